"""Derived channels for Foxglove's 3D panel: the arm's frames and a stick figure of it, from the recorded states.

From ``robot/state`` (decimated to ``transforms_rate_hz``) MuJoCo's forward kinematics of the session's own
model gives the pose of every link; the chain ``base -> link1 -> ... -> link7 -> tool -> tcp`` goes on a
``foxglove.FrameTransforms`` channel, with ``reference`` (the filtered reference the controller tracked, from
``controller/status``) as a child of ``base``. A ``foxglove.SceneUpdate`` draws a line through the joint
origins and a sphere at each, in the ``base`` frame, so the panel shows the arm without a URDF.

Foxglove looks transforms up by their ``timestamp`` on its playback clock, which runs on log time, so the
transforms are stamped with the log (arrival) time of the state they come from.
"""

from __future__ import annotations

from typing import Any

import msgspec
import mujoco
import numpy as np

from common.config import ToolConfig
from common.geometry import quat_conjugate, quat_multiply
from common.messages import ControllerStatus, RobotState
from common.robot_model import JOINT_NAMES, LINK_NAMES, TCP_SITE, TOOL_BODY, SimOptions, load_mujoco
from services.recorder.schemas import FRAME_TRANSFORMS_NAME, SCENE_UPDATE_NAME

TRANSFORMS_TOPIC = "foxglove/transforms"
SCENE_TOPIC = "foxglove/arm"
BASE_FRAME = "base"
_encode = msgspec.json.Encoder().encode
_state_decoder = msgspec.json.Decoder(RobotState)
_status_decoder = msgspec.json.Decoder(ControllerStatus)


def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _vec3(v) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat(q_wxyz) -> dict[str, float]:
    return {"x": float(q_wxyz[1]), "y": float(q_wxyz[2]), "z": float(q_wxyz[3]), "w": float(q_wxyz[0])}


def _transform(stamp: dict[str, int], parent: str, child: str, position, quat_wxyz) -> dict[str, Any]:
    return {"timestamp": stamp, "parent_frame_id": parent, "child_frame_id": child,
            "translation": _vec3(position), "rotation": _quat(quat_wxyz)}


class ArmScene:
    """Forward kinematics of the recorded arm, turned into Foxglove messages."""

    def __init__(self, tool: ToolConfig, control_rate_hz: float, rate_hz: float) -> None:
        self.every = max(1, round(control_rate_hz / rate_hz))
        self.model = load_mujoco(tool, SimOptions(scene="empty"))
        self.data = mujoco.MjData(self.model)
        self.qadr = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self.chain = [BASE_FRAME, *LINK_NAMES, TOOL_BODY]
        self.body_ids = [self.model.body(n).id for n in self.chain]
        self.tcp_site = self.model.site(TCP_SITE).id
        self.reference: tuple[list[float], list[float]] | None = None

    def wants(self, seq: int) -> bool:
        return seq % self.every == 0

    def on_status(self, payload: bytes) -> None:
        """Keep the reference of a decimated controller status (undecodable ones are skipped)."""
        try:
            status = _status_decoder.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError):
            return
        self.reference = (status.reference_base.position_m, status.reference_base.quat_wxyz)

    def on_state(self, payload: bytes, log_time_ns: int) -> list[tuple[str, str, bytes]] | None:
        """``(topic suffix, schema name, payload)`` for the transforms and the scene, or None if undecodable."""
        try:
            state = _state_decoder.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError):
            return None
        q = np.asarray(state.q_rad, dtype=float)
        if not np.all(np.isfinite(q)):
            return None
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        stamp = _time(log_time_ns)
        # Poses in the base body's frame (the MJCF may place the base anywhere in the world).
        base_id = self.body_ids[0]
        p_base = self.data.xpos[base_id].copy()
        q_base = self.data.xquat[base_id].copy()
        R_base_t = self.data.xmat[base_id].reshape(3, 3).T
        positions = [R_base_t @ (self.data.xpos[i] - p_base) for i in self.body_ids]
        quats = [quat_multiply(quat_conjugate(q_base), self.data.xquat[i]) for i in self.body_ids]
        transforms = []
        for k in range(1, len(self.chain)):
            R_parent_t = _rot(quats[k - 1]).T
            position = R_parent_t @ (positions[k] - positions[k - 1])
            quat = quat_multiply(quat_conjugate(quats[k - 1]), quats[k])
            transforms.append(_transform(stamp, self.chain[k - 1], self.chain[k], position, quat))
        tcp = state.pose_tool_base
        tool_R_t = _rot(quats[-1]).T
        tcp_in_tool = tool_R_t @ (np.asarray(tcp.position_m) - positions[-1])
        transforms.append(_transform(stamp, TOOL_BODY, "tcp", tcp_in_tool,
                                     quat_multiply(quat_conjugate(quats[-1]), tcp.quat_wxyz)))
        if self.reference is not None:
            transforms.append(_transform(stamp, BASE_FRAME, "reference", *self.reference))
        points = [_vec3(p) for p in positions] + [_vec3(tcp.position_m)]
        identity = {"position": _vec3((0, 0, 0)), "orientation": _quat((1, 0, 0, 0))}
        grey = {"r": 0.85, "g": 0.45, "b": 0.1, "a": 1.0}
        entity = {
            "timestamp": stamp, "frame_id": BASE_FRAME, "id": "arm", "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "cylinders": [], "triangles": [],
            "texts": [], "models": [],
            "lines": [{"type": 0, "pose": identity, "thickness": 0.05, "scale_invariant": False, "points": points,
                       "color": grey, "colors": [], "indices": []}],
            "spheres": [{"pose": {"position": p, "orientation": _quat((1, 0, 0, 0))},
                         "size": _vec3((0.08, 0.08, 0.08)), "color": {"r": 0.2, "g": 0.2, "b": 0.25, "a": 1.0}}
                        for p in points[1:-1]],
        }
        return [(TRANSFORMS_TOPIC, FRAME_TRANSFORMS_NAME, _encode({"transforms": transforms})),
                (SCENE_TOPIC, SCENE_UPDATE_NAME, _encode({"deletions": [], "entities": [entity]}))]


def _rot(q_wxyz) -> np.ndarray:
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, np.asarray(q_wxyz, dtype=float))
    return m.reshape(3, 3)
