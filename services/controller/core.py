"""The controller's pure core: typed inputs and robot states in, torque commands and status out.

No sockets, no clock, no globals. Inputs (config, reference, wrench) are validated when they are
submitted, rejected whole or saturated to the shared bounds with warnings, and take effect at the first
state whose ``seq`` is greater than theirs, in the order they were submitted. The first state makes
the start bumpless: the reference, its filter and (unless configured) the nullspace target start at
the measured pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import msgspec
import numpy as np

from common.bounds import (
    CONTROLLER_BOUNDS,
    WORKSPACE_CENTRE_BASE_M,
    WORKSPACE_RADIUS_M,
    WRENCH_FORCE_MAX_N,
    WRENCH_TORQUE_MAX_NM,
    OutOfBounds,
    norm,
    saturate,
    saturate_norm,
    saturate_symmetric,
)
from common.codec import InvalidMessage, check_finite
from common.config import ControllerParams
from common.geometry import matrix_from_quat, quat_normalize
from common.messages import (
    ControllerConfig,
    ControllerStatus,
    Event,
    JointTorqueCommand,
    Pose,
    PoseReference,
    RobotState,
    WrenchCommand,
)
from common.robot_model import POSITION_LIMIT_RAD, TORQUE_LIMIT_NM
from services.controller.fast_law import FastImpedanceLaw
from services.controller.filters import LowPass, PoseLowPass
from services.controller.joint_limits import BarrierGains, JointLimitBarrier
from services.controller.joint_speed import BrakeGains, JointSpeedBrake
from services.controller.law import Gains
from services.controller.safety import TorqueGuard
from services.controller.saturation import SaturationWatch, saturation_causes

SOURCE = "controller"
Input = ControllerConfig | PoseReference | WrenchCommand


class Rejected(ValueError):
    """An input that was not applied; the message says why."""


@dataclass
class StepResult:
    command: JointTorqueCommand
    status: ControllerStatus
    events: list[Event] = field(default_factory=list)


def _vec(x: list[float]) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _require_finite(message: Input) -> None:
    """Raise ``Rejected`` naming the first NaN or infinite number in ``message``."""
    try:
        check_finite(message)
    except InvalidMessage as exc:
        raise Rejected(str(exc)) from None


def validate_config(update: ControllerConfig, warnings: list[str]) -> ControllerConfig:
    """Return ``update`` with every given field saturated; raise ``Rejected`` for values below minimum."""
    _require_finite(update)
    changes = {}
    for name, bound in CONTROLLER_BOUNDS.items():
        value = getattr(update, name)
        if value is not None:
            try:
                changes[name] = saturate(name, value, bound, warnings)
            except OutOfBounds as exc:
                raise Rejected(str(exc)) from None
    if update.nullspace_target_rad is not None:
        # Outside the joint limits it means nothing, and an absurd one overflowed the law's torque.
        changes["nullspace_target_rad"] = saturate_symmetric("nullspace_target_rad", update.nullspace_target_rad,
                                                             POSITION_LIMIT_RAD.tolist(), ["rad"] * 7, warnings)
    return msgspec.structs.replace(update, **changes)


def validate_reference(ref: PoseReference, warnings: list[str]) -> PoseReference:
    """Normalise the quaternion (reject a zero one) and saturate the position into the workspace sphere."""
    _require_finite(ref)
    quat = _vec(ref.pose_base.quat_wxyz)
    length = norm(quat)  # overflow-free: any finite number may arrive here
    if length < 0.5 or length > 2.0:
        raise Rejected(f"pose_base.quat_wxyz has norm {length:.3g}: not a rotation (expected a unit quaternion)")
    quat = quat / length
    position = _vec(ref.pose_base.position_m)
    centre = _vec(list(WORKSPACE_CENTRE_BASE_M))
    r = norm(position - centre)
    if r > WORKSPACE_RADIUS_M:
        position = centre + saturate_norm("", (position - centre).tolist(), WORKSPACE_RADIUS_M, "m", [])
        warnings.append(
            f"pose_base.position_m is {r:.3f} m from the shoulder, saturated to the workspace radius {WORKSPACE_RADIUS_M} m"
        )
    twist = ref.twist_base
    if twist is not None:
        twist = saturate_symmetric("twist_base", list(twist), [1.0] * 3 + [2.0] * 3, ["m/s"] * 3 + ["rad/s"] * 3, warnings)
    return msgspec.structs.replace(
        ref, pose_base=Pose(position.tolist(), quat.tolist()), twist_base=twist
    )


def validate_wrench(cmd: WrenchCommand, warnings: list[str]) -> WrenchCommand:
    _require_finite(cmd)
    limits = [WRENCH_FORCE_MAX_N] * 3 + [WRENCH_TORQUE_MAX_NM] * 3
    wrench = saturate_symmetric("wrench", list(cmd.wrench), limits, ["N"] * 3 + ["N m"] * 3, warnings)
    return msgspec.structs.replace(cmd, wrench=wrench)


class ImpedanceController:
    """Cartesian impedance controller core: ``submit`` inputs, ``step`` on every robot state."""

    def __init__(self, pin_model, params: ControllerParams | None = None) -> None:
        self.law = FastImpedanceLaw(pin_model)
        self.params = params or ControllerParams()
        self.guard = TorqueGuard(TORQUE_LIMIT_NM)
        self._pending: list[Input] = []
        self._reference: PoseReference | None = None
        self._set_wrench(WrenchCommand(wrench=[0.0] * 6))
        self._started = False
        self._last_stamp_ns: int | None = None
        p = self.params
        # Stiffness (6), damping factors (6) and nullspace stiffness and damping factor (2) share one time
        # constant: one filter over the 14 values, read through the views below.
        self._gain_filter = LowPass(np.r_[p.stiffness_translational_n_m, p.stiffness_rotational_nm_rad,
                                          p.damping_factor_translational, p.damping_factor_rotational,
                                          p.stiffness_nullspace_nm_rad, p.damping_factor_nullspace])
        self._stiffness = self._gain_filter.value[0:6]
        self._damping = self._gain_filter.value[6:12]
        self._stiffness_ns = self._gain_filter.value[12:14]
        self._wrench_filter = LowPass(np.zeros(6))
        self._ref_filter = PoseLowPass(np.zeros(3), np.array([1.0, 0, 0, 0]))
        self._nullspace_filter = LowPass(np.zeros(self.law.nv))
        self.joint_limits = JointLimitBarrier(pin_model)
        self.joint_speed = JointSpeedBrake(self.joint_limits.joint_inertia)
        self.saturation = SaturationWatch(SOURCE)
        self._retarget()

    def _retarget(self) -> None:
        """The filters' targets as arrays, built when the configuration changes rather than every step."""
        p = self.params
        self._gain_target = _vec(p.stiffness_translational_n_m + p.stiffness_rotational_nm_rad
                                 + p.damping_factor_translational + p.damping_factor_rotational
                                 + [p.stiffness_nullspace_nm_rad, p.damping_factor_nullspace])
        self._nullspace_target = None if p.nullspace_target_rad is None else _vec(p.nullspace_target_rad)
        self._barrier_gains = BarrierGains(p.joint_limit_zone_rad, p.joint_limit_torque_fraction,
                                           p.joint_limit_damping_factor) if p.joint_limit_avoidance else None
        self._brake_gains = BrakeGains(p.joint_speed_start_fraction, p.joint_speed_full_fraction,
                                       p.joint_speed_brake_s) if p.joint_speed_braking else None

    def _set_reference(self, ref: PoseReference) -> None:
        self._reference = ref
        self._ref_position = _vec(ref.pose_base.position_m)
        self._ref_quat = _vec(ref.pose_base.quat_wxyz)
        self._ref_twist = None if ref.twist_base is None else _vec(ref.twist_base)

    def _set_wrench(self, cmd: WrenchCommand) -> None:
        self._wrench = cmd
        self._wrench_target = _vec(cmd.wrench)

    def restart(self) -> None:
        """The robot's clock started again (a restarted gateway): the next state is a new bumpless start.

        The reference goes back to the measured pose and the wrench to zero. Queued references and wrenches
        belonged to the old session and are dropped; queued config updates apply at the next step (their stamps
        belong to the old clock); the configuration is kept.
        """
        self._started = False
        self._last_stamp_ns = None
        self.saturation.reset()
        self._reference = None
        self._set_wrench(WrenchCommand(wrench=[0.0] * 6))
        self._wrench_filter.value[:] = 0.0
        self._pending = [msgspec.structs.replace(m, seq=0) for m in self._pending if isinstance(m, ControllerConfig)]

    # -- inputs ---------------------------------------------------------------------------------

    def submit(self, message: Input) -> list[str]:
        """Validate an input and queue it. Returns warnings (saturations); raises ``Rejected``."""
        warnings: list[str] = []
        match message:
            case ControllerConfig():
                message = validate_config(message, warnings)
                self._check_speed_fractions(message)
            case PoseReference():
                message = validate_reference(message, warnings)
            case WrenchCommand():
                message = validate_wrench(message, warnings)
            case _:
                raise Rejected(f"unsupported input type {type(message).__name__}")
        self._pending.append(message)
        return warnings

    def _check_speed_fractions(self, update: ControllerConfig) -> None:
        """Braking must reach full strength above where it starts, with the fields this update leaves as they will
        be when it applies (in force, or queued before it)."""
        start, full = update.joint_speed_start_fraction, update.joint_speed_full_fraction
        if start is None and full is None:
            return
        for message in reversed(self._pending):
            if isinstance(message, ControllerConfig):
                start = message.joint_speed_start_fraction if start is None else start
                full = message.joint_speed_full_fraction if full is None else full
        start = self.params.joint_speed_start_fraction if start is None else start
        full = self.params.joint_speed_full_fraction if full is None else full
        if full <= start:
            raise Rejected(f"joint_speed_full_fraction = {full:g} must be above joint_speed_start_fraction = {start:g}")

    def effective_config(self) -> ControllerConfig:
        """The settings in force (targets; the filtered values are in the status)."""
        return self.params.as_message()

    def current(self, topic: str) -> ControllerConfig | PoseReference | WrenchCommand | None:
        """The value in force for an input topic: ``config``, ``reference`` or ``wrench``."""
        return {"config": self.effective_config, "reference": self._latest_reference,
                "wrench": lambda: self._wrench}[topic]()

    def _latest_reference(self) -> PoseReference | None:
        """The newest accepted reference, queued or in force (where a new trajectory must start)."""
        for message in reversed(self._pending):
            if isinstance(message, PoseReference):
                return message
        return self._reference

    def _apply(self, message: Input) -> None:
        match message:
            case ControllerConfig():
                changes = {
                    name: value
                    for name in msgspec.structs.asdict(self.params)
                    if (value := getattr(message, name)) is not None
                }
                self.params = msgspec.structs.replace(self.params, **changes)
                self._retarget()
            case PoseReference():
                self._set_reference(message)
            case WrenchCommand():
                self._set_wrench(message)

    # -- the control step -----------------------------------------------------------------------

    def step(self, state: RobotState) -> StepResult:
        events: list[Event] = []
        if self._pending:
            still_pending = []
            for message in self._pending:
                if message.seq < state.seq or message.seq == 0:
                    self._apply(message)
                else:
                    still_pending.append(message)
            self._pending = still_pending

        q = _vec(state.q_rad)
        dq = _vec(state.dq_rad_s)
        p = self.params
        if self._last_stamp_ns is None:
            dt = state.sample_time_s
        else:
            dt = min(max((state.stamp_ns - self._last_stamp_ns) * 1e-9, 0.0), 0.1)
        self._last_stamp_ns = state.stamp_ns

        if not self._started:
            position, quat = self.law.tcp_pose(q)
            if self._reference is None:
                self._set_reference(PoseReference(pose_base=Pose(position.tolist(), quat.tolist()), source=SOURCE))
            self._ref_filter.reset(position, quat)
            self._nullspace_filter.value[:] = q if p.nullspace_target_rad is None else p.nullspace_target_rad
            self.guard.reset()
            self._started = True
            events.append(Event(level="info", code="started", message="bumpless start at the measured pose",
                                seq=state.seq, stamp_ns=state.stamp_ns, source=SOURCE))

        # Filters toward the targets, with the measured dt.
        twist = self._ref_twist
        if twist is None:
            self._ref_filter.step(self._ref_position, self._ref_quat, p.reference_filter_s, dt)
        else:
            # A reference with a twist is a trajectory sample, smooth already: filtering it would only add lag.
            self._ref_filter.reset(self._ref_position, self._ref_quat)
        self._gain_filter.step(self._gain_target, p.stiffness_filter_s, dt)
        K, Z = self._stiffness, self._damping
        Kn, Zn = self._stiffness_ns.tolist()
        if self._nullspace_target is not None:
            qn = self._nullspace_filter.step(self._nullspace_target, p.nullspace_filter_s, dt)
        else:
            qn = self._nullspace_filter.value
        wrench_target = self._wrench_target
        if self._wrench.frame == "tool":
            # Fixed in the tool: re-expressed in the base every step (same point, the TCP, so only R).
            R = matrix_from_quat(quat_normalize(state.pose_tool_base.quat_wxyz))
            wrench_target = np.concatenate((R @ wrench_target[:3], R @ wrench_target[3:]))
        # Filtered in the base frame, so a change of frame never makes the wrench jump.
        wrench_base = self._wrench_filter.step(wrench_target, p.wrench_filter_s, dt)

        # The gains of this step (views of the filter states: read by the law before the next step moves them).
        gains = Gains(
            stiffness=K,
            damping_factor=Z,
            stiffness_nullspace=Kn,
            damping_factor_nullspace=Zn,
            damping_nullspace_min=p.damping_nullspace_min_nm_s_rad,
            damping_design=p.damping_design,
            nullspace_projector=p.nullspace_projector,
            coriolis=p.coriolis_compensation,
            gravity=p.gravity_compensation,
            error_clamp_translational_m=p.error_clamp_translational_m,
            error_clamp_rotational_rad=p.error_clamp_rotational_rad,
        )
        out = self.law.compute(q, dq, self._ref_filter.position_m, self._ref_filter.quat_wxyz, twist,
                               wrench_base, qn, gains)
        if state.holding:
            # The gateway holds the arm with its own torque: the next command ramps from what it applies.
            applied = _vec(state.tau_commanded_nm)
            self.guard.reset(applied if out.tau_gravity_nm is None else applied - out.tau_gravity_nm)
        barrier_gains = self._barrier_gains
        barrier = self.joint_limits(q, dq, barrier_gains)
        tau_law = out.tau_nm + barrier.tau_nm if barrier.active else out.tau_nm
        brake = self.joint_speed(q, dq, self._brake_gains)
        if brake.active:
            tau_law = tau_law + brake.tau_nm
        # One sample's rate budget: after an outage the measured dt is long, but the new torque applies at once.
        rate_dt = min(dt, state.sample_time_s) if state.sample_time_s > 0.0 else dt
        guarded = self.guard.apply(tau_law, p.torque_rate_limit_nm_s, rate_dt, out.tau_gravity_nm)
        if guarded.non_finite:
            events.append(Event(level="error", code="non_finite_torque", seq=state.seq, stamp_ns=state.stamp_ns,
                                source=SOURCE, message="the law gave a non-finite torque; ramping to zero"))
        tau = guarded.tau_nm.tolist()
        header = {"seq": state.seq, "stamp_ns": state.stamp_ns, "source": SOURCE}
        # Saturation: the true (unclamped) error, and one event when a saturation lasts (see saturation.py).
        error_true = out.pose_error_true
        causes = saturation_causes(error_true, p.error_clamp_translational_m, p.error_clamp_rotational_rad,
                                   self.joint_limits.joints_at_limit(q, barrier_gains), guarded.tau_nm,
                                   self.guard.torque_limit_nm)
        events += self.saturation.update(causes, p.saturation_event_s, state.seq, state.stamp_ns)
        command = JointTorqueCommand(tau_nm=tau, **header)
        status = ControllerStatus(
            pose_error=out.pose_error.tolist(),
            reference_base=Pose(self._ref_filter.position_m.tolist(), self._ref_filter.quat_wxyz.tolist()),
            stiffness_effective=K.tolist(),
            damping_effective=out.damping_diag.tolist(),
            stiffness_nullspace_effective=Kn,
            wrench_commanded_base=wrench_base.tolist(),
            tau_nm=tau,
            rate_limited=guarded.rate_limited,
            torque_limited=guarded.torque_limited,
            tick_compute_us=0.0,
            pose_error_true=error_true.tolist(),
            error_clamped=any(kind == "error_clamp" for kind, _ in causes),
            tau_joint_limit_nm=barrier.tau_nm.tolist() if barrier.active else None,
            saturated=self.saturation.saturated,
            **header,
        )
        return StepResult(command, status, events)
