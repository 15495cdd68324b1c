"""The one set of bounds every input path applies (config puts, TOML files, wrench and reference keys).

Below a hard minimum a value is meaningless (a negative stiffness, a negative time constant) and the
whole input is rejected; above the maximum a finite value is saturated to it, with a warning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Bound:
    """``minimum`` rejects, ``maximum`` saturates. Units are those of the field."""

    minimum: float
    maximum: float
    unit: str


CONTROLLER_BOUNDS: dict[str, Bound] = {
    "stiffness_translational_n_m": Bound(0.0, 5000.0, "N/m"),
    "stiffness_rotational_nm_rad": Bound(0.0, 500.0, "N m/rad"),
    "stiffness_nullspace_nm_rad": Bound(0.0, 100.0, "N m/rad"),
    "damping_factor_translational": Bound(0.0, 2.0, ""),
    "damping_factor_rotational": Bound(0.0, 2.0, ""),
    "damping_factor_nullspace": Bound(0.0, 2.0, ""),
    "damping_nullspace_min_nm_s_rad": Bound(0.0, 20.0, "N m s/rad"),
    "stiffness_filter_s": Bound(0.0, 10.0, "s"),
    "reference_filter_s": Bound(0.0, 10.0, "s"),
    "wrench_filter_s": Bound(0.0, 10.0, "s"),
    "nullspace_filter_s": Bound(0.0, 10.0, "s"),
    "torque_rate_limit_nm_s": Bound(1.0, 20000.0, "N m/s"),
    "error_clamp_translational_m": Bound(0.001, 1.0, "m"),
    "error_clamp_rotational_rad": Bound(0.01, 3.1416, "rad"),
    "joint_limit_zone_rad": Bound(0.01, 1.0, "rad"),
    "joint_limit_torque_fraction": Bound(0.0, 1.0, ""),
    "joint_limit_damping_factor": Bound(0.0, 2.0, ""),
    "joint_speed_start_fraction": Bound(0.05, 0.95, ""),
    "joint_speed_full_fraction": Bound(0.1, 1.0, ""),
    "joint_speed_brake_s": Bound(0.002, 1.0, "s"),
    "saturation_event_s": Bound(0.0, 60.0, "s"),
}

#: Trajectory limits: a zero or negative limit is meaningless (rejected); above the maximum, saturated.
TRAJECTORY_BOUNDS: dict[str, Bound] = {
    "v_max_m_s": Bound(1e-4, 1.0, "m/s"),
    "a_max_m_s2": Bound(1e-4, 5.0, "m/s^2"),
    "j_max_m_s3": Bound(1e-3, 100.0, "m/s^3"),
    "omega_max_rad_s": Bound(1e-4, 2.0, "rad/s"),
    "alpha_max_rad_s2": Bound(1e-4, 10.0, "rad/s^2"),
    "zeta_max_rad_s3": Bound(1e-3, 200.0, "rad/s^3"),
    "position_tolerance_m": Bound(1e-5, 0.5, "m"),
    "rotation_tolerance_rad": Bound(1e-5, 1.0, "rad"),
    "settle_timeout_s": Bound(0.0, 600.0, "s"),
}

#: Overlay limits (spiral and circle search motions).
OVERLAY_BOUNDS: dict[str, Bound] = {
    "radius_m": Bound(1e-4, 0.2, "m"),
    "speed_m_s": Bound(1e-4, 0.2, "m/s"),
    "ring_spacing_m": Bound(1e-4, 0.05, "m"),
    "turns": Bound(1e-3, 1000.0, ""),
    "fade_s": Bound(0.0, 10.0, "s"),
}

#: Force/torque estimator settings (``[ft]`` and ``ft/zero``): below the minimum rejected, above saturated.
#: The observer gain is exactly discretised, so any gain is stable; above 1e4 1/s it is deadbeat at 10 kHz.
FT_BOUNDS: dict[str, Bound] = {
    "observer_gain_1_s": Bound(0.1, 1.0e4, "1/s"),
    "filter_force_s": Bound(0.0, 10.0, "s"),
    "filter_torque_s": Bound(0.0, 10.0, "s"),
    "deadband_force_n": Bound(0.0, 50.0, "N"),
    "deadband_torque_nm": Bound(0.0, 10.0, "N m"),
    "damping_sigma_start": Bound(0.0, 1.0, ""),
    "damping_max": Bound(0.0, 1.0, ""),
    "condition_max": Bound(1.0, 1.0e6, ""),
    "zero_window_s": Bound(0.0, 10.0, "s"),
    "window_s": Bound(0.0, 10.0, "s"),
}

#: Commanded wrench limits, symmetric: force [N] and torque [N m].
WRENCH_FORCE_MAX_N = 60.0
WRENCH_TORQUE_MAX_NM = 15.0

#: Perturbations may be larger than commands (they stand for a person or the environment).
PERTURB_FORCE_MAX_N = 200.0
PERTURB_TORQUE_MAX_NM = 50.0
#: Where a perturbation acts, from its body's origin [m], and how long it may last [s]: saturated beyond.
PERTURB_POINT_MAX_M = 1.0
PERTURB_DURATION_MAX_S = 3600.0

#: Reference positions are saturated into a sphere about the shoulder (joint 2) [m].
WORKSPACE_CENTRE_BASE_M = (0.0, 0.0, 0.36)
WORKSPACE_RADIUS_M = 1.0


class OutOfBounds(ValueError):
    """A value below its hard minimum: the input is rejected whole."""


def saturate(name: str, value: float | list[float], bound: Bound, warnings: list[str]) -> float | list[float]:
    """Return ``value`` clipped to ``bound.maximum``; raise ``OutOfBounds`` below ``bound.minimum``.

    Appends a warning naming the field, the value and the limit for every saturated element.
    """
    values = value if isinstance(value, list) else [value]
    out: list[float] = []
    for i, v in enumerate(values):
        label = name if not isinstance(value, list) else f"{name}[{i}]"
        if v < bound.minimum:
            raise OutOfBounds(f"{label} = {v:g} {bound.unit} is below its minimum {bound.minimum:g} {bound.unit}".strip())
        if v > bound.maximum:
            warnings.append(f"{label} = {v:g} {bound.unit} saturated to {bound.maximum:g} {bound.unit}".strip())
            v = bound.maximum
        out.append(float(v))
    return out if isinstance(value, list) else out[0]


def norm(values) -> float:
    """Euclidean norm of finite ``values`` that never overflows on the way (``math.hypot`` scales); inf only when
    the norm itself exceeds the float range. Validation takes any finite number, however large."""
    return math.hypot(*(float(v) for v in values))


def saturate_fields(update, warnings: list[str], names=None) -> dict[str, float | list[float]]:
    """The fields of ``update`` that carry a value (all of ``CONTROLLER_BOUNDS``, or only ``names``), each
    through ``saturate``: what the controller holds after taking the update. Raises ``OutOfBounds``."""
    return {name: saturate(name, value, CONTROLLER_BOUNDS[name], warnings)
            for name in (CONTROLLER_BOUNDS if names is None else names)
            if (value := getattr(update, name)) is not None}


def saturate_norm(name: str, values: list[float], limit: float, unit: str, warnings: list[str]) -> list[float]:
    """Scale ``values`` (finite) down to the Euclidean norm ``limit``, with a warning, when it is longer."""
    length = norm(values)
    if length <= limit:
        return [float(v) for v in values]
    scale = max(abs(float(v)) for v in values)  # divide first: a norm beyond the float range still has a direction
    unit_vector = [float(v) / scale for v in values]
    unit_length = norm(unit_vector)
    warnings.append(f"{name} has length {length:g} {unit}, saturated to {limit:g} {unit}")
    return [v / unit_length * limit for v in unit_vector]


def saturate_symmetric(name: str, values: list[float], limits: list[float], unit: list[str], warnings: list[str]) -> list[float]:
    """Clip each element of ``values`` to ``[-limits[i], limits[i]]`` with a warning per clipped element."""
    out = []
    for i, (v, lim) in enumerate(zip(values, limits, strict=True)):
        if abs(v) > lim:
            clipped = lim if v > 0 else -lim
            warnings.append(f"{name}[{i}] = {v:g} {unit[i]} saturated to {clipped:g} {unit[i]}")
            v = clipped
        out.append(float(v))
    return out
