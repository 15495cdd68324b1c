"""The FRI path as separate processes: router, FRI gateway, controller and fri-mock (the emulated KUKA controller)
over UDP on loopback. The session walk, the foundation's hold and spring, bad datagrams, a killed controller,
late replies and re-entry.

Send period 4 ms (KUKA's torque-overlay examples use up to 5 ms): on this shared 2-core machine, with other
test runs beside it, a cross-process Python controller did not keep its commands within the 20 ms stale timeout
at 2 ms, and the arm then floats under the push (the 2 ms path is measured in bench/bench_fri.py and runs in
test_fri_mock.py in one process). The emulator's quality thresholds are relaxed (``ROBUST``) because this shared 2-core
machine stalls processes for tens of milliseconds now and then; the rules themselves are tested exactly in
test_fri_mock.py.
"""

from __future__ import annotations

import collections
import signal
import socket
import threading
import time

import numpy as np
import pytest

from common.bus import ZenohBus
from common.codec import decode, encode
from common.config import BusConfig
from common.fri import fri_messages_pb2 as pb
from common.fri.wire import COMMAND_MESSAGE_ID, MONITOR_MESSAGE_ID
from common.keys import Keys
from common.messages import Event, JointTorqueCommand, Perturbation, RobotState
from tests.procs import Stack, resume_latched_holds

KEYS = Keys()
ROBUST = {"poor_consecutive_missing": 100, "poor_missing_fraction": 0.6, "fair_missing_fraction": 0.4,
          "fair_late_fraction": 0.6, "publish_truth": False}


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Watch:
    """States, commands and events of the running stack, decoded lazily."""

    def __init__(self, bus) -> None:
        self.states: list[bytes] = []
        self.commands: list[bytes] = []
        self.events: list[bytes] = []
        bus.subscribe(KEYS.state, lambda k, p: self.states.append(p))
        bus.subscribe(KEYS.command, lambda k, p: self.commands.append(p))
        bus.subscribe(KEYS.events, lambda k, p: self.events.append(p))

    def state(self, i: int = -1) -> RobotState:
        return decode(self.states[i], RobotState)

    def since(self, n: int) -> list[RobotState]:
        return [decode(p, RobotState) for p in self.states[n:]]

    def event_list(self) -> list[Event]:
        return [decode(p, Event) for p in list(self.events)]

    def event(self, predicate, timeout_s: float = 3.0) -> Event:
        """The first event that matches, waiting for it (events travel apart from the states)."""
        deadline = time.monotonic() + timeout_s
        while True:
            found = [e for e in self.event_list() if predicate(e)]
            if found or time.monotonic() > deadline:
                assert found, f"no such event; last: {[e.message for e in self.event_list()[-8:]]}"
                return found[0]
            time.sleep(0.05)

    def steps(self, n: int, timeout_s: float = 30.0) -> list[RobotState]:
        """The states of the next ``n`` robot steps: robot time, which runs slower than the wall clock whenever
        this machine stalls the emulator."""
        start = len(self.states)
        first = self.wait(lambda s: True, timeout_s, "a state").seq
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.state().seq < first + n:
            time.sleep(0.02)
        assert self.state().seq >= first + n, f"{n} steps not within {timeout_s} s"
        return self.since(start)

    def wait(self, predicate, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.states:
                s = self.state()
                if predicate(s):
                    return s
            time.sleep(0.02)
        last = self.state().fri if self.states else None
        raise AssertionError(f"{what} not within {timeout_s} s; last FRI status: {last}; "
                             f"events: {[e.message for e in self.event_list()[-8:]]}")


def start_fri_stack(tmp_path, period_ms: int, fri_mock: dict | None = None, gateway_port: int | None = None,
                    mock_target: int | None = None):
    """Router, FRI gateway and controller; fri-mock once both are alive (so their start-up does not load it).
    fri-mock sends to ``mock_target`` (a relay) when given, else straight to the gateway's port."""
    udp = gateway_port or free_udp_port()
    config = {
        "gateway": {"backend": "fri", "mode": "realtime"},
        "fri": {"bind_address": "127.0.0.1", "port": udp},
        "fri_mock": {"gateway_port": mock_target or udp, "send_period_ms": period_ms, **ROBUST, **(fri_mock or {})},
    }
    stack = Stack(tmp_path, config)
    stack.start("router")
    stack.start("gateway")
    stack.start("controller")
    bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
    watch = Watch(bus)
    deadline = time.monotonic() + 30
    while len(bus.alive(KEYS.alive_all)) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(bus.alive(KEYS.alive_all)) == 2, stack.log("gateway") + stack.log("controller")
    stack.start("fri_mock")
    return stack, bus, watch, udp


def _monitoring(counter: int) -> pb.MonitoringMessage:
    m = pb.MonitoringMessage()
    m.header.message_id, m.header.sequence_counter, m.header.reflected_sequence_counter = MONITOR_MESSAGE_ID, counter, 0
    m.monitor_data.measured_joint_position.value.extend([0.0] * 7)
    m.connection_info.session_state = pb.SESSION_COMMANDING_ACTIVE
    m.connection_info.quality = pb.QUALITY_EXCELLENT
    m.ipo_data.command_mode = pb.COMMAND_TORQUE
    return m


def bad_datagrams() -> dict[str, bytes]:
    full = _monitoring(10**6).SerializeToString()
    wrong_id = _monitoring(10**6)
    wrong_id.header.message_id = COMMAND_MESSAGE_ID
    missing = _monitoring(10**6)
    missing.connection_info.ClearField("quality")
    return {
        "garbage": b"\x8f\xff\x00not FRI at all\xff",
        "truncated": full[: len(full) - 20],
        "wrong id": wrong_id.SerializeToString(),
        "missing required": missing.SerializePartialToString(),
    }


@pytest.mark.slow
def test_fri_session_walk_hold_spring_bad_datagrams_and_a_killed_controller(tmp_path):
    period_s, stiffness, force = 0.004, 500.0, 10.0
    # The robot application's joint impedance gets some damping here: the gateway's fallback (zero overlay,
    # position following the measurement) leaves the holding to it, and the push below must not accelerate a
    # free arm whenever this machine stalls the controller for longer than the stale timeout.
    # auto_reenter: should this loaded machine stall a reply long enough to end commanding, the session comes back
    # (and the gateway holds until resumed, which the end of this test handles).
    stack, bus, watch, udp = start_fri_stack(tmp_path, 4, {"joint_damping_nm_s_rad": 2.0, "auto_reenter": True})
    try:
        t0 = time.monotonic()
        active = watch.wait(lambda s: s.fri.session_state == "COMMANDING_ACTIVE" and not s.holding, 30, "applying")
        walk_s = time.monotonic() - t0
        states = watch.since(0)
        seen = [s.fri.session_state for s in states]
        order = [x for i, x in enumerate(seen) if i == 0 or seen[i - 1] != x]
        assert order[-4:] == ["MONITORING_WAIT", "MONITORING_READY", "COMMANDING_WAIT", "COMMANDING_ACTIVE"], order
        # Hold: the impedance controller keeps the TCP where the session started, for 3 s.
        p0 = np.asarray(active.pose_tool_base.position_m)
        held = watch.steps(int(3.0 / period_s))
        drift = max(np.linalg.norm(np.asarray(s.pose_tool_base.position_m) - p0) for s in held)
        assert drift < 1e-3
        # Spring: 10 N along y at the TCP, pushed into the emulated robot as in the simulation.
        bus.session.put(KEYS.perturb, encode(Perturbation(wrench=[0.0, force, 0.0, 0.0, 0.0, 0.0])))
        watch.steps(int(3.0 / period_s))
        # Steady state only: steps with the controller in charge for the last 0.5 s. Whenever this machine stalls
        # the controller beyond the stale timeout the gateway gives zero overlay and the push moves the arm; that
        # is the fallback doing its job, not the spring.
        settled: list[RobotState] = []
        last_hold = -(10**9)
        for _ in range(4):
            window = watch.steps(int(1.0 / period_s))
            for st in window:
                if st.holding:
                    last_hold = st.seq
                elif st.seq - last_hold > 0.5 / period_s:
                    settled.append(st)
            if len(settled) >= 100:
                break
        assert len(settled) >= 100, collections.Counter(st.fri.hold_reason for st in window)
        deflection = np.median([np.asarray(st.pose_tool_base.position_m) - p0 for st in settled], axis=0)
        spread = np.ptp([st.pose_tool_base.position_m[1] for st in settled])
        # 8 %: across processes on this machine the commands are often 2-5 steps (8-20 ms) old, and with that
        # delay the loop rings (runs gave 20.0-21.2 mm, spreads up to 9 mm). With exact timing (one process,
        # test_fri_mock.py) the same path gives F/K within 3 %.
        assert deflection[1] == pytest.approx(force / stiffness, rel=0.08), (deflection, spread)
        assert abs(deflection[0]) < 0.08 * force / stiffness and abs(deflection[2]) < 0.08 * force / stiffness
        # The robot's own external torque estimate, in the stack's sign, is what the push applies.
        assert np.median([s.tau_external_nm[0] for s in window]) != 0.0
        # Bad datagrams at the gateway's port: each rejected with an event, nothing else disturbed.
        rejected_before = watch.state().fri.datagrams_rejected
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for data in bad_datagrams().values():
                s.sendto(data, ("127.0.0.1", udp))
                time.sleep(0.05)
        time.sleep(0.5)
        rejections = [e for e in watch.event_list() if e.code == "fri_rejected"]
        assert len(rejections) >= 1  # repeats within event_interval_s are folded into one event with a count
        assert watch.state().fri.datagrams_rejected - rejected_before == 4
        assert watch.state().fri.session_state == "COMMANDING_ACTIVE" and stack.alive("gateway")
        # A killed controller: zero overlay within the stale timeout, position following the measurement.
        bus.session.put(KEYS.perturb, encode(Perturbation(wrench=[0.0] * 6, duration_s=0.0)))
        time.sleep(1.0)
        n2 = len(watch.states)
        stack.kill("controller", signal.SIGKILL)
        time.sleep(1.0)
        last_command = max(decode(c, JointTorqueCommand).seq for c in watch.commands)
        after = watch.since(n2)
        fallback = next(s for s in after if s.fri.hold_reason == "stale_command")
        age_s = (fallback.seq - last_command) * period_s
        # The test sees the controller's commands on its own link: the gateway may have had its last one a step
        # earlier (or never, when the kill caught it in flight), so the age it judged can be one period more.
        assert 0.02 - period_s < age_s <= 0.02 + 2 * period_s
        later = [s for s in after if s.seq > fallback.seq]
        assert later and all(s.tau_commanded_nm == [0.0] * 7 for s in later)
        assert all(s.fri.q_commanded_sent_rad == s.q_rad for s in later[5:])
        assert all(s.fri.session_state == "COMMANDING_ACTIVE" for s in after)  # the robot saw no gap
        assert any(e.code == "fri_stale_command" for e in watch.event_list())
        # The controller comes back: its torques ramp in again by themselves.
        stack.start("controller")
        back = watch.wait(lambda s: (not s.holding and s.fri.torque_ramp == 1.0) or s.fri.hold_reason == "reentry", 30,
                          "a restarted controller applied")
        if back.fri.hold_reason == "reentry":
            # The session was re-entered meanwhile (a stall during the controller's start-up): resume, as a person would.
            from services.impctl.cli import main as impctl

            assert impctl(["--endpoint", stack.endpoint, "resume", "--reason", "test"]) == 0
            watch.wait(lambda s: not s.holding and s.fri.torque_ramp == 1.0, 30, "resumed after re-entry")
        print(f"\nwalk {walk_s:.2f} s, hold drift {drift * 1e3:.3f} mm, spring {deflection[1] * 1e3:.3f} mm "
              f"(spread {spread * 1e3:.3f} mm) vs "
              f"F/K {force / stiffness * 1e3:.1f} mm, fallback after {age_s * 1e3:.1f} ms")
    finally:
        bus.close()
        stack.stop()


class Relay:
    """UDP between fri-mock and the gateway, delaying the replies on demand (loopback only)."""

    def __init__(self, gateway_port: int) -> None:
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.port = self.front.getsockname()[1]
        self.gateway = ("127.0.0.1", gateway_port)
        self.delay_s = 0.0
        self.mock: tuple | None = None
        self._queue: collections.deque = collections.deque()
        self._stop = threading.Event()
        for sock in (self.front, self.back):
            sock.settimeout(0.1)
        self._threads = [threading.Thread(target=t, daemon=True) for t in (self._forward, self._backward, self._deliver)]
        for t in self._threads:
            t.start()

    def _forward(self) -> None:
        while not self._stop.is_set():
            try:
                data, self.mock = self.front.recvfrom(4096)
                self.back.sendto(data, self.gateway)
            except (TimeoutError, OSError):
                continue

    def _backward(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.back.recv(4096)
            except (TimeoutError, OSError):
                continue
            if self.delay_s > 0.0:
                self._queue.append((time.perf_counter() + self.delay_s, data))
            elif self.mock is not None:
                self.front.sendto(data, self.mock)

    def _deliver(self) -> None:
        while not self._stop.is_set():
            if not self._queue:
                time.sleep(0.0002)
                continue
            due, data = self._queue[0]
            while time.perf_counter() < due:
                pass
            self._queue.popleft()
            self.front.sendto(data, self.mock)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        self.front.close()
        self.back.close()


@pytest.mark.slow
def test_late_replies_end_commanding_and_reentry_holds_until_impctl_resume(tmp_path):
    from services.impctl.cli import main as impctl

    period_ms = 4
    relay = None
    stack = bus = None
    try:
        udp = free_udp_port()
        relay = Relay(udp)
        stack, bus, watch, _ = start_fri_stack(tmp_path, period_ms, {"auto_reenter": True, "joint_damping_nm_s_rad": 2.0},
                                               gateway_port=udp, mock_target=relay.port)
        watch.wait(lambda s: s.fri.session_state == "COMMANDING_ACTIVE" and not s.holding, 30, "applying")
        # A steady second of commanding first: on a loaded machine a stalled start can end it once by itself.
        steady_cycles = int(1.0 / (period_ms * 1e-3))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            window = watch.steps(steady_cycles)
            if all(st.fri.session_state == "COMMANDING_ACTIVE" for st in window):
                break
            if watch.state().fri.hold_reason == "reentry":
                assert impctl(["--endpoint", stack.endpoint, "resume", "--reason", "test"]) in (0, 1)
        relay.delay_s = 0.75 * period_ms * 1e-3  # after half the period: late
        late_from = watch.state().fri.robot_sequence_counter
        t0 = time.monotonic()
        left = watch.wait(lambda s: s.fri.session_state != "COMMANDING_ACTIVE", 10, "commanding ended")
        drop_s = time.monotonic() - t0
        abort = watch.event(lambda e: e.code == "fri_mock_state" and "commanding aborted" in e.message and e.seq >= late_from)
        assert left.fri.quality in ("FAIR", "POOR") and left.fri.session_state == "MONITORING_WAIT", abort.message
        assert "quality FAIR" in abort.message or "quality POOR" in abort.message
        ended = watch.event(lambda e: e.code == "fri_commanding_ended")
        drop_cycles = abort.seq - late_from
        assert 5 <= drop_cycles <= 150  # 61 late of 100 cycles make it FAIR; missing ones (a loaded machine) sooner
        assert ended.source == "gateway"
        # Timely replies again: quality recovers, the emulator re-enters commanding, the gateway holds.
        relay.delay_s = 0.0
        watch.wait(lambda s: s.fri.session_state == "COMMANDING_ACTIVE", 15, "commanding re-entered")
        held = [s for s in watch.steps(int(1.0 / (period_ms * 1e-3))) if s.fri.session_state == "COMMANDING_ACTIVE"]
        assert len(held) > 100  # longer than the start guard and the ramp
        assert all(s.fri.hold_reason == "reentry" and s.tau_commanded_nm == [0.0] * 7 for s in held)
        assert any(e.code == "fri_reentry_hold" for e in watch.event_list())
        # (Should the loaded machine end commanding once more meanwhile, even between the look and the resume, the
        # hold stays and the resume is refused: wait for commanding and resume again.)
        deadline = time.monotonic() + 30
        while True:
            watch.wait(lambda s: s.fri.session_state == "COMMANDING_ACTIVE", 15, "commanding")
            resumed_rc = impctl(["--endpoint", stack.endpoint, "resume", "--reason", "test"])
            if resumed_rc == 0 or time.monotonic() > deadline:
                break
        assert resumed_rc == 0
        # The arm may have drifted during the hold; the spring then pulls it back fast enough to trip the velocity
        # guard (a latched hold): resume that too, as a person would, until the controller is applied at full ramp.
        resume_latched_holds(watch.state, lambda: impctl(["--endpoint", stack.endpoint, "resume", "--reason", "test"]))
        resumed = watch.wait(lambda s: not s.holding and s.fri.torque_ramp == 1.0, 5, "resumed")
        assert resumed.fri.session_state == "COMMANDING_ACTIVE"
        assert impctl(["--endpoint", stack.endpoint, "resume"]) == 1  # nothing left to resume
        print(f"\nlate replies ended commanding after {drop_cycles} cycles ({drop_s:.2f} s wall)")
    finally:
        if bus is not None:
            bus.close()
        if stack is not None:
            stack.stop()
        if relay is not None:
            relay.close()

