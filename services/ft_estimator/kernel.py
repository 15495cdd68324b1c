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

from common.jit import COMPILED, jit

__all__ = ["COMPILED", "OUT_SIZE", "damped_wrench"]

#: ``out`` layout: wrench (6), sigma_min, sigma_max, lambda, residual norm.
OUT_SIZE = 10


@jit
def damped_wrench(J, tau, sigma_start, damping_max, out):
    """The wrench at the TCP that best explains ``tau`` (see the module docstring), into ``out``."""
    n = J.shape[1]
    Q = np.empty((n, 6))
    for i in range(6):
        for k in range(n):
            Q[k, i] = J[i, k]
    W = np.eye(6)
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
