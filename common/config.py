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


class GatewayConfig(Section, kw_only=True):
    """The simulated robot and the clock."""

    mode: Literal["lockstep", "realtime"] = "lockstep"
    control_rate_hz: Annotated[float, Meta(gt=0.0, le=10000.0)] = 1000.0
    physics_substeps: Annotated[int, Meta(ge=1, le=100)] = 1
    gravity_compensation: bool = True
    """The robot compensates gravity itself, as the iiwa does; the controller then sends the overlay only."""
    initial_q_rad: JointVec = msgspec.field(default_factory=lambda: list(WORKING_POSE_RAD))
    scene: Literal["table", "empty"] = "table"
    joint_damping_nm_s_rad: NonNegative = 0.0
    """Viscous joint friction in the simulator (a real-robot-like option; zero by default)."""
    joint_frictionloss_nm: NonNegative = 0.0
    watchdog_timeout_s: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.05
    """Realtime: with no fresh command for this long, the gateway holds the arm."""
    command_window: Annotated[float, Meta(gt=0.0, lt=1.0)] = 0.8
    """Realtime: share of the period the gateway waits for the command of the current state."""
    hold_stiffness_nm_rad: NonNegative = 50.0
    hold_damping_nm_s_rad: NonNegative = 5.0
    lockstep_participants: list[str] = msgspec.field(default_factory=list)
    """Services besides the controller whose ``clock/ack`` the lockstep gateway waits for every step."""
    lockstep_stall_warning_s: Positive = 2.0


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
    wrench_filter_s: float = 0.1
    nullspace_filter_s: float = 0.5
    torque_rate_limit_nm_s: float = 1000.0
    error_clamp_translational_m: float = 0.1
    error_clamp_rotational_rad: float = 0.5

    def __post_init__(self) -> None:
        # TOML and code construct this directly: the same rejection rule as runtime updates.
        warnings: list[str] = []
        for name, bound in CONTROLLER_BOUNDS.items():
            try:
                setattr(self, name, saturate(name, getattr(self, name), bound, warnings))
            except OutOfBounds as exc:
                raise ValueError(str(exc)) from None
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


class StackConfig(Section, kw_only=True):
    """The root of a session's configuration."""

    ns: str = "lab"
    robot: str = "iiwa"
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    tool: ToolConfig = msgspec.field(default_factory=ToolConfig)
    gateway: GatewayConfig = msgspec.field(default_factory=GatewayConfig)
    controller: ControllerParams = msgspec.field(default_factory=ControllerParams)
    trajectory: TrajectoryParams = msgspec.field(default_factory=TrajectoryParams)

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
