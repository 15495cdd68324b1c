"""The arm's frames from the model's kinematics, as ``foxglove.FrameTransforms``.

The tree, every transform the child frame's pose in its parent frame::

    base -> link1 -> ... -> link7 -> flange -> tool -> tcp
    base -> reference                    (the reference the controller tracks, when known)

``base`` is the robot's base body (the root the stack expresses poses in); ``flange`` and ``tcp`` are the
model's sites, ``tool`` its tool body (configured through the tool config, as the simulator and the
controller see it). MuJoCo's forward kinematics gives every frame's pose in the world, re-expressed in
``base`` here, so a model that places the base anywhere in the world still gives base-relative frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from common.geometry import matrix_from_quat, quat_conjugate, quat_multiply
from common.robot_model import FLANGE_SITE, JOINT_NAMES, LINK_NAMES, TCP_SITE, TOOL_BODY, joint_ids

BASE_FRAME = "base"
REFERENCE_FRAME = "reference"
#: (parent, child) of every frame the kinematics gives, parents first.
ARM_TREE: tuple[tuple[str, str], ...] = (
    (BASE_FRAME, LINK_NAMES[0]),
    *zip(LINK_NAMES[:-1], LINK_NAMES[1:], strict=True),
    (LINK_NAMES[-1], FLANGE_SITE),
    (FLANGE_SITE, TOOL_BODY),
    (TOOL_BODY, TCP_SITE),
)
ARM_FRAMES: tuple[str, ...] = (BASE_FRAME, *(child for _, child in ARM_TREE))
Pose = tuple[np.ndarray, np.ndarray]
"""A position [m] and a unit quaternion (w, x, y, z)."""


def foxglove_time(ns: int) -> dict[str, int]:
    """A Foxglove ``Time`` from nanoseconds since the Unix epoch."""
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def vector3(v: Sequence[float]) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def quaternion(q_wxyz: Sequence[float]) -> dict[str, float]:
    """Foxglove's quaternion (x, y, z, w fields) from the stack's (w, x, y, z)."""
    return {"x": float(q_wxyz[1]), "y": float(q_wxyz[2]), "z": float(q_wxyz[3]), "w": float(q_wxyz[0])}


def relative_pose(parent: Pose, child: Pose) -> Pose:
    """The child's pose in the parent's frame, both given in a common frame."""
    R_parent_t = matrix_from_quat(parent[1]).T
    return R_parent_t @ (child[0] - parent[0]), quat_multiply(quat_conjugate(parent[1]), child[1])


def _quat_of(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, R.reshape(9))
    return q


def frame_transform(stamp_ns: int, parent: str, child: str, pose: Pose) -> dict[str, Any]:
    """One ``foxglove.FrameTransform``: the child frame's pose in the parent frame."""
    return {"timestamp": foxglove_time(stamp_ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": vector3(pose[0]), "rotation": quaternion(pose[1])}


class ArmPoses:
    """Every arm frame's rotation and position in the world at one configuration (from MuJoCo's kinematics)."""

    def __init__(self, world: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        self.world = world
        """``{frame: (R_world_frame (3x3), p_world_frame [m])}``."""

    def relative(self, parent: str, child: str) -> tuple[np.ndarray, np.ndarray]:
        """``(R, p)`` of ``child`` in ``parent``: R_pc = R_p^T R_c, p_pc = R_p^T (p_c - p_p)."""
        R_p, p_p = self.world[parent]
        R_c, p_c = self.world[child]
        return R_p.T @ R_c, R_p.T @ (p_c - p_p)

    def in_base(self, frame: str) -> Pose:
        """A frame's pose in ``base`` (position [m], quaternion (w, x, y, z))."""
        R, p = self.relative(BASE_FRAME, frame)
        return p, _quat_of(R)

    def transforms(self, stamp_ns: int, reference_base: Pose | None = None) -> dict[str, Any]:
        """The ``foxglove.FrameTransforms`` of the whole tree, and the reference under ``base`` when known."""
        out = []
        for parent, child in ARM_TREE:
            R, p = self.relative(parent, child)
            out.append(frame_transform(stamp_ns, parent, child, (p, _quat_of(R))))
        if reference_base is not None:
            out.append(frame_transform(stamp_ns, BASE_FRAME, REFERENCE_FRAME, reference_base))
        return {"transforms": out}


class ArmFrames:
    """Forward kinematics of the arm's frames on a compiled MuJoCo model of the robot (with its tool)."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.qadr = joint_ids(model)
        self._bodies = {name: model.body(name).id for name in (BASE_FRAME, *LINK_NAMES, TOOL_BODY)}
        self._sites = {name: model.site(name).id for name in (FLANGE_SITE, TCP_SITE)}

    def poses(self, q_rad: Sequence[float]) -> ArmPoses:
        """The frames at joint positions ``q_rad`` [rad] (7 finite values; anything else raises ``ValueError``)."""
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(q)):
            raise ValueError(f"q_rad must be {len(JOINT_NAMES)} finite joint positions [rad], got {q_rad!r}")
        d = self.data
        d.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, d)
        world = {name: (d.xmat[i].reshape(3, 3).copy(), d.xpos[i].copy()) for name, i in self._bodies.items()}
        world.update({name: (d.site_xmat[i].reshape(3, 3).copy(), d.site_xpos[i].copy()) for name, i in self._sites.items()})
        return ArmPoses(world)

    def poses_base(self, q_rad: Sequence[float]) -> dict[str, Pose]:
        """Every arm frame's pose in ``base`` at ``q_rad`` (the stack's poses are base-relative wherever the model
        puts the base)."""
        poses = self.poses(q_rad)
        return {name: poses.in_base(name) for name in ARM_FRAMES}

    def transforms(self, q_rad: Sequence[float], stamp_ns: int, reference_base: Pose | None = None) -> dict[str, Any]:
        """A ``foxglove.FrameTransforms`` message of the whole tree at ``q_rad``, stamped ``stamp_ns``."""
        return self.poses(q_rad).transforms(stamp_ns, reference_base)
