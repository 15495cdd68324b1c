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
    fri: FriStatus | None = None
    """FRI backend only: the session as the robot controller reports it, and the gateway's own view of it."""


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
    joint_limit_avoidance: bool | None = None
    joint_limit_zone_rad: float | None = None
    joint_limit_torque_fraction: float | None = None
    joint_limit_damping_factor: float | None = None
    joint_speed_braking: bool | None = None
    joint_speed_start_fraction: float | None = None
    joint_speed_full_fraction: float | None = None
    joint_speed_brake_s: float | None = None
    saturation_event_s: float | None = None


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
    inputs_received: int | None = None
    """Inputs (config, reference, wrench; accepted or rejected) the node had received since its start when it took
    this step: where each recorded input took effect, for a bit-identical ``impctl rerun``. None in older files."""
    pose_error_true: Vec6 | None = None
    """Measured minus filtered reference before the error clamp (``pose_error`` is after it)."""
    error_clamped: bool = False
    """The clamp shortened the pose error this step: the spring pulls with less than ``pose_error_true`` asks."""
    tau_joint_limit_nm: JointVec | None = None
    """The joint-limit barrier's torque this step, before the output guard (None: no joint in its zone)."""
    saturated: bool = False
    """A saturation (error clamp, joint limit, torque limit) has lasted ``saturation_event_s``; see ``events``."""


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


# -- trajectory generator -------------------------------------------------------------------------

TrajectoryProfile = Literal["trapezoid", "jerk"]
GoalFrame = Literal["base", "relative_base", "relative_tool"]


class TrajectoryGoal(Message, kw_only=True):
    """A goal for the TCP, by put (or confirming get) on ``<ns>/<robot>/trajectory/goal``.

    ``frame``: ``base``: ``pose`` is the target in the base frame; ``relative_base``: a displacement of the
    current reference, its translation and rotation both expressed in the base frame; ``relative_tool``:
    the same, expressed in the tool frame of the current reference. Limits left out take the configured
    defaults; they bound the path speed [m/s], acceleration [m/s^2] and jerk [m/s^3] along the straight
    line, and the angular rate, acceleration and jerk of the slerp about its fixed axis.
    """

    goal_id: str = ""
    pose: Pose
    frame: GoalFrame = "base"
    profile: TrajectoryProfile = "trapezoid"
    sync: bool = True
    """Translation and rotation start and end together: the shorter is stretched to the longer."""
    v_max_m_s: float | None = None
    a_max_m_s2: float | None = None
    j_max_m_s3: float | None = None
    omega_max_rad_s: float | None = None
    alpha_max_rad_s2: float | None = None
    zeta_max_rad_s3: float | None = None
    """Rotational jerk limit (``jerk`` profile only)."""
    position_tolerance_m: float | None = None
    rotation_tolerance_rad: float | None = None
    settle_timeout_s: float | None = None
    """After the planned time, how long the measured pose may take to come within tolerance."""


class TrajectoryCancel(Message, kw_only=True):
    """Stop the motion within its limits (and fade out overlays), on ``<ns>/<robot>/trajectory/cancel``."""

    goal_id: str = ""
    """Only this goal; empty: whatever is running."""
    motion: bool = True
    overlays: bool = True


OverlayKind = Literal["spiral", "circle"]


class TrajectoryOverlay(Message, kw_only=True):
    """A periodic search motion added on top of the goal motion, on ``<ns>/<robot>/trajectory/overlay``.

    ``spiral``: Archimedean, ``r = ring_spacing_m * phi / (2 pi)`` out to ``radius_m``, at path speed
    ``speed_m_s``; with ``spiral_back`` it winds back in to the centre, else it holds the last point
    until cancelled. ``circle``: radius ``radius_m`` about the start point, entered along a smooth
    radial ramp, for ``turns`` turns (None: until cancelled). The plane is normal to ``normal`` given
    in the base frame or in the tool frame at the overlay's start. Both fade in and out over ``fade_s``.
    """

    overlay_id: str = ""
    kind: OverlayKind
    radius_m: float
    speed_m_s: float
    ring_spacing_m: float | None = None
    normal: Vec3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 1.0])
    frame: Literal["base", "tool"] = "tool"
    spiral_back: bool = False
    turns: float | None = None
    fade_s: float = 0.5


TrajectoryState = Literal["idle", "moving", "settling", "done", "cancelled", "rejected", "timeout", "preempted"]
TRAJECTORY_END_STATES: tuple[str, ...] = ("done", "cancelled", "rejected", "timeout", "preempted")
"""The states a goal ends in."""


OverlayEnd = Literal["", "finished", "cancelled", "preempted", "replaced"]
"""How an overlay ended: its path ran out (a spiral back in, a circle's turns) and it faded out by itself;
a cancel faded it out; another source wrote the reference (dropped at once); a new overlay took its place."""


class TrajectoryStatus(Message, kw_only=True):
    """On ``<ns>/<robot>/trajectory/status``: every step while a goal or overlay runs, then every 100th.

    A goal is ``done`` only when its planned time is up and the measured pose is within its tolerances;
    ``timeout`` when it is not within ``settle_timeout_s`` after that; ``preempted`` when another source
    wrote the controller's reference meanwhile.
    """

    goal_id: str
    state: TrajectoryState
    reason: str = ""
    profile: TrajectoryProfile = "trapezoid"
    time_elapsed_s: float = 0.0
    time_total_s: float = 0.0
    progress_time: float = 0.0
    """Elapsed over planned time, 0..1."""
    progress_path: float = 0.0
    """Share of the translational path (or of the rotation angle, for pure rotations) covered, 0..1."""
    error_position_m: float = 0.0
    """Distance of the measured TCP from the goal [m]."""
    error_rotation_rad: float = 0.0
    reference_base: Pose | None = None
    twist_base: Vec6 | None = None
    overlay_id: str = ""
    overlay_state: Literal["off", "fading_in", "on", "fading_out"] = "off"
    warnings: list[str] = msgspec.field(default_factory=list)
    last_goal_id: str = ""
    """The goal that ended last, and how (``done``, ``timeout``, ...): also in idle statuses."""
    last_goal_state: str = ""
    last_overlay_id: str = ""
    """The overlay that ended last (also in idle statuses), how it ended and how long it ran (robot time)."""
    last_overlay_end: OverlayEnd = ""
    last_overlay_duration_s: float = 0.0
    inputs_received: int | None = None
    """Inputs (goals, cancels, overlays, other sources' references; accepted or rejected) the node had received
    since its start when it took this step: where each recorded input took effect, for ``impctl rerun``."""


# -- force/torque estimator ----------------------------------------------------------------------

FtTorqueSource = Literal["observer", "robot"]


class FtWrench(Message, kw_only=True):
    """The estimated external wrench at the TCP, every step on ``<ns>/<robot>/ft/wrench``.

    Sign: the wrench the environment applies to the tool (as ``wrench_external``), so pressing the tool
    down on a table reads a positive base-frame z force. Both wrenches are taken about the TCP;
    ``_tool_base`` has base-frame components, ``_tool_tool`` tool-frame components. ``seq`` and
    ``stamp_ns`` are those of the robot state the estimate belongs to.
    """

    wrench_tool_base: Vec6
    """Bias removed, low-passed and deadbanded [N, N m]."""
    wrench_tool_tool: Vec6
    wrench_raw_tool_base: Vec6
    """Straight from the mapping of ``tau_external_nm``: no bias, filter or deadband."""
    bias_tool_base: Vec6
    """Subtracted from the raw wrench since the last zeroing (``ft/zero``)."""
    bias_seq: Seq = 0
    """The step at which the bias was taken; 0 while it never was."""
    zeroing: bool = False
    """A zeroing window is running: the bias changes when it ends."""
    tau_external_nm: JointVec
    """External joint torque that was mapped: the observer's, or the robot's own estimate [N m]."""
    torque_source: FtTorqueSource = "observer"
    tau_external_observer_nm: JointVec | None = None
    """The observer's estimate run beside the robot's (``torque_source = "robot"``), else None [N m]."""
    inputs_received: int | None = None
    """Bias resets (accepted or rejected) the node had received since its start when it took this step: where each
    recorded one took effect, for a bit-identical ``impctl rerun``. None in older files."""
    tau_residual_nm: float = 0.0
    """Norm of the part of ``tau_external_nm`` that no wrench at the tool explains (contact elsewhere on
    the arm, or model error) [N m]."""
    condition_number: float
    """Quality: condition number of the TCP Jacobian (largest over smallest singular value, capped at 1e12)."""
    sigma_min: float
    """Smallest singular value of the TCP Jacobian: joint-torque errors reach the wrench amplified by 1/sigma_min."""
    damping: float = 0.0
    """Damping lambda of the pseudo-inverse this step (0 away from singularities)."""
    reliable: bool
    """False near a singularity (``condition_number`` above ``[ft] condition_max``) and while the observer settles."""


class FtZero(Message, kw_only=True):
    """Reset the bias, by put (or confirming get) on ``<ns>/<robot>/ft/zero``.

    From the step after ``seq`` on, the raw wrench is averaged over ``window_s`` (None: the configured
    ``[ft] zero_window_s``; 0: that one step) and subtracted from then on; ``clear`` sets the bias to zero.
    """

    window_s: float | None = None
    clear: bool = False


# -- FRI ------------------------------------------------------------------------------------------

FriSessionState = Literal["IDLE", "MONITORING_WAIT", "MONITORING_READY", "COMMANDING_WAIT", "COMMANDING_ACTIVE"]
FriQuality = Literal["POOR", "FAIR", "GOOD", "EXCELLENT"]
FriHoldReason = Literal["", "not_commanding", "start_guard", "reentry", "velocity_limit", "stale_command",
                        "safety_state", "command_mode"]


class FriStatus(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The FRI part of ``RobotState`` (``fri``): what the robot controller reported in the monitoring message
    of this step, and what the gateway answered. Enum values carry KUKA's names without a prefix."""

    version: str
    """The FRI version the gateway is configured for (what it sends)."""
    session_state: FriSessionState
    quality: FriQuality
    safety_state: str = "NORMAL_OPERATION"
    operation_mode: str = ""
    control_mode: str = ""
    command_mode: str = ""
    """The client command mode the robot application chose (``TORQUE``, ``JOINT_POSITION``, ...)."""
    overlay_type: str = ""
    drive_state: Literal["OFF", "TRANSITIONING", "ACTIVE", ""] = ""
    """Summary over the joints: OFF if all are off, ACTIVE if all are active, else TRANSITIONING."""
    send_period_s: float = 0.0
    receive_multiplier: int = 1
    robot_sequence_counter: int = 0
    """``header.sequenceCounter`` of this monitoring message (the robot's own counter, uint32)."""
    client_sequence_counter: int = 0
    """Counter of the reply sent for this step (the gateway's, +1 per reply sent)."""
    replied: bool = False
    ipo_q_rad: JointVec | None = None
    """The robot's interpolator position, present while a joint overlay runs [rad]."""
    q_commanded_sent_rad: JointVec | None = None
    """Joint position the gateway sent in this step's reply [rad]."""
    tau_commanded_robot_nm: JointVec | None = None
    """The robot's own report of the commanded torque (``commandedTorque``) [N m]."""
    wrench_external_robot: Vec6 | None = None
    """FRI 2.7 ``externalForce`` as the robot sends it (frame and sign as the robot application sets them)."""
    tracking_performance: float = 0.0
    command_age_s: float | None = None
    """Age of the controller command used in this step, in robot time; None when there is none."""
    hold_reason: FriHoldReason = "not_commanding"
    """Why the controller's torque is not applied this step; empty while it is."""
    torque_ramp: float = 0.0
    """Factor 0..1 on the controller's torque: it ramps in after every hold."""
    reply_latency_us: float = 0.0
    """From the datagram's arrival (kernel timestamp) to the reply's send, this step [us]."""
    datagrams_rejected: int = 0
    monitoring_lost: int = 0
    """Monitoring messages missing from the robot's sequence since the gateway started."""


class FriResume(Message, kw_only=True):
    """Resume applying controller torques after a hold that needs a person (re-entry into commanding, velocity
    limit), by put (or confirming get) on ``<ns>/<robot>/gateway/resume``."""

    reason: str = ""


FriMockAction = Literal["start", "stop", "close", "open"]


class FriMockControl(Message, kw_only=True):
    """fri-mock only, on ``<ns>/<robot>/fri_mock/control`` (put, or confirming get): ``start`` commanding (from
    MONITORING_READY), ``stop`` it (back to MONITORING_READY), ``close`` the session (IDLE), ``open`` it again."""

    action: FriMockAction


class FriMockStatus(Message, kw_only=True):
    """fri-mock only, every 0.25 s on ``<ns>/<robot>/fri_mock/status``: the emulated controller's view."""

    session_state: FriSessionState
    quality: FriQuality
    command_mode: str
    send_period_s: float
    window_cycles: int
    """Cycles in the quality window (at most ``[fri_mock] quality_window``)."""
    on_time: int
    late: int
    missing: int
    invalid: int
    latency_median_us: float
    latency_p99_us: float
    """Over the window: from the send of each monitoring message to the arrival of its valid reply."""
    cycles: int
    schedule_overruns: int
    """Send periods lost because the emulator itself stalled for more than 10 periods (it re-anchors its schedule)."""
    last_invalid_reason: str = ""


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
    TrajectoryGoal,
    TrajectoryCancel,
    TrajectoryOverlay,
    TrajectoryStatus,
    FtWrench,
    FtZero,
    FriResume,
    FriMockControl,
    FriMockStatus,
)
