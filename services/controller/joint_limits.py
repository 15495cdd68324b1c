"""Joint-limit avoidance: a damped, repulsive joint torque in the last ``zone_rad`` before each limit.

For joint i with distance ``d_i`` [rad] to its nearer position limit and penetration
``s_i = (zone - d_i) / zone`` (zero outside the zone, 1 at the limit, above 1 past it):

    tau_i = sigma_i * f * tau_max_i * s_i^2 - D_i dq_i       (sigma_i = -1 near the upper limit, +1 near the lower)
    k_i   = |d tau_i / d q_i| = 2 f tau_max_i s_i / zone     [N m/rad]
    D_i   = 2 zeta sqrt(k_i m_i)                             [N m s/rad]

with ``f`` the share of the joint's torque limit ``tau_max_i`` reached at the limit, ``zeta`` the damping
factor and ``m_i = 1 / (M^-1)_ii`` the inertia joint i sees with the other joints free [kg m^2]. Torque,
stiffness and damping all start from zero at the zone's edge, so entering the zone never makes a torque
jump, and the barrier is critically damped at ``zeta = 1`` wherever it acts, so it does not oscillate.

It acts in joint space, not in the nullspace: near a limit the barrier wins over the Cartesian task (a
nullspace term could never push a joint off its limit when the task itself drives it there, which is how the
arm gets stuck). Outside every zone it is exactly zero and the law is unchanged. Its torque is added to
the law's before the output guard, so the torque-rate limit and the joint torque limits bound it too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.robot_model import POSITION_LIMIT_RAD, TORQUE_LIMIT_NM
from services.controller.kernel import near_a_limit

#: A joint this close to its limit [rad] (or past it) is at its limit for the saturation watch, barrier or not.
AT_LIMIT_RAD = 0.02

#: Penetration is capped here (well past the limit), so a wild state cannot make the torque grow without end.
S_MAX = 2.0


@dataclass(frozen=True)
class BarrierGains:
    zone_rad: float
    """Width of the band before each limit where the barrier acts [rad]."""
    torque_fraction: float
    """Share of each joint's torque limit the barrier reaches at the limit."""
    damping_factor: float
    """1: critically damped against the barrier's local stiffness and the joint's own inertia."""


def penetration(q_rad: np.ndarray, lower_rad: np.ndarray, upper_rad: np.ndarray, zone_rad: float) -> np.ndarray:
    """Signed penetration per joint: ``-s`` into the upper zone, ``+s`` into the lower one, 0 outside both."""
    s_upper = np.clip((zone_rad - (upper_rad - q_rad)) / zone_rad, 0.0, S_MAX)
    s_lower = np.clip((zone_rad - (q_rad - lower_rad)) / zone_rad, 0.0, S_MAX)
    return s_lower - s_upper


def barrier_torque(
    q_rad: np.ndarray,
    dq_rad_s: np.ndarray,
    lower_rad: np.ndarray,
    upper_rad: np.ndarray,
    torque_limit_nm: np.ndarray,
    gains: BarrierGains,
    joint_inertia_kg_m2: np.ndarray,
) -> np.ndarray:
    """The barrier's joint torque [N m] (formula in the module docstring); zero for joints outside their zones."""
    signed = penetration(q_rad, lower_rad, upper_rad, gains.zone_rad)
    s = np.abs(signed)
    peak_nm = gains.torque_fraction * torque_limit_nm
    stiffness = 2.0 * peak_nm * s / gains.zone_rad
    damping = 2.0 * gains.damping_factor * np.sqrt(stiffness * np.maximum(joint_inertia_kg_m2, 0.0))
    return np.sign(signed) * peak_nm * s * s - damping * dq_rad_s


@dataclass
class BarrierOutput:
    tau_nm: np.ndarray
    active: bool
    """Some joint is inside its zone (the torque is not all zero)."""


class JointLimitBarrier:
    """The barrier for one robot model: the joint inertia comes from Pinocchio, only when a joint is in its zone."""

    def __init__(self, model: pin.Model, lower_rad: np.ndarray = -POSITION_LIMIT_RAD,
                 upper_rad: np.ndarray = POSITION_LIMIT_RAD, torque_limit_nm: np.ndarray = TORQUE_LIMIT_NM) -> None:
        self.model = model
        self.data = model.createData()  # its own buffers: the law's are left as the law wrote them
        self.lower_rad = np.asarray(lower_rad, dtype=float)
        self.upper_rad = np.asarray(upper_rad, dtype=float)
        self.torque_limit_nm = np.asarray(torque_limit_nm, dtype=float)
        self._zero = np.zeros(model.nv)

    def joint_inertia(self, q_rad: np.ndarray) -> np.ndarray:
        """``1 / (M^-1)_ii`` [kg m^2]: the inertia each joint sees with the others free."""
        Minv = pin.computeMinverse(self.model, self.data, q_rad)
        return 1.0 / np.maximum(np.diag(Minv), 1e-9)

    def __call__(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, gains: BarrierGains | None) -> BarrierOutput:
        """The barrier torque at ``q_rad``; ``gains`` None means avoidance is off."""
        if gains is None or not near_a_limit(q_rad, self.lower_rad, self.upper_rad, gains.zone_rad):
            return BarrierOutput(self._zero, False)  # outside every zone: exactly zero
        tau = barrier_torque(q_rad, dq_rad_s, self.lower_rad, self.upper_rad, self.torque_limit_nm, gains,
                             self.joint_inertia(q_rad))
        return BarrierOutput(tau, True)

    def joints_at_limit(self, q_rad: np.ndarray, gains: BarrierGains | None) -> list[str]:
        """One phrase per joint at or near a limit, e.g. ``joint 6 at 2.059 rad, 0.035 rad from its upper limit
        2.094 rad`` (joints numbered from 1). Near: in the inner quarter of the barrier's zone, where it pushes
        with more than half its peak; at least within ``AT_LIMIT_RAD``, the margin also used with avoidance off."""
        margin = max(AT_LIMIT_RAD, 0.25 * gains.zone_rad) if gains is not None else AT_LIMIT_RAD
        if not near_a_limit(q_rad, self.lower_rad, self.upper_rad, margin):
            return []  # the usual case, in one compiled pass
        to_upper, to_lower = self.upper_rad - q_rad, q_rad - self.lower_rad
        found = []
        for i in np.flatnonzero((to_upper < margin) | (to_lower < margin)):
            side, limit, d = ("upper", self.upper_rad[i], to_upper[i]) if to_upper[i] < to_lower[i] else \
                ("lower", self.lower_rad[i], to_lower[i])
            where = f"{-d:.3f} rad past" if d < 0 else f"{d:.3f} rad from"
            found.append(f"joint {i + 1} at {q_rad[i]:.3f} rad, {where} its {side} limit {limit:.3f} rad")
        return found
