"""The Cartesian impedance law on Pinocchio kinematics and dynamics.

    tau = J^T ( -K e - D (J dq - xdot_d) + F_cmd ) + N^T tau_0 [+ C(q, dq) dq] [+ g(q)]
    tau_0 = -K_n (q - q_n) - D_n dq

with ``e = (p - p_d, log(R R_d^T))`` (thesis eq. 2.25b, 2.26, 2.28 and 4.1), the Jacobian ``J`` of the
TCP in the base frame (``LOCAL_WORLD_ALIGNED``: origin at the TCP, axes of the base), and the
nullspace projector ``N^T`` either dynamically consistent, ``I - J^T Lambda J M^-1`` with
``Lambda = (J M^-1 J^T)^-1`` (eq. 2.33), or static, ``I - J^T (J J^T)^-1 J`` (eq. 4.2).

Damping (eq. 2.30): ``unit_mass`` is ``D = 2 zeta sqrt(K)`` per axis, critical only for a unit mass;
``inertia`` is the factorisation design ``D = Lambda^1/2 Z K^1/2 + K^1/2 Z Lambda^1/2`` with
``Z = diag(zeta)``, which is critical along every axis at zeta = 1 for the arm's own Cartesian inertia.
Every matrix inverse is a 6x6 or 7x7 solve (no per-call SVD).

This is the readable reference formulation. The controller runs ``FastImpedanceLaw``
(``services/controller/fast_law.py``): the same equations as one compiled kernel, tested equal to this one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.geometry import quat_from_matrix
from common.robot_model import TCP_SITE


@dataclass
class Gains:
    """Diagonal gains in the base frame, already filtered."""

    stiffness: np.ndarray  # (6,) [N/m]*3, [N m/rad]*3
    damping_factor: np.ndarray  # (6,)
    stiffness_nullspace: float  # [N m/rad]
    damping_factor_nullspace: float
    damping_nullspace_min: float  # [N m s/rad]
    damping_design: str  # "inertia" | "unit_mass"
    nullspace_projector: str  # "dynamic" | "static"
    coriolis: bool
    gravity: bool
    error_clamp_translational_m: float
    error_clamp_rotational_rad: float


@dataclass
class LawOutput:
    tau_nm: np.ndarray
    position_tcp_base_m: np.ndarray
    quat_tcp_base_wxyz: np.ndarray
    pose_error: np.ndarray
    damping_diag: np.ndarray
    wrench_task_base: np.ndarray
    tau_gravity_nm: np.ndarray | None
    """Model gravity torque when the controller compensates gravity (kept apart from ``tau_nm``)."""
    pose_error_true: np.ndarray
    """The pose error before the clamp (``pose_error`` is after it) [m, rad]."""


def _quat_error(q: np.ndarray, q_d: np.ndarray) -> np.ndarray:
    """Rotation vector of ``q * conj(q_d)`` on the shortest path (scalar maths: this runs every tick)."""
    w1, x1, y1, z1 = q
    w2, x2, y2, z2 = q_d
    # q * conj(q_d), Hamilton product written out.
    w = w1 * w2 + x1 * x2 + y1 * y2 + z1 * z2
    x = -w1 * x2 + x1 * w2 - y1 * z2 + z1 * y2
    y = -w1 * y2 + x1 * z2 + y1 * w2 - z1 * x2
    z = -w1 * z2 - x1 * y2 + y1 * x2 + z1 * w2
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return np.array([2.0 * x, 2.0 * y, 2.0 * z])
    angle = 2.0 * math.atan2(s, w)
    return np.array([x, y, z]) * (angle / s)


def _clamp_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= limit else v * (limit / n)


class ImpedanceLaw:
    """Kinematics, dynamics and the law for one robot model. Holds Pinocchio buffers, no other state."""

    #: Regularisation of ``J M^-1 J^T`` [1/kg]: keeps Lambda finite at a singularity.
    SINGULAR_EPS = 1e-6

    def __init__(self, model: pin.Model) -> None:
        self.model = model
        self.data = model.createData()
        self.frame_id = model.getFrameId(TCP_SITE)
        self.nv = model.nv
        self._eye6 = np.eye(6)
        self._lower = np.tril_indices(self.nv, -1)

    def tcp_rotation(self, q: np.ndarray) -> np.ndarray:
        """R_base_tool: the TCP's rotation in the base frame at ``q``."""
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.frame_id).rotation.copy()

    def tcp_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position [m] and quaternion (w, x, y, z) in the base frame."""
        pin.framesForwardKinematics(self.model, self.data, q)
        oMf = self.data.oMf[self.frame_id]
        return oMf.translation.copy(), quat_from_matrix(oMf.rotation)

    def compute(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        position_ref_base_m: np.ndarray,
        quat_ref_base_wxyz: np.ndarray,
        twist_ref_base: np.ndarray | None,
        wrench_cmd_base: np.ndarray,
        q_nullspace_rad: np.ndarray,
        gains: Gains,
    ) -> LawOutput:
        model, data = self.model, self.data
        # Kinematics: joint placements, frame placement and the TCP Jacobian in one pass.
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacement(model, data, self.frame_id)
        oMf = data.oMf[self.frame_id]
        p = oMf.translation
        quat = quat_from_matrix(oMf.rotation)
        # LOCAL_WORLD_ALIGNED: twist of the TCP point with base-frame axes, as mj_jacSite.
        J = pin.getFrameJacobian(model, data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)

        e_true = np.concatenate((p - position_ref_base_m, _quat_error(quat, quat_ref_base_wxyz)))
        e = np.empty(6)
        e[:3] = _clamp_norm(e_true[:3], gains.error_clamp_translational_m)
        e[3:] = _clamp_norm(e_true[3:], gains.error_clamp_rotational_rad)
        xdot = J @ dq
        if twist_ref_base is not None:
            xdot = xdot - twist_ref_base

        need_dynamics = gains.damping_design == "inertia" or gains.nullspace_projector == "dynamic"
        K = gains.stiffness
        if need_dynamics:
            # M^-1 by ABA (Pinocchio fills the upper triangle).
            Minv = pin.computeMinverse(model, data, q)
            Minv[self._lower] = Minv.T[self._lower]
            JMinv = J @ Minv
            Lambda = np.linalg.inv(JMinv @ J.T + self.SINGULAR_EPS * self._eye6)
        if gains.damping_design == "inertia":
            w, V = np.linalg.eigh(Lambda)
            L_half = (V * np.sqrt(np.maximum(w, 0.0))) @ V.T
            K_half_Z = np.sqrt(K) * gains.damping_factor
            D = L_half * K_half_Z[None, :] + K_half_Z[:, None] * L_half
        else:
            D = np.diag(2.0 * gains.damping_factor * np.sqrt(K))

        F = -K * e - D @ xdot + wrench_cmd_base
        tau = J.T @ F

        # Nullspace: joint impedance projected so it does not disturb the TCP.
        Kn = gains.stiffness_nullspace
        if gains.damping_design == "inertia":
            M_diag = 1.0 / np.maximum(np.diag(Minv), 1e-9)  # joint inertia seen with the others free
            Dn = 2.0 * gains.damping_factor_nullspace * np.sqrt(Kn * M_diag)
        else:
            Dn = 2.0 * gains.damping_factor_nullspace * np.sqrt(Kn) * np.ones(self.nv)
        tau0 = -Kn * (q - q_nullspace_rad) - np.maximum(Dn, gains.damping_nullspace_min) * dq
        if gains.nullspace_projector == "dynamic":
            tau += tau0 - J.T @ (Lambda @ (JMinv @ tau0))
        else:
            tau += tau0 - J.T @ np.linalg.solve(J @ J.T + self.SINGULAR_EPS * self._eye6, J @ tau0)

        g = None
        if gains.coriolis or gains.gravity:
            g = pin.computeGeneralizedGravity(model, data, q)
            if gains.coriolis:
                tau += pin.nonLinearEffects(model, data, q, dq) - g
        return LawOutput(tau, p.copy(), quat, e, np.diag(D).copy(), F, g if gains.gravity else None, e_true)
