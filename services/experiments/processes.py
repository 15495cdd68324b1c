"""Recording one session through the real processes: ``impctl up`` (router, recorder, the composed robot process,
and fri-mock with ``--robot fri-mock``) and ``python -m services.scenario`` with the session's script.

The config and the script go to a temporary folder as the files a person would write (``launch.py``). The stack
runs on its own free loopback port and state folder and records into the session's folder under the session's id.
Its clock runs from the start, so the scenario anchors its script a little after the first state it sees and
announces that origin on ``events``; once the robot state passes the origin plus the session's steps, the session
recorder announces the end there too (``session_end``), and stops the launch with SIGINT, which lets the recorder
finalise. Every process started here is stopped by its PID in a ``finally``, whatever happened.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from common.messages import Event, FriResume, RobotState
from services.experiments.launch import config_toml, process_config, script_toml
from services.experiments.recording import END_EVENT, ORIGIN_EVENT
from services.experiments.spec import ExperimentError, Session

ROOT = Path(__file__).resolve().parents[2]
ANCHOR_STEPS = 100
"""Steps between the first state the scenario sees and its script's step 0 (so that inputs at step 0 and 1 are due
after it has seen a state)."""
START_TIMEOUT_S = 120.0
ORIGIN_TIMEOUT_S = 60.0
COMMANDING_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 60.0
SOURCE = "experiment"


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tail(path: Path, lines: int = 6) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(text[-lines:])


def _stop(proc: subprocess.Popen | None, first: int = signal.SIGINT, grace_s: float = STOP_TIMEOUT_S) -> None:
    """Stop ``proc`` (one we started) by its PID: ``first``, then SIGTERM, then SIGKILL."""
    if proc is None or proc.poll() is not None:
        return
    for sig, wait_s in ((first, grace_s), (signal.SIGTERM, 10.0), (signal.SIGKILL, 10.0)):
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


class _JsonLines:
    """``impctl up --json`` stdout, read on a thread (a launcher whose pipe fills would block)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: queue.Queue[dict] = queue.Queue()
        self.thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self.thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            try:
                self.lines.put(json.loads(line))
            except ValueError:
                continue

    def wait_for(self, event: str, timeout_s: float, alive: Callable[[], bool]) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                item = self.lines.get(timeout=0.2)
            except queue.Empty:
                if not alive():
                    return None
                continue
            if item.get("event") == event:
                return item
        return None


class ProcessSession:
    """One session through the processes; ``run`` returns its recording."""

    def __init__(self, session: Session, directory: Path, session_id: str, *, mode: str, robot: str) -> None:
        self.session, self.directory, self.session_id = session, Path(directory).resolve(), session_id
        self.mode, self.robot = mode, robot
        self.config = process_config(session.config, mode, robot)
        self.port = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.up: subprocess.Popen | None = None
        self.scenario: subprocess.Popen | None = None
        self.client = None

    def fail(self, what: str) -> ExperimentError:
        return ExperimentError(f"session {self.session_id} ({self.mode}, {self.robot}): {what}")

    def run(self) -> Path:
        self.directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="imp-experiment-") as tmp:
            tmp_path = Path(tmp)
            config_dir = tmp_path / "robots"
            config_dir.mkdir()
            config_path = config_dir / f"{self.robot}.toml"
            config_path.write_text(config_toml(self.config))
            script_path = tmp_path / "script.toml"
            script_path.write_text(script_toml(self.session))
            try:
                self._start_up(config_dir, tmp_path)
                self._connect()
                if self.robot == "fri-mock":
                    self._wait_commanding()
                events = self.client.event_queue()
                self._start_scenario(config_path, script_path, tmp_path / "scenario.log")
                origin = self._wait_origin(events, tmp_path / "scenario.log")
                self._wait_end(origin, events, tmp_path / "scenario.log")
                # Said on the bus, so the recording itself holds where the session ended.
                self.client.put(self.client.keys.events, Event(
                    level="info", code=END_EVENT, seq=origin + self.session.steps, source=SOURCE,
                    message=f"session {self.session_id} ended: {self.session.steps} steps from step {origin}"))
                time.sleep(0.3)  # the recorder takes it before the launch stops
            finally:
                _stop(self.scenario)
                if self.client is not None:
                    self.client.close()
                up_rc = self._stop_up()
            if up_rc not in (0, None):
                raise self.fail(f"`impctl up` exited with {up_rc} on stopping: {_tail(tmp_path / 'up.err')}")
        files = sorted(self.directory.glob(f"*_{self.session_id}_*.mcap"))
        if not files:
            raise self.fail(f"the recorder wrote no recording of it into {self.directory}")
        if len(files) > 1:
            raise self.fail(f"the recorder split it into {len(files)} files ({', '.join(f.name for f in files)}): an "
                            "experiment's analysis reads one file per session")
        return files[0]

    # -- the steps ------------------------------------------------------------------------------------------

    def _start_up(self, config_dir: Path, tmp_path: Path) -> None:
        argv = [sys.executable, "-m", "services.impctl", "up", "--robot", self.robot, "--mode", self.mode,
                "--config-dir", str(config_dir), "--recordings", str(self.directory), "--port", str(self.port),
                "--state-dir", str(tmp_path / "state"), "--no-foxglove", "--json", "--no-echo",
                "--start-timeout", str(START_TIMEOUT_S)]
        if self.robot == "fri-mock":
            argv += ["--fri-port", str(free_udp_port())]
        env = {**os.environ, "IMP_SESSION_ID": self.session_id, "PYTHONUNBUFFERED": "1"}
        with open(tmp_path / "up.err", "wb") as err:
            # A session of its own: a Ctrl-C meant for the experiment reaches the launch through ``_stop_up`` only,
            # so the recorder is always finalised in order.
            self.up = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL, text=True,
                                       cwd=ROOT, env=env, start_new_session=True)
        self._up_err = tmp_path / "up.err"
        self._lines = _JsonLines(self.up)
        ready = self._lines.wait_for("ready", START_TIMEOUT_S + 10.0, lambda: self.up.poll() is None)
        if ready is None:
            state = "exited" if self.up.poll() is not None else f"was not ready within {START_TIMEOUT_S:g} s"
            raise self.fail(f"`impctl up` {state}: {_tail(self._up_err)}")

    def _stop_up(self) -> int | None:
        if self.up is None:
            return None
        _stop(self.up)
        self._lines.thread.join(timeout=5.0)
        self.up.stdout.close()
        return self.up.returncode

    def _connect(self) -> None:
        from impedance_stack.client import Robot

        self.client = Robot(self.endpoint, self.config.ns, self.config.robot, timeout_s=5.0, source=SOURCE)
        try:
            self.client.latest_state(timeout_s=30.0)
        except Exception as exc:  # noqa: BLE001 - a missing state is said as one line
            raise self.fail(f"no robot state after `impctl up` was ready: {exc}") from None

    def _state(self) -> RobotState:
        return self.client.latest_state(timeout_s=5.0)

    def _wait_commanding(self) -> None:
        """fri-mock: commanding active, no hold, the controller's torque fully ramped in, before the script starts."""
        deadline = time.monotonic() + COMMANDING_TIMEOUT_S
        state = self._state()
        while time.monotonic() < deadline:
            state = self._state()
            fri = state.fri
            if fri is not None and fri.session_state == "COMMANDING_ACTIVE" and fri.hold_reason == "" \
                    and fri.torque_ramp >= 1.0 and not state.holding:
                return
            if fri is not None and fri.hold_reason == "reentry":
                # A stall of this machine ended the FRI session before the experiment began; it re-entered: resume,
                # as a person would, since nothing of the session has run yet.
                self.client.request(self.client.keys.gateway_resume,
                                    FriResume(source=SOURCE, reason="before the experiment's session"), "gateway")
            time.sleep(0.1)
        fri = state.fri
        seen = "no FRI status" if fri is None else \
            f"{fri.session_state}, quality {fri.quality}, hold {fri.hold_reason or 'none'}, ramp {fri.torque_ramp:.2f}"
        raise self.fail(f"fri-mock's session did not reach COMMANDING_ACTIVE with the controller's torque applied "
                        f"within {COMMANDING_TIMEOUT_S:g} s (last: {seen})")

    def _start_scenario(self, config_path: Path, script_path: Path, log_path: Path) -> None:
        argv = [sys.executable, "-m", "services.scenario", "--script", str(script_path), "--config", str(config_path),
                "--endpoint", self.endpoint, "--ns", self.config.ns, "--robot", self.config.robot, "--mode", self.mode,
                "--anchor", str(ANCHOR_STEPS), "--set", "bus.mode=peer"]
        with open(log_path, "wb") as log:
            self.scenario = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                             cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                             start_new_session=True)

    def _wait_origin(self, events, log_path: Path) -> int:
        deadline = time.monotonic() + ORIGIN_TIMEOUT_S
        while time.monotonic() < deadline:
            try:
                event = events.get(timeout=0.2)
            except queue.Empty:
                if self.scenario.poll() is not None:
                    raise self.fail(f"the scenario process exited with {self.scenario.returncode} before its script "
                                    f"started: {_tail(log_path)}") from None
                continue
            if isinstance(event, Event) and event.code == ORIGIN_EVENT and event.source == "scenario":
                return event.seq
        raise self.fail(f"the scenario process announced no origin ({ORIGIN_EVENT} on events) within "
                        f"{ORIGIN_TIMEOUT_S:g} s: {_tail(log_path) or 'no output'}")

    def _wait_end(self, origin: int, events, log_path: Path) -> None:
        """Until the robot state passes the session's last step; an input the stack refused ends it at once."""
        end = origin + self.session.steps
        # Robot time runs at about wall time; a loaded machine may run it slower (the clock re-anchors when stalled).
        period_s = self.config.fri_mock.send_period_ms * 1e-3 if self.robot == "fri-mock" \
            else 1.0 / self.config.gateway.control_rate_hz
        limit_s = 30.0 + 3.0 * self.session.steps * period_s
        deadline = time.monotonic() + limit_s
        seq = origin
        while time.monotonic() < deadline:
            try:
                event = events.get(timeout=0.1)
            except queue.Empty:
                event = None
            if isinstance(event, Event) and event.level == "error":
                raise self.fail(f"{event.source} reported {event.code} during the session: {event.message}")
            if self.scenario.poll() is not None:
                raise self.fail(f"the scenario process exited with {self.scenario.returncode} during the session: "
                                f"{_tail(log_path)}")
            if self.up.poll() is not None:
                raise self.fail(f"`impctl up` exited with {self.up.returncode} during the session: {_tail(self._up_err)}")
            seq = self._state().seq
            if seq > end:
                return
        raise self.fail(f"the robot state reached step {seq - origin} of {self.session.steps} within {limit_s:.0f} s: "
                        "the clock did not get to the session's end")


def record_processes(session: Session, directory: Path, session_id: str, *, mode: str, robot: str) -> Path:
    """Run ``session`` through ``impctl up`` and the scenario process; return its recording."""
    return ProcessSession(session, directory, session_id, mode=mode, robot=robot).run()
