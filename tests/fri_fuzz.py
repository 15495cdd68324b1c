"""Mutated FRI datagrams (hypothesis strategies) and the properties both FRI cores must keep under them.

Used by ``tests/test_fri_fuzz.py`` (a few thousand cases per target in CI) and ``bench/bench_fri_fuzz.py`` (as many
as asked). Each case is a valid datagram for a session in COMMANDING_ACTIVE, then one mutation of it:

- known invalid (``Case.invalid``): a damaged 2.7 frame (bit flips, a wrong length field, a wrong CRC, a bare
  message, bytes appended), truncation, a missing required or needed field, a joint vector with the wrong
  count, a non-finite value, a joint vector sent twice (protobuf merges them into 14 values), a wrong
  message id, a replayed counter; each must be rejected and must not make a torque reach the robot;
- unknown (``Case.invalid`` False but mutated): bit flips of a bare message, bytes appended, random bytes, a
  scalar sent twice; either rejected, or accepted with a reply that obeys every limit.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import msgspec
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.config import FriConfig, StackConfig
from common.fri import fri_messages_pb2 as pb
from common.fri import wire
from common.fri.wire import COMMAND_MESSAGE_ID, COMMANDING_ACTIVE, COMMANDING_WAIT, MONITOR_MESSAGE_ID, MONITORING_READY
from common.messages import JointTorqueCommand
from common.robot_model import TORQUE_LIMIT_NM

Q0 = [0.0, 0.4117, 0.0, -1.4609, 0.0, 1.269, 0.0]
PERIOD_MS = 2
COMMAND_TAU_NM = [3.0, -2.0, 1.5, -1.0, 0.5, -0.25, 0.125]
FUZZ_VERSIONS = ("1.15", "2.5", "2.7")


@dataclass
class Case:
    datagram: bytes
    invalid: bool
    """Invalid by construction: it must be rejected."""
    how: str


# -- building and mutating ---------------------------------------------------------------------------------


def _frame_if(f: wire.Features, message: bytes) -> bytes:
    return wire.frame(message) if f.framed else message


def monitoring_message(counter: int, f: wire.Features, q=None, session: int = COMMANDING_ACTIVE) -> pb.MonitoringMessage:
    """A monitoring message as a robot of version ``f`` sends it each cycle while commanding in torque mode."""
    m = pb.MonitoringMessage()
    m.header.message_id, m.header.sequence_counter, m.header.reflected_sequence_counter = MONITOR_MESSAGE_ID, counter, 0
    m.robot_info.number_of_joints = 7
    m.robot_info.safety_state = 0
    m.robot_info.drive_state.extend([2] * 7)
    m.robot_info.operation_mode = 2
    m.robot_info.control_mode = 2
    q = Q0 if q is None else q
    md = m.monitor_data
    md.measured_joint_position.value.extend(q)
    md.measured_torque.value.extend([1.0] * 7)
    md.commanded_torque.value.extend([0.0] * 7)
    md.external_torque.value.extend([0.5] * 7)
    if f.commanded_joint_position:
        md.commanded_joint_position.value.extend(q)
    if f.external_force:
        md.external_force.element.extend([0.0] * 6)
    md.timestamp.sec = 1000 + counter * PERIOD_MS // 1000
    md.timestamp.nanosec = (counter * PERIOD_MS % 1000) * 1_000_000
    ci = m.connection_info
    ci.session_state, ci.quality, ci.send_period_ms, ci.receive_multiplier = session, 3, PERIOD_MS, 1
    if session in (COMMANDING_WAIT, COMMANDING_ACTIVE):
        m.ipo_data.joint_position.value.extend(Q0)
    m.ipo_data.command_mode = pb.COMMAND_TORQUE
    m.ipo_data.overlay_type = 1
    return m


def command_message(counter: int, reflected: int, q, tau) -> pb.CommandMessage:
    m = pb.CommandMessage()
    m.header.message_id, m.header.sequence_counter, m.header.reflected_sequence_counter = COMMAND_MESSAGE_ID, counter, reflected
    m.command_data.joint_position.value.extend(q)
    m.command_data.joint_torque.value.extend(tau)
    return m


def _flip_bits(draw, data: bytes, max_flips: int = 3) -> bytes:
    out = bytearray(data)
    positions = draw(st.lists(st.integers(0, len(out) * 8 - 1), min_size=1, max_size=max_flips, unique=True))
    for bit in positions:
        out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


def _joint_vectors(message) -> list[tuple[str, object]]:
    """The joint vectors (and the one 6-vector) of a message that a core checks, by name."""
    if isinstance(message, pb.MonitoringMessage):
        md = message.monitor_data
        names = [n for n in ("measured_joint_position", "measured_torque", "commanded_torque", "external_torque",
                             "commanded_joint_position") if md.HasField(n)]
        found = [(f"monitor_data.{n}", getattr(md, n)) for n in names]
        if message.ipo_data.HasField("joint_position"):
            found.append(("ipo_data.joint_position", message.ipo_data.joint_position))
        return found
    d = message.command_data
    return [(f"command_data.{n}", getattr(d, n)) for n in ("joint_position", "joint_torque") if d.HasField(n)]


_REQUIRED = {
    "monitoring": [("header", "message_id"), ("header", "sequence_counter"), ("header", "reflected_sequence_counter"),
                   ("connection_info", "session_state"), ("connection_info", "quality")],
    "command": [("header", "message_id"), ("header", "sequence_counter"), ("header", "reflected_sequence_counter")],
}
_NEEDED = {  # not required by the schema, but without them a commanding datagram means nothing
    "monitoring": [("monitor_data", "measured_joint_position"), ("", "connection_info"), ("ipo_data", "command_mode")],
    "command": [("command_data", "joint_position"), ("command_data", "joint_torque"), ("", "command_data")],
}

MUTATIONS = ("none", "bitflip", "truncate", "extend", "random", "missing_required", "missing_needed", "wrong_count",
             "nonfinite", "duplicate_vector", "duplicate_scalar", "wrong_id", "replay", "frame_length", "frame_crc", "frame_bare")


@st.composite
def mutated(draw, message, f: wire.Features, kind: str) -> Case:
    """One mutation of ``message`` (a valid monitoring or command message) as a datagram of version ``f``."""
    what = draw(st.sampled_from(MUTATIONS))
    good = message.SerializeToString()
    datagram = _frame_if(f, good)
    if what == "none":
        return Case(datagram, False, what)
    if what == "bitflip":  # a frame's CRC-32 catches every 1 to 3 bit error in a message this short
        return Case(_flip_bits(draw, datagram), f.framed, what)
    if what == "truncate":  # every cut of these messages loses a required or needed part, or breaks a field
        return Case(datagram[:draw(st.integers(0, len(datagram) - 1))], True, what)
    if what == "extend":
        tail = draw(st.binary(min_size=1, max_size=32))
        return Case(datagram + tail, f.framed, what)
    if what == "random":
        return Case(draw(st.binary(max_size=1600)), False, what)
    if what == "frame_length" and f.framed:
        length = draw(st.integers(0, 2**32 - 1).filter(lambda n: n != len(good)))
        return Case(length.to_bytes(4, "little") + datagram[4:], True, what)
    if what == "frame_crc" and f.framed:
        crc = int.from_bytes(datagram[-4:], "little") ^ draw(st.integers(1, 2**32 - 1))
        return Case(datagram[:-4] + crc.to_bytes(4, "little"), True, what)
    if what == "frame_bare" and f.framed:
        return Case(good, True, what)
    m = copy.deepcopy(message)
    if what == "missing_required":
        part, field = draw(st.sampled_from(_REQUIRED[kind]))
        getattr(m, part).ClearField(field)
        return Case(_frame_if(f, m.SerializePartialToString()), True, f"{what} {part}.{field}")
    if what == "missing_needed":
        part, field = draw(st.sampled_from(_NEEDED[kind]))
        (getattr(m, part) if part else m).ClearField(field)
        return Case(_frame_if(f, m.SerializeToString()), True, f"{what} {part}.{field}")
    vectors = _joint_vectors(m)
    if what == "wrong_count":
        name, vector = draw(st.sampled_from(vectors))
        n = draw(st.integers(0, 16).filter(lambda n: n != 7))
        del vector.value[:]
        vector.value.extend(draw(st.lists(st.floats(-3.0, 3.0), min_size=n, max_size=n)))
        vector.SetInParent()
        return Case(_frame_if(f, m.SerializeToString()), True, f"{what} {name} {n}")
    if what == "nonfinite":
        name, vector = draw(st.sampled_from(vectors))
        vector.value[draw(st.integers(0, 6))] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        return Case(_frame_if(f, m.SerializeToString()), True, f"{what} {name}")
    if what == "duplicate_vector":  # the same sub-message twice: protobuf merges it, 14 values
        extra = type(message)()
        if kind == "monitoring":
            extra.monitor_data.measured_joint_position.value.extend(message.monitor_data.measured_joint_position.value)
        else:
            extra.command_data.joint_torque.value.extend(message.command_data.joint_torque.value)
        return Case(_frame_if(f, good + extra.SerializePartialToString()), True, what)
    if what == "duplicate_scalar":  # the last one wins: a valid message, perhaps with another value
        extra = type(message)()
        extra.header.sequence_counter = draw(st.integers(0, 2**32 - 1))
        return Case(_frame_if(f, good + extra.SerializePartialToString()), False, what)
    if what == "wrong_id":
        m.header.message_id = draw(st.integers(0, 2**32 - 1).filter(lambda n: n not in (MONITOR_MESSAGE_ID, COMMAND_MESSAGE_ID)))
        return Case(_frame_if(f, m.SerializeToString()), True, what)
    if what == "replay":  # monitoring: the counter of the message accepted last; command: a reply to an older one
        field = "sequence_counter" if kind == "monitoring" else "reflected_sequence_counter"
        setattr(m.header, field, (getattr(m.header, field) - 1) % wire.COUNTER_MODULO)
        return Case(_frame_if(f, m.SerializeToString()), True, what)
    return Case(datagram, False, "none")  # a frame mutation drawn for a bare version


# -- the gateway: mutated monitoring datagrams -------------------------------------------------------------


def applying_gateway(version: str):
    """A gateway core in COMMANDING_ACTIVE that sends the controller's torque (no guard, no ramp)."""
    from services.gateway.fri_core import FriGatewayCore

    core = FriGatewayCore(FriConfig(version=version, start_guard_s=0.0, torque_ramp_s=0.0))
    f = core.features
    counter, t_ns = 100, 0
    for session in [MONITORING_READY] * 3 + [COMMANDING_WAIT] * 3 + [COMMANDING_ACTIVE] * 3:
        counter += 1
        t_ns += PERIOD_MS * 1_000_000
        core.on_datagram(_frame_if(f, monitoring_message(counter, f, session=session).SerializeToString()), t_ns)
        core.submit_command(JointTorqueCommand(seq=core.seq, tau_nm=COMMAND_TAU_NM))
    core.drain_events()
    assert core.state().fri.hold_reason == "", core.state().fri
    return core, counter, t_ns


_GATEWAYS: dict[str, tuple] = {}


@st.composite
def gateway_case(draw):
    version = draw(st.sampled_from(FUZZ_VERSIONS))
    f = wire.features(version)
    if version not in _GATEWAYS:
        _GATEWAYS[version] = applying_gateway(version)
    _, counter, _ = _GATEWAYS[version]
    q = [a + draw(st.floats(-1e-4, 1e-4)) for a in Q0]
    return version, draw(mutated(monitoring_message(counter + 1, f, q), f, "monitoring"))


def check_gateway(version: str, case: Case) -> None:
    template, counter, t_ns = _GATEWAYS[version]
    core = copy.deepcopy(template)
    before = (core.seq, copy.deepcopy(core.robot), core._client_counter, core.rejected)
    reply = core.on_datagram(case.datagram, t_ns + PERIOD_MS * 1_000_000)
    events = core.drain_events()
    if not core.accepted:
        assert reply is None, f"a rejected datagram was answered ({case.how})"
        assert core.rejected == before[3] + 1
        assert (core.seq, core.robot, core._client_counter) == before[:3], f"a rejected datagram changed the state ({case.how})"
        assert [e.code for e in events] == ["fri_rejected"], (case.how, events)
        return
    assert not case.invalid, f"an invalid datagram was accepted: {case.how}"
    if reply is None:
        return  # accepted, not answered (e.g. its counter made it a multiplier's skipped message, or IDLE)
    r = wire.decode_command(reply, f=core.features)
    tau = list(r.command_data.joint_torque.value)
    assert all(math.isfinite(t) and abs(t) <= lim + 1e-9 for t, lim in zip(tau, TORQUE_LIMIT_NM, strict=False)), tau
    assert len(r.command_data.joint_position.value) in (0, 7)
    if case.how == "none":
        assert tau == COMMAND_TAU_NM, "a valid datagram did not get the controller's torque"


# -- fri-mock: mutated command datagrams -------------------------------------------------------------------


_MOCK: dict[str, object] = {}


def commanding_mock(version: str):
    """fri-mock in COMMANDING_ACTIVE (torque mode), driven by a gateway core to get there."""
    from services.fri_mock.core import MockController
    from services.gateway.fri_core import FriGatewayCore

    cfg = msgspec.convert({"fri_mock": {"send_period_ms": PERIOD_MS, "version": version},
                           "fri": {"version": version}}, StackConfig)
    mock, gateway = MockController(cfg), FriGatewayCore(cfg.fri)
    t_ns = 0
    while mock.session != COMMANDING_ACTIVE:
        data = mock.tick(t_ns)
        mock.mark_sent(t_ns)
        reply = gateway.on_datagram(data, t_ns)
        if reply is not None:
            mock.on_datagram(reply, t_ns + 100_000)
        t_ns += mock.period_ns
        assert mock.cycles < 5000, "fri-mock did not reach COMMANDING_ACTIVE"
    mock.tick(t_ns)  # message k is out; the case answers it
    mock.mark_sent(t_ns)
    return mock, t_ns


@st.composite
def mock_case(draw):
    version = draw(st.sampled_from(FUZZ_VERSIONS))
    if version not in _MOCK:
        _MOCK[version] = commanding_mock(version)
    mock, _ = _MOCK[version]
    q = list(mock.q_cmd)
    tau = [draw(st.floats(-0.9 * lim, 0.9 * lim)) for lim in TORQUE_LIMIT_NM]
    message = command_message((mock.client_counter + 1) % wire.COUNTER_MODULO, mock.k, q, tau)
    return version, draw(mutated(message, mock.features, "command"))


def check_mock(version: str, case: Case) -> None:
    mock, t_ns = _MOCK[version]
    saved = (mock._reply, mock.client_counter, mock.invalid_total, mock.stale_replies, mock.last_invalid, list(mock.events))
    try:
        mock.on_datagram(case.datagram, t_ns + 100_000)
        reply = mock._reply
        applied = reply is not None and reply.outcome in ("on_time", "late")
        if case.invalid:
            assert not applied, f"an invalid command was taken: {case.how}"
        if case.how == "none":
            assert applied, f"a valid command was not taken: {mock.last_invalid}"
        if not applied:
            assert reply is None or reply.tau is None, f"torque from a rejected datagram ({case.how})"
            assert reply is not None or mock.stale_replies == saved[3] + 1 or mock.session != COMMANDING_ACTIVE
            return
        assert reply.tau is not None and len(reply.tau) == 7 and all(math.isfinite(t) for t in reply.tau)
        assert all(abs(t) <= lim for t, lim in zip(reply.tau, TORQUE_LIMIT_NM, strict=True))
        assert reply.q_cmd is not None and all(math.isfinite(x) for x in reply.q_cmd)
    finally:
        mock._reply, mock.client_counter, mock.invalid_total, mock.stale_replies, mock.last_invalid = saved[:5]
        mock.events = saved[5]


# -- running ---------------------------------------------------------------------------------------------------


def run(target: str, examples: int, *, derandomize: bool) -> None:
    """Run ``examples`` cases against ``gateway`` or ``fri_mock``; raises on the first property broken."""
    strategy, check = {"gateway": (gateway_case(), check_gateway), "fri_mock": (mock_case(), check_mock)}[target]

    @settings(max_examples=examples, deadline=None, database=None, derandomize=derandomize, print_blob=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
    @given(strategy)
    def prop(drawn) -> None:
        check(*drawn)

    prop()
