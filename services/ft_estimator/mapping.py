"""External joint torques to the wrench at the TCP: a damped, singularity-robust pseudo-inverse of J^T.

With the TCP Jacobian ``J`` (6 x n, base axes, origin at the TCP) and its SVD ``J = U S V^T``,
``tau_ext = J^T F`` is solved in the least-squares sense as

    F = (J^T)^+_lambda tau_ext = U diag(sigma_i / (sigma_i^2 + lambda^2)) V^T tau_ext.

Away from singularities ``lambda = 0`` and the estimate is unbiased (a constant damping such as 0.2
would shrink a direction with sigma = 0.3 by 30%). Below ``sigma_start`` the damping grows smoothly,
``lambda^2 = lambda_max^2 (1 - (sigma_min / sigma_start)^2)``, so the gain of any direction stays below
``1 / (2 lambda)`` and the estimate stays finite at an exact singularity. The quality figure is the
condition number ``sigma_max / sigma_min``: joint-torque errors reach the wrench amplified by up to
``1 / sigma_min``. One 6 x 7 SVD per step: the singular values are the quality figure, so they are needed
anyway. LAPACK's costs tens of microseconds from Python; the estimator runs the same maths as one compiled
kernel (``kernel.py``, a one-sided Jacobi SVD) in a few.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.ft_estimator import kernel

#: Condition numbers are capped here so that they stay finite (and encodable) at exact singularities.
CONDITION_CAP = 1e12


@dataclass
class Mapped:
    wrench: np.ndarray
    """(force [N], torque [N m]) at the TCP, base axes."""
    condition_number: float
    sigma_min: float
    sigma_max: float
    damping: float
    tau_residual_nm: float
    """Norm of ``tau_ext - J^T F``: what no wrench at the TCP explains."""


def damping_for(sigma_min: float, sigma_start: float, damping_max: float) -> float:
    """The damping lambda for the smallest singular value ``sigma_min``: 0 above ``sigma_start``."""
    if sigma_min >= sigma_start or damping_max <= 0.0:
        return 0.0
    return damping_max * float(np.sqrt(1.0 - (sigma_min / sigma_start) ** 2))


def wrench_from_torques(J: np.ndarray, tau_nm: np.ndarray, sigma_start: float, damping_max: float) -> Mapped:
    """Map joint torques to the TCP wrench that best explains them (see the module docstring). The readable
    reference: the estimator runs ``wrench_from_torques_fast``, held to this in the tests."""
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    sigma_min, sigma_max = float(s[-1]), float(s[0])
    lam = damping_for(sigma_min, sigma_start, damping_max)
    denominator = s * s + lam * lam
    # An exact zero singular value with no damping configured: that direction is not observable, drop it.
    if denominator[-1] > 0.0:  # the smallest is last: every direction observable (the usual case)
        gain = s / denominator
    else:
        gain = np.divide(s, denominator, out=np.zeros_like(s), where=denominator > 0.0)
    wrench = U @ (gain * (Vt @ tau_nm))
    condition = CONDITION_CAP if sigma_min * CONDITION_CAP <= sigma_max else sigma_max / sigma_min
    r = tau_nm - J.T @ wrench
    residual = math.sqrt(float(r @ r))  # np.linalg.norm's value, without its per-call overhead
    return Mapped(wrench, float(condition), sigma_min, sigma_max, lam, residual)


def wrench_from_torques_fast(J: np.ndarray, tau_nm: np.ndarray, sigma_start: float, damping_max: float) -> Mapped:
    """``wrench_from_torques`` by the compiled kernel (``kernel.py``); the reference itself without numba."""
    if not kernel.COMPILED:
        return wrench_from_torques(J, tau_nm, sigma_start, damping_max)
    out = np.empty(kernel.OUT_SIZE)
    kernel.damped_wrench(J, tau_nm, sigma_start, damping_max, out, np.eye(6))
    sigma_min, sigma_max, lam, residual = out[6:].tolist()
    condition = CONDITION_CAP if sigma_min * CONDITION_CAP <= sigma_max else sigma_max / sigma_min
    return Mapped(out[:6], condition, sigma_min, sigma_max, lam, residual)
