"""Rigid-body geometry helpers for Cartesian impedance control.

Conventions (used by every function in this module)
---------------------------------------------------
* Quaternions are numpy arrays ``(w, x, y, z)`` (scalar first), unit norm,
  composed with the Hamilton product.  ``q`` and ``-q`` are the same rotation;
  functions that must pick one use the shortest path (``w >= 0``).
* Rotation matrices are 3x3 numpy arrays acting on column vectors.
* Poses are 4x4 homogeneous numpy arrays.  ``T_a_b`` is "frame b expressed in
  frame a", so a point maps as ``p_a = T_a_b @ p_b`` (homogeneous) and
  ``T_a_c = T_a_b @ T_b_c``.  Names carry the direction, e.g. ``T_base_tool``.
* Twists and wrenches are 6-vectors with the linear part first:
  twist ``= (v, omega)`` in [m/s, rad/s] (or [m, rad] for a displacement),
  wrench ``= (force, torque)`` in [N, N m].  A twist expressed in frame b has
  ``v`` equal to the velocity of the (possibly virtual) body point that
  currently coincides with b's origin; a wrench expressed in b has its torque
  taken about b's origin.
* Angles are in radians, lengths in metres (SI throughout).

All functions accept anything ``np.asarray`` understands (lists, tuples,
arrays), return new float64 arrays and never mutate their inputs.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "adjoint",
    "matrix_from_quat",
    "orientation_error",
    "pos_quat_from_se3",
    "quat_conjugate",
    "quat_exp",
    "quat_from_axis_angle",
    "quat_from_matrix",
    "quat_from_rpy",
    "quat_log",
    "quat_multiply",
    "quat_normalize",
    "rpy_from_quat",
    "se3_exp",
    "se3_from_pos_quat",
    "se3_inverse",
    "se3_log",
    "skew",
    "slerp",
    "so3_exp",
    "so3_log",
    "transform_wrench",
    "wrench_transform",
]

# Below this angle [rad] the closed-form coefficients of the exponential maps
# suffer from cancellation (e.g. (theta - sin theta) / theta^3), so truncated
# Taylor series are used instead.  At 1e-2 the dropped terms are < 1e-18.
_SMALL_ANGLE = 1e-2


# --------------------------------------------------------------------------
# Input helpers
# --------------------------------------------------------------------------
def _vec(x: ArrayLike, n: int, name: str) -> FloatArray:
    """Return ``x`` as a float64 vector of length ``n`` or raise ValueError."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr


def _mat(x: ArrayLike, n: int, name: str) -> FloatArray:
    """Return ``x`` as a float64 ``n x n`` matrix or raise ValueError."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != (n, n):
        raise ValueError(f"{name} must have shape ({n}, {n}), got {arr.shape}")
    return arr


# --------------------------------------------------------------------------
# Quaternions
# --------------------------------------------------------------------------
def quat_normalize(q: ArrayLike) -> FloatArray:
    """Return ``q / ||q||`` for a quaternion ``(w, x, y, z)``.

    Raises ValueError for a (near) zero quaternion, which has no rotation.
    """
    q = _vec(q, 4, "q")
    norm = np.linalg.norm(q)
    if norm < 1e-12:
        raise ValueError("cannot normalize a zero quaternion")
    return q / norm


def quat_multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product ``a * b`` of quaternions ``(w, x, y, z)``.

    With scalar/vector parts ``a = (aw, av)``, ``b = (bw, bv)``::

        a * b = (aw bw - av . bv,  aw bv + bw av + av x bv)

    so that ``matrix_from_quat(a * b) == matrix_from_quat(a) @ matrix_from_quat(b)``
    (apply ``b`` first, then ``a``).
    """
    a = _vec(a, 4, "a")
    b = _vec(b, 4, "b")
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    w = aw * bw - av @ bv
    v = aw * bv + bw * av + cross3(av, bv)
    return np.concatenate(([w], v))


def cross3(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a x b`` for 3-vectors, written out: ``np.cross`` costs about 40 us a call in its axis handling."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def quat_conjugate(q: ArrayLike) -> FloatArray:
    """Conjugate ``(w, -x, -y, -z)``; the inverse rotation for a unit quaternion."""
    q = _vec(q, 4, "q")
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_from_matrix(R: ArrayLike) -> FloatArray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` from a rotation matrix.

    Shepperd's method: of ``4w^2 = 1 + tr R`` and ``4x^2 = 1 + 2 R_00 - tr R``
    (and likewise y, z) take the square root of the largest one, then recover
    the other three components from off-diagonal sums/differences divided by
    it.  Dividing by the largest component avoids the precision loss that the
    naive trace formula suffers near 180 degree rotations.
    """
    # On Python floats: the same operations in the same order as on the array (so the same bits), without
    # NumPy's cost per scalar access (7 -> 3 us, on every published state).
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = _mat(R, 3, "R").tolist()
    tr = r00 + r11 + r22
    diagonal = [r00, r11, r22]
    i = diagonal.index(max(diagonal))
    if tr >= diagonal[i]:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))  # s = 4w
        q = np.array([0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s])
    elif i == 0:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))  # s = 4x
        q = np.array([(r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s])
    elif i == 1:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 0.0))  # s = 4y
        q = np.array([(r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s])
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 0.0))  # s = 4z
        q = np.array([(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s])
    # Normalising absorbs small non-orthogonality of R; the sign convention
    # w >= 0 makes the result unique except exactly at 180 degrees.
    q = quat_normalize(q)
    return -q if q[0] < 0.0 else q


def matrix_from_quat(q: ArrayLike) -> FloatArray:
    """Rotation matrix of the quaternion ``(w, x, y, z)``.

    ``R = (w^2 - v.v) I + 2 v v^T + 2 w [v]x`` for ``q = (w, v)``.  The input
    is normalised first because integrated/filtered quaternions drift off the
    unit sphere and a non-unit q would give a scaled, non-orthogonal R.
    """
    w, x, y, z = quat_normalize(q)
    return np.array([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ])


def quat_from_axis_angle(axis: ArrayLike, angle: float) -> FloatArray:
    """Quaternion of a rotation by ``angle`` [rad] about ``axis`` (any length > 0).

    ``q = (cos(angle/2), sin(angle/2) * axis/||axis||)``.
    """
    axis = _vec(axis, 3, "axis")
    norm = np.linalg.norm(axis)
    if norm < 1e-12:
        raise ValueError("rotation axis must be non-zero")
    half = 0.5 * float(angle)
    return np.concatenate(([np.cos(half)], np.sin(half) * axis / norm))


def quat_from_rpy(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Quaternion from fixed-axis roll/pitch/yaw [rad].

    Fixed (extrinsic) X-Y-Z convention: first roll about x, then pitch about
    the fixed y, then yaw about the fixed z, i.e.
    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` and ``q = qz * qy * qx``.
    """
    qx = quat_from_axis_angle([1.0, 0.0, 0.0], roll)
    qy = quat_from_axis_angle([0.0, 1.0, 0.0], pitch)
    qz = quat_from_axis_angle([0.0, 0.0, 1.0], yaw)
    return quat_multiply(qz, quat_multiply(qy, qx))


def rpy_from_quat(q: ArrayLike) -> FloatArray:
    """Roll, pitch, yaw [rad] with ``R(q) = Rz(yaw) Ry(pitch) Rx(roll)``.

    Returns ``(roll, pitch, yaw)`` with roll, yaw in (-pi, pi] and pitch in
    [-pi/2, pi/2], from ``pitch = atan2(-R20, hypot(R00, R10))``,
    ``roll = atan2(R21, R22)``, ``yaw = atan2(R10, R00)``.  At gimbal lock
    (``|pitch| = pi/2``) only roll -/+ yaw is defined; roll is set to 0 and the
    whole rotation about z is reported as yaw.
    """
    R = matrix_from_quat(q)
    cos_pitch = np.hypot(R[0, 0], R[1, 0])
    # atan2 instead of asin(-R20): well conditioned right up to +-pi/2.
    pitch = np.arctan2(-R[2, 0], cos_pitch)
    if cos_pitch > 1e-9:
        roll = np.arctan2(R[2, 1], R[2, 2])
        yaw = np.arctan2(R[1, 0], R[0, 0])
    else:
        # With cos(pitch) = 0: R01 = -sin(yaw -/+ roll), R11 = cos(yaw -/+ roll).
        roll = 0.0
        yaw = np.arctan2(-R[0, 1], R[1, 1])
    return np.array([roll, pitch, yaw])


# --------------------------------------------------------------------------
# SO(3) exponential / logarithm
# --------------------------------------------------------------------------
def skew(v: ArrayLike) -> FloatArray:
    """Skew-symmetric matrix ``[v]x`` such that ``skew(v) @ u == np.cross(v, u)``."""
    x, y, z = _vec(v, 3, "v")
    return np.array([
        [0.0, -z, y],
        [z, 0.0, -x],
        [-y, x, 0.0],
    ])


def so3_exp(omega: ArrayLike) -> FloatArray:
    """Rotation matrix ``exp([omega]x)`` of a rotation vector ``omega`` [rad].

    Rodrigues: with ``theta = ||omega||`` and ``W = [omega]x``::

        R = I + (sin theta / theta) W + ((1 - cos theta) / theta^2) W^2

    The second coefficient is evaluated as ``2 sin^2(theta/2) / theta^2``
    (no cancellation) and both switch to Taylor series for small theta.
    """
    omega = _vec(omega, 3, "omega")
    theta2 = float(omega @ omega)
    theta = np.sqrt(theta2)
    W = skew(omega)
    if theta < _SMALL_ANGLE:
        a = 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0
        b = 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0
    else:
        a = np.sin(theta) / theta
        b = 2.0 * np.sin(0.5 * theta) ** 2 / theta2
    return np.eye(3) + a * W + b * (W @ W)


def quat_exp(rotvec: ArrayLike) -> FloatArray:
    """Unit quaternion of a rotation vector ``rotvec`` [rad] (axis * angle).

    ``q = (cos(theta/2), sin(theta/2) / theta * rotvec)``, ``theta = ||rotvec||``,
    with a Taylor series of ``sin(theta/2)/theta`` for small theta.
    """
    rotvec = _vec(rotvec, 3, "rotvec")
    theta2 = float(rotvec @ rotvec)
    theta = np.sqrt(theta2)
    if theta < _SMALL_ANGLE:
        k = 0.5 - theta2 / 48.0 + theta2 * theta2 / 3840.0
    else:
        k = np.sin(0.5 * theta) / theta
    return np.concatenate(([np.cos(0.5 * theta)], k * rotvec))


def quat_log(q: ArrayLike) -> FloatArray:
    """Rotation vector (axis * angle [rad], angle in [0, pi]) of a quaternion.

    Shortest path: ``q`` is replaced by ``-q`` when ``w < 0`` so the angle never
    exceeds pi.  With ``q = (w, u)``: ``theta = 2 atan2(||u||, w)`` and
    ``rotvec = theta / ||u|| * u``.  atan2 keeps the angle accurate both near
    0 (where acos(w) is ill conditioned) and near pi; for small ``||u||`` the
    factor ``2 atan2(n, w) / n`` uses its series ``(2/w)(1 - n^2/(3 w^2))``.
    """
    q = quat_normalize(q)
    if q[0] < 0.0:
        q = -q
    w, u = q[0], q[1:]
    n = float(np.linalg.norm(u))
    if n < 1e-8:
        # w ~= 1 here, and the next series term is O(n^4) < 1e-32.
        factor = 2.0 / w * (1.0 - n * n / (3.0 * w * w))
    else:
        factor = 2.0 * np.arctan2(n, w) / n
    return factor * u


def so3_log(R: ArrayLike) -> FloatArray:
    """Rotation vector ``omega`` (angle ``||omega||`` in [0, pi]) with ``so3_exp(omega) = R``.

    Computed as ``quat_log(quat_from_matrix(R))``: Shepperd's method stays
    accurate for all angles and the atan2-based quaternion log is well
    conditioned both near 0 and near pi, where the textbook
    ``theta = acos((tr R - 1)/2)``, ``omega = theta/(2 sin theta) vee(R - R^T)``
    breaks down.  At exactly pi the sign of the axis is arbitrary (both are
    valid logarithms).
    """
    return quat_log(quat_from_matrix(R))


def orientation_error(q_measured: ArrayLike, q_desired: ArrayLike) -> FloatArray:
    """Orientation error rotation vector [rad] for the impedance controller.

    ``e_rot = log(q_measured * conj(q_desired))`` expressed in the world/base
    frame, i.e. ``quat_exp(e_rot) * q_desired = +-q_measured``: rotating the
    desired orientation by ``e_rot`` about base-frame axes yields the measured
    one.  Shortest path: if the product has ``w < 0`` it is negated, so ``q``
    and ``-q`` (same orientation) give the same error and ``||e_rot|| <= pi``.
    The restoring torque is then ``-K_rot @ e_rot``.
    """
    q_err = quat_multiply(quat_normalize(q_measured), quat_conjugate(quat_normalize(q_desired)))
    if q_err[0] < 0.0:
        q_err = -q_err
    return quat_log(q_err)


def rotation_angle_between(q_a: ArrayLike, q_b: ArrayLike) -> float:
    """``||orientation_error(q_a, q_b)||`` [rad], in [0, pi], by scalar maths (a per-step check's cost).

    The angle of ``q_a * conj(q_b)`` is ``2 atan2(|u|, |w|)``; atan2 of the unnormalised product gives the same
    angle as of the normalised one, so neither input needs normalising (zero quaternions still give 0)."""
    aw, ax, ay, az = (float(v) for v in q_a)
    bw, bx, by, bz = (float(v) for v in q_b)
    w = aw * bw + ax * bx + ay * by + az * bz
    x = -aw * bx + ax * bw - ay * bz + az * by
    y = -aw * by + ax * bz + ay * bw - az * bx
    z = -aw * bz - ax * by + ay * bx + az * bw
    return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))


def slerp(q0: ArrayLike, q1: ArrayLike, s: float) -> FloatArray:
    """Spherical linear interpolation from ``q0`` (s = 0) to ``q1`` (s = 1).

    ``slerp = q0 * exp(s * log(conj(q0) * q1))`` with the shortest-path
    logarithm, so the interpolation turns through at most pi and the result is
    constant-angular-velocity in s.  Written with exp/log (which have
    small-angle series) rather than ``sin((1-s)Omega)/sin(Omega)`` weights,
    so it stays stable when ``q0 ~= q1``.  ``s`` must lie in [0, 1].
    """
    s = float(s)
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"s must be in [0, 1], got {s}")
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    delta = quat_log(quat_multiply(quat_conjugate(q0), q1))
    return quat_normalize(quat_multiply(q0, quat_exp(s * delta)))


# --------------------------------------------------------------------------
# SE(3)
# --------------------------------------------------------------------------
def se3_from_pos_quat(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Homogeneous transform ``T_a_b`` from b's origin ``p`` [m] and orientation ``q``, both in a."""
    p = _vec(p, 3, "p")
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat(q)
    T[:3, 3] = p
    return T


def pos_quat_from_se3(T: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Split ``T_a_b`` into position ``p`` [m] and quaternion ``q`` (``w >= 0``)."""
    T = _mat(T, 4, "T")
    return T[:3, 3].copy(), quat_from_matrix(T[:3, :3])


def se3_inverse(T_a_b: ArrayLike) -> FloatArray:
    """Inverse transform ``T_b_a = [[R^T, -R^T p], [0, 1]]`` (exact, no matrix inversion)."""
    T = _mat(T_a_b, 4, "T_a_b")
    R, p = T[:3, :3], T[:3, 3]
    T_inv = np.eye(4)
    T_inv[:3, :3] = R.T
    T_inv[:3, 3] = -R.T @ p
    return T_inv


def _left_jacobian_coeffs(theta2: float) -> tuple[float, float]:
    """Coefficients ``(b, c)`` of ``V = I + b W + c W^2`` (SO(3) left Jacobian).

    ``b = (1 - cos theta)/theta^2``, ``c = (theta - sin theta)/theta^3``.
    """
    theta = np.sqrt(theta2)
    if theta < _SMALL_ANGLE:
        b = 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0
        c = 1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0
    else:
        b = 2.0 * np.sin(0.5 * theta) ** 2 / theta2
        c = (theta - np.sin(theta)) / (theta2 * theta)
    return b, c


def se3_exp(twist: ArrayLike) -> FloatArray:
    """Homogeneous transform ``exp([twist])`` of a twist ``(v, omega)`` [m, rad].

    ``T = [[so3_exp(omega), V v], [0, 1]]`` with the SO(3) left Jacobian::

        V = I + ((1 - cos theta)/theta^2) W + ((theta - sin theta)/theta^3) W^2

    ``W = [omega]x``, ``theta = ||omega||``; Taylor series for small theta (for
    ``omega = 0`` this is a pure translation by ``v``).
    """
    twist = _vec(twist, 6, "twist")
    v, omega = twist[:3], twist[3:]
    W = skew(omega)
    b, c = _left_jacobian_coeffs(float(omega @ omega))
    V = np.eye(3) + b * W + c * (W @ W)
    T = np.eye(4)
    T[:3, :3] = so3_exp(omega)
    T[:3, 3] = V @ v
    return T


def se3_log(T: ArrayLike) -> FloatArray:
    """Twist ``(v, omega)`` [m, rad] with ``se3_exp(twist) = T``, ``||omega|| <= pi``.

    ``omega = so3_log(R)`` and ``v = V^-1 p`` with the closed-form inverse
    left Jacobian::

        V^-1 = I - W/2 + (1/theta^2) (1 - (theta/2) cot(theta/2)) W^2

    The last coefficient tends to 1/12 and uses its Taylor series
    ``1/12 + theta^2/720 + theta^4/30240`` for small theta; at theta = pi it is
    simply ``1/pi^2`` (cot(pi/2) = 0), so no special case is needed there.
    """
    T = _mat(T, 4, "T")
    omega = so3_log(T[:3, :3])
    theta2 = float(omega @ omega)
    theta = np.sqrt(theta2)
    if theta < _SMALL_ANGLE:
        d = 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0
    else:
        half = 0.5 * theta
        d = (1.0 - half * np.cos(half) / np.sin(half)) / theta2
    W = skew(omega)
    V_inv = np.eye(3) - 0.5 * W + d * (W @ W)
    return np.concatenate((V_inv @ T[:3, 3], omega))


def adjoint(T_a_b: ArrayLike) -> FloatArray:
    """6x6 adjoint mapping a twist expressed in b to the same twist expressed in a.

    With ``R, p`` the rotation and origin of b in a and linear part first::

        Ad(T_a_b) = [[R, [p]x R],
                     [0,      R]]

    i.e. ``omega_a = R omega_b`` and ``v_a = R v_b + p x (R omega_b)``: the
    velocity of the body point at a's origin picks up the lever-arm term.
    """
    T = _mat(T_a_b, 4, "T_a_b")
    R, p = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[:3, 3:] = skew(p) @ R
    Ad[3:, 3:] = R
    return Ad


def wrench_transform(T_a_b: ArrayLike) -> FloatArray:
    """6x6 matrix mapping a wrench in frame b (about b's origin) to frame a (about a's origin).

    With ``R, p`` the rotation and origin of b in a and force first::

        force_a  = R f_b
        torque_a = R tau_b + p x (R f_b)

        X = [[R,        0],
             [[p]x R,   R]]

    This equals ``adjoint(se3_inverse(T_a_b)).T``: wrenches transform dually to
    twists so that the power ``twist . wrench`` is frame independent.
    """
    T = _mat(T_a_b, 4, "T_a_b")
    R, p = T[:3, :3], T[:3, 3]
    X = np.zeros((6, 6))
    X[:3, :3] = R
    X[3:, :3] = skew(p) @ R
    X[3:, 3:] = R
    return X


def transform_wrench(T_a_b: ArrayLike, wrench_b: ArrayLike) -> FloatArray:
    """Express ``wrench_b`` (force [N], torque [N m] about b's origin, in b) in frame a.

    Convenience for ``wrench_transform(T_a_b) @ wrench_b``.
    """
    return wrench_transform(T_a_b) @ _vec(wrench_b, 6, "wrench_b")
