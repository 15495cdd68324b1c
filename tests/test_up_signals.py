"""``impctl up`` never orphans the stack: Ctrl-C typed into a terminal with the output piped through ``tee``, a
hang-up, a broken stdout, an exception in the launcher, a second SIGTERM; and a stale state does not block."""

from __future__ import annotations

import fcntl
import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from services.impctl.compose import load_compose
from services.impctl.supervisor import Supervisor, UpOptions, launch_running, process_start_ticks
from tests.procs import alive, free_port, impctl_env

ROOT = Path(__file__).resolve().parents[1]
STACK = ("router", "recorder", "gateway")
"""The default launch: the robot process (gateway) runs the controller, trajectory and FT estimator."""
# Two services that print all the time (their output must be drained to the end) and know nothing of zenoh.
CHATTY = """
services:
  first:
    command: ["python", "-c", "import time\\nwhile True:\\n    print('tick ' * 20, flush=True)\\n    time.sleep(0.005)"]
  second:
    command: ["python", "-c", "{second}"]
    depends_on:
      first:
        condition: service_started
"""
PRINTER = "import time\\nwhile True:\\n    print('tock ' * 20, flush=True)\\n    time.sleep(0.005)"
# Ignores SIGINT: only SIGTERM (after the grace period) ends it.
STUBBORN = "import signal, time\\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\\nwhile True:\\n    time.sleep(0.05)"


def _gone(pids, timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.1)
    return [p for p in pids if alive(p)]


def _kill(pids) -> None:
    for pid in pids:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


class Terminal:
    """A pseudo-terminal with ``bash -c COMMAND`` as its session leader, as a person's terminal window: what
    is typed goes to the master, and Ctrl-C (``\\x03``) makes the line discipline signal the foreground group."""

    def __init__(self, command: str, cwd: Path) -> None:
        self.master, slave = os.openpty()
        self.output = bytearray()

        def take_terminal() -> None:  # in the child: the pty becomes its controlling terminal
            fcntl.ioctl(0, termios.TIOCSCTTY, 0)

        self.shell = subprocess.Popen(["bash", "-c", command], stdin=slave, stdout=slave, stderr=slave, cwd=cwd,
                                      env=impctl_env(), start_new_session=True, preexec_fn=take_terminal)
        os.close(slave)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            if not data:
                return
            self.output.extend(data)

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if match := re.search(pattern, self.output.decode(errors="replace")):
                return match
            if self.shell.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"no {pattern!r} within {timeout_s} s; terminal: {self.output.decode(errors='replace')[-1500:]}")

    def type(self, data: bytes) -> None:
        os.write(self.master, data)

    def hang_up(self) -> None:
        """Close the terminal window: the master goes away, the session gets SIGHUP."""
        os.close(self.master)
        self.master = -1

    def close(self) -> None:
        if self.shell.poll() is None:
            os.killpg(self.shell.pid, signal.SIGKILL)
            self.shell.wait(timeout=10)
        if self.master >= 0:
            os.close(self.master)
        self._reader.join(timeout=5)


def _pids(text: str) -> dict[str, int]:
    listed = re.search(r"pids: (.*?); Ctrl-C", text).group(1)
    return {name: int(pid) for name, pid in (item.split() for item in listed.split(", "))}


def _wait_ready(up: subprocess.Popen) -> dict[str, int]:
    """Read a launcher's binary stdout up to its ready line (failing if it exits first); the pids it lists."""
    ready = b""
    while b"Ctrl-C to stop" not in ready:
        ready += up.stdout.readline()
        assert up.poll() is None, ready
    return _pids(ready.decode())


def _up_command(tmp_path: Path, *args: str) -> str:
    return " ".join([sys.executable, "-m", "services.impctl", "up", "--state-dir", str(tmp_path / "state"), "--no-foxglove",
                     *args])


@pytest.mark.slow
def test_ctrl_c_typed_into_a_terminal_stops_a_launch_piped_through_tee(tmp_path):
    recordings = tmp_path / "recordings"
    log = tmp_path / "up.log"
    command = _up_command(tmp_path, "--port", str(free_port()), "--recordings", str(recordings)) + f" 2>&1 | tee {log}"
    terminal = Terminal(command, ROOT)
    pids: dict[str, int] = {}
    try:
        pids = _pids(terminal.wait_for(r"ready at .*; Ctrl-C to stop", timeout_s=150).group(0))
        assert list(pids) == list(STACK)
        time.sleep(1.0)  # a second of recording
        terminal.type(b"\x03")  # tee dies with it: the launcher's stdout and stderr break while it stops
        assert terminal.shell.wait(timeout=90) == 130  # the pipeline's status: tee killed by SIGINT
        assert _gone(pids.values(), 30) == [], "services orphaned"
        state = json.loads((tmp_path / "state" / "up.json").read_text())
        assert state["state"] == "stopped" and {s["status"] for s in state["services"].values()} == {"stopped"}
        assert not launch_running(state)
        files = sorted(recordings.glob("*.mcap"))
        assert len(files) == 1
        with open(files[0], "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics.message_count > 100  # finalised: summary written
        assert "impctl up: ready at" in log.read_text()
    finally:
        terminal.close()
        _kill(pids.values())


def _chatty(tmp_path: Path, second: str = PRINTER) -> Path:
    compose = tmp_path / "compose.yaml"
    compose.write_text(CHATTY.replace("{second}", second))
    return compose


@pytest.mark.slow
def test_closing_the_terminal_stops_the_launch(tmp_path):
    terminal = Terminal(_up_command(tmp_path, "-f", str(_chatty(tmp_path)), "--port", str(free_port())), ROOT)
    pids: dict[str, int] = {}
    try:
        pids = _pids(terminal.wait_for(r"ready at .*; Ctrl-C to stop", timeout_s=60).group(0))
        state = json.loads((tmp_path / "state" / "up.json").read_text())
        launcher = state["pid"]
        terminal.hang_up()
        assert _gone([launcher, *pids.values()], 30) == []
        assert json.loads((tmp_path / "state" / "up.json").read_text())["state"] == "stopped"
    finally:
        terminal.close()
        _kill(pids.values())


@pytest.mark.slow
def test_a_stalled_reader_never_keeps_the_launch_from_stopping(tmp_path):
    # stderr (the services' echoed output, 20 kB/s here) is a pipe nobody reads: it is full within seconds.
    up = subprocess.Popen(_up_command(tmp_path, "-f", str(_chatty(tmp_path)), "--port", str(free_port())).split(),
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, env=impctl_env())
    reader = threading.Thread()
    try:
        pids = _wait_ready(up)
        reader = threading.Thread(target=up.stdout.read, daemon=True)
        reader.start()
        time.sleep(5.0)
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=30) == 0
        assert _gone(pids.values(), 10) == []
        state = json.loads((tmp_path / "state" / "up.json").read_text())
        assert {s["status"] for s in state["services"].values()} == {"stopped"}
        assert all(s["pid"] for s in state["services"].values())
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(timeout=10)
        if reader.ident is not None:
            reader.join(timeout=5)
        up.stdout.close()
        up.stderr.close()


@pytest.mark.slow
def test_a_broken_stdout_stops_the_launch_and_a_second_sigterm_hurries_it(tmp_path):
    # `impctl up | head -1`: the reader goes away; the launch stops as SIGPIPE would stop any program.
    up = subprocess.Popen(_up_command(tmp_path, "-f", str(_chatty(tmp_path)), "--port", str(free_port()), "--no-echo")
                          .split(), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, cwd=ROOT, env=impctl_env())
    try:
        pids = _wait_ready(up)
        up.stdout.close()  # the next status line meets a closed pipe
        assert up.wait(timeout=30) == 0
        assert _gone(pids.values(), 10) == []
        assert json.loads((tmp_path / "state" / "up.json").read_text())["state"] == "stopped"
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(timeout=10)
    # A service that ignores SIGINT keeps the first stop waiting its grace period; a second SIGTERM cuts it short.
    compose = _chatty(tmp_path, second=STUBBORN)
    up = subprocess.Popen(_up_command(tmp_path, "-f", str(compose), "--port", str(free_port()), "--json", "--no-echo")
                          .split(), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, cwd=ROOT, env=impctl_env(), text=True)
    try:
        line = json.loads(up.stdout.readline())
        while line["event"] != "ready":
            line = json.loads(up.stdout.readline())
        up.send_signal(signal.SIGTERM)
        time.sleep(0.5)
        start = time.monotonic()
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=30) == 0
        assert time.monotonic() - start < 4.0  # not the 5 s grace of SIGINT (then SIGTERM)
        stopped = [json.loads(x) for x in up.stdout.read().splitlines()][-1]
        assert stopped["event"] == "stopped" and stopped["services"]["second"]["stopped_by"] == "SIGTERM"
        assert _gone(line["pids"].values(), 10) == []
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(timeout=10)
        up.stdout.close()


@pytest.mark.slow
def test_an_exception_in_the_launcher_still_stops_every_service_in_reverse_order(tmp_path):
    deployment = load_compose(_chatty(tmp_path), {**os.environ}, set())
    out, err = io.StringIO(), io.StringIO()
    options = UpOptions(prefix="lab/iiwa", endpoint=f"tcp/127.0.0.1:{free_port()}", state_dir=tmp_path / "state",
                        json=True, echo=True, grace_s=2.0)
    supervisor = Supervisor(deployment, options, out, err)

    def broken() -> None:
        raise RuntimeError("the status line could not be built")

    supervisor._supervise_once = broken
    assert supervisor.run(install_signals=False) == 1
    events = [json.loads(line) for line in out.getvalue().splitlines()]
    pids = events[0]["pids"] if events[0]["event"] == "ready" else {}
    stopped = events[-1]
    assert stopped["event"] == "stopped" and list(stopped["services"]) == ["second", "first"]
    assert all(s["stopped_by"] == "SIGINT" for s in stopped["services"].values())
    assert _gone(pids.values(), 5) == [] and len(pids) == 2
    assert "impctl up: the status line could not be built" in err.getvalue()
    assert json.loads((tmp_path / "state" / "up.json").read_text())["state"] == "failed"


def test_a_stale_launch_state_does_not_block_the_next_launch(tmp_path):
    me = {"pid": os.getpid(), "pid_start": process_start_ticks(os.getpid()), "state": "ready"}
    assert launch_running(me)  # a live launcher: refused, as it must be
    assert not launch_running({**me, "pid_start": me["pid_start"] + 1})  # the pid now belongs to another process
    assert not launch_running({**me, "state": "stopped"})
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    assert not launch_running({"pid": dead.pid, "state": "ready"})
    assert not launch_running({"state": "ready"}) and not launch_running({"pid": "x", "state": "ready"})
    # Through `impctl up`: a state left by a launcher that is gone, with its pid reused, is not "already running".
    state = tmp_path / "state"
    state.mkdir()
    (state / "up.json").write_text(json.dumps({**me, "pid_start": me["pid_start"] + 1}))
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = subprocess.run([sys.executable, "-m", "services.impctl", "up", "--state-dir", str(state), "--port",
                                 str(port)], capture_output=True, text=True, cwd=ROOT, env=impctl_env(), timeout=60)
    assert "already running" not in result.stderr
    assert f"port {port} on 127.0.0.1 is already in use" in result.stderr  # the next check refused it instead
