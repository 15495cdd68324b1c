"""Joint-speed braking: a viscous joint torque that keeps every joint under its maximum velocity.

For joint i with speed share ``u_i = |dq_i| / vmax_i`` and ramp ``r_i = clip((u_i - u0) / (u1 - u0), 0, 1)``:

    tau_i = -r_i^2 * (m_i / T) * dq_i

with ``u0`` the share where braking starts, ``u1`` the share where it reaches full strength, ``T`` the time
constant a joint's speed decays with at full strength against ``m_i = 1 / (M^-1)_ii``, the inertia it sees with
the other joints free [kg m^2]. Below ``u0`` it is exactly zero, and it grows from zero without a step.

Why the Cartesian damping does not do this: it damps the TCP's twist, so a joint motion the TCP barely shows
goes undamped. That is the motion near a stretched or straight elbow, where the arm falls into the singular pose
(a reference out of reach) or snaps out of it; the simulated arm reached 1.4 x (out of reach) and 5-8 x (out of
a singularity) its maximum velocity, and the FRI gateway, like the robot, holds the arm above 0.8 x. The torque is
added to the law's before the output guard, so the rate limit and the joint torque limits bound it too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.robot_model import VELOCITY_LIMIT_RAD_S


@dataclass(frozen=True)
class BrakeGains:
    start_fraction: float
    """Share of each joint's maximum velocity where braking starts."""
    full_fraction: float
    """Share where it reaches full strength (above ``start_fraction``)."""
    brake_s: float
    """At full strength a joint's speed decays with this time constant [s]."""


def brake_torque(dq_rad_s: np.ndarray, vmax_rad_s: np.ndarray, joint_inertia_kg_m2: np.ndarray,
                 gains: BrakeGains) -> np.ndarray:
    """The braking torque [N m] (formula in the module docstring); zero for joints below ``start_fraction``."""
    share = np.abs(dq_rad_s) / vmax_rad_s
    ramp = np.clip((share - gains.start_fraction) / (gains.full_fraction - gains.start_fraction), 0.0, 1.0)
    return -ramp * ramp * (np.maximum(joint_inertia_kg_m2, 0.0) / gains.brake_s) * dq_rad_s


@dataclass
class BrakeOutput:
    tau_nm: np.ndarray
    active: bool
    """Some joint is above ``start_fraction`` (the torque is not all zero)."""


class JointSpeedBrake:
    """The brake for one arm; ``joint_inertia`` gives ``1 / (M^-1)_ii`` at q, asked only when a joint is fast."""

    def __init__(self, joint_inertia, vmax_rad_s: np.ndarray = VELOCITY_LIMIT_RAD_S) -> None:
        self.joint_inertia = joint_inertia
        self.vmax_rad_s = np.asarray(vmax_rad_s, dtype=float)
        self._zero = np.zeros(len(self.vmax_rad_s))

    def __call__(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, gains: BrakeGains | None) -> BrakeOutput:
        """The braking torque at (q, dq); ``gains`` None means braking is off."""
        if gains is None or not (np.abs(dq_rad_s) > gains.start_fraction * self.vmax_rad_s).any():
            return BrakeOutput(self._zero, False)  # the usual case: exactly zero
        return BrakeOutput(brake_torque(dq_rad_s, self.vmax_rad_s, self.joint_inertia(q_rad), gains), True)
