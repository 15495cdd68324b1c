"""Derived channels for Foxglove's 3D panel, written into recordings by the same code as the live view.

From ``robot/state`` (decimated to ``transforms_rate_hz``) the live view's core (``services.foxglove.core``)
gives the arm's frame transforms (``foxglove/transforms``: ``base -> link1 ... -> link7 -> flange -> tool
-> tcp`` and ``reference`` under ``base``, from the session's own model), the wrench arrows
(``foxglove/wrench``: the commanded wrench of ``controller/status`` and the estimate of ``ft/wrench``) and,
once a second, the geometry (``foxglove/arm``: the MJCF's geoms at their real sizes, locked to the arm's
frames, with the table or block of the session's scene); every event also becomes a ``foxglove.Log`` line
(``foxglove/log``). A file opened in Foxglove shows the same arm, on
the same topics, as the live view.

Foxglove looks transforms up by their ``timestamp`` on its playback clock, which runs on log time, so every
derived message is stamped with the log (arrival) time of the state it comes from.
"""

from __future__ import annotations

import msgspec

from common.codec import InvalidMessage, decode
from common.config import ToolConfig
from common.messages import RobotState
from common.robot_model import SimOptions, load_mujoco
from services.foxglove.core import GEOMETRY_TOPIC, LOG_TOPIC, TRANSFORMS_TOPIC, WRENCH_TOPIC, ArmView, encode_json, log_entry
from services.recorder.schemas import LOG_NAME

SCENE_TOPIC = GEOMETRY_TOPIC
ARM_INPUTS = ("robot/state", "controller/status", "ft/wrench", "events")
"""The keys (relative, canonical) whose messages feed the derived channels."""
__all__ = ["ARM_INPUTS", "LOG_TOPIC", "SCENE_TOPIC", "TRANSFORMS_TOPIC", "WRENCH_TOPIC", "ArmScene"]


class ArmScene:
    """The live view's ``ArmView`` on the recorded session's model, decimated to ``rate_hz``."""

    def __init__(self, tool: ToolConfig, control_rate_hz: float, rate_hz: float, scene: str = "table") -> None:
        self.every = max(1, round(control_rate_hz / rate_hz))
        self.view = ArmView(load_mujoco(tool, SimOptions(scene=scene)))

    def wants(self, seq: int, canonical_key: str = "robot/state") -> bool:
        """Every event (each is a line of the log); states and their inputs at the decimated rate."""
        return canonical_key == "events" or seq % self.every == 0

    def on_input(self, canonical_key: str, payload: bytes, log_time_ns: int) -> list[tuple[str, str, bytes]]:
        """``(topic suffix, schema name, payload)`` of the derived messages one recorded message gives (often none).

        Undecodable messages give nothing: the recorder keeps them as they came, on their own channel.
        """
        if canonical_key == "events":
            entry = log_entry(payload, log_time_ns)
            return [] if entry is None else [(LOG_TOPIC, LOG_NAME, encode_json(entry))]
        if canonical_key != "robot/state":
            self.view.on_input(canonical_key, payload)
            return []
        try:
            state = decode(payload, RobotState)
        except (InvalidMessage, msgspec.ValidationError):
            return []
        return [(topic, schema, encode_json(message)) for topic, schema, message in self.view.on_state(state, log_time_ns)]

    def new_file(self) -> None:
        """A new file starts: its first state carries the geometry again."""
        self.view.resend_geometry()
