"""The FRI gateway's pure core: replies per session state and version, counters, every safety rule, refusals."""

import math

import msgspec
import numpy as np
import pytest

from common.config import FriConfig
from common.fri import fri_messages_pb2 as pb
from common.fri import wire
from common.fri.wire import COMMAND_MESSAGE_ID, MONITOR_MESSAGE_ID
from common.messages import FriResume, JointTorqueCommand
from common.robot_model import TORQUE_LIMIT_NM, VELOCITY_LIMIT_RAD_S
from services.gateway.fri_core import FriGatewayCore

Q0 = [0.0, 0.4117, 0.0, -1.4609, 0.0, 1.269, 0.0]
PERIOD_MS = 2
DT = PERIOD_MS * 1e-3
IDLE, MON_WAIT, MON_READY, CMD_WAIT, CMD_ACTIVE = range(5)


def monitoring(counter: int, session: int, q=None, *, ipo=None, mode: int = pb.COMMAND_TORQUE, quality: int = 3,
               version: str = "1.15", multiplier: int = 1, tau_ext=None, safety: int = 0) -> bytes:
    f = wire.features(version)
    m = pb.MonitoringMessage()
    m.header.message_id, m.header.sequence_counter, m.header.reflected_sequence_counter = MONITOR_MESSAGE_ID, counter, 0
    m.robot_info.number_of_joints = 7
    m.robot_info.safety_state = safety
    m.robot_info.drive_state.extend([2] * 7)
    m.robot_info.operation_mode = 2
    m.robot_info.control_mode = 2
    q = Q0 if q is None else q
    m.monitor_data.measured_joint_position.value.extend(q)
    m.monitor_data.measured_torque.value.extend([1.0] * 7)
    m.monitor_data.external_torque.value.extend(tau_ext or [0.5] * 7)
    if f.commanded_joint_position:
        m.monitor_data.commanded_joint_position.value.extend(q)
    m.monitor_data.timestamp.sec = 1000 + counter * PERIOD_MS // 1000
    m.monitor_data.timestamp.nanosec = (counter * PERIOD_MS % 1000) * 1_000_000
    m.connection_info.session_state = session
    m.connection_info.quality = quality
    m.connection_info.send_period_ms = PERIOD_MS
    m.connection_info.receive_multiplier = multiplier
    if session in (CMD_WAIT, CMD_ACTIVE):
        m.ipo_data.joint_position.value.extend(ipo or Q0)
    m.ipo_data.command_mode = mode
    m.ipo_data.overlay_type = 1
    data = m.SerializeToString()
    return wire.frame(data) if f.framed else data


def reply_of(data: bytes | None, version: str = "1.15") -> pb.CommandMessage:
    assert data is not None
    return wire.decode_command(data, f=wire.features(version))


class Driver:
    """Feeds the core one monitoring message per period and a controller command answering each state."""

    def __init__(self, **fri) -> None:
        self.core = FriGatewayCore(FriConfig(**fri))
        self.counter = 100
        self.t_ns = 0
        self.events = []

    def step(self, session: int, q=None, *, command: float | None = None, **kw):
        self.counter += 1
        self.t_ns += PERIOD_MS * 1_000_000
        out = self.core.on_datagram(monitoring(self.counter, session, q, **kw), self.t_ns)
        state = self.core.state()
        if command is not None:
            self.core.submit_command(JointTorqueCommand(seq=self.core.seq, tau_nm=[command] * 7))
        self.events += self.core.drain_events()
        return out, state

    def codes(self) -> list[str]:
        return [e.code for e in self.events]

    def walk_to_active(self, command: float = 1.0) -> None:
        for _ in range(3):
            self.step(MON_READY, command=command)
        for _ in range(3):
            self.step(CMD_WAIT, command=command)


def test_idle_gets_no_reply_monitoring_gets_a_header_and_the_counters_count():
    d = Driver(version="2.5")
    out, state = d.step(IDLE, version="2.5")
    assert out is None and state.fri.session_state == "IDLE"
    out, state = d.step(MON_WAIT, version="2.5")
    r = reply_of(out)
    assert len(out) == 10 and not r.HasField("command_data")
    assert (r.header.message_id, r.header.sequence_counter, r.header.reflected_sequence_counter) == (COMMAND_MESSAGE_ID, 0, 102)
    out, state = d.step(MON_READY, version="2.5")
    assert reply_of(out).header.sequence_counter == 1 and state.fri.client_sequence_counter == 1
    assert state.seq == 2 and state.holding and state.fri.hold_reason == "not_commanding"
    assert state.stamp_ns == 1000 * 10**9 + 103 * PERIOD_MS * 10**6  # the robot's timestamp
    assert state.tau_external_nm == [-0.5] * 7  # KUKA's sign turned into the stack's
    assert "fri_state" in d.codes()


def test_1x_monitoring_reply_echoes_the_commanded_joint_position():
    d = Driver(version="1.15")
    out, _ = d.step(MON_WAIT)
    assert list(reply_of(out).command_data.joint_position.value) == Q0
    assert not reply_of(out).command_data.HasField("joint_torque")


def test_receive_multiplier_answers_every_nth_message_only():
    d = Driver()
    answered = [d.step(MON_WAIT, multiplier=3)[0] is not None for _ in range(9)]
    assert answered == [True, False, False] * 3
    assert d.core._client_counter == 3


def test_commanding_wait_mirrors_the_ipo_position_with_zero_torque():
    d = Driver()
    ipo = [q + 0.001 for q in Q0]
    out, state = d.step(CMD_WAIT, ipo=ipo, command=5.0)
    r = reply_of(out)
    assert list(r.command_data.joint_position.value) == ipo
    assert list(r.command_data.joint_torque.value) == [0.0] * 7
    assert state.fri.ipo_q_rad == ipo


def test_start_guard_then_ramp_then_the_controller_torque_with_position_following_the_measurement():
    d = Driver(start_guard_s=0.1, torque_ramp_s=0.04)
    d.walk_to_active(command=10.0)
    sent = []
    for k in range(120):
        q = [a + 1e-4 * k for a in Q0]
        out, state = d.step(CMD_ACTIVE, q, command=10.0)
        r = reply_of(out)
        assert list(r.command_data.joint_position.value) == pytest.approx(q, abs=1e-15)
        sent.append(r.command_data.joint_torque.value[0])
    guard_steps = int(0.1 / DT)
    assert sent[:guard_steps] == [0.0] * guard_steps
    ramp = sent[guard_steps:guard_steps + int(0.04 / DT) + 1]
    assert ramp == pytest.approx([10.0 * i * DT / 0.04 for i in range(len(ramp))])
    assert sent[-1] == 10.0 and state.fri.torque_ramp == 1.0 and not state.holding
    assert state.fri.command_age_s == pytest.approx(DT)  # the freshest command answers the previous state
    assert state.cycles_fresh > 50 and state.cycles_missed == 0
    assert d.codes().count("fri_start_guard") == 1 and "fri_applying" in d.codes()


def test_stale_command_gives_zero_overlay_within_the_timeout_and_recovers_by_itself():
    d = Driver(start_guard_s=0.0, torque_ramp_s=0.0, stale_timeout_s=0.02)
    d.walk_to_active()
    for _ in range(5):
        d.step(CMD_ACTIVE, command=2.0)
    last_seq = d.core._command.seq
    torques = []
    for _ in range(20):  # the controller stops
        out, state = d.step(CMD_ACTIVE)
        torques.append((state.seq, reply_of(out).command_data.joint_torque.value[0], state.fri.hold_reason))
    first_zero = next(seq for seq, t, _ in torques if t == 0.0)
    assert (first_zero - last_seq) * DT == pytest.approx(0.022)  # the first step older than 20 ms
    assert all(t == 2.0 for seq, t, _ in torques if seq < first_zero)
    assert all(reason == "stale_command" for seq, _, reason in torques if seq >= first_zero)
    assert "fri_stale_command" in d.codes()
    assert state.cycles_missed == 20 - (first_zero - last_seq - 1)
    out, _ = d.step(CMD_ACTIVE, command=3.0)  # a command answering an older state is still stale
    out, state = d.step(CMD_ACTIVE, command=3.0)
    assert reply_of(out).command_data.joint_torque.value[0] == 3.0 and not state.holding
    assert d.codes()[-1] == "fri_applying"


def test_reentry_holds_until_resumed_and_resume_is_refused_when_nothing_holds():
    d = Driver(start_guard_s=0.0, torque_ramp_s=0.0)
    assert d.core.resume(FriResume(source="test"))[0] is False
    d.walk_to_active()
    out, _ = d.step(CMD_ACTIVE, command=4.0)
    out, _ = d.step(CMD_ACTIVE, command=4.0)
    assert reply_of(out).command_data.joint_torque.value[0] == 4.0
    d.step(MON_WAIT, quality=1, command=4.0)  # the robot aborts
    d.walk_to_active(command=4.0)
    for _ in range(50):
        out, state = d.step(CMD_ACTIVE, command=4.0)
        assert reply_of(out).command_data.joint_torque.value[0] == 0.0
    assert state.holding and state.fri.hold_reason == "reentry"
    assert "fri_reentry_hold" in d.codes() and "fri_commanding_ended" in d.codes()
    ok, text = d.core.resume(FriResume(source="test", reason="checked the arm"))
    assert ok and "reentry" in text
    out, state = d.step(CMD_ACTIVE, command=4.0)
    assert reply_of(out).command_data.joint_torque.value[0] == 4.0 and not state.holding
    assert d.core.resume()[0] is False  # nothing left to resume


def test_resume_outside_commanding_is_refused_and_the_hold_stays():
    d = Driver(start_guard_s=0.0)
    d.walk_to_active()
    d.step(CMD_ACTIVE, command=1.0)
    d.step(MON_READY)
    d.walk_to_active()
    d.step(CMD_ACTIVE, command=1.0)
    d.step(MON_READY)
    ok, text = d.core.resume()
    assert not ok and "MONITORING_READY" in text
    d.walk_to_active()
    _, state = d.step(CMD_ACTIVE, command=1.0)
    assert state.fri.hold_reason == "reentry"


def test_torques_are_clamped_to_the_joint_limits():
    d = Driver(start_guard_s=0.0, torque_ramp_s=0.0)
    d.walk_to_active()
    d.step(CMD_ACTIVE, command=1000.0)
    out, state = d.step(CMD_ACTIVE, command=-1000.0)
    assert list(reply_of(out).command_data.joint_torque.value) == [float(t) for t in TORQUE_LIMIT_NM]
    assert state.tau_commanded_nm == [float(t) for t in TORQUE_LIMIT_NM]
    out, _ = d.step(CMD_ACTIVE, command=-1000.0)
    assert list(reply_of(out).command_data.joint_torque.value) == [-float(t) for t in TORQUE_LIMIT_NM]
    assert d.codes().count("fri_torque_clamped") == 1  # repeats are throttled (event_interval_s)


def test_position_steps_are_limited_to_vmax_dt():
    d = Driver(start_guard_s=0.0, velocity_limit_fraction=1.0, velocity_filter_s=1.0)
    d.walk_to_active()
    d.step(CMD_ACTIVE, command=0.0)
    jumped = list(Q0)
    jumped[0] += 0.05  # 25 rad/s for one step
    out, _ = d.step(CMD_ACTIVE, jumped, command=0.0)
    sent = list(reply_of(out).command_data.joint_position.value)
    assert sent[0] - Q0[0] == pytest.approx(VELOCITY_LIMIT_RAD_S[0] * DT)
    assert sent[1:] == Q0[1:]
    assert "fri_position_step_limited" in d.codes()


def test_measured_velocity_over_the_limit_holds_until_resumed():
    d = Driver(start_guard_s=0.0, torque_ramp_s=0.0, velocity_filter_s=0.0, velocity_limit_fraction=0.8)
    d.walk_to_active()
    d.step(CMD_ACTIVE, command=1.0)
    q = list(Q0)
    speed = 0.85 * VELOCITY_LIMIT_RAD_S[3]
    q[3] += speed * DT
    out, state = d.step(CMD_ACTIVE, q, command=1.0)
    assert state.dq_rad_s[3] == pytest.approx(speed)
    assert reply_of(out).command_data.joint_torque.value[0] == 0.0 and state.fri.hold_reason == "velocity_limit"
    assert "fri_velocity_limit" in d.codes()
    for _ in range(5):
        out, state = d.step(CMD_ACTIVE, q, command=1.0)  # at rest again: still held
    assert state.fri.hold_reason == "velocity_limit"
    assert d.core.resume()[0]
    out, state = d.step(CMD_ACTIVE, q, command=1.0)
    assert reply_of(out).command_data.joint_torque.value[0] == 1.0


def test_safety_stop_gives_zero_overlay_while_it_lasts():
    d = Driver(start_guard_s=0.0, torque_ramp_s=0.0)
    d.walk_to_active()
    d.step(CMD_ACTIVE, command=1.0)
    out, state = d.step(CMD_ACTIVE, command=1.0, safety=2)
    assert reply_of(out).command_data.joint_torque.value[0] == 0.0 and state.fri.hold_reason == "safety_state"
    assert state.fri.safety_state == "SAFETY_STOP_LEVEL_1"
    out, state = d.step(CMD_ACTIVE, command=1.0)
    assert reply_of(out).command_data.joint_torque.value[0] == 1.0


def test_other_command_modes_mirror_the_robots_path_and_say_so():
    d = Driver(start_guard_s=0.0)
    d.walk_to_active()
    ipo = [q + 0.01 for q in Q0]
    out, state = d.step(CMD_ACTIVE, ipo=ipo, mode=pb.COMMAND_JOINT_POSITION, command=1.0)
    r = reply_of(out)
    assert list(r.command_data.joint_position.value) == ipo and not r.command_data.HasField("joint_torque")
    assert state.fri.hold_reason == "command_mode" and "fri_command_mode" in d.codes()
    out, _ = d.step(CMD_ACTIVE, mode=pb.COMMAND_WRENCH, command=1.0)
    r = reply_of(out)
    assert list(r.command_data.wrench_feed_forward.element) == [0.0] * 6 and len(r.command_data.joint_position.value) == 7


def _valid() -> bytes:
    return monitoring(500, CMD_ACTIVE)


def _wrong_id() -> bytes:
    m = pb.MonitoringMessage.FromString(_valid())
    m.header.message_id = MONITOR_MESSAGE_ID + 1
    return m.SerializeToString()


@pytest.mark.parametrize("data,reason", [
    (b"\x00\x01\x02garbage", "garbage or truncated"),
    (_valid()[:-3], "garbage or truncated"),
    (_wrong_id(), "message id 0x245143 is not 0x245142"),
    (pb.CommandMessage(header=pb.Header(message_id=COMMAND_MESSAGE_ID, sequence_counter=1,
                                        reflected_sequence_counter=1)).SerializeToString(), "is not 0x245142"),
    (pb.MonitoringMessage(header=pb.Header(message_id=MONITOR_MESSAGE_ID, sequence_counter=1)).SerializePartialToString(),
     "lacks required field"),
    (pb.MonitoringMessage(header=pb.Header(message_id=MONITOR_MESSAGE_ID, sequence_counter=1, reflected_sequence_counter=0),
                          connection_info=pb.ConnectionInfo(session_state=2, quality=3)).SerializeToString(),
     "measured_joint_position"),
])
def test_bad_datagrams_are_rejected_with_an_event_and_change_nothing(data, reason):
    d = Driver(start_guard_s=0.0)
    d.walk_to_active()
    before = (d.core.seq, d.core._client_counter, d.core.robot.counter, d.core.stamp_ns)
    out = d.core.on_datagram(data, d.t_ns)
    events = d.core.drain_events()
    assert out is None and not d.core.accepted
    assert (d.core.seq, d.core._client_counter, d.core.robot.counter, d.core.stamp_ns) == before
    assert [e.code for e in events] == ["fri_rejected"] and reason in events[0].message
    assert d.core.rejected == 1
    out, state = d.step(CMD_ACTIVE, command=0.0)  # and the next good message is handled as usual
    assert out is not None and state.fri.datagrams_rejected == 1


def _edited(**changes) -> bytes:
    m = pb.MonitoringMessage.FromString(monitoring(101, CMD_ACTIVE))
    for path, value in changes.items():
        obj = m
        *parents, leaf = path.split("__")
        for p in parents:
            obj = getattr(obj, p)
        if leaf == "value":
            del obj.value[:]
            obj.value.extend(value)
        else:
            obj.ClearField(leaf)
    return m.SerializeToString()


@pytest.mark.parametrize("data,reason", [
    (_edited(monitor_data__measured_joint_position__value=Q0[:6]), "has 6 values, not 7"),
    (_edited(monitor_data__external_torque__value=[0.0] * 6 + [math.inf]), "external_torque[6] is not finite"),
    (_edited(ipo_data__command_mode=None), "without ipo_data.command_mode"),
    (_edited(connection_info=None), "no connection_info"),
])
def test_malformed_content_is_rejected_naming_the_field(data, reason):
    d = Driver()
    assert d.core.on_datagram(data, 0) is None
    events = d.core.drain_events()
    assert len(events) == 1 and reason in events[0].message


def test_every_truncation_of_a_commanding_message_is_rejected():
    d = Driver(start_guard_s=0.0)
    d.walk_to_active()
    good = monitoring(d.counter + 1, CMD_ACTIVE)
    for n in range(1, len(good)):
        assert d.core.on_datagram(good[:n], d.t_ns) is None, n
    assert d.core.rejected == len(good) - 1
    assert d.core.on_datagram(good, d.t_ns) is not None


def test_duplicate_lost_and_wrapping_counters():
    d = Driver()
    d.counter = 2**32 - 3
    d.step(MON_WAIT)
    d.step(MON_WAIT)  # 2**32 - 1
    seq = d.core.seq
    assert d.core.on_datagram(monitoring(2**32 - 1, MON_WAIT), d.t_ns) is None  # duplicate
    assert "duplicate" in d.core.drain_events()[0].message
    d.counter = -1
    _, state = d.step(MON_WAIT)  # wraps to 0
    assert state.seq == seq + 1 and state.fri.monitoring_lost == 0
    d.counter += 3
    _, state = d.step(MON_WAIT)
    assert state.seq == seq + 5 and state.fri.monitoring_lost == 3
    d.counter += 5000  # a reset or a new session: one step, never backwards
    _, state = d.step(MON_WAIT)
    assert state.seq == seq + 6 and "fri_counter_jump" in d.codes()


def test_a_command_for_a_future_step_is_refused():
    d = Driver()
    d.step(MON_WAIT)
    assert not d.core.submit_command(JointTorqueCommand(seq=d.core.seq + 5, tau_nm=[0.0] * 7))
    assert d.core.drain_events()[0].code == "rejected"


@pytest.mark.parametrize("version", wire.VERSIONS)
def test_every_version_is_answered_with_that_versions_fields(version):
    d = Driver(version=version, start_guard_s=0.0, torque_ramp_s=0.0)
    out, state = d.step(MON_WAIT, version=version)
    r = reply_of(out, version)
    assert r.command_data.HasField("joint_position") == wire.features(version).commanded_joint_position
    for _ in range(2):
        d.step(CMD_WAIT, version=version, command=1.0)
    out, state = d.step(CMD_ACTIVE, version=version, command=1.0)
    out, state = d.step(CMD_ACTIVE, version=version, command=1.0)
    r = reply_of(out, version)
    assert list(r.command_data.joint_torque.value) == [1.0] * 7 and len(r.command_data.joint_position.value) == 7
    assert state.fri.version == version
    assert len(out) == len(r.SerializeToString()) + (8 if version == "2.7" else 0)


def test_a_2_7_gateway_answers_framed_and_rejects_bare_or_damaged_frames():
    d = Driver(version="2.7")
    out, _ = d.step(MON_WAIT, version="2.7")
    assert out[:4] == (len(out) - 8).to_bytes(4, "little") and reply_of(out, "2.7").header.sequence_counter == 0
    bare = monitoring(d.counter + 1, MON_WAIT, version="2.5")  # what the project sent for 2.7 before
    damaged = bytearray(monitoring(d.counter + 2, MON_WAIT, version="2.7"))
    damaged[-1] ^= 0x40
    short = monitoring(d.counter + 3, MON_WAIT, version="2.7")[:-1]
    for data, reason in ((bare, "frame says the message is"), (bytes(damaged), "CRC-32"), (short, "frame says")):
        assert d.core.on_datagram(data, d.t_ns) is None
        events = d.core.drain_events()
        assert [e.code for e in events] == ["fri_rejected"] and reason in events[0].message, events
        d.t_ns += 10_000_000_000  # past the repeat interval of the rejection event
    assert d.core.rejected == 3 and d.core.state().fri.client_sequence_counter == 1  # nothing answered or counted


def test_fri_config_is_validated():
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"stale_timeout_s": 0.0}, FriConfig)
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"external_torque_sign": 2}, FriConfig)
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"port": 70000}, FriConfig)


def test_published_poses_are_the_models_frame_placements():
    """The flange and tool poses of the published state equal Pinocchio's full frame placements with the readable
    quaternion conversion, over random joint positions (the gateway computes only those two frames)."""
    import pinocchio as pin

    from common.geometry import quat_from_matrix
    from services.gateway.fri_core import PinocchioKinematics

    kinematics = PinocchioKinematics()
    data = kinematics.model.createData()
    rng = np.random.default_rng(4)
    for _ in range(300):
        q = rng.uniform(-2.9, 2.9, 7)
        poses = kinematics.poses(q.tolist())
        pin.framesForwardKinematics(kinematics.model, data, q)
        for frame, pose in zip(kinematics._frames, poses, strict=True):
            placement = data.oMf[frame]
            assert np.max(np.abs(np.subtract(pose.position_m, placement.translation))) <= 1e-15
            assert np.max(np.abs(np.subtract(pose.quat_wxyz, quat_from_matrix(placement.rotation)))) <= 1e-15
