"""The controller's pure core: typed inputs and robot states in, torque commands and status out.

No sockets, no clock, no globals. Inputs (config, reference, wrench) are validated when they are
submitted, rejected whole or saturated to the shared bounds with warnings, and take effect at the first
state whose ``seq`` is greater than theirs, in the order they were submitted. The first state makes
the start bumpless: the reference, its filter and (unless configured) the nullspace target start at
the measured pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import msgspec
import numpy as np

from common import chain_dynamics
from common.bounds import (
    WORKSPACE_CENTRE_BASE_M,
    WORKSPACE_RADIUS_M,
    WRENCH_FORCE_MAX_N,
    WRENCH_TORQUE_MAX_NM,
    OutOfBounds,
    saturate_fields,
    saturate_norm,
    saturate_symmetric,
)
from common.codec import InvalidMessage, check_finite
from common.config import WORKING_POSE_RAD, ControllerParams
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
from common.robot_model import POSITION_LIMIT_RAD, TORQUE_LIMIT_NM, VELOCITY_LIMIT_RAD_S
from services.controller import kernel
from services.controller import step_kernel as sk
from services.controller.fast_law import FastImpedanceLaw
from services.controller.filters import LowPass, PoseLowPass
from services.controller.joint_limits import AT_LIMIT_RAD, BarrierGains, JointLimitBarrier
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


# The compiled step's output and state vectors, as slices made once (each ``slice(*range)`` costs a call per step).
_OUT_TAU, _OUT_BARRIER = slice(*sk.OUT_TAU), slice(*sk.OUT_BARRIER)
_OUT_ERROR, _OUT_ERROR_TRUE, _OUT_DAMPING = slice(*kernel.OUT_ERROR), slice(*kernel.OUT_ERROR_TRUE), slice(*kernel.OUT_DAMPING)
_S_REFERENCE = slice(sk.S_REF_POSITION[0], sk.S_REF_QUAT[1])
_S_STIFFNESS, _S_WRENCH = slice(*sk.S_STIFFNESS), slice(*sk.S_WRENCH)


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
    try:
        changes = saturate_fields(update, warnings)
    except OutOfBounds as exc:
        raise Rejected(str(exc)) from None
    if update.nullspace_target_rad is not None:
        # Outside the joint limits it means nothing, and an absurd one overflowed the law's torque.
        changes["nullspace_target_rad"] = saturate_symmetric("nullspace_target_rad", update.nullspace_target_rad,
                                                             POSITION_LIMIT_RAD.tolist(), ["rad"] * 7, warnings)
    return msgspec.structs.replace(update, **changes)


#: Limits of a reference's twist: linear [m/s] then angular [rad/s].
TWIST_LIMITS = [1.0] * 3 + [2.0] * 3
TWIST_UNITS = ["m/s"] * 3 + ["rad/s"] * 3


def validate_reference(ref: PoseReference, warnings: list[str]) -> PoseReference:
    """Normalise the quaternion (reject a zero one) and saturate the position into the workspace sphere.

    On Python floats: a trajectory sends one reference per control step, and seven numbers cost less so than as
    arrays (the same IEEE operations, so the same results)."""
    _require_finite(ref)
    quat = ref.pose_base.quat_wxyz
    length = math.hypot(*quat)  # overflow-free: any finite number may arrive here
    if length < 0.5 or length > 2.0:
        raise Rejected(f"pose_base.quat_wxyz has norm {length:.3g}: not a rotation (expected a unit quaternion)")
    quat = [float(v) / length for v in quat]
    position = [float(v) for v in ref.pose_base.position_m]
    offset = [p - c for p, c in zip(position, WORKSPACE_CENTRE_BASE_M, strict=True)]
    r = math.hypot(*offset)
    if r > WORKSPACE_RADIUS_M:
        inside = saturate_norm("", offset, WORKSPACE_RADIUS_M, "m", [])
        position = [c + v for c, v in zip(WORKSPACE_CENTRE_BASE_M, inside, strict=True)]
        warnings.append(
            f"pose_base.position_m is {r:.3f} m from the shoulder, saturated to the workspace radius {WORKSPACE_RADIUS_M} m"
        )
    twist = ref.twist_base
    if twist is not None:
        twist = saturate_symmetric("twist_base", list(twist), TWIST_LIMITS, TWIST_UNITS, warnings)
    return msgspec.structs.replace(ref, pose_base=Pose(position, quat), twist_base=twist)


def validate_wrench(cmd: WrenchCommand, warnings: list[str]) -> WrenchCommand:
    _require_finite(cmd)
    limits = [WRENCH_FORCE_MAX_N] * 3 + [WRENCH_TORQUE_MAX_NM] * 3
    wrench = saturate_symmetric("wrench", list(cmd.wrench), limits, ["N"] * 3 + ["N m"] * 3, warnings)
    return msgspec.structs.replace(cmd, wrench=wrench)


class ImpedanceController:
    """Cartesian impedance controller core: ``submit`` inputs, ``step`` on every robot state.

    ``fast``: run the numeric step as one compiled call (``step_kernel.control_step``); False runs the readable
    formulation (filter objects, ``FastImpedanceLaw.compute``, barrier, brake and guard one call each), which the
    compiled step is tested against. None (the default) takes the compiled step when numba is installed; True
    without numba raises. Both paths step the same state array, so their results are the same numbers.
    """

    def __init__(self, pin_model, params: ControllerParams | None = None, *, fast: bool | None = None,
                 self_check: bool = True) -> None:
        if fast and not sk.COMPILED:
            raise RuntimeError("the compiled controller step needs numba, which is not installed")
        self.law = FastImpedanceLaw(pin_model, self_check=self_check)
        self.fast = sk.COMPILED and self.law.compiled if fast is None else fast
        # The compiled step's model terms: its own (one call per step) where the model is a chain they handle, else
        # Pinocchio's, handed in (``terms_source`` says which; check_fast_step holds either to the readable step).
        try:
            self._chain = chain_dynamics.chain_array(pin_model, self.law.frame_id)
            self._kin = chain_dynamics.kin_array(self._chain)
            self.terms_source = "chain_dynamics"
        except chain_dynamics.UnsupportedChain as exc:
            self._chain = None
            self.terms_source = f"pinocchio ({exc})"
        self.params = params or ControllerParams()
        # Every value the step carries from one state to the next, in one array (layout: step_kernel.S_*): the
        # filter objects and the guard below keep views into it.
        self._state = np.zeros(sk.STATE_SIZE)
        self._targets = np.zeros(sk.TARGETS_SIZE)
        self._step_params = np.zeros(sk.PARAMS_SIZE)
        self._out = np.empty(sk.OUT_SIZE)
        self._q_dq = np.zeros(2 * pin_model.nv)
        self._q, self._dq = self._q_dq[:pin_model.nv], self._q_dq[pin_model.nv:]
        self.guard = TorqueGuard(TORQUE_LIMIT_NM, self._slice(sk.S_GUARD_LAST))
        self._limits = np.array([-POSITION_LIMIT_RAD, POSITION_LIMIT_RAD, TORQUE_LIMIT_NM, VELOCITY_LIMIT_RAD_S],
                                dtype=float)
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
                                          p.stiffness_nullspace_nm_rad, p.damping_factor_nullspace],
                                    self._slice(sk.S_GAINS))
        self._stiffness = self._gain_filter.value[0:6]
        self._damping = self._gain_filter.value[6:12]
        self._stiffness_ns = self._gain_filter.value[12:14]
        self._wrench_filter = LowPass(np.zeros(6), self._slice(sk.S_WRENCH))
        self._ref_filter = PoseLowPass(np.zeros(3), np.array([1.0, 0, 0, 0]),
                                       self._state[sk.S_REF_POSITION[0]:sk.S_REF_QUAT[1]])
        self._nullspace_filter = LowPass(np.zeros(self.law.nv), self._slice(sk.S_NULLSPACE))
        self.joint_limits = JointLimitBarrier(pin_model)
        self.joint_speed = JointSpeedBrake(self.joint_limits.joint_inertia)
        self.saturation = SaturationWatch(SOURCE)
        self._retarget()
        if self.fast:
            sk.warm_up(self._chain)
            if self_check:
                check_fast_step(pin_model, self.params)

    def _slice(self, part: tuple[int, int]) -> np.ndarray:
        return self._state[slice(*part)]

    def _retarget(self) -> None:
        """The filters' targets and the step's parameters as arrays, built when the configuration changes."""
        p = self.params
        t = self._targets
        t[sk.T_GAINS[0]:sk.T_GAINS[1]] = (p.stiffness_translational_n_m + p.stiffness_rotational_nm_rad
                                          + p.damping_factor_translational + p.damping_factor_rotational
                                          + [p.stiffness_nullspace_nm_rad, p.damping_factor_nullspace])
        self._gain_target = t[sk.T_GAINS[0]:sk.T_GAINS[1]]
        self._nullspace_target = None
        if p.nullspace_target_rad is not None:
            self._nullspace_target = t[sk.T_NULLSPACE[0]:sk.T_NULLSPACE[1]]
            self._nullspace_target[:] = p.nullspace_target_rad
        self._barrier_gains = BarrierGains(p.joint_limit_zone_rad, p.joint_limit_torque_fraction,
                                           p.joint_limit_damping_factor) if p.joint_limit_avoidance else None
        self._brake_gains = BrakeGains(p.joint_speed_start_fraction, p.joint_speed_full_fraction,
                                       p.joint_speed_brake_s) if p.joint_speed_braking else None
        # The compiled step's parameters and options (its dt and torque budget are written each step).
        s = self._step_params
        s[sk.P_REF_TAU], s[sk.P_GAIN_TAU] = p.reference_filter_s, p.stiffness_filter_s
        s[sk.P_NS_TAU], s[sk.P_WRENCH_TAU] = p.nullspace_filter_s, p.wrench_filter_s
        s[sk.P_DN_MIN], s[sk.P_EPS] = p.damping_nullspace_min_nm_s_rad, self.law.SINGULAR_EPS
        s[sk.P_CLAMP_T], s[sk.P_CLAMP_R] = p.error_clamp_translational_m, p.error_clamp_rotational_rad
        s[sk.P_ZONE], s[sk.P_FRACTION], s[sk.P_BARRIER_ZETA] = (
            p.joint_limit_zone_rad, p.joint_limit_torque_fraction, p.joint_limit_damping_factor)
        s[sk.P_BRAKE_START], s[sk.P_BRAKE_FULL], s[sk.P_BRAKE_S] = (
            p.joint_speed_start_fraction, p.joint_speed_full_fraction, p.joint_speed_brake_s)
        # Where the saturation watch counts a joint as at its limit (JointLimitBarrier.joints_at_limit).
        s[sk.P_LIMIT_MARGIN] = max(AT_LIMIT_RAD, 0.25 * p.joint_limit_zone_rad) if p.joint_limit_avoidance \
            else AT_LIMIT_RAD
        options = 0
        for flag, on in ((sk.O_INERTIA, p.damping_design == "inertia"), (sk.O_DYNAMIC, p.nullspace_projector == "dynamic"),
                         (sk.O_CORIOLIS, p.coriolis_compensation), (sk.O_GRAVITY, p.gravity_compensation),
                         (sk.O_NS_TARGET, p.nullspace_target_rad is not None),
                         (sk.O_BARRIER, p.joint_limit_avoidance), (sk.O_BRAKE, p.joint_speed_braking)):
            options |= flag if on else 0
        self._options = options
        self._need_minv = bool(options & sk.O_NEEDS_MINV)

    def _set_reference(self, ref: PoseReference) -> None:
        self._reference = ref
        t = self._targets
        t[sk.T_REF_POSITION[0]:sk.T_REF_POSITION[1]] = ref.pose_base.position_m
        t[sk.T_REF_QUAT[0]:sk.T_REF_QUAT[1]] = ref.pose_base.quat_wxyz
        self._ref_position = t[sk.T_REF_POSITION[0]:sk.T_REF_POSITION[1]]
        self._ref_quat = t[sk.T_REF_QUAT[0]:sk.T_REF_QUAT[1]]
        self._ref_twist = None if ref.twist_base is None else _vec(ref.twist_base)
        t[sk.T_TWIST[0]:sk.T_TWIST[1]] = 0.0 if ref.twist_base is None else ref.twist_base

    def _set_wrench(self, cmd: WrenchCommand) -> None:
        self._wrench = cmd
        self._wrench_target = _vec(cmd.wrench)
        self._targets[sk.T_WRENCH[0]:sk.T_WRENCH[1]] = cmd.wrench  # in its own frame: a tool one is turned each step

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

        # q and dq: views of one buffer, filled by one copy (nothing keeps them past the step).
        self._q_dq[:] = state.q_rad + state.dq_rad_s
        q, dq = self._q, self._dq
        if self._last_stamp_ns is None:
            dt = state.sample_time_s
        else:
            dt = min(max((state.stamp_ns - self._last_stamp_ns) * 1e-9, 0.0), 0.1)
        self._last_stamp_ns = state.stamp_ns
        if not self._started:
            self._start(state, q, events)
        # One sample's rate budget: after an outage the measured dt is long, but the new torque applies at once.
        rate_dt = min(dt, state.sample_time_s) if state.sample_time_s > 0.0 else dt
        if self.fast:
            return self._step_compiled(state, q, dq, dt, rate_dt, events)
        return self._step_reference(state, q, dq, dt, rate_dt, events)

    def _start(self, state: RobotState, q: np.ndarray, events: list[Event]) -> None:
        """The first state of a session: reference, its filter and the nullspace target at the measured pose."""
        p = self.params
        position, quat = self.law.tcp_pose(q)
        if self._reference is None:
            self._set_reference(PoseReference(pose_base=Pose(position.tolist(), quat.tolist()), source=SOURCE))
        self._ref_filter.reset(position, quat)
        self._nullspace_filter.value[:] = q if p.nullspace_target_rad is None else p.nullspace_target_rad
        self.guard.reset()
        self._started = True
        events.append(Event(level="info", code="started", message="bumpless start at the measured pose",
                            seq=state.seq, stamp_ns=state.stamp_ns, source=SOURCE))

    def _step_compiled(self, state: RobotState, q: np.ndarray, dq: np.ndarray, dt: float, rate_dt: float,
                       events: list[Event]) -> StepResult:
        """The numeric step in one compiled call (``step_kernel.control_step``); the same numbers as
        ``_step_reference``."""
        p = self.params
        options = self._options
        twist = self._ref_twist
        if twist is not None:
            options |= sk.O_TWIST
        t = self._targets
        if state.holding:
            options |= sk.O_HOLDING
            t[sk.T_APPLIED[0]:sk.T_APPLIED[1]] = state.tau_commanded_nm
        if self._wrench.frame == "tool":
            options |= sk.O_WRENCH_TOOL  # the kernel turns it by the TCP rotation of its own kinematics
        s = self._step_params
        s[sk.P_DT] = dt
        s[sk.P_GUARD_STEP] = p.torque_rate_limit_nm_s * max(rate_dt, 0.0)
        if self._chain is not None:
            flags = sk.control_step_chain(self._chain, self._kin, q, dq, self._state, t, s, self._limits, options, self._out)
        else:
            J, Minv, coriolis_nm, g, oMf = self.law.model_terms(q, dq, self._need_minv, options & sk.O_CORIOLIS,
                                                                options & sk.O_GRAVITY)
            flags = sk.control_step(J, Minv, coriolis_nm, g, oMf.homogeneous, q, dq, self._state, t, s, self._limits,
                                    options, self._out)
        out, st = self._out.tolist(), self._state.tolist()
        causes = []
        if flags & sk.F_MAYBE_SATURATED:
            # Something may saturate the controller: named by the readable rules (rare, so no speed matters).
            causes = saturation_causes(self._out[slice(*kernel.OUT_ERROR_TRUE)], p.error_clamp_translational_m,
                                       p.error_clamp_rotational_rad,
                                       self.joint_limits.joints_at_limit(q, self._barrier_gains),
                                       self._out[slice(*sk.OUT_TAU)], self.guard.torque_limit_nm)
        return self._finish(
            state, events, tau=out[_OUT_TAU], pose_error=out[_OUT_ERROR], reference=st[_S_REFERENCE],
            stiffness=st[_S_STIFFNESS], damping=out[_OUT_DAMPING], stiffness_ns=st[sk.S_KN], wrench_base=st[_S_WRENCH],
            error_true=out[_OUT_ERROR_TRUE], barrier=out[_OUT_BARRIER] if flags & sk.F_BARRIER else None,
            rate_limited=bool(flags & sk.F_RATE_LIMITED), torque_limited=bool(flags & sk.F_TORQUE_LIMITED),
            non_finite=bool(flags & sk.F_NON_FINITE), causes=causes)

    def _step_reference(self, state: RobotState, q: np.ndarray, dq: np.ndarray, dt: float, rate_dt: float,
                        events: list[Event]) -> StepResult:
        """The numeric step in its readable formulation: each filter, the law, the barrier, the brake and the
        guard in turn."""
        p = self.params
        wrench_target = self._wrench_target
        if self._wrench.frame == "tool":
            # Fixed in the tool: re-expressed in the base every step (same point, the TCP, so only R), by the TCP
            # rotation of the model the law uses, at the measured q (not the state's pose: the Jacobian that maps the
            # wrench to torques comes from the same kinematics).
            R = self.law.tcp_rotation(q)
            wrench_target = np.concatenate((R @ wrench_target[:3], R @ wrench_target[3:]))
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
        guarded = self.guard.apply(tau_law, p.torque_rate_limit_nm_s, rate_dt, out.tau_gravity_nm)
        # Saturation: the true (unclamped) error, and one event when a saturation lasts (see saturation.py).
        causes = saturation_causes(out.pose_error_true, p.error_clamp_translational_m, p.error_clamp_rotational_rad,
                                   self.joint_limits.joints_at_limit(q, barrier_gains), guarded.tau_nm,
                                   self.guard.torque_limit_nm)
        return self._finish(
            state, events, tau=guarded.tau_nm.tolist(), pose_error=out.pose_error.tolist(),
            reference=self._ref_filter.position_m.tolist() + self._ref_filter.quat_wxyz.tolist(),
            stiffness=K.tolist(), damping=out.damping_diag.tolist(), stiffness_ns=Kn, wrench_base=wrench_base.tolist(),
            error_true=out.pose_error_true.tolist(), barrier=barrier.tau_nm.tolist() if barrier.active else None,
            rate_limited=guarded.rate_limited, torque_limited=guarded.torque_limited, non_finite=guarded.non_finite,
            causes=causes)

    def _finish(self, state: RobotState, events: list[Event], *, tau: list[float], pose_error: list[float],
                reference: list[float], stiffness: list[float], damping: list[float], stiffness_ns: float,
                wrench_base: list[float], error_true: list[float], barrier: list[float] | None, rate_limited: bool,
                torque_limited: bool, non_finite: bool, causes: list[tuple[str, str]]) -> StepResult:
        """The step's messages and events from its numbers (``reference``: position [m] then quaternion)."""
        p = self.params
        if non_finite:
            events.append(Event(level="error", code="non_finite_torque", seq=state.seq, stamp_ns=state.stamp_ns,
                                source=SOURCE, message="the law gave a non-finite torque; ramping to zero"))
        events += self.saturation.update(causes, p.saturation_event_s, state.seq, state.stamp_ns)
        command = JointTorqueCommand(tau_nm=tau, seq=state.seq, stamp_ns=state.stamp_ns, source=SOURCE)
        status = ControllerStatus(
            pose_error=pose_error,
            reference_base=Pose(reference[0:3], reference[3:7]),
            stiffness_effective=stiffness,
            damping_effective=damping,
            stiffness_nullspace_effective=stiffness_ns,
            wrench_commanded_base=wrench_base,
            tau_nm=tau,
            rate_limited=rate_limited,
            torque_limited=torque_limited,
            tick_compute_us=0.0,
            pose_error_true=error_true,
            error_clamped=bool(causes) and any(kind == "error_clamp" for kind, _ in causes),
            tau_joint_limit_nm=barrier,
            saturated=self.saturation.saturated,
            seq=state.seq,
            stamp_ns=state.stamp_ns,
            source=SOURCE,
        )
        return StepResult(command, status, events)


#: Largest difference between the compiled step and the readable one accepted at construction, relative to scale.
FAST_STEP_RTOL = 1e-9


class StepMismatch(RuntimeError):
    """The compiled controller step does not reproduce the readable formulation."""


def check_fast_step(pin_model, params: ControllerParams) -> float:
    """Step a compiled and a readable controller through the same fixed session; raise ``StepMismatch`` if any
    number of their commands or statuses differs. Returns the largest relative difference seen.

    The session covers a start, reference steps (filtered, and with a twist), a tool-frame wrench, a hold, and a
    joint inside its limit zone moving fast enough to brake."""
    fast = ImpedanceController(pin_model, params, fast=True, self_check=False)
    readable = ImpedanceController(pin_model, params, fast=False, self_check=False)
    rng = np.random.default_rng(20261221)
    q0 = np.asarray(WORKING_POSE_RAD, dtype=float)
    position, quat = fast.law.tcp_pose(q0)
    worst = 0.0
    for k in range(12):
        q = q0 + rng.uniform(-0.05, 0.05, q0.size)
        dq = rng.uniform(-0.3, 0.3, q0.size)
        if k == 9:  # into joint 7's limit zone, fast
            q[6], dq[6] = POSITION_LIMIT_RAD[6] - 0.01, 2.5
        state = RobotState(q_rad=q.tolist(), dq_rad_s=dq.tolist(), tau_measured_nm=[0.0] * 7,
                           tau_commanded_nm=rng.uniform(-5.0, 5.0, 7).tolist(), tau_external_nm=[0.0] * 7,
                           pose_flange_base=Pose(position.tolist(), quat.tolist()),
                           pose_tool_base=Pose(position.tolist(), quat.tolist()), holding=k == 6, seq=k + 1,
                           stamp_ns=(k + 1) * 1_000_000, source="check")
        inputs: list[Input] = []
        if k == 2:
            inputs.append(PoseReference(pose_base=Pose((position + [0.0, 0.03, 0.0]).tolist(), quat.tolist())))
        if k == 4:
            inputs.append(PoseReference(pose_base=Pose((position + [0.01, 0.0, 0.0]).tolist(), quat.tolist()),
                                        twist_base=[0.05, 0.0, 0.0, 0.0, 0.1, 0.0]))
            inputs.append(WrenchCommand(wrench=[2.0, 0.0, -3.0, 0.0, 0.2, 0.0], frame="tool"))
        for controller in (fast, readable):
            for message in inputs:
                controller.submit(message)
        a, b = fast.step(state), readable.step(state)
        for x, y in ((a.command.tau_nm, b.command.tau_nm), *_status_numbers(a.status, b.status)):
            x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
            if x.shape != y.shape:
                raise StepMismatch(f"the compiled controller step's output has shape {x.shape}, the readable one's "
                                   f"{y.shape}, at check step {k}")
            diff = float(np.max(np.abs(x - y), initial=0.0)) / (1.0 + float(np.max(np.abs(y), initial=0.0)))
            worst = max(worst, diff)
            if not diff <= FAST_STEP_RTOL:
                raise StepMismatch(f"the compiled controller step differs from the readable one by {diff:.3g} "
                                   f"(relative) at check step {k}: refusing to control with it")
        if [e.code for e in a.events] != [e.code for e in b.events] or (
                a.status.rate_limited, a.status.torque_limited, a.status.saturated) != (
                b.status.rate_limited, b.status.torque_limited, b.status.saturated):
            raise StepMismatch(f"the compiled controller step's flags or events differ at check step {k}")
    return worst


def _status_numbers(a: ControllerStatus, b: ControllerStatus) -> list[tuple]:
    """The numeric fields of two statuses, pairwise (an absent barrier torque as an empty vector)."""
    return [(a.pose_error, b.pose_error), (a.reference_base.position_m, b.reference_base.position_m),
            (a.reference_base.quat_wxyz, b.reference_base.quat_wxyz), (a.stiffness_effective, b.stiffness_effective),
            (a.damping_effective, b.damping_effective),
            (a.stiffness_nullspace_effective, b.stiffness_nullspace_effective),
            (a.wrench_commanded_base, b.wrench_commanded_base), (a.pose_error_true, b.pose_error_true),
            (a.tau_joint_limit_nm or [], b.tau_joint_limit_nm or [])]
