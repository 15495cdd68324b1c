"""Typed messages of the stack: every key carries exactly one of these.

Conventions, stated once for every message, plot and command of the project:
- Units are SI: m, rad, s, N, N m, kg. Stamps are integers in ns of the robot clock.
- Quaternions are (w, x, y, z). Poses are a position [m] and a quaternion of the frame named in the
  field, both expressed in the frame named after it: ``pose_tool_base`` is the tool frame in the base frame.
- Twists and wrenches are 6-vectors with the linear part first: (v, omega), (force, torque).
- ``tau_external`` / ``wrench_external`` is what the environment applies to the robot (positive when an
  external push would accelerate the joint in the positive direction), as in M ddq + h = tau + tau_ext.
- A commanded wrench (``WrenchCommand``) is the wrench the robot applies to its environment at the TCP:
  the controller adds ``J^T F``.
- Header: ``seq`` is the gateway step the message belongs to, ``stamp_ns`` the robot clock at that step,
  ``source`` the producer. An input stamped ``seq = s`` takes effect from step ``s + 1`` on, which keeps
  lockstep sessions deterministic; unstamped inputs (seq 0) take effect at the next step.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from msgspec import Meta

N_JOINTS = 7

Vec3 = Annotated[list[float], Meta(min_length=3, max_length=3)]
Vec4 = Annotated[list[float], Meta(min_length=4, max_length=4)]
Vec6 = Annotated[list[float], Meta(min_length=6, max_length=6)]
JointVec = Annotated[list[float], Meta(min_length=N_JOINTS, max_length=N_JOINTS)]
Seq = Annotated[int, Meta(ge=0)]


class Message(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """Base of every message: the header. Unknown fields are rejected so typos never pass silently."""

    seq: Seq = 0
    stamp_ns: Annotated[int, Meta(ge=0)] = 0
    source: str = ""


class Pose(msgspec.Struct, forbid_unknown_fields=True):
    """A frame's pose: position [m] and orientation quaternion (w, x, y, z)."""

    position_m: Vec3
    quat_wxyz: Vec4


class RobotState(Message, kw_only=True):
    """Published by the gateway every control step, on ``<ns>/<robot>/robot/state``."""

    q_rad: JointVec
    dq_rad_s: JointVec
    tau_measured_nm: JointVec
    """Joint torque the drives apply (overlay plus the robot's own gravity compensation) [N m]."""
    tau_commanded_nm: JointVec
    """Overlay torque taken from the last command after the gateway's clamps [N m]."""
    tau_external_nm: JointVec
    """External joint torque: simulation ground truth, or the robot's own estimate on FRI [N m]."""
    pose_flange_base: Pose
    pose_tool_base: Pose
    mode: Literal["lockstep", "realtime"] = "lockstep"
    gravity_compensated: bool = True
    holding: bool = False
    """True while the gateway holds the arm because commands went stale."""
    cycles_fresh: int = 0
    cycles_late: int = 0
    cycles_missed: int = 0
    sample_time_s: float = 0.001


class JointTorqueCommand(Message, kw_only=True):
    """The controller's overlay torque for state ``seq``, on ``<ns>/<robot>/robot/command``."""

    tau_nm: JointVec


class PoseReference(Message, kw_only=True):
    """Reference pose of the TCP in the base frame, on ``<ns>/<robot>/controller/reference``."""

    pose_base: Pose
    twist_base: Vec6 | None = None
    """Optional reference twist (v [m/s], omega [rad/s]) in the base frame, for damping about a moving target."""


class WrenchCommand(Message, kw_only=True):
    """Wrench the robot applies to the environment at the TCP, on ``<ns>/<robot>/controller/wrench``.

    ``frame = "tool"`` keeps the wrench fixed in the tool frame: it is re-expressed in the base frame
    every control step as the tool turns.
    """

    wrench: Vec6
    frame: Literal["base", "tool"] = "base"


DampingDesign = Literal["inertia", "unit_mass"]
NullspaceProjector = Literal["dynamic", "static"]


class ControllerConfig(Message, kw_only=True):
    """A partial update (put) or the full effective values (get) on ``<ns>/<robot>/controller/config``.

    Every field left out (null) stays as it is. Gains are diagonal in the base frame.
    """

    stiffness_translational_n_m: Vec3 | None = None
    stiffness_rotational_nm_rad: Vec3 | None = None
    stiffness_nullspace_nm_rad: float | None = None
    damping_factor_translational: Vec3 | None = None
    damping_factor_rotational: Vec3 | None = None
    damping_factor_nullspace: float | None = None
    damping_nullspace_min_nm_s_rad: float | None = None
    damping_design: DampingDesign | None = None
    nullspace_projector: NullspaceProjector | None = None
    nullspace_target_rad: JointVec | None = None
    coriolis_compensation: bool | None = None
    gravity_compensation: bool | None = None
    stiffness_filter_s: float | None = None
    reference_filter_s: float | None = None
    wrench_filter_s: float | None = None
    nullspace_filter_s: float | None = None
    torque_rate_limit_nm_s: float | None = None
    error_clamp_translational_m: float | None = None
    error_clamp_rotational_rad: float | None = None


class ControllerStatus(Message, kw_only=True):
    """Published by the controller every step on ``<ns>/<robot>/controller/status``."""

    pose_error: Vec6
    """Measured minus filtered reference: position [m] and rotation vector [rad], base frame."""
    reference_base: Pose
    """The filtered reference the law used this step."""
    stiffness_effective: Vec6
    damping_effective: Vec6
    """Diagonal of the Cartesian damping matrix [N s/m, N m s/rad]."""
    stiffness_nullspace_effective: float
    wrench_commanded_base: Vec6
    """Commanded wrench after its filter, in the base frame at the TCP."""
    tau_nm: JointVec
    rate_limited: bool
    torque_limited: bool
    tick_compute_us: float
    """Wall time of the law in this step [us]; the one field that is not deterministic."""


class Perturbation(Message, kw_only=True):
    """Simulation only, on ``<ns>/<robot>/sim/perturb``: apply a wrench to a body for a while.

    ``body`` is ``"tcp"`` (the tool centre point) or a link name (``"link4"``); the wrench acts at
    ``point_m`` given in that body's frame, with components in the base frame or that body's frame.
    ``duration_s = 0`` clears the perturbation; ``None`` holds it until the next one.
    """

    wrench: Vec6
    body: str = "tcp"
    point_m: Vec3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])
    frame: Literal["base", "body"] = "base"
    duration_s: Annotated[float, Meta(ge=0.0)] | None = None


class SimTruth(Message, kw_only=True):
    """Simulation ground truth on ``<ns>/<robot>/sim/truth``: wrenches the environment applies to the tool.

    Both are expressed in the base frame about the TCP.
    """

    wrench_applied_tool_base: Vec6
    wrench_contact_tool_base: Vec6
    perturbation_active: bool
    contact_count: int


class TickAck(Message, kw_only=True):
    """A lockstep participant's answer for step ``seq`` on ``<ns>/<robot>/clock/ack``."""


class Event(Message, kw_only=True):
    """Every rejection, warning and state change, on ``<ns>/<robot>/events``."""

    level: Literal["info", "warning", "error"]
    code: str
    """Short machine-readable name: ``rejected``, ``saturated``, ``watchdog_hold``, ..."""
    key: str = ""
    """The key the event is about, when there is one."""
    message: str = ""


MESSAGE_TYPES: tuple[type[Message], ...] = (
    RobotState,
    JointTorqueCommand,
    PoseReference,
    WrenchCommand,
    ControllerConfig,
    ControllerStatus,
    Perturbation,
    SimTruth,
    TickAck,
    Event,
)
