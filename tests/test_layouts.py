"""The two layouts of the same cores: one process per service (split) and one robot process (composed, the
gateway service running the controller, trajectory generator and FT estimator on the in-process bus, every key
still on zenoh). Byte-identical commands for one scripted lockstep session; the bridge's own rules; and FRI
through fri-mock at 1 ms with the controller inside the gateway's reply path."""

from __future__ import annotations

import json
import math
import threading
import time

import pytest

from common.bus import LocalBus, ZenohBus
from common.bus.bridged import BridgedBus
from common.codec import decode
from common.config import BusConfig
from common.keys import Keys
from common.messages import JointTorqueCommand, RobotState
from tests.procs import Stack

KEYS = Keys()
SCRIPT = """
[[step]]
at_seq = 100
key = "trajectory/goal"
payload = { goal_id = "g1", frame = "relative_base", pose = { position_m = [0.0, 0.03, -0.02], quat_wxyz = [1, 0, 0, 0] } }
[[step]]
at_seq = 300
key = "controller/config"
payload = { stiffness_translational_n_m = [800.0, 300.0, 800.0] }
[[step]]
at_seq = 700
key = "sim/perturb"
payload = { wrench = [0.0, 6.0, -3.0, 0.0, 0.0, 0.3], duration_s = 0.2 }
[[step]]
at_seq = 1100
key = "controller/wrench"
payload = { wrench = [0.0, 0.0, 4.0, 0.0, 0.0, 0.0], frame = "tool" }
"""
STEPS = 1500


def _session_commands(tmp_path, layout: str) -> dict[int, bytes]:
    """The commands of the scripted lockstep session (trajectory and script as clock participants) with the
    robot's services laid out as ``layout``; the first of each seq (a re-sent state gets the same again)."""
    (tmp_path / layout).mkdir()
    script = tmp_path / layout / "script.toml"
    script.write_text(SCRIPT)
    stack = Stack(tmp_path / layout, {"gateway": {"lockstep_participants": ["scenario", "trajectory"]}})
    bus = None
    got: dict[int, bytes] = {}
    try:
        stack.start("router")
        bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        bus.subscribe(KEYS.command, lambda k, p: got.setdefault(json.loads(p)["seq"], p))
        stack.start("scenario", "--script", str(script))
        waiting = 1
        if layout == "split":
            for service in ("controller", "trajectory", "ft_estimator"):
                stack.start(service)
            waiting = 4
        deadline = time.monotonic() + 60
        while len(bus.alive(KEYS.alive_all)) < waiting and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)  # let the subscribers' declarations reach every peer before the clock starts
        stack.start("gateway", *(["--layout", "composed"] if layout == "composed" else []))
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and max(got, default=-1) < STEPS:
            time.sleep(0.1)
        assert max(got, default=-1) >= STEPS, stack.log("gateway")[-2000:]
    finally:
        if bus is not None:
            bus.close()
        stack.stop()
    return got


@pytest.mark.slow
def test_composed_and_split_layouts_give_byte_identical_commands(tmp_path):
    composed = _session_commands(tmp_path, "composed")
    split = _session_commands(tmp_path, "split")
    assert [composed[s] for s in range(STEPS + 1)] == [split[s] for s in range(STEPS + 1)]
    # The script and the goal really acted: the commands change over the session.
    taus = [decode(composed[s], JointTorqueCommand).tau_nm for s in (50, 400, 800, 1400)]
    assert len({tuple(t) for t in taus}) == 4


class _Remote(LocalBus):
    """Stands for the zenoh side of a bridge: keeps what is published, answers what the test sends."""

    def __init__(self) -> None:
        super().__init__()
        self.sent: list[tuple[str, bytes]] = []
        self.remote_subscribers: list[tuple[str, object]] = []
        self.remote_queryables: list[str] = []

    def publisher(self, key: str, *, control: bool = False):
        return lambda payload: self.sent.append((key, payload))

    def subscribe(self, key_expr: str, callback, *, remote_only: bool = False, latest_only: bool = False) -> None:
        assert remote_only
        self.remote_subscribers.append((key_expr, callback))

    def queryable(self, key: str, handler, *, remote_only: bool = False) -> None:
        assert remote_only
        self.remote_queryables.append(key)

    def inject(self, key: str, payload: bytes) -> None:
        for expr, callback in self.remote_subscribers:
            if expr == key:
                callback(key, payload)


def test_the_bridge_mirrors_every_put_and_takes_remote_input_once():
    remote = _Remote()
    bus = BridgedBus(remote)
    try:
        seen: list[tuple[str, bytes]] = []
        bus.subscribe("lab/iiwa/**", lambda k, p: seen.append((k, p)))
        bus.subscribe("lab/iiwa/robot/state", lambda k, p: bus.put("lab/iiwa/robot/command", b"c" + p))
        bus.queryable("lab/iiwa/controller/reference", lambda k, p: b'{"accepted":true}')
        bus.publisher("lab/iiwa/robot/state", control=True)(b"1")
        # Inside: the state, then the command it caused, in order; outside: the same puts, in the same order.
        assert seen == [("lab/iiwa/robot/state", b"1"), ("lab/iiwa/robot/command", b"c1")]
        assert remote.sent == seen
        # A get answered inside the process carries its payload out as a put (a recorder sees the input).
        assert bus.get("lab/iiwa/controller/reference", b"ref") == [("lab/iiwa/controller/reference",
                                                                      b'{"accepted":true}', True)]
        assert remote.sent[-1] == ("lab/iiwa/controller/reference", b"ref")
        assert remote.remote_queryables == ["lab/iiwa/controller/reference"]
        # A sample from outside reaches the subscription it came through, once, on the bridge's thread.
        remote.inject("lab/iiwa/**", b"from outside")
        deadline = time.monotonic() + 2
        while ("lab/iiwa/**", b"from outside") not in seen and time.monotonic() < deadline:
            time.sleep(0.01)
        assert seen.count(("lab/iiwa/**", b"from outside")) == 1
        assert not any(k == "lab/iiwa/robot/command" and p == b"cfrom outside" for k, p in seen)
    finally:
        bus.close()


def test_the_bridge_delivers_inputs_from_outside_during_a_long_delivery_in_order():
    remote = _Remote()
    bus = BridgedBus(remote)
    try:
        order: list[bytes] = []
        inside = threading.Event()

        def slow(key, payload):
            order.append(payload)
            if payload == b"first":
                inside.set()
                time.sleep(0.2)  # meanwhile an input arrives from outside: it waits its turn, on this thread
                bus.put("k", b"second")

        bus.subscribe("k", slow)
        worker = threading.Thread(target=bus.put, args=("k", b"first"))
        worker.start()
        inside.wait(2)
        remote.inject("k", b"outside")
        worker.join(5)
        assert order == [b"first", b"outside", b"second"]
    finally:
        bus.close()


def test_samples_from_outside_keep_their_order_when_a_delivery_starts_between_them():
    """An input and the clock ack after it arrive from zenoh; the first waits in the inbox when a delivery starts
    on the control loop's thread, and the second arrives during that delivery: it must not overtake the first
    (else the gateway steps before the input is applied, and the session differs from the split layout's)."""
    remote = _Remote()
    bus = BridgedBus(remote)
    bus._stop.set()  # hold the inbox thread, so the first sample stays in the inbox
    bus._inbox_ready.set()
    for thread in bus._threads:
        thread.join(2)
    order: list[bytes] = []
    bus.subscribe("lab/iiwa/sim/perturb", lambda k, p: order.append(p))
    bus.subscribe("lab/iiwa/clock/ack", lambda k, p: order.append(p))

    def on_state(key, payload):
        order.append(payload)
        remote.inject("lab/iiwa/clock/ack", b"ack")  # arrives while this delivery runs

    bus.subscribe("lab/iiwa/robot/state", on_state)
    remote.inject("lab/iiwa/sim/perturb", b"perturb")
    bus.publisher("lab/iiwa/robot/state")(b"state")
    assert order == [b"state", b"perturb", b"ack"]


def test_a_zenoh_session_runs_callbacks_of_different_keys_in_arrival_order(tmp_path):
    """An input and the ack after it, on two keys from one process: the receiving session's callbacks see them in
    that order (zenoh-python's default, a thread per subscription, swapped them now and then under load)."""
    stack = Stack(tmp_path)
    sender = receiver = None
    try:
        stack.start("router")
        sender = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        receiver = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        seen: list[tuple[str, int]] = []

        def slow(key, payload):  # Python work in the callback, as a node's would be
            seen.append((key.rsplit("/", 1)[-1], int(payload)))
            sum(range(3000))

        receiver.subscribe("lab/iiwa/sim/perturb", slow)
        receiver.subscribe("lab/iiwa/clock/ack", slow)
        time.sleep(0.5)
        perturb = sender.publisher("lab/iiwa/sim/perturb", control=True)
        ack = sender.publisher("lab/iiwa/clock/ack", control=True)
        n = 2000
        for i in range(n):
            perturb(str(i).encode())
            ack(str(i).encode())
        deadline = time.monotonic() + 20
        while len(seen) < 2 * n and time.monotonic() < deadline:
            time.sleep(0.05)
        assert seen == [(k, i) for i in range(n) for k in ("perturb", "ack")]
    finally:
        for bus in (sender, receiver):
            if bus is not None:
                bus.close()
        stack.stop()


def _stalled_outbox(lossless: bool):
    """A deferred bridge (outbox limit 10) over a transport that stalls until ``release`` is set, with put ``0``
    already in the stalled transport's hands: (bus, put, release, what the transport sent, the drop reports)."""
    release = threading.Event()
    sent: list[bytes] = []

    class Stalled(_Remote):
        def publisher(self, key, *, control=False):
            return lambda payload: (release.wait(5), sent.append(payload))

    reports: list[int] = []
    bus = BridgedBus(Stalled(), deferred=True, lossless=lossless, outbox_limit=10, on_outbox_drop=reports.append)
    put = bus.publisher("lab/iiwa/robot/state", control=True)
    put(b"0")
    deadline = time.monotonic() + 2
    while bus._outbox and time.monotonic() < deadline:  # the outbox thread holds it, in the stalled transport
        time.sleep(0.001)
    return bus, put, release, sent, reports


def test_the_outbox_drops_the_oldest_puts_and_says_so():
    """Deferred (a clock runs the loop): a stalled transport costs the loop nothing; beyond the outbox's limit the
    oldest puts go, each counted and reported."""
    bus, put, release, sent, reports = _stalled_outbox(lossless=False)
    try:
        t0 = time.monotonic()
        for i in range(1, 40):
            put(str(i).encode())
        assert time.monotonic() - t0 < 0.5  # the loop never waited for the transport
        release.set()
        deadline = time.monotonic() + 2
        while len(sent) < 11 and time.monotonic() < deadline:
            time.sleep(0.01)
        # One put was in the transport's hands when it stalled; of the other 39 the newest 10 were kept.
        assert sent == [b"0", *(str(i).encode() for i in range(30, 40))]
        assert bus.outbox_dropped == 29 and reports == list(range(1, 30))
    finally:
        release.set()
        bus.close()


def test_a_lossless_outbox_makes_the_loop_wait_instead_of_dropping():
    """Lockstep: the same stalled transport makes a put that finds the outbox full wait until half of it was sent;
    every put goes out, in order, and nothing is dropped."""
    bus, put, release, sent, reports = _stalled_outbox(lossless=True)
    done = threading.Event()
    try:
        def loop() -> None:
            for i in range(1, 40):
                put(str(i).encode())
            done.set()

        threading.Thread(target=loop, daemon=True).start()
        time.sleep(0.3)
        assert not done.is_set() and bus.outbox_waits == 1  # held at the full outbox while the transport stalls
        assert [p for _, p in bus._outbox] == [str(i).encode() for i in range(1, 12)] and sent == []
        release.set()
        assert done.wait(2)
        deadline = time.monotonic() + 2
        while len(sent) < 40 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sent == [str(i).encode() for i in range(40)]
        assert bus.outbox_dropped == 0 and reports == []
    finally:
        release.set()
        bus.close()


@pytest.mark.slow
def test_fri_composed_at_1_ms_replies_carry_the_torque_of_their_own_state(tmp_path):
    from tests.test_fri_processes import ROBUST, Watch, free_udp_port

    udp = free_udp_port()
    # The emulator's quality rules are relaxed further than the other FRI process tests' (ROBUST): at 1 ms on this
    # shared 2-core machine a loaded moment holds replies back past the next send. A session a stall still ends
    # re-enters, and the gateway's latched holds (re-entry, velocity limit after a stall) are resumed as a person
    # would. What a reply must carry is not relaxed: the checks below are exact. (The 60 s figure with the strict
    # rules is bench/bench_fri.py's.)
    lenient = {**ROBUST, "on_time_fraction": 1.0, "fair_late_fraction": 1.0, "fair_missing_fraction": 1.0,
               "poor_missing_fraction": 1.0, "poor_consecutive_missing": 10000}
    stack = Stack(tmp_path, {"gateway": {"backend": "fri", "mode": "realtime"},
                             "fri": {"bind_address": "127.0.0.1", "port": udp},
                             "fri_mock": {"gateway_port": udp, "send_period_ms": 1, "auto_reenter": True, **lenient}})
    bus = None
    try:
        stack.start("router")
        stack.start("gateway", "--layout", "composed")
        bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        watch = Watch(bus)
        # Raw payloads only, decoded once at the end and new states once each: at 1 kHz on two cores a test that
        # decodes every message as it comes, or every state on each look, takes the cycles the stack needs.
        command_payloads: list[bytes] = []
        bus.subscribe(KEYS.command, lambda k, p: command_payloads.append(p))
        deadline = time.monotonic() + 60
        while len(bus.alive(KEYS.alive_all)) < 4 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert len(bus.alive(KEYS.alive_all)) == 4, stack.log("gateway")
        stack.start("fri_mock")
        # A commanded wrench, so that the controller's torques are not the near-zeros of an arm at rest.
        watch.wait(lambda s: s.fri.session_state == "COMMANDING_ACTIVE", 60, "commanding")
        bus.session.put(KEYS.wrench, b'{"wrench": [0, 0, 2, 0, 0, 0]}')
        deadline = time.monotonic() + 90
        applied: list[RobotState] = []
        looked = 0
        while time.monotonic() < deadline and len(applied) < 500:
            time.sleep(0.5)
            new = watch.since(looked)
            looked += len(new)
            if new and new[-1].fri.hold_reason in ("reentry", "velocity_limit"):
                from services.impctl.cli import main as impctl

                impctl(["--endpoint", stack.endpoint, "resume", "--reason", "test"])
            applied += [s for s in new if s.fri.session_state == "COMMANDING_ACTIVE" and not s.holding
                        and s.fri.torque_ramp == 1.0]
        assert len(applied) >= 500, stack.log("gateway")[-2000:]
        assert applied[0].sample_time_s == pytest.approx(0.001)
        time.sleep(0.5)  # the commands travel apart from the states
        commands: dict[int, list[float]] = {}
        for payload in list(command_payloads):
            command = decode(payload, JointTorqueCommand)
            commands.setdefault(command.seq, command.tau_nm)
        # Every applied reply carried the command computed from the very state it answered: no age, and exactly
        # the torque the controller published for that step (within the limits, so nothing was clamped).
        assert all(s.fri.command_age_s == 0.0 for s in applied)
        assert all(s.fri.replied for s in applied)
        answered = [s for s in applied if s.seq in commands]
        assert len(answered) >= 0.99 * len(applied)
        assert all(s.tau_commanded_nm == commands[s.seq] for s in answered)
        assert any(max(abs(t) for t in s.tau_commanded_nm) > 0.2 for s in answered)  # a real torque, not zeros
        assert applied[-1].cycles_fresh > 0 and stack.alive("gateway")
    finally:
        if bus is not None:
            bus.close()
        stack.stop()


class _SendSpy:
    """The gateway's socket, with each reply's moment noted in ``order``."""

    def __init__(self, sock, order: list) -> None:
        self._sock, self._order = sock, order

    def sendto(self, data, addr):
        self._order.append(("reply", threading.current_thread().name))
        return self._sock.sendto(data, addr)

    def __getattr__(self, name):
        return getattr(self._sock, name)


def test_composed_fri_sends_the_reply_before_any_other_core_runs_then_publishes_on_the_socket_thread():
    import socket

    import msgspec

    from common.bus import LocalBus
    from common.config import StackConfig
    from services.composed import Composition
    from tests.test_fri_gateway import CMD_ACTIVE, CMD_WAIT, MON_READY, monitoring
    from tests.test_fri_processes import free_udp_port

    config = msgspec.convert({"gateway": {"backend": "fri", "mode": "realtime"},
                              "fri": {"bind_address": "127.0.0.1", "port": free_udp_port(), "start_guard_s": 0.0,
                                      "torque_ramp_s": 0.0}}, StackConfig)
    bus = LocalBus()
    composition = Composition(bus, config)
    node = composition.gateway
    order: list = []
    for topic in ("robot/state", "robot/command", "controller/status", "ft/wrench", "trajectory/status"):
        bus.subscribe(f"{KEYS.prefix}/{topic}", lambda k, p, t=topic: order.append((t, threading.current_thread().name)))
    node.sock = _SendSpy(node.sock, order)
    robot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sessions = [MON_READY] * 3 + [CMD_WAIT] * 3 + [CMD_ACTIVE] * 5
        for counter, session in enumerate(sessions, start=1):
            order.clear()
            robot.sendto(monitoring(counter, session), ("127.0.0.1", config.fri.port))
            node._cycle()  # on this thread, as the socket thread would
        me = threading.current_thread().name
        # The last cycle: the reply first, then the state (which runs the estimator and the trajectory generator),
        # then what the controller published while computing that reply; all on the socket's thread.
        topics = [t for t, _ in order]
        assert topics[0] == "reply" and topics[1] == "robot/state", topics
        assert topics.index("robot/command") > topics.index("ft/wrench") > topics.index("robot/state")
        assert topics.count("robot/command") == 1 and topics.count("controller/status") == 1
        assert {thread for _, thread in order} == {me}
        state = node.core.state()
        assert state.fri.session_state == "COMMANDING_ACTIVE" and state.fri.command_age_s == 0.0 and not state.holding
        # Outside the reply path, the controller's outputs are not held: a rejected config says so at once.
        events: list[bytes] = []
        bus.subscribe(KEYS.events, lambda k, p: events.append(p))
        bus.put(f"{KEYS.prefix}/controller/config", b'{"stiffness_translational_n_m": -1}')
        assert any(b"rejected" in e for e in events), events
    finally:
        robot.close()
        node.sock.close()
        bus.close()


def test_the_robot_process_refuses_to_start_beside_a_running_controller():
    from common.config import StackConfig
    from services.composed import RobotProcess

    remote = _Remote()
    remote.declare_token("lab/iiwa/@alive/controller")
    with pytest.raises(ValueError, match="lab/iiwa/@alive/controller already run.*use the split layout"):
        RobotProcess(remote, StackConfig())


def test_the_robot_process_batches_what_it_publishes_for_observers(tmp_path):
    """Over a real router: the composed robot process declares its zenoh publishers batched (all its control loops
    run inside it), while a service of the split layout keeps express publishers for its cross-process loop."""
    from common.bus import ZenohBus
    from common.config import BusConfig, StackConfig
    from services.composed import RobotProcess
    from tests.procs import Stack

    stack = Stack(tmp_path)
    stack.start("router")
    remote = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
    split = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
    try:
        assert remote.express and split.express
        robot = RobotProcess(remote, StackConfig())
        assert remote.express is False and split.express is True
        robot.stop()
    finally:
        remote.close()
        split.close()
        stack.stop()


def test_fri_spin_reads_from_shortly_before_the_next_message_is_due_and_blocks_after_a_silence():
    """``[fri] spin_us``: after a datagram the next is due one send period after its kernel arrival; the socket is
    read in a loop from ``spin_us`` before that (a datagram waiting is taken at once); with nothing coming the loop
    ends ``spin_us`` after the due time and the thread blocks, and after a silence nothing is due any more."""
    import socket

    import msgspec

    from common.bus import LocalBus
    from common.config import StackConfig
    from services.composed import Composition
    from tests.test_fri_gateway import MON_READY, monitoring
    from tests.test_fri_processes import free_udp_port

    config = msgspec.convert({"gateway": {"backend": "fri", "mode": "realtime"},
                              "fri": {"bind_address": "127.0.0.1", "port": free_udp_port(), "spin_us": 300.0}},
                             StackConfig)
    bus = LocalBus()
    node = Composition(bus, config).gateway
    robot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert node._due_ns is None
        robot.sendto(monitoring(1, MON_READY), ("127.0.0.1", config.fri.port))
        time.sleep(0.01)
        node._cycle()  # the first message: its send period is now known
        period_ns = int(node.core.robot.send_period_s * 1e9)
        assert period_ns == 2_000_000  # the message's own send period
        sent_ns = time.perf_counter_ns()
        robot.sendto(monitoring(2, MON_READY), ("127.0.0.1", config.fri.port))
        time.sleep(0.01)
        read_ns = time.perf_counter_ns()
        got = node._read()
        assert got is not None and node.core.take_datagram(got[0], time.monotonic_ns(), 0)
        # Due one period after the kernel's arrival stamp (between the send and the read, 10 ms before the read),
        # not one period after the read.
        assert sent_ns + period_ns - 1_000_000 <= node._due_ns <= read_ns + period_ns - 5_000_000
        robot.sendto(monitoring(3, MON_READY), ("127.0.0.1", config.fri.port))
        time.sleep(0.005)
        got = node._receive()  # overdue by more than spin_us: read once, taken at once
        assert got is not None and node.core.take_datagram(got[0], time.monotonic_ns(), 0)
        assert node.core.robot.counter == 3
        t0 = time.perf_counter()
        assert node._receive() is None  # nothing comes: spin ends, then 0.2 s of blocking
        assert 0.19 < time.perf_counter() - t0 < 1.0
        assert node._due_ns is None
    finally:
        robot.close()
        node.sock.close()
        bus.close()


def test_under_sched_fifo_the_spin_is_capped_and_the_bridged_bus_threads_run_one_level_below():
    """A SCHED_FIFO thread that spins through most of each period exhausts the kernel's real-time budget (95 % of
    every second by default) and is then stopped for the rest of the second: under ``thread_priority`` the spin is
    capped to a quarter of the default send period, said in the ``fri_priority`` event. The composed robot process runs its
    bus threads under SCHED_FIFO one level below, so the normal scheduler never parks one holding the interpreter.
    Where the kernel refuses SCHED_FIFO, nothing is capped and the event says why."""
    import os
    import threading

    import msgspec

    from common.bus import LocalBus
    from common.bus.bridged import BridgedBus
    from common.config import StackConfig
    from services.composed import Composition
    from tests.test_fri_processes import free_udp_port

    config = msgspec.convert({"gateway": {"backend": "fri", "mode": "realtime"},
                              "fri": {"bind_address": "127.0.0.1", "port": free_udp_port(), "spin_us": 600.0,
                                      "thread_priority": 20}}, StackConfig)
    bus = LocalBus()
    events = []
    bus.subscribe("lab/iiwa/events", lambda k, p: events.append(p))
    node = Composition(bus, config).gateway
    granted = []

    def fifo_thread():
        node._run_under_fifo()
        granted.append(os.sched_getscheduler(0) == os.SCHED_FIFO)

    try:
        worker = threading.Thread(target=fifo_thread)
        worker.start()
        worker.join(5.0)
        text = b" ".join(events).decode()
        assert granted and "fri_priority" in text
        if granted[0]:
            assert node._spin_ns == 250_000  # a quarter of the 1 ms default send period
            assert "spin_us 600 capped to 250 us" in text
        else:
            assert node._spin_ns == 600_000 and "refused" in text
    finally:
        node.sock.close()
        bus.close()

    bridged = BridgedBus(LocalBus(), deferred=True, thread_priority=19)
    try:
        time.sleep(0.2)
        policies = {t.name: os.sched_getscheduler(t.native_id) for t in bridged._threads}
        assert set(policies) == {"bus-inbox", "bus-outbox"}
        if bridged.threads_priority_refused:
            assert set(policies.values()) == {os.SCHED_OTHER}
        else:
            assert set(policies.values()) == {os.SCHED_FIFO}
            assert {os.sched_getparam(t.native_id).sched_priority for t in bridged._threads} == {19}
    finally:
        bridged.close()


def test_the_composed_reply_path_hands_the_controller_a_control_state_that_the_published_state_completes():
    """Before each reply the controller gets the control state: the message's robot state as the reply finds it,
    without the session report (``fri`` None) and the poses (NaN). After the reply the published state is that
    state completed with what the reply decided (torque sent, hold, command counts), ``fri`` and the poses (the
    model's, at the message's q); every other field is the same. The controller ignores ``fri`` and the poses: a
    second controller fed the published states, with the reply's fields as the control state had them, gives the
    very command bytes each reply was computed from."""

    import msgspec

    from common.codec import encode
    from common.config import StackConfig
    from common.robot_model import load_pinocchio
    from services.composed import Composition
    from services.controller.core import ImpedanceController
    from services.fri_mock.core import MockController
    from services.gateway.fri_core import FriGatewayCore, PinocchioKinematics
    from services.gateway.fri_output import POSES_AFTER_REPLY
    from tests.test_fri_processes import free_udp_port

    config = msgspec.convert({"gateway": {"backend": "fri", "mode": "realtime"},
                              "fri": {"bind_address": "127.0.0.1", "port": free_udp_port()},
                              "fri_mock": {"send_period_ms": 1}}, StackConfig)
    mock, recorder = MockController(config), FriGatewayCore(config.fri)
    messages, t = [], 0
    while len(messages) < 600:  # a session up to commanding (answered by a bare core), then 600 messages
        data = mock.tick(t)
        mock.mark_sent(t)
        reply = recorder.on_datagram(data, t)
        if reply is not None:
            mock.on_datagram(reply, t + 100_000)
        if mock.session == 4:
            messages.append(data)
        t += mock.period_ns
    bus = LocalBus()
    composition = Composition(bus, config)
    node, core = composition.gateway, composition.gateway.core
    commands: list[bytes] = []
    bus.subscribe(node.keys.command, lambda k, p: commands.append(p))
    shadow = ImpedanceController(load_pinocchio(config.tool), config.controller)
    reply_fields = ("tau_commanded_nm", "holding", "cycles_fresh", "cycles_late", "cycles_missed", "fri")
    pose_fields = ("pose_flange_base", "pose_tool_base")
    kinematics = PinocchioKinematics(config.tool)
    checked = applying = 0
    try:
        for i, data in enumerate(messages):
            assert core.take_datagram(data, i * 1_000_000, 0)
            control = core.control_state()
            assert control.fri is None and core.control_state() is control  # built once per message
            command = node.reply_path.answer(control)
            core.submit_command(command, node.keys.command)
            assert core.reply(i * 1_000_000) is not None
            published = core.state()
            node._publish(published, core.drain_events())
            node._release()
            assert published.fri is not None and published.seq == control.seq
            assert (control.pose_flange_base, control.pose_tool_base) == (POSES_AFTER_REPLY, POSES_AFTER_REPLY)
            assert math.isnan(control.pose_tool_base.quat_wxyz[0])
            assert (published.pose_flange_base, published.pose_tool_base) == kinematics.poses(published.q_rad)
            for field in RobotState.__struct_fields__:
                if field not in reply_fields + pose_fields:
                    assert getattr(published, field) == getattr(control, field), field
            assert published.tau_commanded_nm == core._tau_sent and published.holding == core.holding
            as_given = msgspec.structs.replace(published, **{f: getattr(control, f) for f in reply_fields[:-1]})
            assert encode(shadow.step(as_given).command) == commands[-1] == encode(command)
            checked += 1
            applying += not published.holding
    finally:
        node.sock.close()
        bus.close()
    assert checked == 600 and applying > 300  # past the start guard (0.25 s), the torques applied
