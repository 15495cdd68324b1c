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


def frame_transform(stamp_ns: int, parent: str, child: str, pose: Pose) -> dict[str, Any]:
    """One ``foxglove.FrameTransform``: the child frame's pose in the parent frame."""
    return {"timestamp": foxglove_time(stamp_ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": vector3(pose[0]), "rotation": quaternion(pose[1])}


class ArmFrames:
    """Forward kinematics of the arm's frames on a compiled MuJoCo model of the robot (with its tool)."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.qadr = joint_ids(model)
        self.base_id = model.body(BASE_FRAME).id
        self._bodies = {name: model.body(name).id for name in (BASE_FRAME, *LINK_NAMES, TOOL_BODY)}
        self._sites = {name: model.site(name).id for name in (FLANGE_SITE, TCP_SITE)}

    def poses_base(self, q_rad: Sequence[float]) -> dict[str, Pose]:
        """Every arm frame's pose in ``base`` at joint positions ``q_rad`` [rad] (7 values, finite)."""
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(q)):
            raise ValueError(f"q_rad must be {len(JOINT_NAMES)} finite joint positions [rad], got {q_rad!r}")
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        world: dict[str, Pose] = {name: (self.data.xpos[i].copy(), self.data.xquat[i].copy())
                                  for name, i in self._bodies.items()}
        for name, i in self._sites.items():
            quat = np.empty(4)
            mujoco.mju_mat2Quat(quat, self.data.site_xmat[i])
            world[name] = (self.data.site_xpos[i].copy(), quat)
        base = world[BASE_FRAME]
        # Re-expressed in the base frame: the stack's poses are base-relative wherever the model puts the base.
        return {name: relative_pose(base, world[name]) for name in ARM_FRAMES}

    def transforms(self, q_rad: Sequence[float], stamp_ns: int, reference_base: Pose | None = None) -> dict[str, Any]:
        """A ``foxglove.FrameTransforms`` message of the whole tree at ``q_rad``, stamped ``stamp_ns``."""
        return self.transforms_of(self.poses_base(q_rad), stamp_ns, reference_base)

    @staticmethod
    def transforms_of(poses: dict[str, Pose], stamp_ns: int, reference_base: Pose | None = None) -> dict[str, Any]:
        """The ``foxglove.FrameTransforms`` of frame poses in base (``poses_base``) and the reference, if known."""
        transforms = [frame_transform(stamp_ns, parent, child, relative_pose(poses[parent], poses[child]))
                      for parent, child in ARM_TREE]
        if reference_base is not None:
            position, quat = reference_base
            transforms.append(frame_transform(stamp_ns, BASE_FRAME, REFERENCE_FRAME,
                                              (np.asarray(position, dtype=float), np.asarray(quat, dtype=float))))
        return {"transforms": transforms}
