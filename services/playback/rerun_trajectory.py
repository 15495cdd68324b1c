"""Re-run adapter of the trajectory generator: its core fed as ``TrajectoryNode`` feeds it, without a bus.

Inputs: ``robot/state``, ``trajectory/{goal,cancel,overlay}`` (puts and confirming gets) and
``controller/reference``: puts from other sources preempt a running goal, as live. Outputs, in the node's
order: the reference for the next step (``controller/reference`` from ``trajectory``), ``trajectory/status``,
the core's events and, in lockstep, the generator's ``clock/ack``.

Live, the node asks the controller for its reference (a get without payload) before a goal from idle;
that answer is not in the recording, so it is rebuilt from what the controller was given: as the
controller answers, the newest ``controller/reference`` it accepted so far (queued or in force; its
validation included), else its bumpless start (its own forward kinematics of the first state). The
controller's confirmation of each reference is taken as given (it refuses only invalid ones).

Each goal, cancel, overlay and other source's reference goes in before the state the live generator
took it at (``rerun_inputs``), and only the states it answered are answered (in lockstep: those it
acknowledged; in realtime: from its first output to its last).
"""

from __future__ import annotations

import numpy as np

from common.codec import InvalidMessage, decode, encode
from common.config import StackConfig
from common.keys import Keys
from common.messages import Event, Pose, PoseReference, RobotState, TickAck, TrajectoryCancel, TrajectoryGoal, TrajectoryOverlay
from common.robot_model import load_pinocchio
from services.controller.core import Rejected as ControllerRejected
from services.controller.core import validate_reference
from services.controller.law import ImpedanceLaw
from services.playback.rerun_inputs import InputPlacement
from services.recorder.stats import read_header
from services.trajectory.core import SOURCE, Rejected, TrajectoryGenerator

_INPUTS = {"trajectory/goal": TrajectoryGoal, "trajectory/cancel": TrajectoryCancel, "trajectory/overlay": TrajectoryOverlay}


class _ControllerReference:
    """What the controller answers to a get on ``controller/reference``: the reference in force."""

    def __init__(self, pin_model) -> None:
        self.law = ImpedanceLaw(pin_model)
        self.current: PoseReference | None = None
        self.started = False

    def submit(self, payload: bytes) -> None:
        try:
            self.current = validate_reference(decode(payload, PoseReference), [])
        except (InvalidMessage, ControllerRejected):
            pass  # the controller rejected it too

    def on_state(self, state: RobotState) -> None:
        if not self.started:
            if self.current is None:
                position, quat = self.law.tcp_pose(np.asarray(state.q_rad, dtype=float))
                self.current = PoseReference(pose_base=Pose(position.tolist(), quat.tolist()), source="controller")
            self.started = True


class Adapter:
    service = "trajectory"
    input_keys = frozenset({"robot/state", "controller/reference", *_INPUTS})
    required_keys = frozenset({"robot/state"})

    def __init__(self, config: StackConfig, pin_model=None) -> None:
        pin_model = pin_model or load_pinocchio(config.tool)
        self.keys = Keys(config.ns, config.robot)
        self.core = TrajectoryGenerator(pin_model, config.trajectory)
        self.controller = _ControllerReference(pin_model)
        self.lockstep = config.gateway.mode == "lockstep" and SOURCE in config.gateway.lockstep_participants
        self._last_seq = -1
        self.placement: InputPlacement | None = None

    def prepare(self, recording) -> None:
        self.placement = InputPlacement(recording, source=SOURCE, count_key="trajectory/status",
                                        answer_keys=("trajectory/status", "controller/reference"),
                                        is_input=self._counted, every_step=False)
        # The live generator was a lockstep participant when it acknowledged states (the session config may
        # not say so: `impctl up` names the participants on the command line).
        self.lockstep = self.lockstep or self.placement.acks

    @staticmethod
    def _counted(canonical_key: str, payload: bytes, via: str) -> bool:
        """What the live node counts: goals, cancels, overlays; references other sources put."""
        if canonical_key in _INPUTS:
            return True
        header = read_header(payload)
        return canonical_key == "controller/reference" and via == "put" and (header is None or header.source != SOURCE)

    def finish(self) -> list[tuple[str, bytes]]:
        rest = self.placement.rest() if self.placement else []
        return [out for key, payload, via in rest for out in self._take(key, payload, via)]

    def _take(self, canonical_key: str, payload: bytes, via: str) -> list[tuple[str, bytes]]:
        if canonical_key == "controller/reference":
            return self._preempt(payload)
        return self._submit(canonical_key, payload)

    def is_output(self, canonical_key: str, source: str) -> bool:
        return source == SOURCE and canonical_key in ("controller/reference", "trajectory/status", "events", "clock/ack")

    def _event(self, level: str, code: str, message: str, key: str, seq: int = 0) -> tuple[str, bytes]:
        return "events", encode(Event(level=level, code=code, key=key, message=message, seq=seq, source=SOURCE))

    def feed(self, canonical_key: str, payload: bytes, via: str = "put") -> list[tuple[str, bytes]]:
        if canonical_key == "robot/state":
            return self._on_state(payload)
        if canonical_key == "controller/reference":
            header = read_header(payload)
            if header is not None and header.source == SOURCE:
                return []  # the generator's own output (left out of the new file)
            self.controller.submit(payload)
            if via != "put":
                return []  # the node subscribes to puts only: a confirmed reference does not preempt
            if self.placement is not None and self.placement.active:
                return []  # taken before the state the live generator took it at
            return self._preempt(payload)
        if self.placement is not None and self.placement.active:
            return []
        return self._submit(canonical_key, payload)

    def _preempt(self, payload: bytes) -> list[tuple[str, bytes]]:
        try:
            reference = decode(payload, PoseReference)
        except InvalidMessage:
            return []
        events = self.core.preempt(f"another source ({reference.source or 'unnamed'}) wrote {self.keys.reference}")
        return [("events", encode(e)) for e in events]

    def _submit(self, canonical_key: str, payload: bytes) -> list[tuple[str, bytes]]:
        key = f"{self.keys.prefix}/{canonical_key}"
        goal_id = ""
        try:
            message = decode(payload, _INPUTS[canonical_key])
            goal_id = getattr(message, "goal_id", "") or getattr(message, "overlay_id", "")
            if isinstance(message, TrajectoryGoal | TrajectoryOverlay) and not self.core.busy:
                current = self.controller.current
                if current is not None:  # as the node's get: the answer went through JSON
                    self.core.set_reference(decode(encode(current), PoseReference))
            _, warnings, _ = self.core.submit(message)
        except (InvalidMessage, Rejected) as exc:
            reason = f"{exc}; nothing was applied"
            out = [self._event("error", "rejected", reason, key)]
            if canonical_key == "trajectory/goal":
                out.append(("trajectory/status", encode(self.core.reject_status(goal_id, reason, max(self._last_seq, 0)))))
            return out
        return [self._event("warning", "goal_warning", w, key, message.seq) for w in warnings]

    def _on_state(self, payload: bytes) -> list[tuple[str, bytes]]:
        try:
            state = decode(payload, RobotState)
        except InvalidMessage as exc:
            return [self._event("error", "rejected", str(exc), self.keys.state)]
        out: list[tuple[str, bytes]] = []
        if self.placement is not None:
            if not self.placement.answers(state.seq):
                return []
            for key, body, via in self.placement.due(state.seq):
                out += self._take(key, body, via)
        self.controller.on_state(state)
        if state.seq <= self._last_seq:
            if self.lockstep and state.seq == self._last_seq:
                out.append(("clock/ack", encode(TickAck(seq=state.seq, source=SOURCE))))
            return out
        result = self.core.step(state)
        self._last_seq = state.seq
        if result.reference is not None:
            body = encode(result.reference)
            self.controller.submit(body)  # the controller takes it (by the confirming get in lockstep)
            out.append(("controller/reference", body))
        if result.status is not None:
            if self.placement is not None and self.placement.active:
                result.status.inputs_received = self.placement.submitted
            out.append(("trajectory/status", encode(result.status)))
        out += [("events", encode(event)) for event in result.events]
        if self.lockstep:
            out.append(("clock/ack", encode(TickAck(seq=state.seq, source=SOURCE))))
        return out
