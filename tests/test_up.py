"""``impctl up`` end to end: the README's launch, the zenoh command line, restarts, Ctrl-C, detach, errors."""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from common.bus import ZenohBus
from common.codec import decode
from common.config import BusConfig
from common.keys import Keys
from common.messages import ControllerStatus, JointTorqueCommand, RobotState
from tests.procs import free_port, impctl_env, readme_zenoh_session, resume_latched_holds, router_and_one

ROOT = Path(__file__).resolve().parents[1]
KEYS = Keys()
STACK = ("router", "recorder", "gateway", "controller", "trajectory", "ft_estimator")
COMPOSED = ("router", "recorder", "gateway")
"""The processes of the composed layout (the default): the gateway service runs controller, trajectory and FT."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    try:  # a zombie child of ours counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


class JsonLines:
    """The JSON lines of a process's stdout, read by a thread."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.q: queue.Queue = queue.Queue()
        self.seen: list[dict] = []
        self.thread = threading.Thread(target=self._pump, args=(proc.stdout,), daemon=True)
        self.thread.start()

    def _pump(self, stream) -> None:
        for line in stream:
            try:
                self.q.put(json.loads(line))
            except ValueError:
                pass

    def wait_for(self, event: str, timeout: float, **match) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                item = self.q.get(timeout=0.2)
            except queue.Empty:
                continue
            self.seen.append(item)
            if item.get("event") == event and all(item.get(k) == v for k, v in match.items()):
                return item
        raise AssertionError(f"no {event} {match} within {timeout} s; last: {self.seen[-3:]}")


def _impctl(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.impctl", *args], capture_output=True, text=True, cwd=ROOT,
                          env=impctl_env(), timeout=timeout)


def _start_up(tmp_path: Path, *args: str, foxglove_port: int | None = None) -> tuple[subprocess.Popen, JsonLines]:
    """``impctl up`` in the foreground with JSON lines on stdout, its state in ``tmp_path``; the live view only with
    ``foxglove_port``."""
    view = ["--foxglove-port", str(foxglove_port)] if foxglove_port else ["--no-foxglove"]
    up = subprocess.Popen([sys.executable, "-m", "services.impctl", "up", *args, "--state-dir", str(tmp_path / "state"),
                           "--json", "--no-echo", *view], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          cwd=ROOT, env=impctl_env())
    return up, JsonLines(up)


def _end_up(up: subprocess.Popen, lines: JsonLines, bus, pids: list[int]) -> None:
    """Whatever a test left running: the client session, the launcher, any service (by PID)."""
    if bus is not None:
        bus.close()
    if up.poll() is None:
        up.kill()
        up.wait(timeout=10)
    lines.thread.join(timeout=5)
    up.stdout.close()
    up.stderr.close()
    for pid in pids:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["composed", "split"])
def test_up_as_in_the_readme_zenoh_cli_goal_restart_and_ctrl_c(tmp_path, layout):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    recordings = tmp_path / "recordings"
    up, lines = _start_up(tmp_path, "--port", str(port), "--recordings", str(recordings),
                          *(["--layout", layout] if layout == "split" else []))
    processes = STACK if layout == "split" else COMPOSED
    pids: list[int] = []
    bus = None
    try:
        ready = lines.wait_for("ready", timeout=120)
        assert list(ready["pids"]) == list(processes)
        pids = list(ready["pids"].values())
        bus = ZenohBus(BusConfig(endpoint=endpoint), mode="client")
        commands: dict[int, list[float]] = {}
        statuses: list[ControllerStatus] = []
        bus.subscribe(KEYS.command, lambda k, p: commands.setdefault((c := decode(p, JointTorqueCommand)).seq, c.tau_nm))
        bus.subscribe(KEYS.controller_status, lambda k, p: statuses.append(decode(p, ControllerStatus)))

        # The README's zenoh command-line session, run as written (only the port differs).
        outputs = {}
        for line in readme_zenoh_session(port):
            result = subprocess.run(["bash", "-c", f'{readme_zenoh_session(port)[0]}; {line}'] if not line.startswith("Z=")
                                    else ["true"], capture_output=True, text=True, timeout=30, env=impctl_env())
            assert result.returncode in (0, 124), (line, result.stderr[-500:])
            outputs[line] = result.stdout
        config_line = next(v for k, v in outputs.items() if "get -s lab/iiwa/controller/config" in k)
        assert json.loads(config_line.strip().splitlines()[-1])["stiffness_translational_n_m"] == [800.0] * 3
        state_line = next(v for k, v in outputs.items() if "robot/state" in k)
        state = decode(state_line.strip().splitlines()[0].encode(), RobotState)
        assert state.seq > 0 and len(state.q_rad) == 7
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not (statuses and statuses[-1].stiffness_effective[0] > 799.0):
            time.sleep(0.2)
        assert statuses[-1].stiffness_effective[:3] == pytest.approx([800.0] * 3, abs=1.0)  # seen in the status
        goal_line = next(v for k, v in outputs.items() if "get -s lab/iiwa/trajectory/status" in k)
        goal_status = json.loads(goal_line.strip().splitlines()[-1])
        # The README waits 2 s for the 3 cm goal; on a loaded machine the lockstep session runs slower than that
        # assumes, so ask again (the same get) until it reports the goal's end.
        deadline = time.monotonic() + 30
        while goal_status["last_goal_state"] != "done" and time.monotonic() < deadline:
            time.sleep(0.5)
            goal_status = json.loads(bus.get(KEYS.trajectory_status)[0][1])
        assert (goal_status["last_goal_id"], goal_status["last_goal_state"]) == ("cli", "done"), goal_status

        # A goal through impctl, waited for.
        goal = _impctl("--endpoint", endpoint, "--json", "goto", "0", "-0.04", "0.02", "--relative", "--wait")
        assert goal.returncode == 0, goal.stderr
        assert json.loads(goal.stdout)["state"] == "done"

        if layout == "split":
            # Kill the controller: restart: on-failure brings it back, and it starts bumpless.
            before = max(commands)
            os.kill(ready["pids"]["controller"], signal.SIGKILL)
            restart = lines.wait_for("service_restart", timeout=30, service="controller")
            pids.append(restart["pid"])
            deadline = time.monotonic() + 40
            while time.monotonic() < deadline and max(commands) < before + 2000:
                time.sleep(0.2)
            assert max(commands) >= before + 2000, "the controller did not resume"
        else:
            # Kill the robot process: restart: on-failure brings the whole robot back, its clock from step 0.
            os.kill(ready["pids"]["gateway"], signal.SIGKILL)
            restart = lines.wait_for("service_restart", timeout=30, service="gateway")
            pids.append(restart["pid"])
            commands.clear()
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and len(commands) < 2000:
                time.sleep(0.2)
            assert len(commands) >= 2000 and min(commands) < 1000, "the robot process did not come back"
        seqs = sorted(commands)
        taus = np.array([commands[s] for s in seqs])
        steps = np.abs(np.diff(taus, axis=0)).max(axis=1)
        rate_limit_step = 1000.0 * 1e-3  # torque_rate_limit_nm_s * dt
        assert steps.max() <= rate_limit_step + 1e-9, (steps.max(), seqs[int(steps.argmax())])
        assert seqs == list(range(seqs[0], seqs[-1] + 1))  # no step was made without a command
        # The launcher's status line samples the robot state over a short window before each line only.
        for _ in range(10):  # just after the restart a window may hold no state, or only its last few
            robot = lines.wait_for("status", timeout=10)["robot"]
            if robot is not None and robot.get("rate_hz") and robot["window_s"] > 0.2:
                break
        assert robot["rate_hz"] > 50 and robot["samples"] > 10 and 0.2 < robot["window_s"] < 0.35, robot

        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=60) == 0, up.stderr.read()[-2000:]
        stopped = lines.wait_for("stopped", timeout=5)
        assert stopped["exit_code"] == 0 and set(stopped["services"]) == set(processes)
        assert all(s["stopped_by"] == "SIGINT" for s in stopped["services"].values()), stopped
        time.sleep(0.5)
        assert not [pid for pid in pids if _alive(pid)]
        files = sorted(recordings.glob("*.mcap"))
        assert len(files) == 1
        with open(files[0], "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics.message_count > 5000  # finalised: summary and index
        topics = {c.topic for c in summary.channels.values()}
        assert {"lab/iiwa/robot/state", "lab/iiwa/robot/command", "lab/iiwa/trajectory/goal"} <= topics
    finally:
        _end_up(up, lines, bus, pids)


@pytest.mark.slow
def test_detached_up_status_logs_and_down(tmp_path):
    port = free_port()
    state_dir = tmp_path / "state"
    common = ["--state-dir", str(state_dir)]
    result = _impctl("up", "--port", str(port), "--recordings", str(tmp_path / "rec"), "--detach", "--json", "--no-foxglove",
                     *common,
                     timeout=150)
    assert result.returncode == 0, result.stderr
    ready = json.loads(result.stdout)
    pids = [s["pid"] for s in ready["services"].values()] + [ready["pid"]]
    try:
        assert all(_alive(p) for p in pids)
        status = _impctl("--endpoint", f"tcp/127.0.0.1:{port}", "--json", "status")
        assert status.returncode == 0, status.stderr
        services = json.loads(status.stdout)["services"]
        assert all(services[name]["alive"] for name in STACK if name != "router")
        assert services["gateway"]["rate_hz"] > 50 and services["ft_estimator"]["rate_hz"] > 50
        logs = _impctl("logs", "gateway", *common)
        assert logs.returncode == 0 and "gateway: running as lab/iiwa (lockstep)" in logs.stdout
        missing = _impctl("logs", "nobody", *common)
        assert missing.returncode == 1 and "services: gateway, recorder, router" in missing.stderr  # composed
        again = _impctl("up", "--port", str(free_port()), *common)
        assert again.returncode == 1 and "already running" in again.stderr
        down = _impctl("down", *common)
        assert down.returncode == 0, down.stderr
        time.sleep(0.5)
        assert not [p for p in pids if _alive(p)]
        assert json.loads((state_dir / "up.json").read_text())["state"] == "stopped"
        assert _impctl("down", *common).returncode == 1
    finally:
        for pid in pids:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
def test_launch_errors_are_one_line(tmp_path):
    # A port in use.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        result = _impctl("up", "--port", str(busy), "--state-dir", str(tmp_path / "a"))
    assert result.returncode == 1 and f"port {busy} on 127.0.0.1 is already in use" in result.stderr
    assert result.stderr.count("\n") == 1
    # A robot without a config.
    result = _impctl("up", "--robot", "fri", "--config-dir", str(tmp_path), "--state-dir", str(tmp_path / "b"))
    assert result.returncode == 1 and "no robot config" in result.stderr and result.stderr.count("\n") == 1
    # A service that dies during start-up (as one without its model would): named, with its last words.
    compose = tmp_path / "compose.yaml"
    compose.write_text(router_and_one(
        "gateway", "import sys; print('model file not found: iiwa14.xml', file=sys.stderr); sys.exit(2)", restart="on-failure"))
    result = _impctl("up", "-f", str(compose), "--port", str(free_port()), "--state-dir", str(tmp_path / "c"), "--no-echo")
    assert result.returncode == 1
    assert "impctl up: gateway exited with code 2 during start-up" in result.stderr
    assert "    model file not found: iiwa14.xml" in result.stderr
    assert "Traceback" not in result.stderr
    assert re.search(r"impctl up: stopping .*router\nimpctl up: stopped", result.stdout)


@pytest.mark.slow
def test_up_through_the_fri_path_against_fri_mock(tmp_path):
    port, fri_port = free_port(), _free_udp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    up, lines = _start_up(tmp_path, "--robot", "fri-mock", "--port", str(port), "--fri-port", str(fri_port),
                          "--recordings", str(tmp_path / "rec"))
    pids: list[int] = []
    bus = None
    try:
        ready = lines.wait_for("ready", timeout=120)
        assert list(ready["pids"]) == ["router", "recorder", "fri_mock", "gateway"]  # the composed layout
        pids = list(ready["pids"].values())
        bus = ZenohBus(BusConfig(endpoint=endpoint), mode="client")
        states: list[RobotState] = []
        bus.subscribe(KEYS.state, lambda k, p: states.append(decode(p, RobotState)))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (states and states[-1].fri is not None
                                                   and states[-1].fri.session_state == "COMMANDING_ACTIVE"
                                                   and states[-1].fri.hold_reason == ""):
            if states and states[-1].fri is not None and states[-1].fri.hold_reason == "reentry":
                # A stall of this shared machine ended the session once; it re-entered: resume, as a person would.
                _impctl("--endpoint", endpoint, "resume", "--reason", "test")
            time.sleep(0.2)
        assert states[-1].fri.session_state == "COMMANDING_ACTIVE" and states[-1].fri.hold_reason == ""
        assert states[-1].sample_time_s == pytest.approx(0.004)
        start = np.array(states[-1].pose_tool_base.position_m)
        goal = _impctl("--endpoint", endpoint, "--json", "goto", "0", "0.03", "0", "--relative", "--wait")
        assert goal.returncode == 0, goal.stderr
        assert json.loads(goal.stdout)["state"] == "done"
        time.sleep(0.5)
        # A stall of this machine may have ended the session or tripped a hold during the goal: resume latched holds
        # as a person would, until the controller is applied again at full ramp; the arm then goes on to the goal.
        resume_latched_holds(lambda: states[-1], lambda: _impctl("--endpoint", endpoint, "resume", "--reason", "test"))
        time.sleep(1.0)
        moved = np.array(states[-1].pose_tool_base.position_m) - start
        assert moved == pytest.approx([0.0, 0.03, 0.0], abs=0.005)
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=60) == 0
        time.sleep(0.5)
        assert not [pid for pid in pids if _alive(pid)]
    finally:
        _end_up(up, lines, bus, pids)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
