"""fri-mock's pure core (the emulated KUKA controller) against the FRI gateway's core and the impedance
controller, in one process with exact timing: the session walk, quality rules, reply validation, and the
foundation's hold and spring through FRI."""

import msgspec
import numpy as np
import pytest

from common.config import StackConfig
from common.fri import fri_messages_pb2 as pb
from common.fri import wire
from common.fri.wire import COMMAND_MESSAGE_ID
from common.messages import FriResume, Perturbation
from common.robot_model import load_pinocchio
from services.controller.core import ImpedanceController
from services.fri_mock.core import MockController
from services.gateway.fri_core import FriGatewayCore, PinocchioKinematics

PERIOD_MS = 2
_PIN = None


def config(fri_mock=None, fri=None, controller=None) -> StackConfig:
    data = {"fri_mock": {"send_period_ms": PERIOD_MS, **(fri_mock or {})}, "fri": fri or {}, "controller": controller or {}}
    return msgspec.convert(data, StackConfig)


class Loop:
    """mock.tick -> gateway -> mock (reply after ``latency_ns``) and gateway state -> controller -> gateway."""

    def __init__(self, cfg: StackConfig, controller: bool = True) -> None:
        global _PIN
        self.mock = MockController(cfg)
        self.gw = FriGatewayCore(cfg.fri, PinocchioKinematics(cfg.tool))
        if controller and _PIN is None:
            _PIN = load_pinocchio(cfg.tool)
        self.ctl = ImpedanceController(_PIN, cfg.controller) if controller else None
        self.t_ns = 0
        self.latency_ns = 100_000
        self.drop = False
        self.states = []
        self.events = []

    def step(self, n: int = 1, keep: bool = True) -> None:
        for _ in range(n):
            data = self.mock.tick(self.t_ns)
            self.mock.mark_sent(self.t_ns)
            reply = self.gw.on_datagram(data, self.t_ns)
            if reply is not None and not self.drop and self.latency_ns < self.mock.period_ns:
                self.mock.on_datagram(reply, self.t_ns + self.latency_ns)
            state = self.gw.state()
            if keep:
                self.states.append(state)
            if self.ctl is not None:
                self.gw.submit_command(self.ctl.step(state).command)
            self.events += self.gw.drain_events() + self.mock.drain_events()
            self.t_ns += self.mock.period_ns

    def until(self, predicate, limit: int = 5000) -> int:
        for i in range(limit):
            self.step()
            if predicate(self.states[-1]):
                return i + 1
        raise AssertionError(f"not reached in {limit} cycles; last events: {[e.message for e in self.events[-5:]]}")

    def first(self, source: str, code: str, text: str = ""):
        return next(e for e in self.events if e.source == source and e.code == code and text in e.message)

    def applying(self) -> int:
        return self.until(lambda s: s.fri.session_state == "COMMANDING_ACTIVE" and not s.holding)


def test_session_walk_and_its_timing():
    loop = Loop(config())
    loop.applying()
    ready = loop.first("fri_mock", "fri_mock_state", "-> MONITORING_READY")
    wait = loop.first("fri_mock", "fri_mock_state", "-> COMMANDING_WAIT")
    active = loop.first("fri_mock", "fri_mock_state", "-> COMMANDING_ACTIVE")
    applied = loop.first("gateway", "fri_applying")
    # The quality window (100 cycles) fills, then 0.5 s in READY, 0.1 s of synchronisation, the 0.25 s guard.
    assert ready.seq == 100
    assert wait.seq - ready.seq == 250
    assert active.seq - wait.seq == 50
    assert applied.seq - active.seq == 125
    walk = [s.fri.session_state for s in loop.states]
    assert [x for i, x in enumerate(walk) if i == 0 or walk[i - 1] != x] == [
        "MONITORING_WAIT", "MONITORING_READY", "COMMANDING_WAIT", "COMMANDING_ACTIVE"]
    assert loop.states[-1].fri.quality == "EXCELLENT"
    assert loop.mock.invalid_total == 0


def test_hold_and_spring_through_fri_match_the_simulation():
    stiffness, force = 500.0, 10.0
    loop = Loop(config(controller={"stiffness_translational_n_m": [stiffness] * 3}))
    loop.applying()
    p0 = np.asarray(loop.states[-1].pose_tool_base.position_m)
    n0 = len(loop.states)
    loop.step(1500)  # 3 s
    drift = max(np.linalg.norm(np.asarray(s.pose_tool_base.position_m) - p0) for s in loop.states[n0:])
    assert drift < 1e-3
    loop.mock.submit_perturbation(Perturbation(wrench=[0.0, force, 0.0, 0.0, 0.0, 0.0]))
    loop.step(1500)
    deflection = np.asarray(loop.states[-1].pose_tool_base.position_m) - p0
    assert deflection[1] == pytest.approx(force / stiffness, rel=0.03)
    assert abs(deflection[0]) < 0.03 * force / stiffness and abs(deflection[2]) < 0.03 * force / stiffness
    # The robot's external torque estimate reaches the stack in its own sign: J^T F at the TCP.
    state = loop.states[-1]
    law = loop.ctl.law
    import pinocchio as pin

    J = pin.computeFrameJacobian(law.model, law.data, np.asarray(state.q_rad), law.frame_id, pin.LOCAL_WORLD_ALIGNED)
    assert np.asarray(state.tau_external_nm) == pytest.approx(J.T @ [0.0, force, 0.0, 0.0, 0.0, 0.0], abs=1e-6)
    assert loop.mock.invalid_total == 0 and all(s.fri.session_state == "COMMANDING_ACTIVE" for s in loop.states[n0:])


def test_late_replies_lower_quality_and_end_commanding():
    loop = Loop(config(), controller=False)
    loop.until(lambda s: s.fri.session_state == "COMMANDING_ACTIVE")
    loop.step(100)
    loop.latency_ns = int(0.6 * loop.mock.period_ns)  # later than half the period: late
    n0 = len(loop.states)
    k0 = loop.mock.k
    loop.until(lambda s: s.fri.session_state != "COMMANDING_ACTIVE")
    abort = loop.first("fri_mock", "fri_mock_state", "commanding aborted")
    # fair_late_fraction 0.2 of a 100-cycle window: the 21st late reply makes it FAIR.
    assert abort.seq - k0 == 21 and "quality FAIR" in abort.message
    gw_state = loop.states[-1]
    assert gw_state.fri.session_state == "MONITORING_WAIT" and gw_state.fri.quality == "FAIR"
    assert any(e.code == "fri_commanding_ended" for e in loop.events)
    assert len(loop.states) - n0 == 22  # the gateway sees it in the next message


def test_missing_replies_end_commanding_and_reentry_holds_until_resumed():
    loop = Loop(config(fri_mock={"auto_reenter": True}))
    loop.applying()
    loop.drop = True
    k0 = loop.mock.k
    loop.until(lambda s: s.fri.session_state != "COMMANDING_ACTIVE")
    abort = loop.first("fri_mock", "fri_mock_state", "commanding aborted")
    assert abort.seq - k0 == 5 and "quality POOR" in abort.message  # poor_consecutive_missing
    loop.drop = False
    loop.until(lambda s: s.fri.session_state == "COMMANDING_ACTIVE")
    loop.step(400)  # longer than the start guard and the ramp: still held
    assert all(s.fri.hold_reason == "reentry" for s in loop.states[-300:])
    assert all(s.tau_commanded_nm == [0.0] * 7 for s in loop.states[-300:])
    ok, _ = loop.gw.resume(FriResume(source="test"))
    assert ok
    loop.step(100)
    assert not loop.states[-1].holding and loop.states[-1].fri.torque_ramp == 1.0
    assert loop.mock.entries == 2


def _active_mock():
    """A commanding mock that has just sent message k and waits for its reply."""
    loop = Loop(config(), controller=False)
    loop.until(lambda s: s.fri.session_state == "COMMANDING_ACTIVE")
    loop.step(3)
    loop.mock.tick(loop.t_ns)
    loop.mock.mark_sent(loop.t_ns)
    return loop


def _reply(loop: Loop, *, q=None, tau=None, wrench=False, counter=None, reflected=None, message_id=COMMAND_MESSAGE_ID):
    m = pb.CommandMessage()
    m.header.message_id = message_id
    m.header.sequence_counter = counter if counter is not None else (loop.mock.client_counter + 1) % 2**32
    m.header.reflected_sequence_counter = loop.mock.k if reflected is None else reflected
    measured = loop.mock.sim.q.tolist()
    if q is not False:
        m.command_data.joint_position.value.extend(q if q is not None else measured)
    if tau is not False:
        m.command_data.joint_torque.value.extend(tau if tau is not None else [0.0] * 7)
    if wrench:
        m.command_data.wrench_feed_forward.element.extend([0.0] * 6)
    return m.SerializeToString()


@pytest.mark.parametrize("make,reason", [
    (lambda lp: b"\x12\x34garbage", "garbage or truncated"),
    (lambda lp: _reply(lp, message_id=0x245142), "is not 0x34001"),
    (lambda lp: _reply(lp, tau=False), "TORQUE mode needs command_data.joint_torque"),
    (lambda lp: _reply(lp, q=False), "TORQUE mode needs command_data.joint_position"),
    (lambda lp: _reply(lp, wrench=True), "wrench_feed_forward is not allowed in TORQUE mode"),
    (lambda lp: _reply(lp, tau=[500.0] + [0.0] * 6), "exceeds the joint's limit"),
    (lambda lp: _reply(lp, q=(lp.mock.sim.q + [0.2, 0, 0, 0, 0, 0, 0]).tolist()), "illegal axis delta"),
    (lambda lp: _reply(lp, q=(lp.mock.sim.q + [0.01, 0, 0, 0, 0, 0, 0]).tolist()), "exceeds vmax * dt"),
    (lambda lp: _reply(lp, q=lp.mock.sim.q.tolist()[:6]), "has 6 values"),
    (lambda lp: _reply(lp, counter=lp.mock.client_counter - 3), "client sequence counter went from"),
    (lambda lp: _reply(lp, reflected=lp.mock.k + 7), "which the robot never sent"),
])
def test_invalid_replies_end_commanding_with_the_reason(make, reason):
    loop = _active_mock()
    loop.mock.on_datagram(make(loop), loop.t_ns + 100_000)
    loop.mock.tick(loop.t_ns + loop.mock.period_ns)
    events = loop.mock.drain_events()
    assert [e.code for e in events if e.code != "fri_mock_quality"] == ["fri_mock_invalid_reply", "fri_mock_state"]
    assert reason in events[0].message and "commanding aborted: invalid reply" in events[-1].message
    assert loop.mock.session == wire.MONITORING_READY  # quality is still GOOD: READY, not WAIT


def test_commanding_wait_requires_the_ipo_position_mirrored():
    loop = Loop(config(), controller=False)
    loop.until(lambda s: s.fri.session_state == "COMMANDING_WAIT")
    loop.mock.tick(loop.t_ns)
    loop.mock.mark_sent(loop.t_ns)
    q = (np.asarray(loop.mock.ipo_q) + 1e-3).tolist()
    loop.mock.on_datagram(_reply(loop, q=q), loop.t_ns + 100_000)
    loop.mock.tick(loop.t_ns + loop.mock.period_ns)
    assert loop.mock.session == wire.MONITORING_READY and "must mirror it" in loop.mock.last_invalid


def test_control_requests_are_checked_and_applied_at_the_next_tick():
    loop = Loop(config(fri_mock={"auto_start_s": None}), controller=False)
    ok, reason = loop.mock.request("start")
    assert not ok and "needs MONITORING_READY" in reason
    assert not loop.mock.request("jump")[0]
    loop.until(lambda s: s.fri.session_state == "MONITORING_READY")
    loop.step(300)
    assert loop.states[-1].fri.session_state == "MONITORING_READY"  # no automatic start
    assert loop.mock.request("start")[0]
    loop.until(lambda s: s.fri.session_state == "COMMANDING_ACTIVE")
    assert loop.mock.request("stop")[0]
    loop.step(2)
    assert loop.states[-1].fri.session_state == "MONITORING_READY"
    assert loop.mock.request("close")[0]
    loop.step(2)
    assert loop.states[-1].fri.session_state == "IDLE" and loop.gw._replied is False
    assert loop.mock.request("open")[0]
    loop.until(lambda s: s.fri.session_state == "MONITORING_READY")
    assert any(e.code == "fri_session_closed" for e in loop.events)


def test_fri_2_7_messages_carry_pose_redundancy_and_external_force():
    cfg = config(fri_mock={"version": "2.7"}, fri={"version": "2.7"})
    mock = MockController(cfg)
    mock.submit_perturbation(Perturbation(wrench=[0.0, 0.0, -5.0, 0.0, 0.0, 0.0]))
    mock.tick(0)
    datagram = mock.tick(2_000_000)
    m = wire.decode_monitoring(datagram, f=mock.features)
    assert len(datagram) == len(m.SerializeToString()) + 8  # framed
    md = m.monitor_data
    assert not md.HasField("commanded_joint_position") and len(md.measured_cartesian_pose.values) == 7
    flange = mock.sim.state().pose_flange_base.position_m
    assert list(md.measured_cartesian_pose.values)[:3] == pytest.approx([1000 * x for x in flange])
    assert md.measured_redundancy.value == pytest.approx(md.measured_joint_position.value[2])
    # externalForce: sign -1 times the push on the tool in tool-frame components; the tool points down, so the
    # base-frame -5 N along z is +5 N along the tool's z, and the sign makes it -5.
    assert list(md.external_force.element) == pytest.approx([0.0, 0.0, -5.0, 0.0, 0.0, 0.0], abs=1e-3)
    assert len(mock.tick(4_000_000)) < wire.MAX_DATAGRAM_BYTES


def test_a_2_7_session_runs_framed_both_ways_and_a_version_mismatch_is_refused_on_both_sides():
    loop = Loop(config(fri_mock={"version": "2.7"}, fri={"version": "2.7"}), controller=False)
    loop.until(lambda s: s.fri.session_state == "COMMANDING_ACTIVE")
    assert loop.mock.invalid_total == 0 and loop.gw.rejected == 0
    # A 2.5 gateway behind a 2.7 robot: every framed message is rejected, nothing answered, the session never opens.
    mixed = Loop(config(fri_mock={"version": "2.7"}, fri={"version": "2.5"}), controller=False)
    mixed.step(200)
    assert mixed.gw.rejected == 200 and mixed.mock.invalid_total == 0 and mixed.mock.session == wire.MONITORING_WAIT
    assert mixed.first("gateway", "fri_rejected")
    # A 2.7 gateway behind a 2.5 robot: the other way round.
    mixed = Loop(config(fri_mock={"version": "2.5"}, fri={"version": "2.7"}), controller=False)
    mixed.step(200)
    assert mixed.gw.rejected == 200 and mixed.mock.session == wire.MONITORING_WAIT
    assert "frame says the message is" in mixed.first("gateway", "fri_rejected").message


def test_a_reply_is_timed_by_its_kernel_arrival_not_by_when_the_emulator_got_round_to_it():
    import socket
    import time

    from common.bus import LocalBus
    from services.fri_mock.node import FriMockNode

    loop = _active_mock()
    cfg = config(fri_mock={"bind_address": "127.0.0.1", "bind_port": 0})
    node = FriMockNode(LocalBus(), cfg)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert node._kernel_stamps
        node.core = loop.mock
        loop.mock.mark_sent(time.perf_counter_ns())
        client.sendto(_reply(loop), node.sock.getsockname())
        time.sleep(0.03)  # the emulator busy elsewhere for 30 ms (15 periods) before it reads the socket
        with node._lock:
            node._take_replies()
        reply = loop.mock._reply
        # Loopback delivers in well under a millisecond; stamped on reading, the latency would be over 30 ms.
        assert reply is not None and reply.outcome == "on_time", reply
        assert reply.latency_ns < 0.5 * loop.mock.period_ns
    finally:
        client.close()
        node.sock.close()


@pytest.mark.parametrize("period_ms, frequency_hz", [(4, 10.0), (1, 10.0), (4, 50.0)])
def test_the_robots_position_servo_holds_and_settles_without_coupling(period_ms, frequency_hz):
    """The emulated controller's hold (monitoring): from a 0.01 rad offset on every joint the arm settles on the hold
    position and stays at rest. The per-joint servo it replaced grew a 1e-9 rad/s departure to over 1 rad/s at 4 ms."""
    robot = MockController(config(fri_mock=dict(send_period_ms=period_ms, hold_frequency_hz=frequency_hz)))
    q_hold = robot.sim.q
    robot.q_hold = q_hold + 0.01
    peak = 0.0
    for _ in range(int(round(3.0 / robot.period_s))):  # 3 s
        robot._step_plant()
        peak = max(peak, float(np.abs(robot.sim.dq).max()))
    assert np.abs(robot.sim.q - robot.q_hold).max() < 1e-6
    assert np.abs(robot.sim.dq).max() < 1e-5
    assert peak < 0.8  # no fast joint on the way (at 4 ms the servo is capped at 10 Hz)
