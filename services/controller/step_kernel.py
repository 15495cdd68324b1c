"""The controller's whole numeric step as one compiled call: filters, law, joint-limit barrier, speed brake, guard.

``ImpedanceController.step`` (``services/controller/core.py``) runs this when numba compiled it. The readable
formulation is the same core with ``fast=False``: the filter objects, ``FastImpedanceLaw.compute``, the barrier,
the brake and ``TorqueGuard.apply``, one call each. Both step the same state, one float array whose slices
*are* the filters' values and the guard's last torque, so switching path or resetting a filter needs no copy
(tests/test_fast_step.py holds the two paths equal on every field of every message).

``control_step`` takes the model terms (``J``, ``M^-1``, ``C dq``, ``g``, the TCP placement) as arguments;
``control_step_chain`` computes them first with ``common.chain_dynamics`` (held to Pinocchio's at 1e-12,
tests/test_chain_dynamics.py), so the controller's step is one call from Python. The layouts below are the
contract between this module and the core.
"""

from __future__ import annotations

import math

import numpy as np

from common import chain_dynamics
from common.jit import COMPILED  # noqa: F401 - re-exported: the core asks this module whether it compiled
from common.jit import jit as _jit
from services.controller import kernel

#: Controller state: filtered reference pose, gains (K 6, zeta 6, K_n, zeta_n), wrench, nullspace target, and the
#: guard's last overlay torque (the law's part as sent, before the gravity feed-forward).
#: Each part as (start, stop).
S_REF_POSITION, S_REF_QUAT = (0, 3), (3, 7)
S_GAINS, S_STIFFNESS, S_DAMPING_FACTOR = (7, 21), (7, 13), (13, 19)
S_KN, S_ZN = 19, 20
S_WRENCH, S_NULLSPACE, S_GUARD_LAST = (21, 27), (27, 34), (34, 41)
STATE_SIZE = 41

#: Targets and inputs of the step: the gains (14), reference position (3), quaternion (4) and twist (6), and
#: nullspace posture (7) the filters move toward; the wrench target (6: in the base frame, or in the tool frame
#: with O_WRENCH_TOOL); the torque the gateway applies while it holds the arm (7).
T_GAINS, T_REF_POSITION, T_REF_QUAT, T_TWIST = (0, 14), (14, 17), (17, 21), (21, 27)
T_NULLSPACE, T_WRENCH, T_APPLIED = (27, 34), (34, 40), (40, 47)
TARGETS_SIZE = 47

#: Scalar parameters: filter time constants [s], this step's dt [s] and torque-change budget [N m], the law's
#: scalars, the barrier's and the brake's gains, and the margin a joint counts as at its limit within [rad].
(P_REF_TAU, P_GAIN_TAU, P_NS_TAU, P_WRENCH_TAU, P_DT, P_GUARD_STEP, P_DN_MIN, P_CLAMP_T, P_CLAMP_R, P_EPS,
 P_ZONE, P_FRACTION, P_BARRIER_ZETA, P_BRAKE_START, P_BRAKE_FULL, P_BRAKE_S, P_LIMIT_MARGIN) = range(17)
PARAMS_SIZE = 17

#: Rows of the limits array (4 x n): lower and upper position [rad], torque [N m], velocity [rad/s].
L_LOWER, L_UPPER, L_TORQUE, L_VELOCITY = range(4)

#: Option bits. O_WRENCH_TOOL: the wrench target is fixed in the tool, turned into the base frame each step by the
#: TCP's rotation from this step's kinematics (the placement ``oMf``).
O_INERTIA, O_DYNAMIC, O_CORIOLIS, O_GRAVITY, O_TWIST, O_HOLDING, O_NS_TARGET, O_BARRIER, O_BRAKE, O_WRENCH_TOOL = (
    1 << i for i in range(10))
#: The options that read M^-1: the law's inertia design and dynamic projector, and the barrier's and brake's joint
#: inertia (the model terms are computed before the step knows whether those act).
O_NEEDS_MINV = O_INERTIA | O_DYNAMIC | O_BARRIER | O_BRAKE

#: Output buffer: the law kernel's layout (``kernel.OUT_*``), then the guarded torque and the barrier's torque.
OUT_TAU = (kernel.OUT_SIZE, kernel.OUT_SIZE + 7)
OUT_BARRIER = (kernel.OUT_SIZE + 7, kernel.OUT_SIZE + 14)
OUT_SIZE = kernel.OUT_SIZE + 14

#: Returned flags (the guard's three bits, as ``kernel.torque_guard``, then the step's own).
F_NON_FINITE, F_RATE_LIMITED, F_TORQUE_LIMITED, F_BARRIER, F_MAYBE_SATURATED = (1 << i for i in range(5))

#: Penetration cap of the barrier (``joint_limits.S_MAX``).
S_MAX = 2.0


@_jit
def _blend(tau_s, dt_s):
    """``services.controller.filters.blend``."""
    if tau_s <= 0.0:
        return 1.0
    if dt_s <= 0.0:
        return 0.0
    return -math.expm1(-dt_s / tau_s)


@_jit
def _low_pass(value, target, a):
    for i in range(value.shape[0]):
        value[i] += a * (target[i] - value[i])


@_jit
def control_step(J, Minv, coriolis_nm, g, oMf, q, dq, state, targets, params, limits, options, out):
    """One controller step after its model terms; updates ``state`` in place and returns the flags.

    ``oMf`` is the TCP's placement in the base frame as a 4 x 4 homogeneous matrix, ``coriolis_nm`` C(q, dq) dq
    (read with the Coriolis option) and ``g`` the gravity torque (read with the gravity option).
    ``Minv`` is read for the law when the inertia design or the dynamic projector needs it, and for the joint
    inertia ``1 / (M^-1)_ii`` of the barrier and the brake when they act."""
    n = q.shape[0]
    dt = params[P_DT]
    ref_p, ref_q = state[S_REF_POSITION[0]:S_REF_POSITION[1]], state[S_REF_QUAT[0]:S_REF_QUAT[1]]
    gains, wrench = state[S_GAINS[0]:S_GAINS[1]], state[S_WRENCH[0]:S_WRENCH[1]]
    q_nullspace, last = state[S_NULLSPACE[0]:S_NULLSPACE[1]], state[S_GUARD_LAST[0]:S_GUARD_LAST[1]]
    target_p, target_q = targets[T_REF_POSITION[0]:T_REF_POSITION[1]], targets[T_REF_QUAT[0]:T_REF_QUAT[1]]
    twist, applied = targets[T_TWIST[0]:T_TWIST[1]], targets[T_APPLIED[0]:T_APPLIED[1]]

    # Filters toward their targets, with the measured dt (the order of services.controller.core's step).
    a = _blend(params[P_REF_TAU], dt)
    if options & O_TWIST:
        # A trajectory sample is smooth already: taken as it is.
        ref_p[:] = target_p
        ref_q[:] = target_q
    else:
        _low_pass(ref_p, target_p, a)
        if a >= 1.0:
            ref_q[:] = target_q
        elif a > 0.0:
            kernel.slerp_into(ref_q, target_q, a, ref_q)
    _low_pass(gains, targets[T_GAINS[0]:T_GAINS[1]], _blend(params[P_GAIN_TAU], dt))
    if options & O_NS_TARGET:
        _low_pass(q_nullspace, targets[T_NULLSPACE[0]:T_NULLSPACE[1]], _blend(params[P_NS_TAU], dt))
    wrench_target = targets[T_WRENCH[0]:T_WRENCH[1]]
    if options & O_WRENCH_TOOL:
        # Fixed in the tool: the same point (the TCP), so only the axes turn, R_base_tool w.
        tool = wrench_target
        wrench_target = np.empty(6)
        for part in (0, 3):
            for i in range(3):
                wrench_target[part + i] = oMf[i, 0] * tool[part] + oMf[i, 1] * tool[part + 1] + oMf[i, 2] * tool[part + 2]
    _low_pass(wrench, wrench_target, _blend(params[P_WRENCH_TAU], dt))

    # The law, with this step's filtered gains.
    scalars = np.empty(kernel.N_SCALARS)
    scalars[kernel.SCALAR_KN] = state[S_KN]
    scalars[kernel.SCALAR_ZN] = state[S_ZN]
    scalars[kernel.SCALAR_DN_MIN] = params[P_DN_MIN]
    scalars[kernel.SCALAR_CLAMP_T] = params[P_CLAMP_T]
    scalars[kernel.SCALAR_CLAMP_R] = params[P_CLAMP_R]
    scalars[kernel.SCALAR_EPS] = params[P_EPS]
    kernel.impedance_torque(J, Minv, coriolis_nm, oMf[0:3, 3], oMf[0:3, 0:3], q, dq, ref_p, ref_q, twist, wrench,
                            q_nullspace, gains[0:6], gains[6:12], scalars, (options & O_INERTIA) != 0, (options & O_DYNAMIC) != 0,
                            (options & O_CORIOLIS) != 0, (options & O_TWIST) != 0, out)
    gravity = (options & O_GRAVITY) != 0
    if options & O_HOLDING:
        # The gateway holds the arm with its own torque: the next command ramps from what it applies.
        for j in range(n):
            last[j] = applied[j] - g[j] if gravity else applied[j]

    tau = np.empty(n)
    for j in range(n):
        tau[j] = out[kernel.OUT_TAU[0] + j]
    flags = 0
    lower, upper = limits[L_LOWER], limits[L_UPPER]
    torque_limit, vmax = limits[L_TORQUE], limits[L_VELOCITY]
    barrier = out[OUT_BARRIER[0]:OUT_BARRIER[1]]
    zone = params[P_ZONE]
    if (options & O_BARRIER) and kernel.near_a_limit(q, lower, upper, zone):
        # services/controller/joint_limits.py: barrier_torque, with its operations in its order.
        flags |= F_BARRIER
        for j in range(n):
            s_upper = min(max((zone - (upper[j] - q[j])) / zone, 0.0), S_MAX)
            s_lower = min(max((zone - (q[j] - lower[j])) / zone, 0.0), S_MAX)
            signed = s_lower - s_upper
            s = abs(signed)
            peak = params[P_FRACTION] * torque_limit[j]
            stiffness = 2.0 * peak * s / zone
            m = 1.0 / max(Minv[j, j], 1e-9)
            damping = 2.0 * params[P_BARRIER_ZETA] * math.sqrt(stiffness * max(m, 0.0))
            sign = 1.0 if signed > 0.0 else (-1.0 if signed < 0.0 else 0.0)
            barrier[j] = sign * peak * s * s - damping * dq[j]
            tau[j] = tau[j] + barrier[j]
    else:
        for j in range(n):
            barrier[j] = 0.0
    if options & O_BRAKE:
        start, full = params[P_BRAKE_START], params[P_BRAKE_FULL]
        fast = False
        for j in range(n):
            if abs(dq[j]) > start * vmax[j]:
                fast = True
        if fast:
            # services/controller/joint_speed.py: brake_torque.
            for j in range(n):
                share = abs(dq[j]) / vmax[j]
                ramp = min(max((share - start) / (full - start), 0.0), 1.0)
                m = 1.0 / max(Minv[j, j], 1e-9)
                tau[j] = tau[j] + -ramp * ramp * (max(m, 0.0) / params[P_BRAKE_S]) * dq[j]

    guarded = out[OUT_TAU[0]:OUT_TAU[1]]
    flags |= kernel.torque_guard(tau, g if gravity else last, gravity, last, torque_limit, params[P_GUARD_STEP],
                                 guarded)
    # Whether anything may saturate the controller (services/controller/saturation.py names what, when so).
    e = out[kernel.OUT_ERROR_TRUE[0]:kernel.OUT_ERROR_TRUE[1]]
    ex, ey, ez, rx, ry, rz = e[0], e[1], e[2], e[3], e[4], e[5]
    if (math.sqrt(ex * ex + ey * ey + ez * ez) > params[P_CLAMP_T] or math.sqrt(rx * rx + ry * ry + rz * rz)
            > params[P_CLAMP_R] or kernel.near_a_limit(q, lower, upper, params[P_LIMIT_MARGIN])
            or kernel.any_at_limit(guarded, torque_limit)):
        flags |= F_MAYBE_SATURATED
    return flags


@_jit
def chain_terms(chain, kin, q, dq, options, oMf, J, Minv, coriolis_nm, g):
    """The model terms ``control_step`` reads, from ``chain`` (``common.chain_dynamics.chain_array``; ``kin`` its
    work array), into the given buffers: the TCP placement and Jacobian always, ``M^-1`` (by a Cholesky inverse of
    ``M``), ``C dq`` and ``g`` only when the options read them, zeros otherwise, as the readable step's."""
    n = q.shape[0]
    chain_dynamics.kinematics(chain, q, kin)
    chain_dynamics.tcp_placement(kin, oMf)
    chain_dynamics.tcp_jacobian(chain, kin, J)
    if options & O_NEEDS_MINV:
        M = np.empty((n, n))
        chain_dynamics.mass_matrix(chain, kin, M)
        kernel.cholesky_inverse(M, Minv)
    else:
        Minv[:, :] = 0.0
    coriolis_nm[:] = 0.0
    if options & O_CORIOLIS:
        chain_dynamics.coriolis(chain, kin, dq, coriolis_nm)
    g[:] = 0.0
    if options & O_GRAVITY:
        chain_dynamics.gravity(chain, kin, g)


@_jit
def control_step_chain(chain, kin, q, dq, state, targets, params, limits, options, out):
    """``control_step`` with its model terms computed first (``chain_terms``), in the same call."""
    n = q.shape[0]
    oMf, J, Minv = np.empty((4, 4)), np.empty((6, n)), np.empty((n, n))
    coriolis_nm, g = np.empty(n), np.empty(n)
    chain_terms(chain, kin, q, dq, options, oMf, J, Minv, coriolis_nm, g)
    return control_step(J, Minv, coriolis_nm, g, oMf, q, dq, state, targets, params, limits, options, out)


def warm_up(chain: np.ndarray | None = None) -> None:
    """Compile (or load from the disk cache) the step now, with the argument types of a real step."""
    n = 7
    J, M = np.zeros((6, n)), np.eye(n)
    state = np.zeros(STATE_SIZE)
    state[S_REF_QUAT[0]:S_REF_QUAT[1]] = (1.0, 0.0, 0.0, 0.0)
    targets = np.zeros(TARGETS_SIZE)
    targets[T_REF_QUAT[0]:T_REF_QUAT[1]] = (1.0, 0.0, 0.0, 0.0)
    limits = np.ones((4, n))
    limits[L_LOWER] = -1.0
    v = np.zeros(n)
    control_step(J, M, v, v, np.eye(4), v, v, state, targets, np.ones(PARAMS_SIZE), limits, 0, np.empty(OUT_SIZE))
    if chain is not None:
        control_step_chain(chain, chain_dynamics.kin_array(chain), v, v, state, targets, np.ones(PARAMS_SIZE), limits, 0,
                           np.empty(OUT_SIZE))
