"""Typed configuration of a session, loaded from TOML with validation and clear errors.

One root, ``StackConfig``; every section forbids unknown fields so a misspelt key is an error that
names it, not a silently ignored setting.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import msgspec
from msgspec import Meta

from common.bounds import CONTROLLER_BOUNDS, OutOfBounds, saturate
from common.codec import InvalidMessage, check_finite
from common.keys import InvalidKeyName, check_name
from common.messages import ControllerConfig, DampingDesign, JointVec, NullspaceProjector, Vec3, Vec4
from common.robot_limits import POSITION_LIMIT_RAD, TORQUE_LIMIT_NM

#: Working pose for table tasks [rad]: TCP at about (0.55, 0, 0.40) m in the base frame with the tool
#: pointing straight down, elbow up, all joints well inside their limits (Jacobian condition ~9).
WORKING_POSE_RAD = [0.0, 0.4117, 0.0, -1.4609, 0.0, 1.2690, 0.0]

Positive = Annotated[float, Meta(gt=0.0)]
NonNegative = Annotated[float, Meta(ge=0.0)]


class ConfigError(ValueError):
    """A configuration file or value that cannot be used; the message names the file and the field."""


class Section(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """Base of config sections: strict (unknown fields are errors), keyword-only, defaults everywhere."""


class ToolConfig(Section, kw_only=True):
    """The tool rigidly mounted at the flange. Frames: the tool frame is the flange frame shifted by
    ``tcp_offset_m`` and turned by ``tcp_quat_wxyz``; mass and centre of mass are in the flange frame."""

    tcp_offset_m: Vec3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.1])
    tcp_quat_wxyz: Vec4 = msgspec.field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0])
    mass_kg: NonNegative = 0.2
    com_m: Vec3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.05])


class BusConfig(Section, kw_only=True):
    """How services reach each other: a zenoh router at ``endpoint``, never multicast scouting."""

    endpoint: str = "tcp/127.0.0.1:7447"
    mode: Literal["peer", "client"] = "peer"
    """``peer``: data flows directly between services once the router introduced them; ``client``: all via the router."""


class JointFrictionConfig(Section, kw_only=True):
    """Per-joint friction of the simulated robot (``services/gateway/friction.py``), off by default.

    Stribeck model: ``tau_f = -(c + (s - c) exp(-(dq / v_s)^2)) sign(dq) - v dq``. Defaults are estimates for the
    iiwa 14, not an identification: sized so that the stationary Cartesian error at 200 N/m is about 2 cm, as the
    thesis saw on the real robot (0.02 m x 200 N/m x ~0.6 m lever is about 2.4 N m at the base joints)."""

    enabled: bool = False
    coulomb_nm: JointVec = msgspec.field(default_factory=lambda: [1.2, 1.2, 0.8, 0.8, 0.4, 0.3, 0.2])
    stiction_nm: JointVec = msgspec.field(default_factory=lambda: [1.8, 1.8, 1.2, 1.2, 0.6, 0.45, 0.3])
    """Breakaway torque at rest (at least the Coulomb level) [N m]."""
    viscous_nm_s_rad: JointVec = msgspec.field(default_factory=lambda: [0.5, 0.5, 0.3, 0.3, 0.1, 0.1, 0.05])
    stribeck_velocity_rad_s: Positive = 0.02

    def __post_init__(self) -> None:
        for name in ("coulomb_nm", "stiction_nm", "viscous_nm_s_rad"):
            if any(v < 0.0 for v in getattr(self, name)):
                raise ValueError(f"joint_friction.{name} must not be negative: {getattr(self, name)}")
        if any(s < c for s, c in zip(self.stiction_nm, self.coulomb_nm, strict=True)):
            raise ValueError(f"joint_friction.stiction_nm {self.stiction_nm} must be at least coulomb_nm {self.coulomb_nm}")


class CommandDelayConfig(Section, kw_only=True):
    """A delay line between the controller and the simulated joints (``services/gateway/delay.py``), off by default:
    each command is applied ``steps`` control periods late, plus a random ``0..jitter_steps`` more (seeded)."""

    steps: Annotated[int, Meta(ge=0, le=1000)] = 0
    jitter_steps: Annotated[int, Meta(ge=0, le=1000)] = 0
    seed: int = 0


class GatewayConfig(Section, kw_only=True):
    """The simulated robot and the clock."""

    mode: Literal["lockstep", "realtime"] = "lockstep"
    control_rate_hz: Annotated[float, Meta(gt=0.0, le=10000.0)] = 1000.0
    physics_substeps: Annotated[int, Meta(ge=1, le=100)] = 1
    gravity_compensation: bool = True
    """The robot compensates gravity itself, as the iiwa does; the controller then sends the overlay only."""
    initial_q_rad: JointVec = msgspec.field(default_factory=lambda: list(WORKING_POSE_RAD))
    scene: Literal["table", "empty", "block", "peg", "peg_rough"] = "table"
    """``table``: a table top at z = 0.20 m; ``empty``: the arm alone; ``block``: a fixed block, face at x = 0.60 m;
    ``peg`` / ``peg_rough``: a box with a 25 mm hole on the table and a 20 mm peg on the tool (contact friction 0.3 / 0.8)."""
    joint_damping_nm_s_rad: NonNegative = 0.0
    """Viscous joint friction in the simulator (a real-robot-like option; zero by default)."""
    joint_frictionloss_nm: NonNegative = 0.0
    watchdog_timeout_s: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.05
    """Realtime: with no fresh command for this long, the gateway holds the arm."""
    command_window: Annotated[float, Meta(gt=0.0, lt=1.0)] = 0.8
    """Realtime: share of the period the gateway waits for the command of the current state."""
    hold_stiffness_nm_rad: NonNegative = 50.0
    hold_damping_nm_s_rad: NonNegative = 5.0
    torque_fade_s: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.02
    """Realtime: each switch between the controller's command, zero overlay (a missed step) and the hold torque
    is a linear cross-fade over this time, never a step (0: switch at once)."""
    lockstep_participants: list[str] = msgspec.field(default_factory=list)
    """Services besides the controller whose ``clock/ack`` the lockstep gateway waits for every step."""
    lockstep_stall_warning_s: Positive = 2.0
    joint_friction: JointFrictionConfig = msgspec.field(default_factory=JointFrictionConfig)
    command_delay: CommandDelayConfig = msgspec.field(default_factory=CommandDelayConfig)
    backend: Literal["sim", "fri"] = "sim"
    """``sim``: the MuJoCo robot in this process; ``fri``: a real robot (or fri-mock) over KUKA FRI, see ``[fri]``."""


FriVersion = Literal["1.11", "1.14", "1.15", "1.16", "2.5", "2.7"]


def _torque_limits() -> list[float]:
    return [float(x) for x in TORQUE_LIMIT_NM]


class FriConfig(Section, kw_only=True):
    """The FRI gateway (``[gateway] backend = "fri"``): UDP towards the robot controller, and its safety rules.

    Every period the robot sends a monitoring message; the gateway answers at once with the newest controller
    torque (normally computed from the previous state) and a joint position that follows the measured one.
    """

    bind_address: str = "0.0.0.0"
    """Local address to bind (the SDK binds all interfaces); tests use 127.0.0.1."""
    port: Annotated[int, Meta(ge=1, le=65535)] = 30200
    controller_address: str = ""
    """Accept datagrams only from this host (the robot controller, e.g. 192.170.10.2); empty: from any host."""
    version: FriVersion = "1.15"
    """FRI version of the robot controller: chooses which optional fields are sent."""
    stale_timeout_s: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.02
    """A controller command older than this (robot time) is not applied: zero overlay, position follows the measurement."""
    start_guard_s: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.25
    """Zero overlay for this long after each entry into COMMANDING_ACTIVE."""
    torque_ramp_s: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.1
    """After every hold the controller's torque is faded in linearly over this time."""
    hold_on_reentry: bool = True
    """After the session re-enters COMMANDING_ACTIVE, hold (zero overlay) until resumed on ``gateway/resume``."""
    torque_limit_nm: JointVec = msgspec.field(default_factory=_torque_limits)
    """Overlay torques are clamped to +-this per joint before sending [N m]."""
    velocity_limit_fraction: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.8
    """A measured joint speed above this share of the joint's maximum velocity trips a hold until resumed."""
    position_step_fraction: Annotated[float, Meta(gt=0.0, le=1.0)] = 1.0
    """The sent joint position moves at most this share of vmax * dt per reply (dt = send period x multiplier)."""
    velocity_filter_s: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.003
    """Time constant of the low-pass on the finite-difference joint velocity [s]."""
    external_torque_sign: Literal[-1, 1] = -1
    """``tau_external_nm = sign * externalTorque``. KUKA defines externalTorque as measured torque minus the robot's
    own dynamics, the negative of what the environment applies in the stack's convention (an inference: check it
    on the robot with a known push)."""
    default_send_period_ms: Annotated[int, Meta(ge=1, le=100)] = 1
    """Used while the robot's messages carry no ``sendPeriod``."""
    silence_warning_s: Annotated[float, Meta(gt=0.0)] = 1.0
    """Warn when no monitoring message arrived for this long while a session was open."""
    event_interval_s: Annotated[float, Meta(ge=0.0)] = 1.0
    """A repeating warning (clamps, rejected datagrams) is sent at most this often, with a count of the rest."""
    spin_us: Annotated[float, Meta(ge=0.0, le=1000.0)] = 0.0
    """Read the socket in a loop from this long before the next monitoring message is due (the last one's arrival
    plus the send period) until it comes, at most this long past its due time, instead of blocking: an idle vCPU
    wakes 100-300 us late on a VM, and the reply would wait for it. Costs up to twice this much CPU per period;
    0: block at once. Under ``thread_priority`` it is capped to a quarter of ``default_send_period_ms``: a real-time thread that
    spins through most of each period exhausts the kernel's real-time budget and is stopped for up to 50 ms a
    second."""
    thread_priority: Annotated[int, Meta(ge=0, le=99)] = 0
    """1..99: run the UDP thread under SCHED_FIFO at this priority (needs CAP_SYS_NICE; an event says if refused);
    0: the normal scheduler. The thread blocks between datagrams, so it never starves the machine."""


class FriMockConfig(Section, kw_only=True):
    """fri-mock: an emulator of the robot controller's side of FRI, MuJoCo behind it (plant settings from ``[gateway]``).

    Session: MONITORING_WAIT until the quality window is full and quality is GOOD or better, MONITORING_READY,
    then COMMANDING_WAIT on request (``fri_mock/control``, or ``auto_start_s``), COMMANDING_ACTIVE after
    ``commanding_wait_s``. Late, missing or invalid replies lower quality and end commanding.
    """

    gateway_address: str = "127.0.0.1"
    gateway_port: Annotated[int, Meta(ge=1, le=65535)] = 30200
    bind_address: str = "127.0.0.1"
    bind_port: Annotated[int, Meta(ge=0, le=65535)] = 0
    """0: an ephemeral port (the gateway answers to the sender's address)."""
    version: FriVersion = "1.15"
    send_period_ms: Annotated[int, Meta(ge=1, le=100)] = 2
    command_mode: Literal["torque", "joint_position", "wrench", "none"] = "torque"
    """The client command mode the emulated robot application uses."""
    joint_stiffness_nm_rad: Annotated[float, Meta(ge=0.0, le=5000.0)] = 0.0
    """Torque mode: the robot's joint impedance around the commanded position (zero, as in torque-overlay practice)."""
    joint_damping_nm_s_rad: Annotated[float, Meta(ge=0.0, le=100.0)] = 0.0
    hold_frequency_hz: Annotated[float, Meta(gt=0.0, le=50.0)] = 10.0
    """Outside commanding the robot holds its position (critically damped joint servo at this bandwidth, decoupled
    through the joint-space inertia; at most 0.25 / send period rad/s, 10 Hz at 4 ms, where the discrete servo is
    well damped)."""
    quality_window: Annotated[int, Meta(ge=5, le=10000)] = 100
    """Cycles over which the reply timing is rated."""
    on_time_fraction: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.5
    """A reply arriving within this share of the send period is on time, later (before the next send) late."""
    excellent_late_fraction: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.02
    fair_late_fraction: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.2
    fair_missing_fraction: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.05
    poor_missing_fraction: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.2
    poor_consecutive_missing: Annotated[int, Meta(ge=1, le=10000)] = 5
    auto_start_s: Annotated[float, Meta(ge=0.0)] | None = 0.5
    """Seconds in MONITORING_READY before commanding starts by itself; None: only on request."""
    auto_reenter: bool = False
    """Also start commanding again by itself after an abort (else only the first time)."""
    commanding_wait_s: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.1
    max_axis_delta_rad: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.1
    """A commanded joint position further than this from the measured one ends commanding ("illegal axis delta")."""
    position_step_tolerance: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.2
    """Commanded steps may exceed vmax * dt by this share before commanding ends."""
    mirror_tolerance_rad: Annotated[float, Meta(ge=0.0, le=0.1)] = 1e-6
    """COMMANDING_WAIT: the reply's joint position must equal the IPO position within this."""
    external_torque_sign: Literal[-1, 1] = -1
    """externalTorque sent = sign * (what the environment applies, stack convention); see ``[fri]``."""
    publish_truth: bool = True
    """Publish ``sim/truth`` every cycle (as the sim gateway does)."""


class ControllerParams(Section, kw_only=True):
    """Full, effective controller settings; the same names as the ``ControllerConfig`` message."""

    stiffness_translational_n_m: Vec3 = msgspec.field(default_factory=lambda: [500.0, 500.0, 500.0])
    stiffness_rotational_nm_rad: Vec3 = msgspec.field(default_factory=lambda: [50.0, 50.0, 50.0])
    stiffness_nullspace_nm_rad: float = 10.0
    damping_factor_translational: Vec3 = msgspec.field(default_factory=lambda: [1.0, 1.0, 1.0])
    damping_factor_rotational: Vec3 = msgspec.field(default_factory=lambda: [1.0, 1.0, 1.0])
    damping_factor_nullspace: float = 1.0
    damping_nullspace_min_nm_s_rad: float = 2.0
    """Joint damping kept in the nullspace even at zero nullspace stiffness, so the elbow never drifts freely."""
    damping_design: DampingDesign = "inertia"
    """``inertia``: damping shaped by the Cartesian inertia (factorisation design, critical at factor 1);
    ``unit_mass``: the thesis' ``D = 2 zeta sqrt(K)``, critical only for a unit mass."""
    nullspace_projector: NullspaceProjector = "dynamic"
    """``dynamic``: ``I - J^T (J M^-1 J^T)^-1 J M^-1`` (eq. 2.33); ``static``: ``I - J^T (J^T)^+`` (eq. 4.2)."""
    nullspace_target_rad: JointVec | None = None
    """None: the joint configuration measured at start."""
    coriolis_compensation: bool = True
    gravity_compensation: bool = False
    """Off when the robot compensates gravity itself (the iiwa, and the sim gateway by default)."""
    stiffness_filter_s: float = 0.1
    reference_filter_s: float = 0.05
    """Low-pass on step references (no twist); a reference with a twist (a trajectory sample) passes unfiltered."""
    wrench_filter_s: float = 0.1
    nullspace_filter_s: float = 0.5
    torque_rate_limit_nm_s: float = 1000.0
    error_clamp_translational_m: float = 0.1
    error_clamp_rotational_rad: float = 0.5
    joint_limit_avoidance: bool = True
    """A damped repulsive joint torque in the last ``joint_limit_zone_rad`` before each joint limit (joint space,
    so it wins over the Cartesian task there; zero elsewhere)."""
    joint_limit_zone_rad: float = 0.4
    joint_limit_torque_fraction: float = 0.5
    """Share of each joint's torque limit the barrier reaches at the limit (quadratic from the zone's edge)."""
    joint_limit_damping_factor: float = 1.0
    """1: critically damped against the barrier's stiffness and the joint's inertia."""
    joint_speed_braking: bool = True
    """A viscous joint torque as a joint nears its maximum velocity (``services/controller/joint_speed.py``): zero
    below ``joint_speed_start_fraction`` of vmax, full strength from ``joint_speed_full_fraction``, so the arm stays
    under the FRI gateway's speed guard (0.8 vmax) also where the Cartesian damping cannot see the motion."""
    joint_speed_start_fraction: float = 0.5
    joint_speed_full_fraction: float = 0.7
    joint_speed_brake_s: float = 0.02
    """At full strength a joint's speed decays with this time constant against its own inertia [s]."""
    saturation_event_s: float = 0.5
    """Error clamp, a joint at its limit or the torque limit engaged for this long [s] sends ``controller_saturated``."""

    def __post_init__(self) -> None:
        # TOML and code construct this directly: the same rejection rule as runtime updates.
        warnings: list[str] = []
        for name, bound in CONTROLLER_BOUNDS.items():
            try:
                setattr(self, name, saturate(name, getattr(self, name), bound, warnings))
            except OutOfBounds as exc:
                raise ValueError(str(exc)) from None
        if self.joint_speed_full_fraction <= self.joint_speed_start_fraction:
            raise ValueError(f"joint_speed_full_fraction = {self.joint_speed_full_fraction:g} must be above "
                             f"joint_speed_start_fraction = {self.joint_speed_start_fraction:g}")
        if self.nullspace_target_rad is not None:
            for i, (q, limit) in enumerate(zip(self.nullspace_target_rad, POSITION_LIMIT_RAD, strict=True)):
                if abs(q) > limit:
                    raise ValueError(f"nullspace_target_rad[{i}] = {q:g} rad is outside the joint limits +-{limit:g} rad")
        if warnings:
            raise ValueError("; ".join(warnings).replace("saturated to", "exceeds its maximum"))

    def as_message(self) -> ControllerConfig:
        return ControllerConfig(**msgspec.structs.asdict(self))


class TrajectoryParams(Section, kw_only=True):
    """Defaults of the trajectory generator; a goal overrides any limit for itself."""

    profile: Literal["trapezoid", "jerk"] = "trapezoid"
    sync: bool = True
    v_max_m_s: Positive = 0.2
    a_max_m_s2: Positive = 0.5
    j_max_m_s3: Positive = 5.0
    omega_max_rad_s: Positive = 0.5
    alpha_max_rad_s2: Positive = 1.0
    zeta_max_rad_s3: Positive = 10.0
    position_tolerance_m: Positive = 0.01
    rotation_tolerance_rad: Positive = 0.05
    settle_timeout_s: NonNegative = 5.0
    singularity_warning_sigma: NonNegative = 0.05
    """Warn when the smallest singular value of the 6x7 Jacobian along the path falls below this."""
    ik_check_points: Annotated[int, Meta(ge=1, le=200)] = 12
    """Poses along the path checked by inverse kinematics (joint limits included) before a goal is accepted."""
    idle_status_every: Annotated[int, Meta(ge=1)] = 100
    """While idle, status is published every this many steps."""

    def __post_init__(self) -> None:
        from common.bounds import TRAJECTORY_BOUNDS

        for name, bound in TRAJECTORY_BOUNDS.items():
            value = getattr(self, name)
            if not bound.minimum <= value <= bound.maximum:
                raise ValueError(f"{name} = {value:g} {bound.unit} is outside {bound.minimum:g}..{bound.maximum:g}")


class FtParams(Section, kw_only=True):
    """The force/torque estimator: external joint torques mapped to the wrench the environment applies at the TCP."""

    torque_source: Literal["observer", "robot"] = "observer"
    """``observer``: the generalised-momentum observer on measured torques (simulation, or a robot that supplies
    no estimate); ``robot``: the robot's own ``tau_external_nm`` (FRI). In simulation that field is ground truth,
    so it must stay ``observer`` there."""
    observer_beside_robot: bool = True
    """With ``torque_source = "robot"``: run the observer as well and publish its torques beside the robot's."""
    observer_gain_1_s: float = 100.0
    """Observer bandwidth K [1/s]: the estimate follows the true external torque as 1 / (1 + s / K)."""
    filter_force_s: float = 0.01
    """Time constant of the first-order low-pass on the force [s] (0: off)."""
    filter_torque_s: float = 0.01
    deadband_force_n: float = 0.0
    """Forces below this norm read zero; above twice it they pass unchanged (a continuous ramp between) [N]."""
    deadband_torque_nm: float = 0.0
    damping_sigma_start: float = 0.05
    """The pseudo-inverse is damped once the Jacobian's smallest singular value falls below this."""
    damping_max: float = 0.05
    """Damping lambda at an exact singularity; it grows smoothly from 0 at ``damping_sigma_start``."""
    condition_max: float = 30.0
    """Above this Jacobian condition number the estimate is flagged unreliable."""
    zero_window_s: float = 0.1
    """Default averaging window of a bias reset [s]."""

    def __post_init__(self) -> None:
        from common.bounds import FT_BOUNDS

        for name, bound in FT_BOUNDS.items():
            if name in self.__struct_fields__:
                value = getattr(self, name)
                if not bound.minimum <= value <= bound.maximum:
                    unit = f" {bound.unit}" if bound.unit else ""
                    raise ValueError(f"{name} = {value:g}{unit} is outside {bound.minimum:g}..{bound.maximum:g}{unit}")


class RecorderParams(Section, kw_only=True):
    """The session recorder (MCAP): what it subscribes to, where files go, when they are split."""

    directory: str = "recordings"
    """Where files land (relative paths are relative to the working directory)."""
    key_exprs: list[str] = msgspec.field(default_factory=lambda: ["{prefix}/**"])
    """Zenoh key expressions to record; ``{prefix}`` is ``<ns>/<robot>``."""
    record_queries: bool = True
    """Also record the payload of every get that carries one (confirmed inputs) on its key, without answering it."""
    stream_keys: list[str] = msgspec.field(
        default_factory=lambda: ["robot/state", "robot/command", "controller/status", "sim/truth", "clock/ack", "ft/wrench"])
    """Keys (relative to the prefix) that carry one message per step per source: their seq gaps are counted."""
    split_size_mb: NonNegative = 0.0
    """Start a new file once this many MB are written (0: never)."""
    split_duration_s: NonNegative = 0.0
    """Start a new file after this many seconds of wall time (0: never)."""
    chunk_size_bytes: Annotated[int, Meta(ge=1024, le=64 * 1024 * 1024)] = 1024 * 1024
    chunk_flush_s: Annotated[float, Meta(gt=0.0, le=60.0)] = 0.5
    """A chunk is written at least this often, so a killed recorder loses at most about this much."""
    compression: Literal["zstd", "none"] = "zstd"
    transforms_rate_hz: Annotated[float, Meta(ge=0.0, le=1000.0)] = 50.0
    """Rate of the derived Foxglove frame-transform and arm-scene channels (0: none)."""


class StackConfig(Section, kw_only=True):
    """The root of a session's configuration."""

    ns: str = "lab"
    robot: str = "iiwa"
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    tool: ToolConfig = msgspec.field(default_factory=ToolConfig)
    gateway: GatewayConfig = msgspec.field(default_factory=GatewayConfig)
    controller: ControllerParams = msgspec.field(default_factory=ControllerParams)
    trajectory: TrajectoryParams = msgspec.field(default_factory=TrajectoryParams)
    ft: FtParams = msgspec.field(default_factory=FtParams)
    recorder: RecorderParams = msgspec.field(default_factory=RecorderParams)
    fri: FriConfig = msgspec.field(default_factory=FriConfig)
    fri_mock: FriMockConfig = msgspec.field(default_factory=FriMockConfig)

    def __post_init__(self) -> None:
        try:
            check_name("namespace", self.ns)
            check_name("robot", self.robot)
            for name in self.gateway.lockstep_participants:
                check_name("participant", name)
        except InvalidKeyName as exc:
            raise ValueError(str(exc)) from None


def load_config(path: str | Path | None = None, text: str | None = None) -> StackConfig:
    """Load a ``StackConfig`` from a TOML file or string; missing sections take their defaults.

    Raises ``ConfigError`` naming the file and the offending field.
    """
    where = str(path) if path is not None else "<string>"
    if text is None:
        if path is None:
            return StackConfig()
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{where}: cannot read config file: {exc.strerror or exc}") from None
    try:
        config = msgspec.toml.decode(text.encode("utf-8"), type=StackConfig)
        check_finite(config)
        return config
    except InvalidMessage as exc:
        raise ConfigError(f"{where}: {exc}") from None
    except msgspec.ValidationError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from None


def set_fields(data: dict, overrides: list[str]) -> None:
    """Apply ``SECTION.FIELD=VALUE`` overrides (VALUE as JSON when it parses, else a string) to a config's
    builtins (``msgspec.to_builtins(config)``), in place. Raises ``ConfigError`` naming the override for a
    malformed one, an unknown section or an unknown field; the caller converts back (and so validates)."""
    import json

    for item in overrides:
        name, sep, text = item.partition("=")
        parts = name.strip().split(".")
        if not sep or not all(parts):
            raise ConfigError(f"--set {item!r}: expected SECTION.FIELD=VALUE, e.g. controller.stiffness_nullspace_nm_rad=5")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        node = data
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise ConfigError(f"--set {item!r}: the config has no section {part!r}")
            node = node[part]
        if parts[-1] not in node:
            raise ConfigError(f"--set {item!r}: the config has no field {name.strip()!r}")
        node[parts[-1]] = value
