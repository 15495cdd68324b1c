"""The pure core of the live view: the stack's messages in, Foxglove messages out.

``channel_specs`` names one JSON channel per key of the robot, under its own key as the topic, with the
JSON Schema the recorder writes (generated from the msgspec types) under a readable name
(``lab.RobotState``). ``ArmView`` turns robot states, controller statuses and wrench estimates into the
derived channels: the frame transforms, the geometry (sent when due) and the wrench arrows. The recorder
writes the very same derived messages into its files (``services/recorder/foxglove.py``), so Foxglove
shows the same arm live and in a recording, on the same topics.

No clock here: every output is stamped with the time the caller gives (the arrival time of the state,
since Foxglove looks transforms up on its own clock, which runs on receive or log time).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import msgspec
import mujoco
import numpy as np

from common.codec import InvalidMessage, decode
from common.keys import Keys
from common.messages import ControllerStatus, Event, FtWrench, RobotState
from common.registry import KEY_TYPES
from common.robot_model import TCP_SITE
from services.foxglove.frames import BASE_FRAME, ArmFrames, foxglove_time
from services.foxglove.scene import ArrowStyle, SceneGeometry, wrench_arrows
from services.recorder.schemas import FRAME_TRANSFORMS_NAME, LOG_NAME, SCENE_UPDATE_NAME, foxglove_schema, message_schema

SCHEMA_PACKAGE = "lab"
"""Schema names are ``lab.<message type>``: readable, and the same whatever the robot's key namespace."""
TRANSFORMS_TOPIC = "foxglove/transforms"
GEOMETRY_TOPIC = "foxglove/arm"
WRENCH_TOPIC = "foxglove/wrench"
LOG_TOPIC = "foxglove/log"
DERIVED = {TRANSFORMS_TOPIC: FRAME_TRANSFORMS_NAME, GEOMETRY_TOPIC: SCENE_UPDATE_NAME, WRENCH_TOPIC: SCENE_UPDATE_NAME,
           LOG_TOPIC: LOG_NAME}
"""Derived topic (relative to ``<ns>/<robot>``) -> its Foxglove schema name."""
GEOMETRY_PERIOD_NS = 1_000_000_000
"""The geometry is sent again this often, so a viewer that joins (or a file opened at any point) gets it."""


@dataclass(frozen=True)
class ChannelSpec:
    """One Foxglove channel: topic, JSON Schema name and bytes; message encoding is always ``json``."""

    topic: str
    schema_name: str
    schema: bytes


def schema_name(message_type: type) -> str:
    return f"{SCHEMA_PACKAGE}.{message_type.__name__}"


def channel_specs(keys: Keys) -> list[ChannelSpec]:
    """Every key of the robot and the derived Foxglove channels, topics spelled as the keys (``lab/iiwa/robot/state``)."""
    specs = [ChannelSpec(f"{keys.prefix}/{key}", schema_name(t), message_schema(t)) for key, t in KEY_TYPES.items()]
    specs += [ChannelSpec(f"{keys.prefix}/{topic}", name, foxglove_schema(name)) for topic, name in DERIVED.items()]
    return specs


_LOG_LEVELS = {"info": 2, "warning": 3, "error": 4}


def log_entry(payload: bytes, stamp_ns: int) -> dict[str, Any] | None:
    """An ``events`` message as a ``foxglove.Log`` (for Foxglove's Log panel), or None when it does not decode."""
    try:
        event = decode(payload, Event)
    except InvalidMessage:
        return None
    where = f" [{event.key}]" if event.key else ""
    return {"timestamp": foxglove_time(stamp_ns), "level": _LOG_LEVELS[event.level],
            "message": f"{event.code}: {event.message}{where}", "name": event.source, "file": "", "line": 0}


class ArmView:
    """The derived Foxglove messages of one arm: frames, geometry and wrench arrows.

    ``on_input`` keeps the newest reference and commanded wrench (``controller/status``) and the newest
    estimated wrench (``ft/wrench``); ``on_state`` gives the messages for one robot state.
    """

    def __init__(self, model: mujoco.MjModel, *, geometry_period_ns: int = GEOMETRY_PERIOD_NS,
                 arrows: ArrowStyle | None = None) -> None:
        self.frames = ArmFrames(model)
        self.geometry = SceneGeometry(model)
        self.geometry_period_ns = geometry_period_ns
        self.arrows = arrows or ArrowStyle()
        self.reference_base: tuple[list[float], list[float]] | None = None
        self.wrench_commanded_base: list[float] | None = None
        self.wrench_estimated_base: list[float] | None = None
        self._geometry_sent_ns: int | None = None

    def on_input(self, relative_key: str, payload: bytes) -> bool:
        """Take a ``controller/status`` or ``ft/wrench``; False (and nothing kept) when it does not decode."""
        try:
            if relative_key == "controller/status":
                status = decode(payload, ControllerStatus)
                self.reference_base = (status.reference_base.position_m, status.reference_base.quat_wxyz)
                self.wrench_commanded_base = status.wrench_commanded_base
            elif relative_key == "ft/wrench":
                self.wrench_estimated_base = decode(payload, FtWrench).wrench_tool_base
            else:
                return False
        except InvalidMessage:
            return False
        return True

    def resend_geometry(self) -> None:
        """Send the geometry with the next state (a viewer subscribed to it)."""
        self._geometry_sent_ns = None

    def on_state(self, state: RobotState, stamp_ns: int) -> list[tuple[str, str, dict[str, Any]]]:
        """``(derived topic, schema name, message)`` for one state, stamped ``stamp_ns`` [ns since the epoch].

        The transforms and the wrench arrows every time; the geometry the first time and then every
        ``geometry_period_ns``. A state whose joint positions are not finite gives nothing.
        """
        if not np.all(np.isfinite(state.q_rad)):
            return []
        poses = self.frames.poses(state.q_rad)
        transforms = poses.transforms(stamp_ns, self.reference_base)
        tcp_base = poses.relative(BASE_FRAME, TCP_SITE)[1]  # the arrows start at the TCP
        out = [(TRANSFORMS_TOPIC, FRAME_TRANSFORMS_NAME, transforms),
               (WRENCH_TOPIC, SCENE_UPDATE_NAME, wrench_arrows(stamp_ns, tcp_base, self.wrench_commanded_base,
                                                               self.wrench_estimated_base, self.arrows))]
        if self._geometry_sent_ns is None or stamp_ns - self._geometry_sent_ns >= self.geometry_period_ns \
                or stamp_ns < self._geometry_sent_ns:
            out.append((GEOMETRY_TOPIC, SCENE_UPDATE_NAME, self.geometry.update(stamp_ns)))
            self._geometry_sent_ns = stamp_ns
        return out


encode_json = msgspec.json.Encoder().encode
"""The derived messages' JSON encoding (one encoder for the live view and the recorder)."""
