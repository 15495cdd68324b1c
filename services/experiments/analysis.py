"""Small numeric helpers shared by the experiments' metrics: windows, Euler XYZ errors, peaks."""

from __future__ import annotations

import numpy as np

from common.geometry import matrix_from_quat


def euler_xyz(R: np.ndarray) -> np.ndarray:
    """Euler XYZ angles [rad] (R = Rx(a) Ry(b) Rz(c), as the thesis plots orientation errors) of each 3x3 in ``R``."""
    R = np.asarray(R).reshape(-1, 3, 3)
    b = np.arcsin(np.clip(R[:, 0, 2], -1.0, 1.0))
    a = np.arctan2(-R[:, 1, 2], R[:, 2, 2])
    c = np.arctan2(-R[:, 0, 1], R[:, 0, 0])
    return np.stack([a, b, c], axis=1)


def rotation_error_euler_xyz(quat_measured: np.ndarray, quat_reference: np.ndarray) -> np.ndarray:
    """Euler XYZ [rad] of R_ref^T R_measured per row: the measured orientation seen from the reference."""
    Rm = np.array([matrix_from_quat(q) for q in quat_measured])
    Rr = np.array([matrix_from_quat(q) for q in quat_reference])
    return euler_xyz(np.einsum("nji,njk->nik", Rr, Rm))


def rotation_angle(quat_measured: np.ndarray, quat_reference: np.ndarray) -> np.ndarray:
    """Angle [rad] between two orientations per row (sign of the quaternion ignored)."""
    dots = np.abs(np.sum(np.asarray(quat_measured) * np.asarray(quat_reference), axis=1))
    return 2.0 * np.arccos(np.clip(dots, 0.0, 1.0))


def window(t: np.ndarray, start_s: float, end_s: float) -> np.ndarray:
    """Boolean mask of samples with ``start_s <= t < end_s``."""
    return (t >= start_s) & (t < end_s)


def norms(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(x), axis=1)


def rel_error(value: float, reference: float) -> float:
    return abs(value - reference) / max(abs(reference), 1e-12)
