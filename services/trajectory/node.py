"""The trajectory generator's thin node: binds the core to the bus.

Reads ``robot/state`` and the inputs ``trajectory/{goal,cancel,overlay}`` (by put, or by a get carrying
the input, which replies with the goal id, warnings and planned duration, or the reason it was
rejected); writes ``controller/reference`` every step while a goal or overlay runs, and
``trajectory/status`` and ``events``. In lockstep it is a clock participant: it hands the reference
for step k+1 to the controller with a confirming get, then acknowledges k, so the controller always
has it before the state it acts on.
"""

from __future__ import annotations

import threading

from common.bus import Bus, serve_input
from common.codec import InvalidMessage, decode, encode
from common.config import StackConfig
from common.events import EventSink
from common.keys import Keys
from common.messages import PoseReference, RobotState, TickAck, TrajectoryCancel, TrajectoryGoal, TrajectoryOverlay
from common.robot_model import load_pinocchio
from services.controller.node import RESTART_GAP
from services.trajectory.core import SOURCE, Rejected, TrajectoryGenerator


class TrajectoryNode:
    def __init__(self, bus: Bus, config: StackConfig, *, pin_model=None) -> None:
        self.bus, self.config = bus, config
        self.keys = Keys(config.ns, config.robot)
        self.core = TrajectoryGenerator(pin_model or load_pinocchio(config.tool), config.trajectory)
        self.events = EventSink(bus, self.keys, SOURCE)
        self.lockstep = config.gateway.mode == "lockstep" and SOURCE in config.gateway.lockstep_participants
        self._lock = threading.Lock()
        self._last_seq = -1
        self._last_status = b""
        self.failures: list[str] = []
        self.inputs_received = 0
        """Inputs taken so far (and other sources' references), reported with each status, for a re-run."""
        self._put_reference = bus.publisher(self.keys.reference, control=True)
        self._put_status = bus.publisher(self.keys.trajectory_status, control=True)
        self._put_ack = bus.publisher(self.keys.clock_ack, control=True)
        self._inputs = {
            self.keys.trajectory_goal: TrajectoryGoal,
            self.keys.trajectory_cancel: TrajectoryCancel,
            self.keys.trajectory_overlay: TrajectoryOverlay,
        }
        for key in self._inputs:
            serve_input(bus, key, self._submit, self._no_input)
        bus.queryable(self.keys.key("trajectory", "config"), lambda k, p: encode(config.trajectory))
        bus.queryable(self.keys.trajectory_status, lambda k, p: self._last_status or b"null")
        bus.subscribe(self.keys.reference, self._on_reference)
        bus.subscribe(self.keys.state, self._on_state)
        bus.declare_token(self.keys.alive(SOURCE))

    # -- inputs ---------------------------------------------------------------------------------

    def _controller_reference(self) -> None:
        """Before a goal from idle: ask the controller where its reference is (it may have been moved directly)."""
        if self.core.busy:
            return
        for _, payload, ok in self.bus.get(self.keys.reference, timeout_s=2.0):
            if ok and payload not in (b"", b"null"):
                try:
                    reference = decode(payload, PoseReference)
                except InvalidMessage:
                    continue
                with self._lock:
                    self.core.set_reference(reference)
                return

    def _submit(self, key: str, payload: bytes) -> dict | str:
        """Decode, validate and queue an input; returns the reply, or the reason it was rejected."""
        goal_id = ""
        counted = False
        try:
            message = decode(payload, self._inputs[key])
            goal_id = getattr(message, "goal_id", "") or getattr(message, "overlay_id", "")
            if isinstance(message, TrajectoryGoal | TrajectoryOverlay):
                self._controller_reference()
            with self._lock:
                self.inputs_received += 1  # with the submit: a step sees both or neither
                counted = True
                input_id, warnings, duration = self.core.submit(message)
        except (InvalidMessage, Rejected) as exc:
            if not counted:
                with self._lock:
                    self.inputs_received += 1
            reason = f"{exc}; nothing was applied"
            self.events.emit("error", "rejected", reason, key=key)
            if key == self.keys.trajectory_goal:
                self._put_status(encode(self.core.reject_status(goal_id, reason, max(self._last_seq, 0))))
            return reason
        for warning in warnings:
            self.events.emit("warning", "goal_warning", warning, key=key, seq=message.seq)
        return {"accepted": True, "id": input_id, "warnings": warnings,
                "duration_s": None if duration is None else float(duration)}

    def _no_input(self, key: str) -> bytes:
        raise ValueError(f"{key} takes an input: send a {self._inputs[key].__name__} as the payload")

    def _on_reference(self, key: str, payload: bytes) -> None:
        """A reference from anyone else while a goal runs: theirs wins, this goal stops writing."""
        try:
            reference = decode(payload, PoseReference)
        except InvalidMessage:
            return  # the controller reports it
        if reference.source == SOURCE:
            return
        with self._lock:
            self.inputs_received += 1
            events = self.core.preempt(f"another source ({reference.source or 'unnamed'}) wrote {key}")
        for event in events:
            self.events.publish(event)

    # -- the step -------------------------------------------------------------------------------

    def _on_state(self, key: str, payload: bytes) -> None:
        state = self.events.decode(payload, RobotState, key)
        if state is None:
            return
        with self._lock:
            if self._last_seq >= 0 and state.seq + RESTART_GAP < self._last_seq:
                # The gateway restarted: plans timed on the old clock are void.
                for event in self.core.restart(f"robot step {state.seq} after {self._last_seq}: the gateway restarted"):
                    self.events.publish(event)
                self._last_seq = -1
            if state.seq <= self._last_seq:
                repeated = state.seq == self._last_seq
                out = None
            else:
                repeated = False
                out = self.core.step(state)
                if out.status is not None:
                    out.status.inputs_received = self.inputs_received
                self._last_seq = state.seq
        if out is not None:
            if out.reference is not None:
                body = encode(out.reference)
                if self.lockstep:
                    replies = self.bus.get(self.keys.reference, payload=body, timeout_s=5.0)
                    if not any(ok for _, _, ok in replies):
                        reason = replies[0][1].decode(errors="replace") if replies else "no reply from the controller"
                        self.failures.append(f"seq {state.seq}: {reason}")
                        self.events.emit("error", "reference_refused", reason, key=self.keys.reference, seq=state.seq)
                else:
                    self._put_reference(body)
            if out.status is not None:
                self._last_status = encode(out.status)
                self._put_status(self._last_status)
            for event in out.events:
                self.events.publish(event)
        if self.lockstep and (out is not None or repeated):
            self._put_ack(encode(TickAck(seq=state.seq, source=SOURCE)))
