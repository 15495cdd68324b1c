"""The force/torque estimator's thin node: binds the core to the bus.

Reads ``robot/state`` and ``ft/zero`` (put, or a get carrying the request, which confirms it);
writes ``ft/wrench`` every state and ``events``. The estimate runs inside the state callback, so states
are handled one by one, in order, with no thread hop. When the session lists ``ft_estimator`` among
``[gateway] lockstep_participants``, it acknowledges every state on ``clock/ack`` after publishing its
estimate, so a lockstep recording holds the estimate of every step.
"""

from __future__ import annotations

import threading

from common.bus import Bus, serve_input
from common.codec import InvalidMessage, decode, encode
from common.config import StackConfig
from common.events import EventSink
from common.keys import Keys
from common.messages import FtZero, RobotState, TickAck
from common.robot_model import load_pinocchio
from services.ft_estimator.core import SOURCE, FtEstimator, Rejected


class FtEstimatorNode:
    def __init__(self, bus: Bus, config: StackConfig, *, pin_model=None) -> None:
        self.keys = Keys(config.ns, config.robot)
        self.core = FtEstimator(pin_model or load_pinocchio(config.tool), config.ft)
        self.events = EventSink(bus, self.keys, SOURCE)
        self.ack = config.gateway.mode == "lockstep" and SOURCE in config.gateway.lockstep_participants
        self._lock = threading.Lock()
        self.steps = 0
        self.inputs_received = 0
        """Bias resets taken so far, reported with each estimate (where each took effect, for a re-run)."""
        self._put_wrench = bus.publisher(self.keys.ft_wrench, control=True)  # reliable: every step is recorded
        self._put_ack = bus.publisher(self.keys.clock_ack, control=True)
        # A get with or without a request zeroes; the reply confirms it is queued (or says why not).
        serve_input(bus, self.keys.ft_zero, self._submit)
        bus.queryable(self.keys.key("ft", "config"), lambda k, p: encode(config.ft))
        bus.subscribe(self.keys.state, self._on_state)
        bus.declare_token(self.keys.alive(SOURCE))

    def _submit(self, key: str, payload: bytes) -> dict | str:
        """Decode, validate and queue a bias reset; returns the reply with its warnings, or the reason it was rejected."""
        counted = False
        try:
            request = decode(payload, FtZero) if payload else FtZero()
            with self._lock:
                self.inputs_received += 1  # with the submit: a step sees both or neither
                counted = True
                warnings = self.core.submit(request)
        except (InvalidMessage, Rejected) as exc:
            if not counted:
                with self._lock:
                    self.inputs_received += 1
            reason = f"{exc}; nothing was applied"
            self.events.emit("error", "rejected", reason, key=key)
            return reason
        for warning in warnings:
            self.events.emit("warning", "saturated" if "saturated" in warning else "ft_warning", warning, key=key,
                             seq=request.seq)
        return {"accepted": True, "warnings": warnings}

    def _on_state(self, key: str, payload: bytes) -> None:
        state = self.events.decode(payload, RobotState, key)
        if state is None:
            return
        try:
            with self._lock:
                result = self.core.step(state)
                result.wrench.inputs_received = self.inputs_received
                self.steps += 1
        except Exception as exc:  # noqa: BLE001 - an estimator fault must never take the process down
            self.events.emit("error", "ft_step_failed", f"{type(exc).__name__}: {exc}; estimator restarted",
                             key=key, seq=state.seq, stamp_ns=state.stamp_ns)
            with self._lock:
                self.core.reset()
        else:
            self._put_wrench(encode(result.wrench))
            for event in result.events:
                self.events.publish(event)
        if self.ack:  # also after a failed step: the lockstep session must go on
            self._put_ack(encode(TickAck(seq=state.seq, stamp_ns=state.stamp_ns, source=SOURCE)))
