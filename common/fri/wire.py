"""The FRI wire rules as code: message ids, versions, limits, checked decoding and checked encoding.

Facts from ``shared/fri/FRI_FACTS.md``; the schema is ``fri_messages.proto`` (a superset of every listed
version). Decoding accepts any version; what is *sent* is checked against the configured version, and against
the limits of the robot's nanopb decoder (exactly 7 joints, 6 wrench values, 7 or 12 frame values, names of at
most 63 bytes, at most 10 IO values and 5 frames), because that decoder fails on overflow, mixes up short
joint vectors and rejects a message with a required field missing.

KUKA's names and the project's (names never reach the wire):

| KUKA                          | here                      | KUKA                         | here                     |
|-------------------------------|---------------------------|------------------------------|--------------------------|
| FRIMonitoringMessage          | MonitoringMessage         | FRICommandMessage            | CommandMessage           |
| MessageHeader                 | Header                    | messageIdentifier            | message_id               |
| MessageMonitorData            | MonitorData               | MessageCommandData           | CommandData              |
| MessageIpoData                | IpoData                   | MessageEndOf                 | EndOfMessage             |
| JointValues                   | JointVector               | CartesianVector              | CartesianVector6         |
| TimeStamp                     | Timestamp                 | FriIOValue                   | IoValue                  |
| Transformation (1.x)          | FrameTransform (12 values)| QuaternionTransformation (2.x)| FrameTransform (7 values)|
| RedundancyInformation         | Redundancy                | ClientCommandMode            | CommandMode              |
| FRISessionState               | SessionState              | FRIConnectionQuality         | ConnectionQuality        |
| cartesianWrenchFeedForward    | wrench_feed_forward       | readIORequest / writeIORequest | read_io / write_io     |
| measuredRedundancyInformation | measured_redundancy       | endOfMessageData             | end_of_message           |

Enum values carry a prefix (``SESSION_``, ``QUALITY_``, ``SAFETY_``, ``OPERATION_``, ``DRIVE_``, ``CONTROL_``,
``COMMAND_``, ``OVERLAY_``, ``IO_``, ``REDUNDANCY_``) because protobuf puts them in one namespace per package.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

from google.protobuf.message import DecodeError, EncodeError

from common.fri import fri_messages_pb2 as pb

MONITOR_MESSAGE_ID = 0x245142
"""``header.messageIdentifier`` of an LBR monitoring message (robot to client)."""
COMMAND_MESSAGE_ID = 0x34001
"""``header.messageIdentifier`` of an LBR command message (client to robot)."""
N_JOINTS = 7
MAX_DATAGRAM_BYTES = 1500
"""The SDK's receive buffers (both directions): a whole datagram, the 2.7 frame included, must fit."""
FRAME_OVERHEAD_BYTES = 8
"""What the 2.7 frame adds around a message: the 4-byte length before it and the 4-byte CRC-32 after it."""
MAX_NAME_BYTES = 63
MAX_IO_VALUES = 10
MAX_TRANSFORMS = 5
COUNTER_MODULO = 1 << 32

VERSIONS = ("1.11", "1.14", "1.15", "1.16", "2.5", "2.7")

SESSION_STATES = ("IDLE", "MONITORING_WAIT", "MONITORING_READY", "COMMANDING_WAIT", "COMMANDING_ACTIVE")
QUALITIES = ("POOR", "FAIR", "GOOD", "EXCELLENT")
SAFETY_STATES = ("NORMAL_OPERATION", "SAFETY_STOP_LEVEL_0", "SAFETY_STOP_LEVEL_1", "SAFETY_STOP_LEVEL_2")
OPERATION_MODES = ("TEST_MODE_1", "TEST_MODE_2", "AUTOMATIC_MODE")
DRIVE_STATES = ("OFF", "TRANSITIONING", "ACTIVE")
CONTROL_MODES = ("POSITION_CONTROLMODE", "CARTESIAN_IMPEDANCE_CONTROLMODE", "JOINT_IMPEDANCE_CONTROLMODE", "NO_CONTROLMODE")
COMMAND_MODES = ("NO_COMMAND_MODE", "JOINT_POSITION", "WRENCH", "TORQUE", "CARTESIAN_POSE")
OVERLAY_TYPES = ("NO_OVERLAY", "JOINT", "CARTESIAN")

IDLE, MONITORING_WAIT, MONITORING_READY, COMMANDING_WAIT, COMMANDING_ACTIVE = range(5)
POOR, FAIR, GOOD, EXCELLENT = range(4)


def name_of(names: tuple[str, ...], value: int) -> str:
    """KUKA's name of an enum value (``name_of(SESSION_STATES, 4) == "COMMANDING_ACTIVE"``), ``"UNKNOWN(n)"`` else."""
    return names[value] if 0 <= value < len(names) else f"UNKNOWN({value})"


@dataclass(frozen=True)
class Features:
    """What a FRI version has on the wire (section 2.8 of the fact sheet)."""

    version: str
    major: int
    io: bool
    """FriIOValue, monitor #8 and command #5 (from 1.14)."""
    commanded_joint_position: bool
    """monitor #3 (1.x only)."""
    frame_values: int
    """Values of a frame: 12 (1.x 3x4 matrix) or 7 (2.x translation in mm + quaternion)."""
    cartesian_pose: bool
    """CARTESIAN_POSE mode, measured/IPO Cartesian pose and redundancy fields (from 2.5)."""
    external_force: bool
    """monitor #6 (2.7 only)."""
    end_of_message: bool
    """field #15 of both top-level messages (up to 2.5)."""
    framed: bool
    """Every datagram is length + message + CRC-32 (2.7); bare messages up to 2.5."""


def features(version: str) -> Features:
    if version not in VERSIONS:
        raise ValueError(f"FRI version {version!r} is not supported: use one of {', '.join(VERSIONS)}")
    major, minor = (int(x) for x in version.split("."))
    return Features(
        version=version,
        major=major,
        io=(major, minor) >= (1, 14),
        commanded_joint_position=major == 1,
        frame_values=12 if major == 1 else 7,
        cartesian_pose=major >= 2,
        external_force=(major, minor) >= (2, 7),
        end_of_message=(major, minor) <= (2, 5),
        framed=(major, minor) >= (2, 7),
    )


class FriWireError(ValueError):
    """A datagram that is not a usable FRI message; the text says what is wrong with it."""


# -- the 2.7 frame ----------------------------------------------------------------------------------------

_U32 = struct.Struct("<I")


def frame(message: bytes) -> bytes:
    """The 2.7 datagram around ``message``: its length, the message, its CRC-32 (both little-endian uint32)."""
    return _U32.pack(len(message)) + message + _U32.pack(zlib.crc32(message))


def unframe(datagram: bytes) -> bytes:
    """The message inside a 2.7 datagram; ``FriWireError`` when the length or the CRC-32 does not match."""
    n = len(datagram)
    if n < FRAME_OVERHEAD_BYTES:
        raise FriWireError(f"FRI 2.7 frame of {n} B is shorter than its {FRAME_OVERHEAD_BYTES} B of length and CRC-32")
    (length,) = _U32.unpack_from(datagram, 0)
    if length != n - FRAME_OVERHEAD_BYTES:
        raise FriWireError(f"FRI 2.7 frame says the message is {length} B, but the datagram of {n} B holds "
                           f"{n - FRAME_OVERHEAD_BYTES} B (a bare message, or truncated)")
    message = datagram[4:n - 4]
    (crc,) = _U32.unpack_from(datagram, n - 4)
    if crc != zlib.crc32(message):
        raise FriWireError(f"FRI 2.7 frame CRC-32 0x{crc:08x} does not match the message's 0x{zlib.crc32(message):08x}")
    return message


# -- decoding -------------------------------------------------------------------------------------------


def _parse(data: bytes, message, kind: str, expected_id: int, f: Features | None):
    if not data:
        raise FriWireError("empty datagram")
    if len(data) > MAX_DATAGRAM_BYTES:
        raise FriWireError(f"datagram of {len(data)} B exceeds the FRI maximum of {MAX_DATAGRAM_BYTES} B")
    if f is not None and f.framed:
        data = unframe(data)
        if not data:
            raise FriWireError("FRI 2.7 frame holds an empty message")
    try:
        message.ParseFromString(data)
    except DecodeError as exc:
        raise FriWireError(f"not a valid FRI {kind} message ({len(data)} B, garbage or truncated): {exc}") from None
    if not message.IsInitialized():
        # Python's parser accepts a message with required fields missing; KUKA's nanopb decoder does not.
        missing = ", ".join(message.FindInitializationErrors())
        raise FriWireError(f"FRI {kind} message ({len(data)} B) lacks required field(s): {missing}")
    if message.header.message_id != expected_id:
        raise FriWireError(f"message id 0x{message.header.message_id:x} is not 0x{expected_id:x} (LBR {kind} message)")
    return message


def decode_monitoring(data: bytes, message: pb.MonitoringMessage | None = None,
                      f: Features | None = None) -> pb.MonitoringMessage:
    """Parse a robot-to-client datagram of version ``f`` (``None``: a bare message, as up to 2.5); raise
    ``FriWireError`` for a bad 2.7 frame, garbage, truncation, a missing required field or a wrong message id.
    ``message`` is reused when given (parsing clears it first)."""
    return _parse(data, message if message is not None else pb.MonitoringMessage(), "monitoring", MONITOR_MESSAGE_ID, f)


def decode_command(data: bytes, message: pb.CommandMessage | None = None, f: Features | None = None) -> pb.CommandMessage:
    """Parse a client-to-robot datagram with the same checks as ``decode_monitoring``."""
    return _parse(data, message if message is not None else pb.CommandMessage(), "command", COMMAND_MESSAGE_ID, f)


def all_finite(values: list[float]) -> bool:
    """Whether every value is finite: one sum (NaN and inf make ``sum - sum`` NaN), element by element only when the
    sum itself overflowed, so that large finite values are never refused."""
    total = sum(values)
    return total - total == 0.0 or all(math.isfinite(v) for v in values)


def joint_values(vector: pb.JointVector, field: str) -> list[float]:
    """The 7 finite values of a joint vector; ``FriWireError`` naming ``field`` otherwise."""
    values = vector.value[:]  # a slice is one C call; list() walks the container in Python's iterator protocol
    if len(values) != N_JOINTS:
        raise FriWireError(f"{field} has {len(values)} values, not {N_JOINTS}")
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise FriWireError(f"{field}[{i}] is not finite ({v})")
    return values


# -- encoding -------------------------------------------------------------------------------------------


def _check_joint_vector(vector: pb.JointVector, field: str, errors: list[str]) -> None:
    values = vector.value[:]
    n = len(values)
    if n != N_JOINTS:
        errors.append(f"{field} has {n} values; the robot needs exactly {N_JOINTS}")
    elif not all_finite(values):
        errors.append(f"{field} holds a non-finite value")


def _check_name(name: str, field: str, errors: list[str]) -> None:
    if len(name.encode("utf-8")) > MAX_NAME_BYTES:
        errors.append(f"{field} is {len(name.encode('utf-8'))} bytes long; at most {MAX_NAME_BYTES}")


def _check_frame(frame: pb.FrameTransform, field: str, f: Features, errors: list[str], allow_empty: bool = False) -> None:
    _check_name(frame.name, f"{field}.name", errors)
    if len(frame.values) != f.frame_values and not (allow_empty and len(frame.values) == 0):
        errors.append(f"{field} has {len(frame.values)} values; FRI {f.version} frames have {f.frame_values}")


def _check_io(values, field: str, f: Features, errors: list[str]) -> None:
    if len(values) and not f.io:
        errors.append(f"{field} is not part of FRI {f.version} (IO values exist from 1.14)")
    if len(values) > MAX_IO_VALUES:
        errors.append(f"{field} has {len(values)} entries; at most {MAX_IO_VALUES}")
    for i, io in enumerate(values):
        _check_name(io.name, f"{field}[{i}].name", errors)


def _serialize(message, errors: list[str], f: Features) -> bytes:
    if errors:
        raise FriWireError("; ".join(errors))
    try:
        data = message.SerializeToString()
    except EncodeError as exc:
        raise FriWireError(f"cannot encode: {exc}") from None
    if f.framed:
        data = frame(data)
    if len(data) > MAX_DATAGRAM_BYTES:
        raise FriWireError(f"encoded datagram of {len(data)} B exceeds {MAX_DATAGRAM_BYTES} B")
    return data


def encode_command(message: pb.CommandMessage, f: Features) -> bytes:
    """The datagram of a command (framed for 2.7), after checking the robot decoder's limits and the version's
    fields."""
    errors: list[str] = []
    if message.header.message_id != COMMAND_MESSAGE_ID:
        errors.append(f"message id 0x{message.header.message_id:x} is not the command id 0x{COMMAND_MESSAGE_ID:x}")
    if message.HasField("command_data"):
        d = message.command_data
        for field in ("joint_position", "joint_torque"):
            if d.HasField(field):
                _check_joint_vector(getattr(d, field), f"command_data.{field}", errors)
        if d.HasField("wrench_feed_forward") and len(d.wrench_feed_forward.element) != 6:
            errors.append(f"command_data.wrench_feed_forward has {len(d.wrench_feed_forward.element)} values, not 6")
        if len(d.commanded_transformations) > MAX_TRANSFORMS:
            errors.append(f"command_data.commanded_transformations has {len(d.commanded_transformations)}; at most 5")
        for i, t in enumerate(d.commanded_transformations):
            _check_frame(t, f"command_data.commanded_transformations[{i}]", f, errors)
        _check_io(d.write_io, "command_data.write_io", f, errors)
        for field in ("cartesian_pose", "redundancy"):
            if d.HasField(field) and not f.cartesian_pose:
                errors.append(f"command_data.{field} is not part of FRI {f.version} (from 2.5)")
        if d.HasField("cartesian_pose"):
            _check_frame(d.cartesian_pose, "command_data.cartesian_pose", f, errors)
    if message.HasField("end_of_message") and not f.end_of_message:
        errors.append(f"end_of_message is not part of FRI {f.version}")
    return _serialize(message, errors, f)


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


#: ``JointVector.value`` is repeated and not packed: a tag (field 1, 64-bit: 0x09) before each of the 7 doubles.
_JOINT_VECTOR = struct.Struct("<" + "Bd" * N_JOINTS)
_JOINT_VECTOR_FIELD = {1: b"\x0a" + _varint(_JOINT_VECTOR.size), 3: b"\x1a" + _varint(_JOINT_VECTOR.size)}
_COMMAND_HEADER_START = b"\x08" + _varint(COMMAND_MESSAGE_ID) + b"\x10"


def _joint_vector(field: int, v: list[float]) -> bytes:
    return _JOINT_VECTOR_FIELD[field] + _JOINT_VECTOR.pack(9, v[0], 9, v[1], 9, v[2], 9, v[3], 9, v[4], 9, v[5], 9, v[6])


def encode_joint_command(sequence_counter: int, reflected_sequence_counter: int, joint_position: list[float] | None,
                         joint_torque: list[float] | None, f: Features) -> bytes | None:
    """The datagram of a command holding a header and at most a joint position and a joint torque, the gateway's
    reply on every step: byte for byte what ``encode_command`` writes for that message (tested), without building
    it (the protobuf objects cost more than the reply's other work together). None when a vector is not
    ``N_JOINTS`` finite values: ``encode_command`` then says what is wrong."""
    header = _COMMAND_HEADER_START + _varint(sequence_counter) + b"\x18" + _varint(reflected_sequence_counter)
    message = b"\x0a" + _varint(len(header)) + header
    if joint_position is not None or joint_torque is not None:
        data = b""
        for field, values in ((1, joint_position), (3, joint_torque)):
            if values is not None:
                if len(values) != N_JOINTS or not all_finite(values):
                    return None
                data += _joint_vector(field, values)
        message += b"\x12" + _varint(len(data)) + data
    return frame(message) if f.framed else message


def encode_monitoring(message: pb.MonitoringMessage, f: Features) -> bytes:
    """The datagram of a monitoring message (fri-mock's side) with the same limit, version and framing rules."""
    errors: list[str] = []
    if message.header.message_id != MONITOR_MESSAGE_ID:
        errors.append(f"message id 0x{message.header.message_id:x} is not the monitoring id 0x{MONITOR_MESSAGE_ID:x}")
    m = message.monitor_data
    for field in ("measured_joint_position", "measured_torque", "commanded_joint_position", "commanded_torque",
                  "external_torque"):
        if m.HasField(field):
            _check_joint_vector(getattr(m, field), f"monitor_data.{field}", errors)
    if m.HasField("commanded_joint_position") and not f.commanded_joint_position:
        errors.append(f"monitor_data.commanded_joint_position is not part of FRI {f.version} (1.x only)")
    if m.HasField("external_force") and not f.external_force:
        errors.append(f"monitor_data.external_force is not part of FRI {f.version} (2.7 only)")
    for field in ("measured_cartesian_pose", "measured_redundancy"):
        if m.HasField(field) and not f.cartesian_pose:
            errors.append(f"monitor_data.{field} is not part of FRI {f.version} (from 2.5)")
    if m.HasField("measured_cartesian_pose"):
        _check_frame(m.measured_cartesian_pose, "monitor_data.measured_cartesian_pose", f, errors)
    _check_io(m.read_io, "monitor_data.read_io", f, errors)
    if message.ipo_data.HasField("joint_position"):
        _check_joint_vector(message.ipo_data.joint_position, "ipo_data.joint_position", errors)
    if message.HasField("robot_info") and len(message.robot_info.drive_state) not in (0, N_JOINTS):
        errors.append(f"robot_info.drive_state has {len(message.robot_info.drive_state)} values, not {N_JOINTS}")
    if len(message.requested_transformations) > MAX_TRANSFORMS:
        errors.append(f"requested_transformations has {len(message.requested_transformations)}; at most 5")
    for i, t in enumerate(message.requested_transformations):
        _check_frame(t, f"requested_transformations[{i}]", f, errors, allow_empty=True)
    if message.HasField("end_of_message") and not f.end_of_message:
        errors.append(f"end_of_message is not part of FRI {f.version}")
    return _serialize(message, errors, f)
