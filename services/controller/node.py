"""The controller's thin node: binds the core to the bus.

Reads ``robot/state`` and the inputs ``controller/{config,reference,wrench}``; writes ``robot/command``,
``controller/status`` and ``events``; answers gets on ``controller/config`` with the effective values, and on
``controller/effective_config`` (read-only: any payload is ignored, so access control can let viewers read it).
The law runs inside the state callback: no thread hop between a state and its command.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import NamedTuple

from common.bus import Bus, serve_input
from common.codec import InvalidMessage, decode, encode
from common.config import StackConfig
from common.events import EventSink
from common.keys import Keys
from common.messages import (
    ControllerConfig,
    ControllerStatus,
    Event,
    JointTorqueCommand,
    PoseReference,
    RobotState,
    WrenchCommand,
)
from common.robot_model import load_pinocchio
from services.controller.core import SOURCE, ImpedanceController, Rejected

#: A state this many steps older than the newest one means a restarted clock, not a late datagram.
RESTART_GAP = 100


class StepOutcome(NamedTuple):
    """What one state's step gives: the command, the status (None for a repeated state, answered with the same
    command again) and the events."""

    command: JointTorqueCommand
    status: ControllerStatus | None
    events: Sequence[Event]


class ControllerNode:
    def __init__(self, bus: Bus, config: StackConfig, *, pin_model=None) -> None:
        self.keys = Keys(config.ns, config.robot)
        self.core = ImpedanceController(pin_model or load_pinocchio(config.tool), config.controller)
        self.events = EventSink(bus, self.keys, SOURCE)
        self._lock = threading.Lock()
        self._last_seq = -1
        self._last_command: JointTorqueCommand | None = None
        self.steps = 0
        self.inputs_received = 0
        """Inputs taken so far, reported with each step (where each took effect, for a re-run)."""
        self._put_command = bus.publisher(self.keys.command, control=True)
        self._put_status = bus.publisher(self.keys.controller_status, control=True)
        self._inputs = {
            self.keys.controller_config: ControllerConfig,
            self.keys.reference: PoseReference,
            self.keys.wrench: WrenchCommand,
        }
        for key in self._inputs:
            # A get without payload reads the current value; with one it submits it and confirms (lockstep scripts
            # wait for that before they go on).
            serve_input(bus, key, self._submit, self._current)
        # Read-only twin of the config key: a payload here is never an update (nothing subscribes to this key either).
        bus.queryable(self.keys.controller_effective_config, lambda key, payload: self._current(self.keys.controller_config))
        bus.subscribe(self.keys.state, self._on_state)
        bus.declare_token(self.keys.alive(SOURCE))

    def _submit(self, key: str, payload: bytes) -> dict | str:
        """Decode, validate and queue an input; returns the reply with its warnings, or the reason it was rejected."""
        counted = False
        try:
            message = decode(payload, self._inputs[key])
            with self._lock:
                self.inputs_received += 1  # with the submit: a step sees both or neither
                counted = True
                warnings = self.core.submit(message)
        except (InvalidMessage, Rejected) as exc:
            if not counted:
                with self._lock:
                    self.inputs_received += 1
            reason = f"{exc}; nothing was applied"
            self.events.emit("error", "rejected", reason, key=key)
            return reason
        for warning in warnings:
            self.events.emit("warning", "saturated", warning, key=key, seq=message.seq)
        return {"accepted": True, "warnings": warnings}

    def _current(self, key: str) -> bytes:
        with self._lock:
            return encode(self.core.current(key.rsplit("/", 1)[-1]))

    def _on_state(self, key: str, payload: bytes) -> None:
        state = self.events.decode(payload, RobotState, key)
        if state is not None:
            self.on_state(state)

    def on_state(self, state: RobotState) -> None:
        """One robot state, decoded and checked already (``_on_state``): the step, then its messages."""
        outcome = self.step_state(state)
        if outcome is not None:
            self.publish(outcome)

    def step_state(self, state: RobotState) -> StepOutcome | None:
        """The step on one state, nothing published yet (``publish`` does that): the FRI reply path replies with
        the command before the status is encoded or anything is put. None: no answer (an older state)."""
        with self._lock:
            if self._last_command is not None and state.seq + RESTART_GAP < self._last_seq:
                # The step count went back: the gateway restarted. Start again, bumpless, at the measured pose.
                self.events.emit("warning", "clock_restarted", f"robot step {state.seq} after {self._last_seq}: the "
                                 "gateway restarted; bumpless start at the measured pose", seq=state.seq)
                self.core.restart()
                self._last_seq, self._last_command = -1, None
            if state.seq <= self._last_seq and self._last_command is not None:
                # A repeated state (the gateway re-sends when it waited too long): same answer again.
                return StepOutcome(self._last_command, None, ()) if state.seq == self._last_seq else None
            t0 = time.perf_counter_ns()
            result = self.core.step(state)
            result.status.tick_compute_us = (time.perf_counter_ns() - t0) * 1e-3
            result.status.inputs_received = self.inputs_received
            self._last_seq = state.seq
            self._last_command = result.command
            self.steps += 1
        return StepOutcome(result.command, result.status, result.events)

    def publish(self, outcome: StepOutcome) -> None:
        """Put a step's command, then its status and events."""
        self._put_command(encode(outcome.command))
        if outcome.status is not None:
            self._put_status(encode(outcome.status))
        for event in outcome.events:
            self.events.publish(event)
