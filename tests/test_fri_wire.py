"""FRI on the wire: golden bytes written from the fact sheet's field tables, every listed version decoding, the
robot decoder's limits on what is sent, and the committed generated module matching the .proto."""

import importlib.util
import math
import struct

import pytest

from common.fri import fri_messages_pb2 as pb
from common.fri import wire
from common.fri.wire import COMMAND_MESSAGE_ID, MONITOR_MESSAGE_ID, FriWireError

# -- an independent encoder of the few wire types FRI uses (proto2 rules, nothing from protobuf) -------------


def varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte = n & 0x7F
        n >>= 7
        if n:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def tag(field: int, wire_type: int) -> bytes:
    return varint(field << 3 | wire_type)


def u(field: int, n: int) -> bytes:  # varint: uint32, int32, uint64, enum
    return tag(field, 0) + varint(n)


def f64(field: int, x: float) -> bytes:  # fixed64 little-endian double
    return tag(field, 1) + struct.pack("<d", x)


def ld(field: int, payload: bytes) -> bytes:  # length-delimited: string, sub-message, packed array
    return tag(field, 2) + varint(len(payload)) + payload


def text(field: int, s: str) -> bytes:
    return ld(field, s.encode("utf-8"))


def joints(field: int, values) -> bytes:
    """JointVector: one tag per element (KUKA's client writes it unpacked)."""
    return ld(field, b"".join(f64(1, v) for v in values))


def packed(field: int, values) -> bytes:
    return ld(field, b"".join(struct.pack("<d", v) for v in values))


def cartesian(field: int, values) -> bytes:
    """CartesianVector6: a sub-message whose field 1 is a packed array of doubles."""
    return ld(field, packed(1, values))


def header(message_id: int, seq: int, reflected: int) -> bytes:
    return ld(1, u(1, message_id) + u(2, seq) + u(3, reflected))


def crc32_bitwise(data: bytes) -> int:
    """The standard CRC-32 (reflected polynomial 0xEDB88320, init and final xor 0xFFFFFFFF), bit by bit."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def framed(message: bytes) -> bytes:
    """The 2.7 datagram: 4-byte little-endian length, the message, 4-byte little-endian CRC-32."""
    return struct.pack("<I", len(message)) + message + struct.pack("<I", crc32_bitwise(message))


Q = [0.1, -0.2, 0.3, -1.4, 0.5, 1.2, -0.7]
TAU = [1.5, -2.5, 3.5, -4.5, 0.25, -0.125, 0.0625]
WRENCH = [1.0, -2.0, 3.0, 0.1, -0.2, 0.3]
SEC, NANOSEC = 1_760_000_000, 123_456_789  # nanosec < 2^28: a 4-byte varint


def full_monitoring(version: str, seq: int = 5, reflected: int = 4) -> bytes:
    """A monitoring message with every non-repeated field of ``version`` that a robot fills in each cycle."""
    f = wire.features(version)
    robot_info = u(1, 7) + u(2, 0) + b"".join(u(5, 2) for _ in range(7)) + u(6, 2) + u(7, 2)
    monitor = joints(1, Q) + joints(2, TAU)
    if f.commanded_joint_position:
        monitor += joints(3, Q)
    monitor += joints(4, TAU) + joints(5, [-t for t in TAU])
    if f.external_force:
        monitor += cartesian(6, WRENCH)
    if f.cartesian_pose:
        monitor += ld(9, text(1, "") + packed(2, [550.0, 0.0, 400.0, 0.0, 1.0, 0.0, 0.0]))
        monitor += ld(10, u(1, 0) + f64(2, Q[2]))
    monitor += ld(15, u(1, SEC) + u(2, NANOSEC))
    connection = u(1, 4) + u(2, 3) + u(3, 1) + u(4, 1)
    ipo = joints(1, Q) + u(10, 3) + u(11, 1) + f64(12, 1.0)
    return (header(MONITOR_MESSAGE_ID, seq, reflected) + ld(2, robot_info) + ld(3, monitor) + ld(4, connection)
            + ld(5, ipo))


# -- golden bytes -------------------------------------------------------------------------------------------


def test_header_only_command_is_the_10_bytes_the_wire_rules_give():
    # 0a 08: field 1 (header), 8 bytes; 08 81 80 0d: message id 0x34001 as a 3-byte varint; 10 00 and 18 00:
    # both counters 0, present because they are required.
    golden = bytes.fromhex("0a08" "0881800d" "1000" "1800")
    m = pb.CommandMessage()
    m.header.message_id = COMMAND_MESSAGE_ID
    m.header.sequence_counter = 0
    m.header.reflected_sequence_counter = 0
    assert wire.encode_command(m, wire.features("2.5")) == golden
    assert len(golden) == 10
    # 2.7: the same message framed: length 10 (0a 00 00 00), the message, CRC-32 0x86d6bffb little-endian.
    datagram = wire.encode_command(m, wire.features("2.7"))
    assert datagram == bytes.fromhex("0a000000" "0a080881800d10001800" "fbbfd686") == framed(golden)
    assert len(datagram) == 18
    assert pb.CommandMessage.FromString(golden).SerializeToString() == golden
    assert header(COMMAND_MESSAGE_ID, 0, 0) == golden  # the independent encoder agrees


def test_position_and_torque_command_is_147_bytes_with_3_byte_counters():
    # Counters of 20000 take 3 varint bytes each (a0 9c 01), making the header 14 B; the command data holds two
    # unpacked joint vectors of 7 x 9 B (65 B each with tag and length): 14 + 3 + 130 = 147 B.
    m = pb.CommandMessage()
    m.header.message_id = COMMAND_MESSAGE_ID
    m.header.sequence_counter = 20000
    m.header.reflected_sequence_counter = 20000
    m.command_data.joint_position.value.extend(Q)
    m.command_data.joint_torque.value.extend(TAU)
    data = wire.encode_command(m, wire.features("1.15"))
    assert data[:20] == bytes.fromhex("0a0c" "0881800d" "10a09c01" "18a09c01" "128201" "0a3f" "09")
    assert data == header(COMMAND_MESSAGE_ID, 20000, 20000) + ld(2, joints(1, Q) + joints(3, TAU))
    assert len(data) == 147
    assert data[20:28] == struct.pack("<d", Q[0])
    assert pb.CommandMessage.FromString(data).SerializeToString() == data


def test_position_torque_and_wrench_command_is_195_bytes_with_the_wrench_packed():
    m = pb.CommandMessage()
    m.header.message_id = COMMAND_MESSAGE_ID
    m.header.sequence_counter = 1
    m.header.reflected_sequence_counter = 2
    m.command_data.joint_position.value.extend(Q)
    m.command_data.wrench_feed_forward.element.extend(WRENCH)
    m.command_data.joint_torque.value.extend(TAU)
    data = m.SerializeToString()
    expected = header(COMMAND_MESSAGE_ID, 1, 2) + ld(2, joints(1, Q) + cartesian(2, WRENCH) + joints(3, TAU))
    assert data == expected
    assert len(data) == 195
    # The wrench: 12 32 (field 2, 50 B) 0a 30 (field 1 packed, 48 B) then six doubles without tags.
    i = data.index(bytes.fromhex("12320a30"))
    assert data[i + 4:i + 52] == struct.pack("<6d", *WRENCH)


@pytest.mark.parametrize("version,size,wire_size", [("1.15", 466, 466), ("2.5", 476, 476), ("2.7", 528, 536)])
def test_full_monitoring_messages_round_trip_byte_for_byte_at_the_fact_sheets_sizes(version, size, wire_size):
    golden = full_monitoring(version)
    assert len(golden) == size
    datagram = golden if version != "2.7" else framed(golden)
    assert len(datagram) == wire_size
    m = wire.decode_monitoring(datagram, f=wire.features(version))
    assert m.SerializeToString() == golden
    assert list(m.monitor_data.measured_joint_position.value) == Q
    assert list(m.robot_info.drive_state) == [2] * 7
    assert m.connection_info.session_state == pb.SESSION_COMMANDING_ACTIVE
    assert m.connection_info.quality == pb.QUALITY_EXCELLENT
    assert m.ipo_data.command_mode == pb.COMMAND_TORQUE
    assert (m.monitor_data.timestamp.sec, m.monitor_data.timestamp.nanosec) == (SEC, NANOSEC)
    assert m.monitor_data.HasField("commanded_joint_position") == (version == "1.15")
    assert m.monitor_data.HasField("external_force") == (version == "2.7")
    # Building the same message field by field with protobuf gives the same bytes.
    again = pb.MonitoringMessage()
    again.CopyFrom(m)
    assert wire.encode_monitoring(again, wire.features(version)) == datagram


def test_the_2_7_frame_is_checked_and_only_2_7_is_framed():
    f25, f27 = wire.features("2.5"), wire.features("2.7")
    message = full_monitoring("2.7")
    good = framed(message)
    assert wire.frame(message) == good and wire.unframe(good) == message
    assert wire.decode_monitoring(good, f=f27).header.sequence_counter == 5
    crc = good[-4:]
    cases = {
        message: "frame says the message is",  # a bare message to a 2.7 client: its first bytes read as a length
        good[:-1]: "frame says the message is 528 B, but the datagram of 535 B holds 527 B",
        good + b"\x00": "holds 529 B",
        struct.pack("<I", 527) + message + crc: "frame says the message is 527 B",
        good[:-4] + bytes([crc[0] ^ 0x01]) + crc[1:]: "CRC-32 .* does not match",
        good[:4] + bytes([message[0] ^ 0x80]) + good[5:]: "CRC-32 .* does not match",  # a flipped message bit
        good[:7]: "shorter than its 8 B of length and CRC-32",
        framed(b""): "holds an empty message",
        framed(header(COMMAND_MESSAGE_ID, 1, 1)): "is not 0x245142",
    }
    for data, reason in cases.items():
        with pytest.raises(FriWireError, match=reason):
            wire.decode_monitoring(data, f=f27)
    with pytest.raises(FriWireError):  # a 2.7 datagram to a 2.5 client is not a message either
        wire.decode_monitoring(good, f=f25)
    assert [v for v in wire.VERSIONS if wire.features(v).framed] == ["2.7"]
    # Commands: framed for 2.7 only, and the robot side checks the frame the same way.
    command = header(COMMAND_MESSAGE_ID, 9, 8)
    m = wire.decode_command(framed(command), f=f27)
    assert wire.encode_command(m, f27) == framed(command) and wire.encode_command(m, f25) == command
    with pytest.raises(FriWireError, match="CRC-32"):
        wire.decode_command(framed(command)[:-1] + b"\x00", f=f27)
    with pytest.raises(FriWireError, match="frame says"):
        wire.decode_command(command, f=f27)


def test_joint_values_are_unpacked_and_fixed_arrays_packed_in_our_output():
    m = pb.MonitoringMessage()
    m.header.message_id, m.header.sequence_counter, m.header.reflected_sequence_counter = MONITOR_MESSAGE_ID, 0, 0
    m.robot_info.drive_state.extend([2] * 7)
    m.monitor_data.measured_joint_position.value.extend(Q)
    m.monitor_data.external_force.element.extend(WRENCH)
    data = m.SerializeToString()
    assert ld(2, b"".join(u(5, 2) for _ in range(7))) in data  # drive states: a tag each
    assert joints(1, Q) in data
    assert cartesian(6, WRENCH) in data


# -- every version decodes ---------------------------------------------------------------------------------


def _io(name: str, io_type: int, direction: int, value: bytes) -> bytes:
    return text(1, name) + u(2, io_type) + u(3, direction) + value


def version_monitoring(version: str) -> bytes:
    """What a robot of ``version`` may send, with the fields only that version has."""
    f = wire.features(version)
    body = header(MONITOR_MESSAGE_ID, 77, 76)
    body += ld(2, u(1, 7) + u(2, 0) + b"".join(u(5, d) for d in (2, 2, 2, 1, 2, 2, 2)) + u(6, 0) + u(7, 2))
    monitor = joints(1, Q) + joints(2, TAU)
    if f.commanded_joint_position:
        monitor += joints(3, Q)
    monitor += joints(4, TAU) + joints(5, TAU)
    if f.external_force:
        monitor += cartesian(6, WRENCH)
    if f.io:
        monitor += ld(8, _io("Group.Flag", 0, 1, u(4, 1))) + ld(8, _io("Group.Level", 2, 0, f64(5, 4.5)))
    if f.cartesian_pose:
        monitor += ld(9, text(1, "") + packed(2, [550.0, 1.0, 400.0, 0.0, 1.0, 0.0, 0.0]))
        monitor += ld(10, u(1, 0) + f64(2, 0.25))
    monitor += ld(15, u(1, SEC) + u(2, 0))  # nanosec 0: still on the wire (required)
    body += ld(3, monitor)
    body += ld(4, u(1, 3) + u(2, 2) + u(3, 2) + u(4, 1))
    ipo = joints(1, Q)
    if f.cartesian_pose:
        ipo += ld(2, text(1, "") + packed(2, [550.0, 1.0, 400.0, 0.0, 1.0, 0.0, 0.0])) + ld(3, u(1, 0) + f64(2, 0.25))
    ipo += u(10, 4 if f.cartesian_pose else 3) + u(11, 1) + f64(12, 0.0)
    body += ld(5, ipo)
    frame = [1.0, 0.0, 0.0, 10.0, 0.0, 1.0, 0.0, 20.0, 0.0, 0.0, 1.0, 30.0] if f.frame_values == 12 else \
        [10.0, 20.0, 30.0, 1.0, 0.0, 0.0, 0.0]
    body += ld(6, text(1, "Tool.TCP") + packed(2, frame) + ld(3, u(1, SEC) + u(2, 5)))
    if f.end_of_message:
        body += ld(15, u(1, 0) + ld(2, u(1, 12345)))
    return body


@pytest.mark.parametrize("version", wire.VERSIONS)
def test_monitoring_messages_of_every_version_decode(version):
    f = wire.features(version)
    data = version_monitoring(version)
    m = wire.decode_monitoring(data)
    assert m.SerializeToString() == data
    md = m.monitor_data
    assert list(md.measured_joint_position.value) == Q
    assert list(m.robot_info.drive_state) == [2, 2, 2, 1, 2, 2, 2]
    assert m.robot_info.control_mode == pb.CONTROL_JOINT_IMPEDANCE
    assert m.connection_info.session_state == pb.SESSION_COMMANDING_WAIT
    assert md.timestamp.nanosec == 0 and md.timestamp.sec == SEC
    assert len(md.read_io) == (2 if f.io else 0)
    if f.io:
        assert md.read_io[0].name == "Group.Flag" and md.read_io[0].digital_value == 1
        assert md.read_io[1].type == pb.IO_ANALOG and md.read_io[1].analog_value == 4.5
    t = m.requested_transformations[0]
    assert t.name == "Tool.TCP" and len(t.values) == f.frame_values and t.timestamp.nanosec == 5
    assert md.HasField("commanded_joint_position") == f.commanded_joint_position
    assert md.HasField("external_force") == f.external_force
    if f.external_force:
        assert list(md.external_force.element) == WRENCH
    if f.cartesian_pose:
        assert list(md.measured_cartesian_pose.values)[:3] == [550.0, 1.0, 400.0]
        assert md.measured_redundancy.value == 0.25
        assert m.ipo_data.command_mode == pb.COMMAND_CARTESIAN_POSE
        assert m.ipo_data.redundancy.strategy == pb.REDUNDANCY_E1
    assert m.HasField("end_of_message") == f.end_of_message
    if f.end_of_message:
        assert m.end_of_message.message_checksum.crc32 == 12345


@pytest.mark.parametrize("version", wire.VERSIONS)
def test_command_messages_of_every_version_decode(version):
    f = wire.features(version)
    frame = [1.0] * f.frame_values
    body = joints(1, Q) + joints(3, TAU) + ld(4, text(1, "Tool.TCP") + packed(2, frame))
    if f.io:
        body += ld(5, _io("Group.Out", 1, 1, u(4, 7)))
    if f.cartesian_pose:
        body += ld(6, text(1, "") + packed(2, [1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0])) + ld(7, u(1, 4) + f64(2, 0.5))
    data = header(COMMAND_MESSAGE_ID, 9, 8) + ld(2, body)
    datagram = framed(data) if f.framed else data
    m = wire.decode_command(datagram, f=f)
    assert m.SerializeToString() == data
    assert list(m.command_data.joint_torque.value) == TAU
    assert len(m.command_data.write_io) == (1 if f.io else 0)
    assert m.command_data.HasField("cartesian_pose") == f.cartesian_pose
    if f.cartesian_pose:
        assert m.command_data.redundancy.strategy == pb.REDUNDANCY_NONE
    # And our checked encoder accepts it for that version.
    assert wire.encode_command(m, f) == datagram


# -- what is wrong is named -----------------------------------------------------------------------------------


def test_bad_datagrams_are_rejected_with_a_reason():
    good = full_monitoring("1.15")
    cases = {
        b"": "empty datagram",
        b"\xff" * 40: "garbage or truncated",
        good[:100]: "garbage or truncated",
        good + b"\x00" * 1200: "exceeds the FRI maximum",
        header(COMMAND_MESSAGE_ID, 1, 1): "is not 0x245142",
        ld(1, u(1, MONITOR_MESSAGE_ID) + u(2, 1)): "header.reflected_sequence_counter",
        header(MONITOR_MESSAGE_ID, 1, 1) + ld(4, u(1, 2)): "connection_info.quality",
        header(MONITOR_MESSAGE_ID, 1, 1) + ld(4, u(1, 9) + u(2, 2)): "connection_info.session_state",  # 9: unknown
    }
    for data, reason in cases.items():
        with pytest.raises(FriWireError, match=reason):
            wire.decode_monitoring(data)


def test_outgoing_limits_are_enforced():
    f15, f27 = wire.features("1.15"), wire.features("2.7")

    def command(**fill):
        m = pb.CommandMessage()
        m.header.message_id, m.header.sequence_counter, m.header.reflected_sequence_counter = COMMAND_MESSAGE_ID, 0, 0
        for name, values in fill.items():
            getattr(m.command_data, name).value.extend(values)
        return m

    with pytest.raises(FriWireError, match="has 6 values; the robot needs exactly 7"):
        wire.encode_command(command(joint_position=Q[:6]), f15)
    with pytest.raises(FriWireError, match="has 8 values"):
        wire.encode_command(command(joint_torque=TAU + [0.0]), f15)
    with pytest.raises(FriWireError, match="non-finite"):
        wire.encode_command(command(joint_torque=TAU[:6] + [math.nan]), f15)
    m = command()
    m.command_data.cartesian_pose.name = ""
    m.command_data.cartesian_pose.values.extend([0.0] * 7)
    with pytest.raises(FriWireError, match="cartesian_pose is not part of FRI 1.15"):
        wire.encode_command(m, f15)
    assert len(wire.encode_command(m, f27)) > 10
    m = command()
    t = m.command_data.commanded_transformations.add()
    t.name = "x" * 64
    t.values.extend([0.0] * 7)
    with pytest.raises(FriWireError, match="64 bytes long; at most 63"):
        wire.encode_command(m, f27)
    m = command()
    for i in range(11):
        io = m.command_data.write_io.add()
        io.name, io.type, io.direction = f"G.o{i}", pb.IO_BOOLEAN, pb.IO_OUTPUT
    with pytest.raises(FriWireError, match="11 entries; at most 10"):
        wire.encode_command(m, f27)
    with pytest.raises(FriWireError, match="not part of FRI 1.11"):
        wire.encode_command(m, wire.features("1.11"))
    m = pb.CommandMessage()
    m.header.message_id = COMMAND_MESSAGE_ID  # counters unset: the robot's decoder would reject it
    with pytest.raises(FriWireError, match="cannot encode"):
        wire.encode_command(m, f15)
    mon = pb.MonitoringMessage()
    mon.CopyFrom(wire.decode_monitoring(full_monitoring("2.7")))  # no version: a bare message
    with pytest.raises(FriWireError, match="external_force is not part of FRI 2.5"):
        wire.encode_monitoring(mon, wire.features("2.5"))
    with pytest.raises(ValueError, match="FRI version '3.0' is not supported"):
        wire.features("3.0")


def test_version_features_follow_the_fact_sheet():
    table = {v: wire.features(v) for v in wire.VERSIONS}
    assert [v for v, f in table.items() if f.io] == ["1.14", "1.15", "1.16", "2.5", "2.7"]
    assert [v for v, f in table.items() if f.commanded_joint_position] == ["1.11", "1.14", "1.15", "1.16"]
    assert [v for v, f in table.items() if f.external_force] == ["2.7"]
    assert [v for v, f in table.items() if not f.end_of_message] == ["2.7"]
    assert {v: f.frame_values for v, f in table.items()} == {"1.11": 12, "1.14": 12, "1.15": 12, "1.16": 12, "2.5": 7, "2.7": 7}


@pytest.mark.skipif(importlib.util.find_spec("grpc_tools") is None, reason="grpcio-tools is not installed")
def test_committed_generated_module_matches_the_proto():
    from common.fri.generate import MODULE, generate

    committed = MODULE.read_text(encoding="utf-8")
    fresh = generate()
    # The serialized descriptor is what the runtime uses: it must match whatever protoc version generated it.
    def descriptor(text_: str) -> str:
        start = text_.index("AddSerializedFile(")
        return text_[start:text_.index("\n", start)]

    assert descriptor(committed) == descriptor(fresh), "run `python -m common.fri.generate` and commit the result"
    version_line = [line for line in fresh.splitlines() if line.startswith("# Protobuf Python Version")]
    if version_line and version_line[0] in committed:
        assert committed == fresh


# -- the gateway's direct reply encoder -----------------------------------------------------------------------


@pytest.mark.parametrize("version", ["1.15", "2.7"])
def test_the_direct_joint_command_encoder_writes_what_protobuf_writes_byte_for_byte(version):
    """``wire.encode_joint_command`` writes the gateway's usual reply (header, joint position and/or joint torque)
    without protobuf objects: the same bytes as ``encode_command`` for counters across every varint length and
    values of every kind (signed zero, subnormal, huge, integral), with or without each vector, framed for 2.7;
    a vector that is not 7 finite values gives None (then ``encode_command`` names what is wrong)."""
    import random

    f = wire.features(version)
    rng = random.Random(11)
    specials = [0.0, -0.0, 5e-324, -2.2e-308, 1.7e308, -1.0, 3.0, 1e-9, math.pi]
    counters = [0, 1, 127, 128, 16383, 16384, 2**21, 2**28, 2**32 - 1]
    checked = 0
    for i in range(400):
        client, reflected = rng.choice(counters + [rng.randrange(2**32)]), rng.choice(counters + [rng.randrange(2**32)])
        vectors = [[rng.choice(specials) if rng.random() < 0.3 else rng.uniform(-300.0, 300.0) for _ in range(7)]
                   for _ in range(2)]
        q = vectors[0] if i % 4 in (0, 1) else None
        tau = vectors[1] if i % 4 in (0, 2) else None
        message = pb.CommandMessage()
        message.header.message_id = COMMAND_MESSAGE_ID
        message.header.sequence_counter = client
        message.header.reflected_sequence_counter = reflected
        if q is not None:
            message.command_data.joint_position.value.extend(q)
        if tau is not None:
            message.command_data.joint_torque.value.extend(tau)
        direct = wire.encode_joint_command(client, reflected, q, tau, f)
        assert direct == wire.encode_command(message, f), (client, reflected, q, tau)
        checked += 1
        if f.framed:
            assert direct[:4] == struct.pack("<I", len(direct) - 8)
    assert checked == 400
    good = [0.1] * 7
    for bad in ([0.1] * 6, [0.1] * 8, [0.1] * 6 + [math.nan], [math.inf] + [0.1] * 6):
        assert wire.encode_joint_command(1, 2, bad, good, f) is None
        assert wire.encode_joint_command(1, 2, good, bad, f) is None
    # Large finite values whose sum overflows are still sent.
    assert wire.encode_joint_command(1, 2, [1.7e308] * 7, None, f) is not None
