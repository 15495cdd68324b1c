"""Recording one session through the real processes: ``impctl up`` (router, recorder, the composed robot process,
and fri-mock with ``--robot fri-mock``) and ``python -m services.scenario`` with the session's script.

The config and the script go to a temporary folder as the files a person would write (``launch.py``). The stack
runs on its own free loopback port and state folder and records into the session's folder under the session's id.
Its clock runs from the start, so the scenario (started as soon as the stack is ready, so that its own start-up
does not compete with the session) anchors its script a little after the first state it sees with the robot under
control, and announces that origin on ``events``; once the robot state passes the origin plus the session's steps,
the session recorder announces the end there too (``session_end``), and stops the launch with SIGINT, which lets
the recorder finalise. Every process started here is stopped by its PID in a ``finally``, whatever happened.

A session the running clock spoiled (an error event such as fri-mock ending commanding when replies came too late,
or a hold that waits for a person) is not reported: its recording goes to ``discarded/`` beside the others and the
session is recorded again, up to ``ATTEMPTS`` times in all, each retry said through ``on_retry``.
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
from services.experiments.launch import config_toml, on_robot_steps, process_config, robot_period_ms, script_toml
from services.experiments.recording import END_EVENT, ORIGIN_EVENT
from services.experiments.spec import ExperimentError, Session

ROOT = Path(__file__).resolve().parents[2]
ANCHOR_STEPS = 250
"""Steps between the first state the scenario sees under control and its script's step 0: through FRI the
controller's torque ramps in over 0.1 s after the start guard."""
ATTEMPTS = 3
LATCHED_HOLDS = ("reentry", "velocity_limit", "safety_state", "command_mode")
"""FRI holds that last until a person resumes: a session that runs into one is spoiled."""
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


class ClockFailure(ExperimentError):
    """The running clock, not the scenario, spoiled the session: recording it again may succeed."""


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
        self.period_ms = robot_period_ms(self.config, robot)
        self.session = on_robot_steps(session, int(self.period_ms)) if robot == "fri-mock" else session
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
            log = tmp_path / "scenario.log"
            try:
                self._start_up(config_dir, tmp_path)
                self._connect()
                events = self.client.event_queue()
                self._start_scenario(config_path, script_path, log)
                origin = self._wait_origin(events, log)
                self._wait_end(origin, events, log)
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
        return self.recording()

    def recording(self) -> Path:
        files = sorted(self.directory.glob(f"*_{self.session_id}_*.mcap"))
        if not files:
            raise self.fail(f"the recorder wrote no recording of it into {self.directory}")
        if len(files) > 1:
            raise self.fail(f"the recorder split it into {len(files)} files ({', '.join(f.name for f in files)}): an "
                            "experiment's analysis reads one file per session")
        return files[0]

    def discard(self) -> None:
        """Move what a spoiled attempt recorded out of the way (kept, not reported)."""
        aside = self.directory / "discarded"
        for path in self.directory.glob(f"*_{self.session_id}_*.mcap"):
            aside.mkdir(exist_ok=True)
            path.rename(aside / path.name)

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

    def _resume_if_latched(self, state: RobotState) -> None:
        """Before the session: a stall of this machine ended the FRI session and it re-entered: resume, as a person
        would, since nothing of the session has run yet."""
        if state.fri is not None and state.fri.hold_reason == "reentry":
            self.client.request(self.client.keys.gateway_resume,
                                FriResume(source=SOURCE, reason="before the experiment's session"), "gateway")

    def _start_scenario(self, config_path: Path, script_path: Path, log_path: Path) -> None:
        argv = [sys.executable, "-m", "services.scenario", "--script", str(script_path), "--config", str(config_path),
                "--endpoint", self.endpoint, "--ns", self.config.ns, "--robot", self.config.robot, "--mode", self.mode,
                "--anchor", str(ANCHOR_STEPS), "--set", "bus.mode=peer"]
        with open(log_path, "wb") as log:
            self.scenario = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                             cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                             start_new_session=True)

    def _wait_origin(self, events, log_path: Path) -> int:
        """Until the scenario anchors its script (the robot under control); errors before it do not matter."""
        deadline = time.monotonic() + ORIGIN_TIMEOUT_S
        next_look = 0.0
        while time.monotonic() < deadline:
            try:
                event = events.get(timeout=0.1)
            except queue.Empty:
                event = None
            if isinstance(event, Event) and event.code == ORIGIN_EVENT and event.source == "scenario":
                return event.seq
            if self.scenario.poll() is not None:
                raise self.fail(f"the scenario process exited with {self.scenario.returncode} before its script "
                                f"started: {_tail(log_path)}")
            if time.monotonic() >= next_look:
                self._resume_if_latched(self._state())
                next_look = time.monotonic() + 0.5
        state = self._state()
        held = f"; the robot is held ({state.fri.hold_reason if state.fri else 'watchdog'}, " \
               f"{state.fri.session_state if state.fri else ''})" if state.holding else ""
        raise self.fail(f"the scenario process announced no origin ({ORIGIN_EVENT} on events) within "
                        f"{ORIGIN_TIMEOUT_S:g} s{held}: {_tail(log_path) or 'no output'}")

    def _wait_end(self, origin: int, events, log_path: Path) -> None:
        """Until the robot state passes the session's last step; an error, or a hold that waits for a person, ends
        it at once."""
        end = origin + self.session.steps
        period_s = self.period_ms * 1e-3
        # Robot time runs at about wall time; a loaded machine may run it slower (the clock re-anchors when stalled).
        limit_s = 30.0 + 3.0 * self.session.steps * period_s
        deadline = time.monotonic() + limit_s
        seq = origin
        while time.monotonic() < deadline:
            try:
                event = events.get(timeout=0.1)
            except queue.Empty:
                event = None
            if isinstance(event, Event) and event.level == "error":
                kind = ExperimentError if event.code == "scenario_input_refused" else ClockFailure
                raise kind(f"session {self.session_id} ({self.mode}, {self.robot}): {event.source} reported "
                           f"{event.code} during the session: {event.message}")
            if self.scenario.poll() is not None:
                raise self.fail(f"the scenario process exited with {self.scenario.returncode} during the session: "
                                f"{_tail(log_path)}")
            if self.up.poll() is not None:
                raise self.fail(f"`impctl up` exited with {self.up.returncode} during the session: {_tail(self._up_err)}")
            state = self._state()
            seq = state.seq
            if state.fri is not None and state.fri.hold_reason in LATCHED_HOLDS:
                raise ClockFailure(f"session {self.session_id} ({self.mode}, {self.robot}): the FRI gateway holds the "
                                   f"arm ({state.fri.hold_reason}) at step {seq - origin} of the session")
            if seq > end:
                return
        raise self.fail(f"the robot state reached step {seq - origin} of {self.session.steps} within {limit_s:.0f} s: "
                        "the clock did not get to the session's end")


def record_processes(session: Session, directory: Path, session_id: str, *, mode: str, robot: str,
                     on_retry: Callable[[str], None] | None = None) -> Path:
    """Run ``session`` through ``impctl up`` and the scenario process; return its recording. A session the clock
    spoiled is recorded again (``ATTEMPTS`` in all); ``on_retry`` hears why each time."""
    for attempt in range(1, ATTEMPTS + 1):
        recorder = ProcessSession(session, directory, session_id, mode=mode, robot=robot)
        try:
            return recorder.run()
        except ClockFailure as exc:
            recorder.discard()
            if attempt == ATTEMPTS:
                raise ExperimentError(f"{exc} (attempt {attempt} of {ATTEMPTS}: given up)") from None
            if on_retry is not None:
                on_retry(f"{exc} (attempt {attempt} of {ATTEMPTS}: recording it again)")
    raise AssertionError("unreachable")
