"""Re-run adapter of the controller: its core fed as ``ControllerNode`` feeds it, without a bus.

Inputs: ``robot/state`` and ``controller/{config,reference,wrench}`` (puts and confirming gets alike).
Outputs, in the node's order: ``robot/command``, ``controller/status``, then the core's events; a rejected
or saturated input gives the node's ``rejected`` / ``saturated`` event. A repeated state gets the previous
command again, as the node does. Each input goes in before the state the live controller took it at
(``rerun_inputs``), and only the states it answered are answered. ``tick_compute_us`` (wall time of the
law) stays 0: it is the one field that is not deterministic, and ``impctl diff`` ignores it by default.
"""

from __future__ import annotations

from common.codec import InvalidMessage, decode, encode
from common.config import StackConfig
from common.keys import Keys
from common.messages import ControllerConfig, Event, PoseReference, RobotState, WrenchCommand
from common.robot_model import load_pinocchio
from services.controller.core import SOURCE, ImpedanceController, Rejected
from services.playback.rerun_inputs import InputPlacement

_INPUTS = {"controller/config": ControllerConfig, "controller/reference": PoseReference, "controller/wrench": WrenchCommand}


class Adapter:
    service = "controller"
    input_keys = frozenset({"robot/state", *_INPUTS})
    required_keys = frozenset({"robot/state"})

    def __init__(self, config: StackConfig, pin_model=None) -> None:
        self.keys = Keys(config.ns, config.robot)
        self.core = ImpedanceController(pin_model or load_pinocchio(config.tool), config.controller)
        self._last_seq = -1
        self._last_command: bytes | None = None
        self.placement: InputPlacement | None = None

    def prepare(self, recording) -> None:
        self.placement = InputPlacement(recording, source=SOURCE, count_key="controller/status",
                                        answer_keys=("controller/status",), is_input=lambda key, payload, via: key in _INPUTS)

    def finish(self) -> list[tuple[str, bytes]]:
        rest = self.placement.rest() if self.placement else []
        return [out for key, payload, _ in rest for out in self._submit(key, payload)]

    def is_output(self, canonical_key: str, source: str) -> bool:
        return canonical_key in ("robot/command", "controller/status") or (canonical_key == "events" and source == SOURCE)

    def _event(self, level: str, code: str, message: str, key: str, seq: int = 0) -> tuple[str, bytes]:
        return "events", encode(Event(level=level, code=code, key=key, message=message, seq=seq, source=SOURCE))

    def feed(self, canonical_key: str, payload: bytes, via: str = "put") -> list[tuple[str, bytes]]:
        del via  # puts and confirming gets act alike here
        if canonical_key == "robot/state":
            return self._on_state(payload)
        if self.placement is not None and self.placement.active:
            return []  # submitted before the state the live controller took it at
        return self._submit(canonical_key, payload)

    def _submit(self, canonical_key: str, payload: bytes) -> list[tuple[str, bytes]]:
        key = f"{self.keys.prefix}/{canonical_key}"
        try:
            message = decode(payload, _INPUTS[canonical_key])
            warnings = self.core.submit(message)
        except (InvalidMessage, Rejected) as exc:
            return [self._event("error", "rejected", f"{exc}; nothing was applied", key)]
        return [self._event("warning", "saturated", w, key, message.seq) for w in warnings]

    def _on_state(self, payload: bytes) -> list[tuple[str, bytes]]:
        try:
            state = decode(payload, RobotState)
        except InvalidMessage as exc:
            return [self._event("error", "rejected", str(exc), self.keys.state)]
        out: list[tuple[str, bytes]] = []
        if self.placement is not None:
            if not self.placement.answers(state.seq):
                return []
            for key, body, _ in self.placement.due(state.seq):
                out += self._submit(key, body)
        if state.seq <= self._last_seq and self._last_command is not None:
            return out + ([("robot/command", self._last_command)] if state.seq == self._last_seq else [])
        result = self.core.step(state)
        if self.placement is not None and self.placement.active:
            result.status.inputs_received = self.placement.submitted
        self._last_seq = state.seq
        self._last_command = encode(result.command)
        out += [("robot/command", self._last_command), ("controller/status", encode(result.status))]
        out += [("events", encode(event)) for event in result.events]
        return out
