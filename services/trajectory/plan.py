"""A Cartesian plan: a straight line for the TCP position and a slerp about a fixed axis for its orientation.

Each part is a scalar profile along its path (``s`` metres along the line, ``theta`` radians about the
axis). A plan may start while the reference still moves: the start velocity is split into the part
along the new path, which the profile takes over, and the part across it, which a second profile
(in the perpendicular direction ``e1``, and ``e2`` for the jerk-limited case) brakes and returns to
zero. The cross profiles are orthogonal to the path, so speeds add in quadrature; the limit budget is
split so the norm stays within ``v_max``/``a_max`` (and ``omega_max``/``alpha_max``). From rest the
cross profiles are idle and the plan is exactly the thesis' (eq. 2.13-2.15).

Orientation: ``q(t) = exp(rho(t)) * exp(n theta(t)) * q0``, all rotations about base-frame axes, with
``rho`` the cross rotation vector (perpendicular to the path axis ``n``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.geometry import (
    cross3,
    matrix_from_quat,
    quat_conjugate,
    quat_exp,
    quat_log,
    quat_multiply,
    quat_normalize,
    skew,
)
from services.trajectory.profiles import JerkLimited, Still, Trapezoid

_EPS_M = 1e-9
_EPS_RAD = 1e-9
#: Share of the acceleration budget the path keeps while a cross motion is braked (0.8^2 + 0.6^2 = 1).
_PATH_SHARE, _CROSS_SHARE = 0.8, 0.6


@dataclass(frozen=True)
class Limits:
    """Path limits: translational [m/s, m/s^2, m/s^3] and rotational [rad/s, rad/s^2, rad/s^3]."""

    v_max_m_s: float
    a_max_m_s2: float
    j_max_m_s3: float
    omega_max_rad_s: float
    alpha_max_rad_s2: float
    zeta_max_rad_s3: float


@dataclass
class Sample:
    """The reference at one instant, base frame: position, quaternion, twist (v, omega), acceleration."""

    position_m: np.ndarray
    quat_wxyz: np.ndarray
    twist: np.ndarray
    accel: np.ndarray
    path_s: float
    """Distance covered along the line [m]."""
    angle_rad: float
    """Angle turned about the slerp axis [rad]."""


def _frame(direction: np.ndarray, v0: np.ndarray, a0: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal (u, e1, e2): u the path direction, e1 along the start velocity's cross part (or accel's)."""
    u = direction
    for cand in (v0 - (v0 @ u) * u, a0 - (a0 @ u) * u):
        if np.linalg.norm(cand) > eps:
            e1 = cand / np.linalg.norm(cand)
            break
    else:
        helper = np.eye(3)[int(np.argmin(np.abs(u)))]
        e1 = np.cross(u, helper)
        e1 /= np.linalg.norm(e1)
    return u, e1, np.cross(u, e1)


def _direction(delta: np.ndarray, v0: np.ndarray, eps: float) -> np.ndarray:
    n = float(np.linalg.norm(delta))
    if n > eps:
        return delta / n
    if np.linalg.norm(v0) > eps:
        return v0 / np.linalg.norm(v0)
    return np.array([1.0, 0.0, 0.0])


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    theta2 = float(phi @ phi)
    W = skew(phi)
    if theta2 < 1e-12:
        return np.eye(3) + 0.5 * W
    theta = math.sqrt(theta2)
    b = (1.0 - math.cos(theta)) / theta2
    c = (theta - math.sin(theta)) / (theta2 * theta)
    return np.eye(3) + b * W + c * W @ W


class CartesianPlan:
    """From a start state (pose, twist, acceleration) to a goal pose at rest, within ``limits``."""

    def __init__(self, p0: np.ndarray, q0: np.ndarray, twist0: np.ndarray, accel0: np.ndarray,
                 p_goal: np.ndarray, q_goal: np.ndarray, limits: Limits, *, profile: str = "trapezoid",
                 sync: bool = True) -> None:
        self.p0, self.q0 = np.asarray(p0, float), quat_normalize(q0)
        self.p_goal = np.asarray(p_goal, float)
        q_goal = quat_normalize(q_goal)
        self.limits, self.profile, self.sync = limits, profile, sync
        v0, w0 = np.asarray(twist0[:3], float), np.asarray(twist0[3:], float)
        a0, dw0 = np.asarray(accel0[:3], float), np.asarray(accel0[3:], float)
        delta = self.p_goal - self.p0
        self.length_m = float(np.linalg.norm(delta))
        rot = quat_log(quat_multiply(q_goal, quat_conjugate(self.q0)))  # shortest path, base-frame axis
        self.angle_rad = float(np.linalg.norm(rot))
        self.q_goal = quat_normalize(quat_multiply(quat_exp(rot), self.q0))  # the same orientation, sign of the path
        self.T = _frame(_direction(delta, v0, _EPS_M), v0, a0, _EPS_M)
        self.R = _frame(_direction(rot, w0, _EPS_RAD), w0, dw0, _EPS_RAD)
        self._T, self._R = np.array(self.T), np.array(self.R)
        self._plan(v0, w0, a0, dw0)
        self._straight = self._straight_path()

    @classmethod
    def stop(cls, p0: np.ndarray, q0: np.ndarray, twist0: np.ndarray, accel0: np.ndarray, limits: Limits,
             profile: str = "trapezoid") -> CartesianPlan:
        """Brake the moving reference to rest along its current direction, within ``limits`` (a cancel).

        The goal is the point where a full brake ends; the profile from there is a pure brake.
        """
        v0, w0 = np.asarray(twist0[:3], float), np.asarray(twist0[3:], float)
        lim = limits
        jerk = profile == "jerk"
        d_lin = _brake_distance(float(np.linalg.norm(v0)), lim.a_max_m_s2, lim.j_max_m_s3 if jerk else None)
        d_rot = _brake_distance(float(np.linalg.norm(w0)), lim.alpha_max_rad_s2, lim.zeta_max_rad_s3 if jerk else None)
        p_stop = p0 + _unit(v0) * d_lin
        q_stop = quat_multiply(quat_exp(_unit(w0) * d_rot), q0)
        return cls(p0, q0, twist0, accel0, p_stop, q_stop, limits, profile=profile, sync=False)

    # -- planning -------------------------------------------------------------------------------

    def _plan(self, v0: np.ndarray, w0: np.ndarray, a0: np.ndarray, dw0: np.ndarray) -> None:
        lim = self.limits
        vt = np.array([v0 @ e for e in self.T])  # start velocity in (u, e1, e2)
        wr = np.array([w0 @ e for e in self.R])
        if self.profile == "jerk":
            at = np.array([a0 @ e for e in self.T])
            ar = np.array([dw0 @ e for e in self.R])
            self._plan_jerk(vt, wr, at, ar)
            return
        self._jerk = None
        self._profiles_t = self._trapezoids(self.length_m, vt, lim.v_max_m_s, lim.a_max_m_s2)
        self._profiles_r = self._trapezoids(self.angle_rad, wr, lim.omega_max_rad_s, lim.alpha_max_rad_s2)
        main_t, main_r = self._profiles_t[0], self._profiles_r[0]
        if self.sync and main_t.duration_s > 0.0 and main_r.duration_s > 0.0:
            common = max(main_t.duration_s, main_r.duration_s)
            for main in (main_t, main_r):
                if main.duration_s < common:
                    main.stretch(common)
        self.duration_s = max(p.duration_s for p in (*self._profiles_t, *self._profiles_r))

    @staticmethod
    def _trapezoids(distance: float, v_frame: np.ndarray, v_max: float, a_max: float) -> list:
        cross = float(np.linalg.norm(v_frame[1:]))
        if cross <= 1e-12:
            main = Trapezoid(distance, v_frame[0], v_max, a_max) if (distance > 0 or abs(v_frame[0]) > 0) else Still()
            return [main, Still(), Still()]
        # The cross speed only decreases from ``cross`` (brake, then return at most cross/sqrt 2).
        v_path = math.sqrt(max(v_max * v_max - cross * cross, (0.2 * v_max) ** 2))
        main = Trapezoid(distance, v_frame[0], max(v_path, abs(v_frame[0])), _PATH_SHARE * a_max)
        across = Trapezoid(0.0, cross, max(cross, 1e-9), _CROSS_SHARE * a_max)
        return [main, across, Still()]  # e1 is along the cross velocity, so e2 starts at rest

    def _plan_jerk(self, vt: np.ndarray, wr: np.ndarray, at: np.ndarray, ar: np.ndarray) -> None:
        lim = self.limits

        def budgets(v: np.ndarray, a: np.ndarray, v_max: float, a_max: float, j_max: float):
            # Cross axes that start moving share the cross budget in quadrature; one at rest stays at rest.
            moving_axes = (np.abs(v[1:]) > 1e-12) | (np.abs(a[1:]) > 1e-12)
            k = int(moving_axes.sum())
            cross_share = np.where(moving_axes, _CROSS_SHARE / math.sqrt(max(k, 1)), 0.05)
            path_share = _PATH_SHARE if k else 1.0
            cross_v = np.where(moving_axes, np.maximum(np.abs(v[1:]), 0.1 * v_max), 0.05 * v_max)
            moving_v = float(cross_v[moving_axes] @ cross_v[moving_axes]) if k else 0.0
            path_v = math.sqrt(max(v_max ** 2 - moving_v, (0.2 * v_max) ** 2))
            vel = np.r_[max(path_v, abs(v[0])), cross_v]
            acc = np.r_[path_share * a_max, cross_share * a_max]
            jerk = np.r_[path_share * j_max, cross_share * j_max]
            return vel, acc, jerk

        vel_t, acc_t, jerk_t = budgets(vt, at, lim.v_max_m_s, lim.a_max_m_s2, lim.j_max_m_s3)
        vel_r, acc_r, jerk_r = budgets(wr, ar, lim.omega_max_rad_s, lim.alpha_max_rad_s2, lim.zeta_max_rad_s3)
        self._jerk = JerkLimited(
            np.zeros(6), np.r_[vt, wr], np.r_[at, ar], np.array([self.length_m, 0, 0, self.angle_rad, 0, 0]),
            np.r_[vel_t, vel_r], np.r_[acc_t, acc_r], np.r_[jerk_t, jerk_r], synchronise=self.sync,
        )
        self.duration_s = self._jerk.duration_s

    # -- sampling -------------------------------------------------------------------------------

    def sample(self, t_s: float) -> Sample:
        """The reference ``t_s`` seconds after the plan's start (at rest on the goal after its end)."""
        if self._straight is not None:
            return self._sample_straight(t_s)
        return self.sample_reference(t_s)

    def _straight_path(self) -> tuple | None:
        """For the usual plan (trapezoids from rest, nothing across the path or the rotation axis): the profiles and
        the unit vectors ``_sample_straight`` needs, as floats; None for any other plan."""
        if self._jerk is not None or not all(isinstance(p, Still) for p in (*self._profiles_t[1:], *self._profiles_r[1:])):
            return None
        return (self._profiles_t[0], self._profiles_r[0], tuple(self.p0.tolist()), tuple(self._T[0].tolist()),
                tuple(self._R[0].tolist()), tuple(self.q0.tolist()))

    def _sample_straight(self, t_s: float) -> Sample:
        """``sample_reference`` for a straight plan, in scalar maths (a trajectory step's cost; the tests hold the two
        equal): along the path direction u, about the fixed axis n, ``q = exp(n theta) q0``."""
        main_t, main_r, (px, py, pz), (ux, uy, uz), (nx, ny, nz), (qw, qx, qy, qz) = self._straight
        x, v, a = main_t.sample(t_s)
        theta, omega, alpha = main_r.sample(t_s)
        half = 0.5 * theta
        c, k = math.cos(half), math.sin(half)
        ew, ex, ey, ez = c, k * nx, k * ny, k * nz  # quat_exp(n theta), n a unit vector
        w = ew * qw - ex * qx - ey * qy - ez * qz
        i = ew * qx + ex * qw + ey * qz - ez * qy
        j = ew * qy - ex * qz + ey * qw + ez * qx
        m = ew * qz + ex * qy - ey * qx + ez * qw
        scale = 1.0 / math.sqrt(w * w + i * i + j * j + m * m)
        return Sample(np.array((px + x * ux, py + x * uy, pz + x * uz)), np.array((w * scale, i * scale, j * scale, m * scale)),
                      np.array((v * ux, v * uy, v * uz, omega * nx, omega * ny, omega * nz)),
                      np.array((a * ux, a * uy, a * uz, alpha * nx, alpha * ny, alpha * nz)), float(x), float(theta))

    def sample_reference(self, t_s: float) -> Sample:
        """``sample`` in the readable formulation (matrices and quaternion algebra), for every kind of plan."""
        if self._jerk is not None:
            x, v, a = self._jerk.sample(t_s)
            xt, vt, at, xr, vr, ar = x[:3], v[:3], a[:3], x[3:], v[3:], a[3:]
        else:
            st = np.array([p.sample(t_s) for p in self._profiles_t])
            sr = np.array([p.sample(t_s) for p in self._profiles_r])
            xt, vt, at, xr, vr, ar = st[:, 0], st[:, 1], st[:, 2], sr[:, 0], sr[:, 1], sr[:, 2]
        T, R = self._T, self._R  # rows: basis vectors
        position = self.p0 + xt @ T
        if not (xr[1] or xr[2] or vr[1] or vr[2] or ar[1] or ar[2]):
            # No cross rotation (the usual case, from rest): q = exp(n theta) q0 about the fixed axis n.
            n = R[0]
            quat = quat_normalize(quat_multiply(quat_exp(n * xr[0]), self.q0))
            return Sample(position, quat, np.concatenate((vt @ T, n * vr[0])), np.concatenate((at @ T, n * ar[0])),
                          float(xt[0]), float(xr[0]))
        rho = xr[1:] @ R[1:]
        n = R[0]
        q_cross = quat_exp(rho)
        quat = quat_normalize(quat_multiply(q_cross, quat_multiply(quat_exp(n * xr[0]), self.q0)))
        rot_cross = matrix_from_quat(q_cross)
        omega_path = rot_cross @ n * vr[0]
        omega_cross = _left_jacobian(rho) @ (vr[1:] @ R[1:])
        omega = omega_cross + omega_path
        alpha = ar[1:] @ R[1:] + rot_cross @ n * ar[0] + cross3(omega_cross, omega_path)
        return Sample(position, quat, np.concatenate((vt @ T, omega)), np.concatenate((at @ T, alpha)), float(xt[0]),
                      float(xr[0]))


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else np.zeros(3)


def _brake_distance(speed: float, accel_max: float, jerk_max: float | None) -> float:
    """Distance to rest from ``speed`` at full deceleration (with the jerk ramps, when jerk-limited)."""
    if jerk_max is None:
        return speed * speed / (2.0 * accel_max)
    if speed * jerk_max >= accel_max * accel_max:
        return 0.5 * speed * (speed / accel_max + accel_max / jerk_max)
    return speed * math.sqrt(speed / jerk_max)
