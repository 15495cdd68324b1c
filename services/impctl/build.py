"""Pure builders: command-line values to messages. No bus, no clock; what the unit tests exercise.

Every function raises ``ValueError`` with a message that names the option, for the CLI to print.
Units are SI (m, rad, N, N m, s); quaternions are (w, x, y, z); roll-pitch-yaw is the fixed-axis
X-Y-Z convention of ``common.geometry.quat_from_rpy``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import msgspec
import numpy as np

from common.geometry import matrix_from_quat, quat_from_rpy, quat_multiply, quat_normalize
from common.messages import (
    N_JOINTS,
    ControllerConfig,
    Perturbation,
    Pose,
    PoseReference,
    WrenchCommand,
)

SOURCE = "impctl"
HEADER_FIELDS = ("seq", "stamp_ns", "source")


def finite(text: str) -> float:
    """``argparse`` type: a finite float (NaN and inf never leave the command line)."""
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{text!r} is not a finite number")
    return value


def axes3(values: Sequence[float] | None, option: str) -> list[float] | None:
    """One value means all three axes; three values are x, y, z. ``None`` stays ``None``."""
    if values is None:
        return None
    if len(values) == 1:
        return [float(values[0])] * 3
    if len(values) == 3:
        return [float(v) for v in values]
    raise ValueError(f"{option} takes 1 value (all three axes) or 3 (x y z), got {len(values)}")


def config_update(**fields: Any) -> ControllerConfig:
    """A partial ``ControllerConfig`` from the given fields (``None`` = leave as it is).

    Raises ``ValueError`` when nothing would change or a field does not validate.
    """
    given = {name: value for name, value in fields.items() if value is not None}
    if not given:
        raise ValueError("nothing to change: give at least one option (see --help)")
    try:
        return msgspec.convert({**given, "source": SOURCE}, ControllerConfig)
    except msgspec.ValidationError as exc:
        raise ValueError(str(exc)) from None


def stiffness_update(translational=None, rotational=None, nullspace=None) -> ControllerConfig:
    return config_update(
        stiffness_translational_n_m=axes3(translational, "--translational"),
        stiffness_rotational_nm_rad=axes3(rotational, "--rotational"),
        stiffness_nullspace_nm_rad=nullspace,
    )


def damping_update(translational=None, rotational=None, nullspace=None, design=None) -> ControllerConfig:
    return config_update(
        damping_factor_translational=axes3(translational, "--translational"),
        damping_factor_rotational=axes3(rotational, "--rotational"),
        damping_factor_nullspace=nullspace,
        damping_design=design,
    )


def nullspace_update(stiffness=None, target=None, damping=None, projector=None) -> ControllerConfig:
    if target is not None and len(target) != N_JOINTS:
        raise ValueError(f"--target takes {N_JOINTS} joint angles [rad], got {len(target)}")
    return config_update(
        stiffness_nullspace_nm_rad=stiffness,
        nullspace_target_rad=None if target is None else [float(v) for v in target],
        damping_factor_nullspace=damping,
        nullspace_projector=projector,
    )


def parse_assignment(text: str) -> tuple[str, Any]:
    """``FIELD=VALUE`` with VALUE as JSON (``[1,2,3]``, ``0.2``, ``true``), ``1,2,3``, or a bare word."""
    name, sep, raw = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise ValueError(f"{text!r} is not FIELD=VALUE")
    if name not in ControllerConfig.__struct_fields__ or name in HEADER_FIELDS:
        known = ", ".join(f for f in ControllerConfig.__struct_fields__ if f not in HEADER_FIELDS)
        raise ValueError(f"unknown controller config field {name!r}; known: {known}")
    raw = raw.strip()
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        if "," in raw:
            try:
                value = [finite(part) for part in raw.split(",")]
            except ValueError as exc:
                raise ValueError(f"{name}: {exc}") from None
        else:
            value = raw
    return name, value


def rotation_quat(quat: Sequence[float] | None = None, rpy: Sequence[float] | None = None) -> np.ndarray | None:
    """The rotation given as ``--quat W X Y Z`` (normalised) or ``--rpy R P Y`` [rad]; ``None`` if neither."""
    if quat is not None and rpy is not None:
        raise ValueError("give --quat or --rpy, not both")
    if quat is not None:
        try:
            q = quat_normalize(quat)
        except ValueError:
            raise ValueError("--quat is zero: not a rotation") from None
        return -q if q[0] < 0.0 else q
    if rpy is not None:
        return quat_from_rpy(*rpy)
    return None


def target_pose(
    xyz: Sequence[float],
    *,
    quat: Sequence[float] | None = None,
    rpy: Sequence[float] | None = None,
    relative: bool = False,
    frame: str = "base",
    current: Pose | None = None,
) -> Pose:
    """The TCP reference pose in the base frame for ``impctl goto``.

    Absolute (base frame): position ``xyz``; orientation the given one, else the current TCP orientation.
    ``relative`` with ``frame="base"``: ``p = p_c + d``, ``q = q_off * q_c`` (offset turned about base axes).
    ``frame="tool"`` (always relative): ``p = p_c + R_c d``, ``q = q_c * q_off`` (offset in the current tool frame).
    """
    if frame not in ("base", "tool"):
        raise ValueError(f"--frame must be base or tool, got {frame!r}")
    d = np.asarray([float(v) for v in xyz])
    if d.shape != (3,):
        raise ValueError(f"goto takes 3 coordinates X Y Z [m], got {d.size}")
    q_off = rotation_quat(quat, rpy)
    relative = relative or frame == "tool"
    if current is None and (relative or q_off is None):
        raise ValueError("the current TCP pose is needed (relative move or no orientation given) but is unknown")
    if not relative:
        q = q_off if q_off is not None else quat_normalize(current.quat_wxyz)
        return _pose(d, q)
    p_c = np.asarray(current.position_m, dtype=float)
    q_c = quat_normalize(current.quat_wxyz)
    q_off = np.array([1.0, 0.0, 0.0, 0.0]) if q_off is None else q_off
    if frame == "tool":
        # The offset is expressed in the current tool frame: rotate it into the base frame.
        return _pose(p_c + matrix_from_quat(q_c) @ d, quat_multiply(q_c, q_off))
    return _pose(p_c + d, quat_multiply(q_off, q_c))


def _pose(position: np.ndarray, quat: np.ndarray) -> Pose:
    q = quat_normalize(quat)
    if q[0] < 0.0:
        q = -q  # same rotation; w >= 0 for readability
    return Pose([float(v) for v in position], [float(v) for v in q])


def pose_reference(pose: Pose) -> PoseReference:
    return PoseReference(pose_base=pose, source=SOURCE)


def wrench6(values: Sequence[float], what: str) -> list[float]:
    """``FX FY FZ`` [N] (torque zero) or ``FX FY FZ TX TY TZ`` [N, N m]."""
    if len(values) == 3:
        return [float(v) for v in values] + [0.0, 0.0, 0.0]
    if len(values) == 6:
        return [float(v) for v in values]
    raise ValueError(f"{what} takes 3 values (FX FY FZ [N]) or 6 (and TX TY TZ [N m]), got {len(values)}")


def wrench_command(values: Sequence[float] | None, frame: str = "base", clear: bool = False) -> WrenchCommand:
    if clear:
        if values:
            raise ValueError("give wrench values or --clear, not both")
        return WrenchCommand(wrench=[0.0] * 6, frame=frame, source=SOURCE)
    if not values:
        raise ValueError("give FX FY FZ [TX TY TZ], or --clear")
    return WrenchCommand(wrench=wrench6(values, "wrench"), frame=frame, source=SOURCE)


def perturbation(
    values: Sequence[float] | None,
    *,
    body: str = "tcp",
    point: Sequence[float] | None = None,
    frame: str = "base",
    duration: float | None = None,
    clear: bool = False,
) -> Perturbation:
    """A ``Perturbation`` for ``impctl perturb``; ``clear`` ends the running one (``duration_s = 0``)."""
    if clear:
        if values:
            raise ValueError("give perturbation values or --clear, not both")
        return Perturbation(wrench=[0.0] * 6, body=body, frame=frame, duration_s=0.0, source=SOURCE)
    if not values:
        raise ValueError("give FX FY FZ [TX TY TZ] and --duration, or --clear")
    if duration is None:
        raise ValueError("--duration S is required (how long the push lasts [s]); --clear ends one early")
    if duration <= 0.0:
        raise ValueError(f"--duration must be > 0 s, got {duration:g} (use --clear to end a perturbation)")
    point_m = [0.0, 0.0, 0.0] if point is None else [float(v) for v in point]
    return Perturbation(wrench=wrench6(values, "perturb"), body=body, point_m=point_m, frame=frame,
                        duration_s=float(duration), source=SOURCE)


def given_fields(message: msgspec.Struct) -> dict[str, Any]:
    """The message as a dict without header and without unset (null) fields: what the user asked for."""
    data = msgspec.to_builtins(message)
    return {k: v for k, v in data.items() if k not in HEADER_FIELDS and v is not None}
