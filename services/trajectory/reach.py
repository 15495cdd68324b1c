"""Can the arm follow a planned path? Workspace sphere, inverse kinematics within joint limits, singularities.

Checked once per goal, before any motion: poses along the path are solved by damped least squares
from the measured joints, each warm-started from the previous one, so the check follows one
continuous branch of solutions as the arm would.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from common.bounds import WORKSPACE_CENTRE_BASE_M, WORKSPACE_RADIUS_M
from common.geometry import orientation_error, quat_from_matrix, quat_normalize
from common.robot_model import POSITION_LIMIT_RAD, TCP_SITE

#: Solutions must keep this far from the joint limits [rad] (2 degrees).
JOINT_MARGIN_RAD = np.radians(2.0)
_POSITION_TOL_M = 1e-4
_ROTATION_TOL_RAD = 1e-3


@dataclass
class ReachReport:
    reachable: bool
    reason: str = ""
    warnings: list[str] = field(default_factory=list)
    q_goal_rad: np.ndarray | None = None
    min_singular_value: float = float("inf")


class ReachChecker:
    """Inverse kinematics of the TCP on the controller's Pinocchio model."""

    def __init__(self, model: pin.Model, *, damping: float = 0.02, max_iterations: int = 200) -> None:
        self.model, self.data = model, model.createData()
        self.frame_id = model.getFrameId(TCP_SITE)
        self.damping, self.max_iterations = damping, max_iterations
        self.q_low = -POSITION_LIMIT_RAD + JOINT_MARGIN_RAD
        self.q_high = POSITION_LIMIT_RAD - JOINT_MARGIN_RAD

    def _pose_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        oMf = self.data.oMf[self.frame_id]
        J = pin.getFrameJacobian(self.model, self.data, self.frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return oMf.translation.copy(), oMf.rotation.copy(), J

    def solve(self, position_m: np.ndarray, quat_wxyz: np.ndarray, q_seed: np.ndarray) -> tuple[np.ndarray | None, float]:
        """Joint angles reaching the pose within the limits (or None) and the Jacobian's smallest singular value."""
        q = np.clip(np.asarray(q_seed, float), self.q_low, self.q_high)
        q_goal = quat_normalize(quat_wxyz)
        lam2 = self.damping ** 2
        for _ in range(self.max_iterations):
            p, R, J = self._pose_jacobian(q)
            err_p = position_m - p
            err_r = orientation_error(q_goal, quat_from_matrix(R))  # rotates the current onto the goal
            if np.linalg.norm(err_p) < _POSITION_TOL_M and np.linalg.norm(err_r) < _ROTATION_TOL_RAD:
                sigma = np.linalg.svd(J, compute_uv=False)
                return q, float(sigma[-1])
            e = np.r_[err_p, err_r]
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
            step = float(np.max(np.abs(dq)))
            if step > 0.2:
                dq *= 0.2 / step  # small steps keep the solution on the branch it started on
            q = np.clip(q + dq, self.q_low, self.q_high)
        return None, 0.0

    def check_path(self, poses: list[tuple[np.ndarray, np.ndarray]], q_start: np.ndarray,
                   sigma_warning: float) -> ReachReport:
        """Check the goal (the last pose) first, then the poses along the path, in order."""
        centre = np.asarray(WORKSPACE_CENTRE_BASE_M)
        goal_p, goal_q = poses[-1]
        r = float(np.linalg.norm(goal_p - centre))
        if r > WORKSPACE_RADIUS_M:
            return ReachReport(False, f"goal position {np.round(goal_p, 4).tolist()} m is {r:.3f} m from the shoulder, "
                                      f"outside the workspace sphere of radius {WORKSPACE_RADIUS_M} m")
        report = ReachReport(True)
        q = np.asarray(q_start, float)
        worst_fraction = None
        for i, (p, quat) in enumerate(poses):
            fraction = (i + 1) / len(poses)
            q_next, sigma = self.solve(p, quat, q)
            if q_next is None:
                where = "the goal" if i == len(poses) - 1 else f"{fraction:.0%} of the path"
                return ReachReport(False, f"no inverse-kinematics solution within the joint limits at {where} "
                                          f"(position {np.round(p, 4).tolist()} m)")
            q = q_next
            if sigma < report.min_singular_value:
                report.min_singular_value = sigma
                worst_fraction = fraction
        report.q_goal_rad = q
        if report.min_singular_value < sigma_warning:
            report.warnings.append(
                f"the path passes near a singularity: smallest Jacobian singular value {report.min_singular_value:.3g} "
                f"(warning below {sigma_warning:g}) at {worst_fraction:.0%} of the path")
        return report
