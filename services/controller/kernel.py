"""The impedance law's arithmetic as one compiled kernel (numba, cached on disk).

The same equations as ``services/controller/law.py`` (the readable reference, see its docstring), written
as loops over the 6x7 Jacobian so that numba compiles them into one call without temporaries. Pinocchio
still computes every kinematic and dynamic quantity (``J``, ``M^-1``, ``C dq``); the kernel only
combines them. Where the reference calls LAPACK it uses closed, exact-in-exact-arithmetic forms of the
same quantities:

- ``Lambda = (J M^-1 J^T + eps I)^-1`` and the static projector's ``(J J^T + eps I)^-1 J tau_0`` by a
  Cholesky factorisation (both matrices are symmetric positive definite by construction);
- ``Lambda^1/2`` from the eigen-decomposition of the 6x6 ``Lambda`` by Householder tridiagonalisation and implicit
  QL steps (eigenvalues and vectors to working precision, as ``numpy.linalg.eigh``; 1.7x faster here than the
  cyclic Jacobi rotations it replaced).

``COMPILED`` tells whether numba compiled it. Without numba the functions are still plain Python with the
same results, far too slow for a control loop: ``services/controller/fast_law.py`` then falls back to the
reference law and says so.
"""

from __future__ import annotations

import math

import numpy as np

from common.geometry import _SMALL_ANGLE as SMALL_ANGLE  # the series switch of quat_exp, shared
from common.jit import COMPILED  # noqa: F401 - re-exported: callers ask this module whether it compiled
from common.jit import jit as _jit
from common.rotation_kernel import quat_from_rotation

#: Layout of the kernel's output buffer: (start, stop) of each part.
OUT_TAU = (0, 7)
OUT_POSITION = (7, 10)
OUT_QUAT = (10, 14)
OUT_ERROR = (14, 20)
OUT_DAMPING = (20, 26)
OUT_WRENCH = (26, 32)
OUT_ERROR_TRUE = (32, 38)
OUT_SIZE = 38

#: Layout of the scalar parameters.
SCALAR_KN, SCALAR_ZN, SCALAR_DN_MIN, SCALAR_CLAMP_T, SCALAR_CLAMP_R, SCALAR_EPS = range(6)
N_SCALARS = 6


@_jit
def cholesky_inverse(A, out):
    """``out = A^-1`` for a symmetric positive definite ``A`` (lower Cholesky factor, then its inverse)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    # Linv = L^-1 (lower triangular), by forward substitution on the identity.
    Li = np.zeros((n, n))
    for j in range(n):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * Li[k, j]
            Li[i, j] = s / L[i, i]
    # A^-1 = L^-T L^-1, symmetric by construction.
    for i in range(n):
        for j in range(i, n):
            s = 0.0
            for k in range(j, n):
                s += Li[k, i] * Li[k, j]
            out[i, j] = s
            out[j, i] = s


#: Unit roundoff of float64: where an off-diagonal of the tridiagonal counts as zero beside its diagonals.
_EPS = 2.220446049250313e-16


@_jit
def _tridiagonalize(a, Z, d, e):
    """Householder reduction of the symmetric ``a`` (overwritten) to tridiagonal form, ``a = Z T Z^T``: ``d``
    gets T's diagonal and ``e[i]`` its entry (i + 1, i); ``Z`` (identity on entry) the product of reflections."""
    n = a.shape[0]
    v = np.empty(n)
    w = np.empty(n)
    for k in range(n - 2):
        # The reflection I - 2 v v^T that maps column k below the diagonal onto its first entry.
        norm = 0.0
        for i in range(k + 1, n):
            norm += a[i, k] * a[i, k]
        norm = math.sqrt(norm)
        alpha = -norm if a[k + 1, k] >= 0.0 else norm  # the sign that avoids cancellation in v
        for i in range(k + 1, n):
            v[i] = a[i, k]
        v[k + 1] -= alpha
        v_norm = 0.0
        for i in range(k + 1, n):
            v_norm += v[i] * v[i]
        if v_norm == 0.0:
            continue  # the column is zero already
        v_norm = math.sqrt(v_norm)
        for i in range(k + 1, n):
            v[i] /= v_norm
        # The trailing block as H a H = a - 2 v w^T - 2 w v^T, with w = a v - (v^T a v) v.
        vav = 0.0
        for i in range(k + 1, n):
            acc = 0.0
            for j in range(k + 1, n):
                acc += a[i, j] * v[j]
            w[i] = acc
            vav += v[i] * acc
        for i in range(k + 1, n):
            w[i] -= vav * v[i]
        for i in range(k + 1, n):
            for j in range(k + 1, n):
                a[i, j] -= 2.0 * (v[i] * w[j] + w[i] * v[j])
        a[k + 1, k] = alpha
        for i in range(k + 2, n):
            a[i, k] = 0.0
        for r in range(n):
            acc = 0.0
            for j in range(k + 1, n):
                acc += Z[r, j] * v[j]
            for j in range(k + 1, n):
                Z[r, j] -= 2.0 * acc * v[j]
    for i in range(n):
        d[i] = a[i, i]
        e[i] = a[i + 1, i] if i < n - 1 else 0.0


@_jit
def _tridiagonal_eigen(d, e, Z):
    """Eigenvalues of the tridiagonal (``d``, ``e``) into ``d`` by implicit QL steps with Wilkinson's shift; the
    rotations are applied to the columns of ``Z``, which then hold the eigenvectors of ``Z T Z^T``."""
    n = d.shape[0]
    for low in range(n):
        for _iteration in range(60):  # two or three are the rule; the cap only guards against a NaN input
            # The first negligible off-diagonal at or after `low` ends the block this step works on.
            m = low
            while m < n - 1 and abs(e[m]) > _EPS * (abs(d[m]) + abs(d[m + 1])):
                m += 1
            if m == low:
                break  # d[low] is an eigenvalue
            # The shift: the eigenvalue of the leading 2x2 nearer d[low].
            g = (d[low + 1] - d[low]) / (2.0 * e[low])
            # sqrt(x^2 + y^2), not hypot: the QL steps take a third less time. It cannot overflow here: e[low] is not
            # negligible, so |g| < 1 / (2 eps), and the rotations below work on the entries of a 6 x 6 inertia.
            r = math.sqrt(g * g + 1.0)
            g = d[m] - d[low] + e[low] / (g + (r if g >= 0.0 else -r))
            s = 1.0
            c = 1.0
            p = 0.0
            deflated = False
            for i in range(m - 1, low - 1, -1):
                # A Givens rotation in the plane (i, i + 1) chases the bulge up the diagonal.
                f = s * e[i]
                b = c * e[i]
                r = math.sqrt(f * f + g * g)
                e[i + 1] = r
                if r == 0.0:
                    d[i + 1] -= p  # an off-diagonal vanished: the block splits here
                    e[m] = 0.0
                    deflated = True
                    break
                s = f / r
                c = g / r
                g = d[i + 1] - p
                r = (d[i] - g) * s + 2.0 * c * b
                p = s * r
                d[i + 1] = g + p
                g = c * r - b
                for k in range(n):
                    z1 = Z[k, i + 1]
                    Z[k, i + 1] = s * Z[k, i] + c * z1
                    Z[k, i] = c * Z[k, i] - s * z1
            if not deflated:
                d[low] -= p
                e[low] = g
                e[m] = 0.0


@_jit
def symmetric_sqrt(A, out):
    """``out = A^1/2`` of a symmetric positive semi-definite ``A``: ``A = Z diag(w) Z^T`` by Householder
    tridiagonalisation and implicit QL (the method of LAPACK's ``dsteqr``, so of ``numpy.linalg.eigh``'s family),
    then ``Z diag(sqrt(max(w, 0))) Z^T``."""
    n = A.shape[0]
    a = A.copy()
    Z = np.eye(n)
    w = np.empty(n)
    e = np.empty(n)
    _tridiagonalize(a, Z, w, e)
    _tridiagonal_eigen(w, e, Z)
    for k in range(n):
        w[k] = math.sqrt(max(w[k], 0.0))
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for k in range(n):
                acc += Z[i, k] * w[k] * Z[j, k]
            out[i, j] = acc
            out[j, i] = acc


@_jit
def _clamp_norm3(v, limit):
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if n > limit:
        f = limit / n
        v[0] *= f
        v[1] *= f
        v[2] *= f


@_jit
def _matvec(A, x, out):
    """``out = A x``, each row summed from the first column on (the order the kernel's results were pinned in)."""
    for i in range(A.shape[0]):
        acc = 0.0
        for k in range(A.shape[1]):
            acc += A[i, k] * x[k]
        out[i] = acc


@_jit
def impedance_torque(J, Minv, coriolis_nm, p, R, q, dq, p_ref, quat_ref, twist, wrench, qn, K, Z, scalars,
                     inertia_damping, dynamic_projector, coriolis, has_twist, out):
    """One evaluation of the impedance law; writes torque, pose, error, damping and wrench into ``out``.

    ``J`` (6 x n) is the TCP Jacobian in LOCAL_WORLD_ALIGNED, ``Minv`` Pinocchio's ``M^-1`` (upper triangle
    filled; read only when the inertia design or the dynamic projector needs it) and ``coriolis_nm`` = C(q, dq) dq
    (read only with ``coriolis``). ``scalars`` follows the ``SCALAR_*`` layout.
    """
    n = q.shape[0]
    Kn = scalars[SCALAR_KN]
    Zn = scalars[SCALAR_ZN]
    eps = scalars[SCALAR_EPS]

    # Pose and error e = (p - p_d, log(R R_d^T)), each part clamped in norm (the unclamped one kept too).
    quat = np.empty(4)
    quat_from_rotation(R, quat)
    e = np.empty(6)
    for i in range(3):
        e[i] = p[i] - p_ref[i]
    w1, x1, y1, z1 = quat[0], quat[1], quat[2], quat[3]
    w2, x2, y2, z2 = quat_ref[0], quat_ref[1], quat_ref[2], quat_ref[3]
    w = w1 * w2 + x1 * x2 + y1 * y2 + z1 * z2
    x = -w1 * x2 + x1 * w2 - y1 * z2 + z1 * y2
    y = -w1 * y2 + x1 * z2 + y1 * w2 - z1 * x2
    z = -w1 * z2 - x1 * y2 + y1 * x2 + z1 * w2
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        e[3], e[4], e[5] = 2.0 * x, 2.0 * y, 2.0 * z
    else:
        f = 2.0 * math.atan2(s, w) / s
        e[3], e[4], e[5] = x * f, y * f, z * f
    for i in range(6):
        out[OUT_ERROR_TRUE[0] + i] = e[i]  # before the clamp: the status reports both
    rot = e[3:]
    _clamp_norm3(e, scalars[SCALAR_CLAMP_T])
    _clamp_norm3(rot, scalars[SCALAR_CLAMP_R])

    # Cartesian velocity error J dq - xdot_d.
    xdot = np.empty(6)
    _matvec(J, dq, xdot)
    if has_twist:
        for i in range(6):
            xdot[i] -= twist[i]

    need_dynamics = inertia_damping or dynamic_projector
    Mi = np.empty((n, n))
    JMinv = np.zeros((6, n))
    Lam = np.empty((6, 6))
    if need_dynamics:
        for i in range(n):
            for j in range(i, n):
                Mi[i, j] = Minv[i, j]
                Mi[j, i] = Minv[i, j]
        for i in range(6):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += J[i, k] * Mi[k, j]
                JMinv[i, j] = acc
        A = np.empty((6, 6))
        for i in range(6):
            for j in range(6):
                acc = 0.0
                for k in range(n):
                    acc += JMinv[i, k] * J[j, k]
                A[i, j] = acc
        for i in range(6):
            for j in range(i + 1, 6):  # symmetric in exact arithmetic: use one triangle
                A[j, i] = A[i, j]
            A[i, i] += eps
        cholesky_inverse(A, Lam)

    D = np.zeros((6, 6))
    if inertia_damping:
        L_half = np.empty((6, 6))
        symmetric_sqrt(Lam, L_half)
        kz = np.empty(6)
        for i in range(6):
            kz[i] = math.sqrt(K[i]) * Z[i]
        for i in range(6):
            for j in range(6):
                D[i, j] = L_half[i, j] * kz[j] + kz[i] * L_half[i, j]
    else:
        for i in range(6):
            D[i, i] = 2.0 * Z[i] * math.sqrt(K[i])

    F = np.empty(6)
    for i in range(6):
        acc = 0.0
        for j in range(6):
            acc += D[i, j] * xdot[j]
        F[i] = -K[i] * e[i] - acc + wrench[i]
    tau = np.empty(n)
    for j in range(n):
        acc = 0.0
        for i in range(6):
            acc += J[i, j] * F[i]
        tau[j] = acc

    # Nullspace joint impedance, projected so that it does not disturb the TCP.
    tau0 = np.empty(n)
    sqrt_kn = math.sqrt(Kn)
    for j in range(n):
        if inertia_damping:
            m_diag = 1.0 / max(Mi[j, j], 1e-9)
            dn = 2.0 * Zn * math.sqrt(Kn * m_diag)
        else:
            dn = 2.0 * Zn * sqrt_kn
        tau0[j] = -Kn * (q[j] - qn[j]) - max(dn, scalars[SCALAR_DN_MIN]) * dq[j]
    y6 = np.empty(6)
    if dynamic_projector:
        b = np.empty(6)
        _matvec(JMinv, tau0, b)
        _matvec(Lam, b, y6)
    else:
        A2 = np.empty((6, 6))
        for i in range(6):
            for j in range(i, 6):
                acc = 0.0
                for k in range(n):
                    acc += J[i, k] * J[j, k]
                A2[i, j] = acc
                A2[j, i] = acc
            A2[i, i] += eps
        A2inv = np.empty((6, 6))
        cholesky_inverse(A2, A2inv)
        b = np.empty(6)
        _matvec(J, tau0, b)
        _matvec(A2inv, b, y6)
    for j in range(n):
        acc = 0.0
        for i in range(6):
            acc += J[i, j] * y6[i]
        tau[j] += tau0[j] - acc
        if coriolis:
            tau[j] += coriolis_nm[j]

    for j in range(n):
        out[OUT_TAU[0] + j] = tau[j]
    for i in range(3):
        out[OUT_POSITION[0] + i] = p[i]
    for i in range(4):
        out[OUT_QUAT[0] + i] = quat[i]
    for i in range(6):
        out[OUT_ERROR[0] + i] = e[i]
        out[OUT_DAMPING[0] + i] = D[i, i]
        out[OUT_WRENCH[0] + i] = F[i]


@_jit
def slerp_into(q0, q1, s, out):
    """``common.geometry.slerp(q0, q1, s)`` written into ``out``: ``q0 * exp(s * log(conj(q0) * q1))`` on unit
    quaternions, the logarithm on the shortest path, with the same small-angle series."""
    n0 = math.sqrt(q0[0] * q0[0] + q0[1] * q0[1] + q0[2] * q0[2] + q0[3] * q0[3])
    n1 = math.sqrt(q1[0] * q1[0] + q1[1] * q1[1] + q1[2] * q1[2] + q1[3] * q1[3])
    aw, ax, ay, az = q0[0] / n0, q0[1] / n0, q0[2] / n0, q0[3] / n0
    bw, bx, by, bz = q1[0] / n1, q1[1] / n1, q1[2] / n1, q1[3] / n1
    # d = conj(a) * b
    w = aw * bw + ax * bx + ay * by + az * bz
    x = aw * bx - bw * ax - (ay * bz - az * by)
    y = aw * by - bw * ay - (az * bx - ax * bz)
    z = aw * bz - bw * az - (ax * by - ay * bx)
    nd = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / nd, x / nd, y / nd, z / nd
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    nu = math.sqrt(x * x + y * y + z * z)
    if nu < 1e-8:
        factor = 2.0 / w * (1.0 - nu * nu / (3.0 * w * w))
    else:
        factor = 2.0 * math.atan2(nu, w) / nu
    # exp(s * delta)
    rx, ry, rz = s * factor * x, s * factor * y, s * factor * z
    theta2 = rx * rx + ry * ry + rz * rz
    theta = math.sqrt(theta2)
    if theta < SMALL_ANGLE:
        k = 0.5 - theta2 / 48.0 + theta2 * theta2 / 3840.0
    else:
        k = math.sin(0.5 * theta) / theta
    ew, ex, ey, ez = math.cos(0.5 * theta), k * rx, k * ry, k * rz
    # a * e, normalised
    rw = aw * ew - (ax * ex + ay * ey + az * ez)
    rxx = aw * ex + ew * ax + (ay * ez - az * ey)
    ryy = aw * ey + ew * ay + (az * ex - ax * ez)
    rzz = aw * ez + ew * az + (ax * ey - ay * ex)
    nr = math.sqrt(rw * rw + rxx * rxx + ryy * ryy + rzz * rzz)
    out[0] = rw / nr
    out[1] = rxx / nr
    out[2] = ryy / nr
    out[3] = rzz / nr


@_jit
def torque_guard(tau, feedforward, has_feedforward, last, limit, step, out):
    """``services.controller.safety.TorqueGuard.apply`` in one pass; returns the flags as bits
    (1: non-finite, 2: rate limited, 4: torque limited). ``last`` is updated in place."""
    n = tau.shape[0]
    non_finite = False
    for j in range(n):
        if not math.isfinite(tau[j]):
            non_finite = True
    use_ff = has_feedforward
    if use_ff:
        for j in range(n):
            if not math.isfinite(feedforward[j]):
                non_finite = True
                use_ff = False
    rate_limited = False
    torque_limited = False
    for j in range(n):
        target = 0.0 if non_finite else tau[j]
        limited = min(max(target, last[j] - step), last[j] + step)
        if limited != target:
            rate_limited = True
        total = limited + feedforward[j] if use_ff else limited
        clamped = min(max(total, -limit[j]), limit[j])
        if clamped != total:
            torque_limited = True
        out[j] = clamped
        last[j] = clamped - feedforward[j] if use_ff else clamped
    return (1 if non_finite else 0) | (2 if rate_limited else 0) | (4 if torque_limited else 0)


@_jit
def near_a_limit(q, lower, upper, width):
    """Whether some joint is within ``width`` [rad] of a position limit, or past it (the usual answer, no, in one
    pass: the joint-limit barrier and the saturation watch ask every step)."""
    for j in range(q.shape[0]):
        if upper[j] - q[j] < width or q[j] - lower[j] < width:
            return True
    return False


@_jit
def any_at_limit(values, limits):
    """Whether some ``|values[j]| >= limits[j]``."""
    for j in range(values.shape[0]):
        if abs(values[j]) >= limits[j]:
            return True
    return False


def warm_up() -> None:
    """Compile (or load from the disk cache) the filter and guard kernels now, not at their first use in a step.

    The law's kernel is compiled by ``FastImpedanceLaw``'s construction check, for every option."""
    q = np.array([1.0, 0.0, 0.0, 0.0])
    slerp_into(q, np.array([0.0, 1.0, 0.0, 0.0]), 0.5, np.empty(4))
    zeros = np.zeros(7)
    for has_feedforward in (False, True):
        torque_guard(zeros, zeros, has_feedforward, np.zeros(7), np.ones(7), 1.0, np.empty(7))
    near_a_limit(zeros, zeros - 1.0, zeros + 1.0, 0.1)
    any_at_limit(zeros, np.ones(7))
