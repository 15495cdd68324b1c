"""Re-run adapter of the force/torque estimator: its core fed as ``FtEstimatorNode`` feeds it, without a bus.

Inputs: ``robot/state`` and ``ft/zero`` (puts and confirming gets alike). Outputs, in the node's order:
``ft/wrench`` then the core's events for each state, and the estimator's ``clock/ack`` when the session
had it as a lockstep participant; a rejected or warned bias reset gives the node's event. A step that
raises gives the node's ``ft_step_failed`` event and a reset core, as live. Each bias reset goes in before
the state the live estimator took it at (``rerun_inputs``), and only the states it answered are answered.
"""

from __future__ import annotations

from common.codec import InvalidMessage, decode, encode
from common.config import StackConfig
from common.keys import Keys
from common.messages import Event, FtZero, RobotState, TickAck
from common.robot_model import load_pinocchio
from services.ft_estimator.core import SOURCE, FtEstimator, Rejected
from services.playback.rerun_inputs import InputPlacement


class Adapter:
    service = "ft_estimator"
    input_keys = frozenset({"robot/state", "ft/zero"})
    required_keys = frozenset({"robot/state"})

    def __init__(self, config: StackConfig, pin_model=None) -> None:
        self.keys = Keys(config.ns, config.robot)
        self.core = FtEstimator(pin_model or load_pinocchio(config.tool), config.ft)
        self.ack = config.gateway.mode == "lockstep" and SOURCE in config.gateway.lockstep_participants
        self.placement: InputPlacement | None = None

    def prepare(self, recording) -> None:
        self.placement = InputPlacement(recording, source=SOURCE, count_key="ft/wrench", answer_keys=("ft/wrench",),
                                        is_input=lambda key, payload, via: key == "ft/zero")
        self.ack = self.ack or self.placement.acks  # a lockstep participant (`impctl up` names them on its command line)

    def finish(self) -> list[tuple[str, bytes]]:
        rest = self.placement.rest() if self.placement else []
        return [out for _, payload, _ in rest for out in self._zero(payload)]

    def is_output(self, canonical_key: str, source: str) -> bool:
        return canonical_key == "ft/wrench" or (canonical_key in ("events", "clock/ack") and source == SOURCE)

    def _event(self, level: str, code: str, message: str, key: str, seq: int = 0, stamp_ns: int = 0) -> tuple[str, bytes]:
        return "events", encode(Event(level=level, code=code, key=key, message=message, seq=seq, stamp_ns=stamp_ns,
                                      source=SOURCE))

    def feed(self, canonical_key: str, payload: bytes, via: str = "put") -> list[tuple[str, bytes]]:
        del via  # puts and confirming gets act alike here
        if canonical_key == "ft/zero":
            if self.placement is not None and self.placement.active:
                return []  # submitted before the state the live estimator took it at
            return self._zero(payload)
        try:
            state = decode(payload, RobotState)
        except InvalidMessage as exc:
            return [self._event("error", "rejected", str(exc), self.keys.state)]
        out: list[tuple[str, bytes]] = []
        if self.placement is not None:
            if not self.placement.answers(state.seq):
                return []
            for _, body, _ in self.placement.due(state.seq):
                out += self._zero(body)
        try:
            result = self.core.step(state)
        except Exception as exc:  # noqa: BLE001 - as the node: a failing step restarts the estimator
            out.append(self._event("error", "ft_step_failed", f"{type(exc).__name__}: {exc}; estimator restarted",
                                   self.keys.state, state.seq, state.stamp_ns))
            self.core.reset()
        else:
            if self.placement is not None and self.placement.active:
                result.wrench.inputs_received = self.placement.submitted
            out.append(("ft/wrench", encode(result.wrench)))
            out += [("events", encode(event)) for event in result.events]
        if self.ack:
            out.append(("clock/ack", encode(TickAck(seq=state.seq, stamp_ns=state.stamp_ns, source=SOURCE))))
        return out

    def _zero(self, payload: bytes) -> list[tuple[str, bytes]]:
        key = self.keys.ft_zero
        try:
            request = decode(payload, FtZero) if payload else FtZero()
            warnings = self.core.submit(request)
        except (InvalidMessage, Rejected) as exc:
            return [self._event("error", "rejected", f"{exc}; nothing was applied", key)]
        return [self._event("warning", "saturated" if "saturated" in w else "ft_warning", w, key, request.seq)
                for w in warnings]
