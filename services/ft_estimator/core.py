"""The force/torque estimator's pure core: robot states in, the external wrench at the TCP out.

No sockets, no clock, no globals: the same states give the same estimates, so a recording can be
re-run through it offline. Each step:

1. external joint torques: the momentum observer (``observer.py``) on the measured joint torques, or
   the robot's own estimate (``[ft] torque_source = "robot"``, FRI), optionally with the observer beside it;
2. the wrench at the TCP by the damped pseudo-inverse of ``J^T`` (``mapping.py``), with the Jacobian's
   condition number as its quality figure;
3. minus the bias (base frame), a first-order low-pass and a deadband (``filters.py``);
4. re-expressed in the tool frame (same point, the TCP: only the rotation changes).

Sign: the wrench the environment applies to the tool (``common.messages``, conventions). A bias reset
(``FtZero``) averages the raw wrench over a window; it takes effect at the first state after its
``seq``, like every input of the stack.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import msgspec
import numpy as np
import pinocchio as pin

from common import chain_dynamics
from common.bounds import FT_BOUNDS, OutOfBounds, saturate
from common.codec import InvalidMessage, check_finite
from common.config import FtParams
from common.messages import Event, FtWrench, FtZero, Pose, RobotState
from common.robot_model import TCP_SITE
from services.ft_estimator import kernel
from services.ft_estimator.filters import LowPass, deadband
from services.ft_estimator.mapping import CONDITION_CAP, wrench_from_torques_fast
from services.ft_estimator.observer import MomentumObserver

SOURCE = "ft_estimator"
_ORIGIN = Pose([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
#: The observer is trusted after this many time constants 1/K (99.3% of a step).
WARMUP_TIME_CONSTANTS = 5.0
#: A longer gap between two states restarts the momentum balance (the estimate is kept) [s].
MAX_GAP_S = 0.1


class Rejected(ValueError):
    """An input that was not applied; the message says why."""


@dataclass
class FtStepResult:
    wrench: FtWrench
    events: list[Event] = field(default_factory=list)


class _Estimate(msgspec.Struct):
    """One step's numbers, as the message carries them (lists of floats). A Struct: built in a fifth of a
    NamedTuple's time, once per step."""

    wrench_raw: list
    wrench_base: list
    wrench_tool: list
    tau_external: list
    tau_observer: list | None
    sigma_min: float
    sigma_max: float
    damping: float
    residual: float
    non_finite: bool


@dataclass
class _ZeroWindow:
    """A running bias reset: the raw wrench summed from ``start_ns`` on, for ``window_s``."""

    window_s: float
    start_ns: int | None = None
    total: np.ndarray = field(default_factory=lambda: np.zeros(6))
    count: int = 0


def validate_zero(request: FtZero, warnings: list[str]) -> FtZero:
    """Reject non-finite or negative windows; saturate a window above its maximum, with a warning."""
    try:
        check_finite(request)
    except InvalidMessage as exc:
        raise Rejected(str(exc)) from None
    if request.window_s is None:
        return request
    try:
        window = saturate("window_s", request.window_s, FT_BOUNDS["window_s"], warnings)
    except OutOfBounds as exc:
        raise Rejected(str(exc)) from None
    return msgspec.structs.replace(request, window_s=window)


class FtEstimator:
    """``submit`` bias resets, ``step`` on every robot state, in order."""

    def __init__(self, pin_model, params: FtParams | None = None, fast: bool | None = None) -> None:
        """``fast``: the compiled step (``kernel.estimate``, with its own rigid-body terms; the default where numba
        is installed and the model is a chain it handles) or the readable reference on Pinocchio (``False``); asking
        for the compiled step where it cannot run is an error naming why, never a silent fallback."""
        self.model = pin_model
        self.data = pin_model.createData()
        self.frame_id = pin_model.getFrameId(TCP_SITE)
        self._chain, self.fast_unavailable = None, ""
        if not kernel.COMPILED:
            self.fast_unavailable = "numba is not installed"
        else:
            try:
                self._chain = chain_dynamics.chain_array(pin_model, self.frame_id)
            except chain_dynamics.UnsupportedChain as exc:
                self.fast_unavailable = str(exc)
        if fast and self.fast_unavailable:
            raise RuntimeError(f"the compiled FT estimator step cannot run: {self.fast_unavailable}")
        self.fast = not self.fast_unavailable if fast is None else fast
        if self._chain is not None:
            self._kin = chain_dynamics.kin_array(self._chain)
        self._x = np.zeros(1 + 4 * pin_model.nv)  # the compiled step's inputs: dt, dq, tau measured and external, q
        self._tcp = np.eye(4)
        self._lower = np.tril_indices(pin_model.nv, -1)
        self.params = params or FtParams()
        p = self.params
        self._time_constants_s = np.array([p.filter_force_s] * 3 + [p.filter_torque_s] * 3)
        self._observer_runs = p.torque_source == "observer" or p.observer_beside_robot
        # The estimator's state, one array (layout: kernel.W_*) stepped by the compiled step, and by the readable one
        # through the observer's and the filter's views into it.
        self._work = np.zeros((kernel.WORK_ROWS, max(pin_model.nv, 6)))
        self.observer = MomentumObserver(pin_model.nv, self._work[kernel.W_P:kernel.W_FLAGS + 1])
        self.filter = LowPass(6, self._work[kernel.W_FILTER, :6], self._work[kernel.W_FLAGS, 1:2])
        self._out = np.zeros(kernel.out_size(pin_model.nv))
        self._kernel_params = np.array([p.observer_gain_1_s, p.damping_sigma_start, p.damping_max, p.deadband_force_n,
                                        p.deadband_torque_nm, p.torque_source == "robot", self._observer_runs,
                                        p.filter_force_s, p.filter_torque_s], dtype=float)
        self._no_dynamics = (np.zeros((pin_model.nv, pin_model.nv)), np.zeros((pin_model.nv, pin_model.nv)),
                             np.zeros(pin_model.nv))
        self._pending: list[FtZero] = []
        self.reset()
        if self.fast:
            self._warm_up()

    def _warm_up(self) -> None:
        """Run the compiled kernels once, with the argument types of a real step, so that numba compiles them now
        (about 12 s on a cold cache here, well under a second from its on-disk cache) and not at the first state."""
        q = np.zeros(self.model.nv)
        state = RobotState(seq=0, stamp_ns=0, q_rad=q.tolist(), dq_rad_s=q.tolist(), tau_measured_nm=q.tolist(),
                           tau_commanded_nm=q.tolist(), tau_external_nm=q.tolist(),
                           pose_flange_base=_ORIGIN, pose_tool_base=_ORIGIN)
        self._estimate_fast(state, state.sample_time_s, [])
        self._zero = _ZeroWindow(0.0)
        self._estimate_fast(state, state.sample_time_s, [])  # the split call a bias window makes
        self.reset()

    def reset(self) -> None:
        """Start afresh (a restarted gateway): observer, filter, bias and timing."""
        self._work[:] = 0.0  # the observer, the filter and the bias
        self._bias_list = [0.0] * 6
        self.bias_seq = 0
        self._zero: _ZeroWindow | None = None
        self._last_seq: int | None = None
        self._last_stamp_ns: int | None = None
        self._last_result: FtStepResult | None = None
        self._observed_s = 0.0
        self._singular = False

    # -- inputs ---------------------------------------------------------------------------------

    def submit(self, request: FtZero) -> list[str]:
        """Validate a bias reset and queue it. Returns warnings; raises ``Rejected``."""
        if not isinstance(request, FtZero):
            raise Rejected(f"unsupported input type {type(request).__name__}")
        warnings: list[str] = []
        request = validate_zero(request, warnings)
        last = self._last_result
        if last is not None and not last.wrench.reliable:
            warnings.append(f"zeroing while the estimate is unreliable (Jacobian condition "
                            f"{last.wrench.condition_number:.3g}): the bias may be poor")
        self._pending.append(request)
        return warnings

    def _apply_pending(self, state: RobotState, events: list[Event]) -> None:
        keep = []
        for request in self._pending:
            if request.seq < state.seq or request.seq == 0:
                if request.clear:
                    self._set_bias(np.zeros(6), state, events, "bias cleared")
                    self._zero = None
                else:
                    window = self.params.zero_window_s if request.window_s is None else request.window_s
                    self._zero = _ZeroWindow(window)
            else:
                keep.append(request)
        self._pending = keep

    def _set_bias(self, bias: np.ndarray, state: RobotState, events: list[Event], what: str) -> None:
        # The filter holds (raw - old bias): shift it so the output takes the new bias at once, without a ramp.
        self.filter.value += self.bias_tool_base - bias
        self.bias_tool_base[:] = bias
        self._bias_list = self.bias_tool_base.tolist()  # what each estimate carries, made once per change
        self.bias_seq = state.seq
        f, t = bias[:3], bias[3:]
        events.append(Event(level="info", code="ft_zeroed", seq=state.seq, stamp_ns=state.stamp_ns, source=SOURCE,
                            message=f"{what}: force [{f[0]:.3f}, {f[1]:.3f}, {f[2]:.3f}] N, "
                                    f"torque [{t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}] N m (base frame)"))

    def _zero_step(self, raw: np.ndarray, state: RobotState, events: list[Event]) -> None:
        z = self._zero
        if z is None:
            return
        if z.start_ns is None:
            z.start_ns = state.stamp_ns
        z.total += raw
        z.count += 1
        if (state.stamp_ns - z.start_ns) * 1e-9 >= z.window_s - 1e-12:
            self._set_bias(z.total / z.count, state, events, f"bias taken over {z.count} steps")
            self._zero = None

    def _reanchor(self) -> None:
        """Keep the estimate, restart the momentum balance (after a gap in the states)."""
        self.observer.reanchor()

    @property
    def bias_tool_base(self) -> np.ndarray:
        """The bias taken off the raw wrench [N, N m] (base axes, about the TCP): a view of the state."""
        return self._work[kernel.W_BIAS, :6]

    def _dynamics(self, q: np.ndarray, dq: np.ndarray) -> tuple:
        """Pinocchio's terms at (``q``, ``dq``): M (upper triangle), C, g (zeros when the observer is off), the
        TCP's Jacobian (LOCAL_WORLD_ALIGNED: base axes, so ``J^T F`` takes F about the TCP) and its placement
        ``oMf`` (the rotation R_base_tool is its 3x3 block)."""
        model, data = self.model, self.data
        if self._observer_runs:
            # The Coriolis pass also leaves the joint placements and Jacobians (what the frame Jacobian needs).
            C = pin.computeCoriolisMatrix(model, data, q, dq)
            # The placement it returns: no lookup in data.oMf (which costs more than the update itself).
            oMf = pin.updateFramePlacement(model, data, self.frame_id)
            J = pin.getFrameJacobian(model, data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)
            M = pin.crba(model, data, q)
            g = pin.computeGeneralizedGravity(model, data, q)
            return M, C, g, J, oMf
        pin.computeJointJacobians(model, data, q)
        oMf = pin.updateFramePlacement(model, data, self.frame_id)
        J = pin.getFrameJacobian(model, data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)
        return (*self._no_dynamics, J, oMf)

    def _estimate_reference(self, state: RobotState, dt: float, events: list[Event]) -> _Estimate:
        """The readable formulation: observer, mapping and output filters one after the other, in NumPy."""
        p = self.params
        dq = np.asarray(state.dq_rad_s, dtype=float)
        M, C, g, J, oMf = self._dynamics(np.asarray(state.q_rad, dtype=float), dq)
        R_base_tool = oMf.rotation
        tau_observer = None
        if self._observer_runs:
            M = M.copy()
            M[self._lower] = M.T[self._lower]  # Pinocchio fills the upper triangle: mirror it
            beta = g - C.T @ dq
            tau_observer = self.observer.update(M @ dq, beta, np.asarray(state.tau_measured_nm, dtype=float),
                                                dt, p.observer_gain_1_s).copy()
        tau_ext = np.asarray(state.tau_external_nm, dtype=float) if p.torque_source == "robot" else tau_observer
        mapped = wrench_from_torques_fast(J, tau_ext, p.damping_sigma_start, p.damping_max)
        raw = mapped.wrench
        non_finite = not np.isfinite(raw).all()
        if non_finite:
            self.observer.reset()
            self.filter.reset()
            raw = np.zeros(6)
        self._zero_step(raw, state, events)
        filtered = self.filter.step(raw - self.bias_tool_base, self._time_constants_s, dt)
        force = deadband(filtered[:3], p.deadband_force_n)
        torque = deadband(filtered[3:], p.deadband_torque_nm)
        # Same point (the TCP), other axes: only the rotation changes.
        force_tool, torque_tool = R_base_tool.T @ force, R_base_tool.T @ torque
        return _Estimate(raw.tolist(), [*force.tolist(), *torque.tolist()], [*force_tool.tolist(), *torque_tool.tolist()],
                         tau_ext.tolist(), None if tau_observer is None else tau_observer.tolist(),
                         mapped.sigma_min, mapped.sigma_max,
                         mapped.damping, mapped.tau_residual_nm, non_finite)

    def _estimate_fast(self, state: RobotState, dt: float, events: list[Event]) -> _Estimate:
        """The same step as ``_estimate_reference`` by one compiled kernel, the rigid-body terms included (tests hold
        the two together)."""
        x = self._x
        x[0] = dt
        x[1:] = state.dq_rad_s + state.tau_measured_nm + state.tau_external_nm + state.q_rad  # one copy: 1 us, not 3
        R_base_tool = self._tcp  # the kernel writes the TCP's placement; its 3x3 block is the rotation
        out, work, params = self._out, self._work, self._kernel_params
        zeroing = self._zero is not None
        kernel.estimate(self._chain, self._kin, R_base_tool, x, params, work, out, not zeroing)
        if zeroing:  # the window sums the raw wrench before the output filter takes the (maybe new) bias off
            self._zero_step(out[:6].copy(), state, events)
            kernel.condition_output(R_base_tool, x, params, work, out)
        v = out.tolist()
        n, o = self.model.nv, kernel.O_TAU_EXT
        tail = v[o + 2 * n:]
        return _Estimate(v[0:6], v[6:12], v[12:18], v[o:o + n], v[o + n:o + 2 * n] if self._observer_runs else None,
                         tail[0], tail[1], tail[2], tail[3], tail[4] != 0.0)

    # -- the estimation step --------------------------------------------------------------------

    def step(self, state: RobotState) -> FtStepResult:
        """The estimate for ``state``; a repeated state gets the same answer again."""
        events: list[Event] = []
        if self._last_seq is not None and state.seq <= self._last_seq:
            if state.seq == self._last_seq and self._last_result is not None:
                return FtStepResult(self._last_result.wrench)
            self.reset()  # the robot's clock went back: a restarted gateway
            events.append(Event(level="info", code="ft_restarted", seq=state.seq, stamp_ns=state.stamp_ns,
                                source=SOURCE, message="robot state went back in time: estimator restarted"))
        if self._pending:
            self._apply_pending(state, events)
        p = self.params

        if self._last_stamp_ns is None:
            dt = state.sample_time_s
        else:
            dt = (state.stamp_ns - self._last_stamp_ns) * 1e-9
            if dt > MAX_GAP_S or dt <= 0.0:
                self._reanchor()
                events.append(Event(level="warning", code="ft_gap", seq=state.seq, stamp_ns=state.stamp_ns, source=SOURCE,
                                    message=f"{dt * 1e3:.1f} ms between robot states: momentum balance restarted"))
                dt = state.sample_time_s
        self._last_seq, self._last_stamp_ns = state.seq, state.stamp_ns

        est = self._estimate_fast(state, dt, events) if self.fast else self._estimate_reference(state, dt, events)
        if self._observer_runs:
            self._observed_s += dt
        if est.non_finite:
            # Cannot happen with finite inputs; if it ever does, it is never published and the observer starts afresh.
            self._observed_s = 0.0
            events.append(Event(level="error", code="non_finite_estimate", seq=state.seq, stamp_ns=state.stamp_ns,
                                source=SOURCE, message="the estimate was not finite: observer restarted"))
        if p.torque_source == "robot":
            warmed = True
        else:
            warmed = self._observed_s >= WARMUP_TIME_CONSTANTS / p.observer_gain_1_s
        sigma_min, sigma_max = est.sigma_min, est.sigma_max
        condition = CONDITION_CAP if sigma_min * CONDITION_CAP <= sigma_max else sigma_max / sigma_min

        singular = condition > p.condition_max
        if singular != self._singular:
            self._singular = singular
            if singular:
                events.append(Event(level="warning", code="ft_unreliable", seq=state.seq, stamp_ns=state.stamp_ns,
                                    source=SOURCE, message=f"Jacobian condition {condition:.3g} above "
                                    f"{p.condition_max:g} (near a singularity): the wrench estimate is unreliable"))
            else:
                events.append(Event(level="info", code="ft_reliable", seq=state.seq, stamp_ns=state.stamp_ns,
                                    source=SOURCE, message=f"Jacobian condition {condition:.3g} back "
                                    f"below {p.condition_max:g}: the wrench estimate is reliable again"))

        wrench = FtWrench(
            seq=state.seq,
            stamp_ns=state.stamp_ns,
            source=SOURCE,
            wrench_tool_base=est.wrench_base,
            wrench_tool_tool=est.wrench_tool,
            wrench_raw_tool_base=est.wrench_raw,
            bias_tool_base=self._bias_list,
            bias_seq=self.bias_seq,
            zeroing=self._zero is not None,
            tau_external_nm=est.tau_external,
            torque_source=p.torque_source,
            tau_external_observer_nm=est.tau_observer if p.torque_source == "robot" else None,
            tau_residual_nm=est.residual,
            condition_number=condition,
            sigma_min=sigma_min,
            damping=est.damping,
            reliable=warmed and not singular,
        )
        self._last_result = FtStepResult(wrench, events)
        return self._last_result
