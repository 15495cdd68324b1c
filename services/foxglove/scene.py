"""The arm, the table and the scene's objects as a ``foxglove.SceneUpdate``, from the MJCF's own geoms.

Every geom of the compiled model becomes Foxglove primitives at its real size: a box a cube (MuJoCo's
half-sizes doubled), a cylinder a cylinder (Foxglove's runs along z like MuJoCo's), a capsule a cylinder
with a sphere at each end, a sphere or an ellipsoid a sphere. Planes (the floor) are left out, as Foxglove
draws its own ground grid; meshes and height fields have no primitive and are listed in ``skipped``.

Geoms of the arm's bodies go into one entity per body, ``frame_locked`` to that body's frame, so the
geometry is sent once and the frame transforms move it. Geoms of any other body (the table, a block) are
placed by their pose at the model's rest configuration: in the nearest arm frame they hang from, or in
``base`` when they are fixed to the world.

The commanded and the estimated wrench are drawn as arrows from the TCP, in ``base`` (``wrench_arrows``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from common.geometry import matrix_from_quat
from common.robot_model import LINK_NAMES, TOOL_BODY
from services.foxglove.frames import BASE_FRAME, Pose, foxglove_time, quaternion, relative_pose, vector3

ARM_BODIES = (BASE_FRAME, *LINK_NAMES, TOOL_BODY)
GEOMETRY_NAMESPACE = "geometry"
WRENCH_ENTITY = "wrench"
_ZERO_DURATION = {"sec": 0, "nsec": 0}


def color(rgba: Sequence[float]) -> dict[str, float]:
    return {"r": float(rgba[0]), "g": float(rgba[1]), "b": float(rgba[2]), "a": float(rgba[3])}


def pose(position: Sequence[float], quat_wxyz: Sequence[float]) -> dict[str, Any]:
    """A Foxglove ``Pose`` from a position [m] and a quaternion (w, x, y, z)."""
    return {"position": vector3(position), "orientation": quaternion(quat_wxyz)}


def entity(stamp_ns: int, frame_id: str, entity_id: str, *, frame_locked: bool, **primitives: list) -> dict[str, Any]:
    """A ``foxglove.SceneEntity`` with every primitive list present (empty unless given)."""
    out: dict[str, Any] = {"timestamp": foxglove_time(stamp_ns), "frame_id": frame_id, "id": entity_id,
                           "lifetime": _ZERO_DURATION, "frame_locked": frame_locked, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        out[kind] = primitives.pop(kind, [])
    if primitives:
        raise TypeError(f"unknown primitive kinds: {', '.join(primitives)}")
    return out


@dataclass(frozen=True)
class GeomPrimitives:
    """One geom's primitives in the frame of the entity that holds it."""

    geom: str
    body: str
    frame: str
    cubes: list[dict[str, Any]]
    spheres: list[dict[str, Any]]
    cylinders: list[dict[str, Any]]


def _primitives(kind: int, size: np.ndarray, at: Pose, rgba: Sequence[float]) -> tuple[list, list, list] | None:
    """(cubes, spheres, cylinders) of one geom of MuJoCo type ``kind`` posed ``at``; None when it has no primitive."""
    p, q = at
    c = color(rgba)
    t = mujoco.mjtGeom
    if kind == t.mjGEOM_BOX:
        return [{"pose": pose(p, q), "size": vector3(2.0 * size[:3]), "color": c}], [], []
    if kind == t.mjGEOM_SPHERE:
        return [], [{"pose": pose(p, q), "size": vector3([2.0 * size[0]] * 3), "color": c}], []
    if kind == t.mjGEOM_ELLIPSOID:
        return [], [{"pose": pose(p, q), "size": vector3(2.0 * size[:3]), "color": c}], []
    if kind in (t.mjGEOM_CYLINDER, t.mjGEOM_CAPSULE):
        radius, half_length = float(size[0]), float(size[1])
        cylinder = {"pose": pose(p, q), "size": vector3([2.0 * radius, 2.0 * radius, 2.0 * half_length]),
                    "bottom_scale": 1.0, "top_scale": 1.0, "color": c}
        spheres = []
        if kind == t.mjGEOM_CAPSULE:  # the caps: spheres of the capsule's radius at both ends of its axis
            axis = matrix_from_quat(q)[:, 2]
            spheres = [{"pose": pose(p + s * half_length * axis, q), "size": vector3([2.0 * radius] * 3), "color": c}
                       for s in (-1.0, 1.0)]
        return [], spheres, [cylinder]
    return None


class SceneGeometry:
    """The model's geoms as Foxglove primitives, read once from a compiled MuJoCo model."""

    def __init__(self, model: mujoco.MjModel) -> None:
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)  # the rest configuration places the bodies that hang from no arm frame
        names = {model.body(i).name: i for i in range(model.nbody)}
        missing = [b for b in ARM_BODIES if b not in names]
        if missing:
            raise ValueError(f"the model has no body {', '.join(missing)}; bodies: {', '.join(names)}")
        arm_ids = {names[b]: b for b in ARM_BODIES}
        self.geoms: list[GeomPrimitives] = []
        self.skipped: list[str] = []
        for g in range(model.ngeom):
            geom = model.geom(g)
            name = geom.name or f"geom{g}"
            kind = int(model.geom_type[g])
            if kind == mujoco.mjtGeom.mjGEOM_PLANE:
                continue  # the floor: Foxglove's grid stands in for it
            body = int(model.geom_bodyid[g])
            frame_body = body
            while frame_body not in arm_ids and frame_body != 0:
                frame_body = int(model.body_parentid[frame_body])
            frame = arm_ids.get(frame_body, BASE_FRAME)
            anchor_id = names[frame]
            quat = np.empty(4)
            mujoco.mju_mat2Quat(quat, data.geom_xmat[g])
            at = relative_pose((data.xpos[anchor_id], data.xquat[anchor_id]), (data.geom_xpos[g].copy(), quat))
            prims = _primitives(kind, model.geom_size[g], at, model.geom_rgba[g])
            if prims is None:
                self.skipped.append(name)
                continue
            self.geoms.append(GeomPrimitives(name, model.body(body).name, frame, *prims))

    def update(self, stamp_ns: int) -> dict[str, Any]:
        """A ``foxglove.SceneUpdate`` with one entity per frame that holds geoms (``geometry/<frame>``)."""
        by_frame: dict[str, dict[str, list]] = {}
        for g in self.geoms:
            lists = by_frame.setdefault(g.frame, {"cubes": [], "spheres": [], "cylinders": []})
            lists["cubes"] += g.cubes
            lists["spheres"] += g.spheres
            lists["cylinders"] += g.cylinders
        # Frames of the arm move with it (frame_locked); the world's objects sit still in base.
        entities = [entity(stamp_ns, frame, f"{GEOMETRY_NAMESPACE}/{frame}", frame_locked=True, **lists)
                    for frame, lists in by_frame.items()]
        return {"deletions": [], "entities": entities}


@dataclass(frozen=True)
class ArrowStyle:
    """How long an arrow is per unit of force or moment, and its proportions."""

    force_scale_m_n: float = 0.01
    """Arrow length per newton [m/N]: 10 N draws 0.1 m."""
    moment_scale_m_nm: float = 0.05
    """Arrow length per newton metre [m/(N m)]."""
    max_length_m: float = 0.6
    min_length_m: float = 0.002
    """Shorter arrows (a negligible wrench) are not drawn."""
    shaft_diameter_m: float = 0.008
    head_diameter_m: float = 0.02


COMMANDED_RGBA = (0.1, 0.45, 0.95, 1.0)
ESTIMATED_RGBA = (0.9, 0.15, 0.15, 1.0)


def _quat_x_to(d: np.ndarray) -> list[float]:
    """The shortest rotation (w, x, y, z) that turns +x (a Foxglove arrow's axis) onto the unit vector ``d``.

    From the half-way quaternion: q = (1 + x.d, x cross d) normalised, x cross d = (0, -d_z, d_y).
    """
    w, x, y, z = 1.0 + float(d[0]), 0.0, -float(d[2]), float(d[1])
    norm = math.sqrt(w * w + y * y + z * z)
    if norm < 1e-9:  # antiparallel to x: half a turn about z
        return [0.0, 0.0, 0.0, 1.0]
    return [w / norm, x, y / norm, z / norm]


def arrow(origin_m: Sequence[float], vector: Sequence[float], scale: float, rgba: Sequence[float],
          style: ArrowStyle, thickness: float = 1.0) -> dict[str, Any] | None:
    """An arrow from ``origin_m`` along ``vector`` (a force [N] or a moment [N m]) scaled by ``scale``; None if too short."""
    v = np.asarray(vector, dtype=float)
    magnitude = float(np.linalg.norm(v))
    length = min(magnitude * scale, style.max_length_m)
    if length < style.min_length_m or not np.isfinite(length):
        return None
    head = min(0.3 * length, 0.04)
    return {"pose": pose(origin_m, _quat_x_to(v / magnitude)), "shaft_length": length - head,
            "shaft_diameter": thickness * style.shaft_diameter_m, "head_length": head,
            "head_diameter": thickness * style.head_diameter_m,
            "color": color(rgba)}


def wrench_arrows(stamp_ns: int, tcp_base_m: Sequence[float], commanded_base: Sequence[float] | None,
                  estimated_base: Sequence[float] | None, style: ArrowStyle | None = None) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` of the wrenches at the TCP in ``base``: force and moment of each, as arrows.

    ``commanded_base`` is what the controller makes the robot apply to its environment (blue);
    ``estimated_base`` is the estimated external wrench the environment applies to the robot (red).
    Moments are drawn thinner (their arrow is the moment's axis, right-handed).
    """
    style = style or ArrowStyle()
    arrows = []
    metadata = []
    for name, wrench, rgba in (("commanded", commanded_base, COMMANDED_RGBA), ("estimated", estimated_base, ESTIMATED_RGBA)):
        if wrench is None:
            continue
        force, moment = wrench[:3], wrench[3:6]
        drawn = (arrow(tcp_base_m, force, style.force_scale_m_n, rgba, style),
                 arrow(tcp_base_m, moment, style.moment_scale_m_nm, rgba, style, thickness=0.5))
        arrows += [a for a in drawn if a is not None]
        metadata += [{"key": f"{name}_force_n", "value": " ".join(f"{v:.3f}" for v in force)},
                     {"key": f"{name}_moment_nm", "value": " ".join(f"{v:.3f}" for v in moment)}]
    e = entity(stamp_ns, BASE_FRAME, WRENCH_ENTITY, frame_locked=False, arrows=arrows)
    e["metadata"] = metadata
    return {"deletions": [], "entities": [e]}
