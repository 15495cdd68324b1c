"""``mapping.wrench_from_torques`` as one compiled kernel: the same damped pseudo-inverse, from a one-sided
Jacobi SVD instead of LAPACK's.

One-sided (Hestenes) Jacobi rotates pairs of columns of ``Q = J^T`` (n x 6) until they are orthogonal, keeping
the rotations in ``W`` (6 x 6): then ``J^T W = Q`` with ``Q = V S``, so ``J = W S V^T`` is the SVD with
``U = W`` and ``sigma_i = |Q_i|``. Each singular value comes out to high relative accuracy (as LAPACK's), so the
condition number and the damping are the reference's. The wrench is then

    F = U diag(sigma_i / (sigma_i^2 + lambda^2)) V^T tau = W diag(1 / (sigma_i^2 + lambda^2)) Q^T tau,

a direction with ``sigma_i^2 + lambda^2 = 0`` dropped, as the reference does. tests/test_ft_estimator.py holds
it to the reference on random and near-singular Jacobians.
"""

from __future__ import annotations

import math

import numpy as np

from common import chain_dynamics
from common.jit import COMPILED, jit

__all__ = ["COMPILED", "OUT_SIZE", "damped_wrench"]

#: ``out`` layout: wrench (6), sigma_min, sigma_max, lambda, residual norm.
OUT_SIZE = 10


@jit
def damped_wrench(J, tau, sigma_start, damping_max, out, W):
    """The wrench at the TCP that best explains ``tau`` (see the module docstring), into ``out``.

    ``W`` (6 x 6, orthogonal) is where the rotations start, and holds them on return, orthonormalised again: the
    identity, or the last step's ``W``, which for a Jacobian that moved a little is nearly right already, so
    fewer sweeps are needed. Either way the sweeps run until the columns are orthogonal, so the result is the same
    to rounding."""
    n = J.shape[1]
    Q = np.empty((n, 6))
    for i in range(6):
        for k in range(n):
            acc = 0.0
            for j in range(6):
                acc += J[j, k] * W[j, i]
            Q[k, i] = acc
    for _sweep in range(60):
        rotated = False
        for p in range(5):
            for r in range(p + 1, 6):
                alpha = 0.0
                beta = 0.0
                gamma = 0.0
                for k in range(n):
                    alpha += Q[k, p] * Q[k, p]
                    beta += Q[k, r] * Q[k, r]
                    gamma += Q[k, p] * Q[k, r]
                if gamma == 0.0 or abs(gamma) <= 1e-15 * math.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                t = 1.0 / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                if zeta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(1.0 + t * t)
                s = c * t
                for k in range(n):
                    qp = Q[k, p]
                    qr = Q[k, r]
                    Q[k, p] = c * qp - s * qr
                    Q[k, r] = s * qp + c * qr
                for k in range(6):
                    wp = W[k, p]
                    wr = W[k, r]
                    W[k, p] = c * wp - s * wr
                    W[k, r] = s * wp + c * wr
        if not rotated:
            break
    sigma = np.empty(6)
    for i in range(6):
        acc = 0.0
        for k in range(n):
            acc += Q[k, i] * Q[k, i]
        sigma[i] = math.sqrt(acc)
    sigma_min = sigma.min()
    sigma_max = sigma.max()
    lam = 0.0
    if sigma_min < sigma_start and damping_max > 0.0:
        lam = damping_max * math.sqrt(1.0 - (sigma_min / sigma_start) ** 2)
    coefficient = np.empty(6)
    for i in range(6):
        denominator = sigma[i] * sigma[i] + lam * lam
        acc = 0.0
        for k in range(n):
            acc += Q[k, i] * tau[k]
        coefficient[i] = acc / denominator if denominator > 0.0 else 0.0
    for j in range(6):
        acc = 0.0
        for i in range(6):
            acc += W[j, i] * coefficient[i]
        out[j] = acc
    residual = 0.0
    for k in range(n):
        acc = tau[k]
        for i in range(6):
            acc -= J[i, k] * out[i]
        residual += acc * acc
    out[6] = sigma_min
    out[7] = sigma_max
    out[8] = lam
    out[9] = math.sqrt(residual)
    _orthonormalise_columns(W)


@jit
def _orthonormalise_columns(W):
    """Modified Gram-Schmidt on ``W``'s columns in place: the rounding of many steps' rotations never builds up."""
    m = W.shape[1]
    for i in range(m):
        for j in range(i):
            dot = 0.0
            for k in range(W.shape[0]):
                dot += W[k, i] * W[k, j]
            for k in range(W.shape[0]):
                W[k, i] -= dot * W[k, j]
        length = 0.0
        for k in range(W.shape[0]):
            length += W[k, i] * W[k, i]
        length = math.sqrt(length)
        for k in range(W.shape[0]):
            W[k, i] /= length


# -- the whole numeric step as one kernel ----------------------------------------------------------------------

#: ``work`` rows (n = nv columns, at least 6): the observer's last momentum and beta, its estimate, flags [momentum
#: balance anchored, filter started, rotation kept], the filter's value (6 used), the bias (6 used), and the last
#: step's SVD rotation (6 x 6, rows W_ROT to W_ROT + 5: where the next one starts). The readable step's observer
#: holds rows 0-3 as its state and its filter the value and flag, so both steps step one state.
W_P, W_BETA, W_TAU_OBS, W_FLAGS, W_FILTER, W_BIAS, W_ROT = range(7)
WORK_ROWS = W_ROT + 6
#: ``params``: observer gain K [1/s], sigma_start, damping_max, deadband force [N], deadband torque [N m],
#: torque from the robot (1) or the observer (0), observer runs (1/0), filter time constants force, torque [s].
P_GAIN, P_SIGMA_START, P_DAMPING_MAX, P_DB_FORCE, P_DB_TORQUE, P_USE_ROBOT, P_OBSERVER, P_T_FORCE, P_T_TORQUE = range(9)
PARAMS_SIZE = 9
#: ``x``: dt [s], then dq, tau_measured, tau_external (robot) and q with nv entries each.
#: ``R`` (R_base_tool) is read as its top-left 3x3 block, so a 4x4 placement serves as it is.
#: ``out`` (nv = 7): raw wrench, wrench (filtered, base axes), wrench (tool axes), tau_ext, tau_observer,
#: sigma_min, sigma_max, lambda, residual norm, non-finite flag.
O_RAW, O_BASE, O_TOOL, O_TAU_EXT = 0, 6, 12, 18


def out_size(nv: int) -> int:
    return 18 + 2 * nv + 5


@jit
def _deadband_into(src, start, width, dst):
    norm = math.sqrt(src[start] ** 2 + src[start + 1] ** 2 + src[start + 2] ** 2)
    scale = 1.0
    if width > 0.0 and norm < 2.0 * width:
        scale = 0.0 if norm <= width else 2.0 * (norm - width) / norm
    for i in range(3):
        dst[start + i] = src[start + i] * scale


@jit
def condition_output(R, x, params, work, out):
    """Filter ``out``'s raw wrench minus the bias, apply the deadbands, and turn it into tool axes (``out``)."""
    dt = x[0]
    target = np.empty(6)
    for i in range(6):
        target[i] = out[O_RAW + i] - work[W_BIAS, i]
    if work[W_FLAGS, 1] == 0.0:
        for i in range(6):
            work[W_FILTER, i] = target[i]
        work[W_FLAGS, 1] = 1.0
    else:
        for i in range(6):
            T = params[P_T_FORCE] if i < 3 else params[P_T_TORQUE]
            blend = -math.expm1(-max(dt, 0.0) / T) if T > 0.0 else 1.0
            work[W_FILTER, i] += blend * (target[i] - work[W_FILTER, i])
    filtered = work[W_FILTER, :6]
    base = out[O_BASE:O_BASE + 6]
    _deadband_into(filtered, 0, params[P_DB_FORCE], base)
    _deadband_into(filtered, 3, params[P_DB_TORQUE], base)
    for part in (0, 3):  # force, then torque: the same point, so only the axes change (R^T v)
        for i in range(3):
            acc = 0.0
            for k in range(3):
                acc += R[k, i] * base[part + k]
            out[O_TOOL + part + i] = acc


@jit
def estimate(chain, kin, tcp, x, params, work, out, condition):
    """One estimation step (``core.FtEstimator.step``'s numeric part) into ``out``, the rigid-body terms included
    (``common.chain_dynamics`` on ``chain``; ``kin`` its work array); the TCP's placement goes to ``tcp`` (4 x 4).
    ``condition`` runs ``condition_output`` too (the caller runs it later when a bias window needs the raw wrench
    first)."""
    n = chain.shape[0] - 1
    dt = x[0]
    dq = x[1:1 + n]
    tau_measured = x[1 + n:1 + 2 * n]
    tau_robot = x[1 + 2 * n:1 + 3 * n]
    chain_dynamics.kinematics(chain, x[1 + 3 * n:1 + 4 * n], kin)
    chain_dynamics.tcp_placement(kin, tcp)
    J = np.empty((6, n))
    chain_dynamics.tcp_jacobian(chain, kin, J)
    if params[P_OBSERVER] != 0.0:
        # p = M dq and beta = g - C^T dq at this state.
        momentum = np.empty(n)
        beta = np.empty(n)
        g = np.empty(n)
        chain_dynamics.momentum_terms(chain, kin, dq, momentum, beta)
        chain_dynamics.gravity(chain, kin, g)
        for i in range(n):
            beta[i] = g[i] - beta[i]
        if work[W_FLAGS, 0] != 0.0 and dt > 0.0:
            blend = -math.expm1(-params[P_GAIN] * dt)
            for i in range(n):
                residual = (momentum[i] - work[W_P, i]) / dt - tau_measured[i] + work[W_BETA, i]
                work[W_TAU_OBS, i] += blend * (residual - work[W_TAU_OBS, i])
        for i in range(n):
            work[W_P, i] = momentum[i]
            work[W_BETA, i] = beta[i]
        work[W_FLAGS, 0] = 1.0
    tau_ext = tau_robot if params[P_USE_ROBOT] != 0.0 else work[W_TAU_OBS]
    mapped = np.empty(OUT_SIZE)
    W = work[W_ROT:W_ROT + 6, :6]
    if work[W_FLAGS, 2] == 0.0:  # a fresh (or reset) estimator starts from the identity
        W[:, :] = 0.0
        for i in range(6):
            W[i, i] = 1.0
        work[W_FLAGS, 2] = 1.0
    damped_wrench(J, tau_ext, params[P_SIGMA_START], params[P_DAMPING_MAX], mapped, W)
    finite = True
    for i in range(6):
        if not math.isfinite(mapped[i]):
            finite = False
    o_obs = O_TAU_EXT + n
    o_tail = o_obs + n
    for i in range(n):
        out[O_TAU_EXT + i] = tau_ext[i]
        out[o_obs + i] = work[W_TAU_OBS, i]
    out[o_tail:o_tail + 4] = mapped[6:]
    out[o_tail + 4] = 0.0
    if finite:
        out[O_RAW:O_RAW + 6] = mapped[:6]
    else:  # never published: the observer and the filter start afresh (the caller restarts its warm-up)
        out[O_RAW:O_RAW + 6] = 0.0
        out[o_tail + 4] = 1.0
        work[W_TAU_OBS, :] = 0.0
        work[W_FLAGS, 0] = 0.0
        work[W_FILTER, :] = 0.0
        work[W_FLAGS, 1] = 0.0
        work[W_FLAGS, 2] = 0.0  # and the rotation, which the non-finite input has spoilt
    if condition:
        condition_output(tcp, x, params, work, out)
