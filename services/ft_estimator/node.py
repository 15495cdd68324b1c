"""The force/torque estimator's thin node: binds the core to the bus.

Reads ``robot/state`` and ``ft/zero`` (put, or a get carrying the request, which confirms it);
writes ``ft/wrench`` every state and ``events``. The estimate runs inside the state callback, so states
are handled one by one, in order, with no thread hop. When the session lists ``ft_estimator`` among
``[gateway] lockstep_participants``, it acknowledges every state on ``clock/ack`` after publishing its
estimate, so a lockstep recording holds the estimate of every step. Otherwise nothing waits for it: when it
is slower than the robot state it takes the newest state waiting (``ft_behind`` says how many it skipped),
so the estimate stays current instead of falling behind.
"""

from __future__ import annotations

import threading
import time

from common.bus import Bus, serve_input
from common.codec import InvalidMessage, decode, encode
from common.config import StackConfig
from common.events import EventSink
from common.keys import Keys
from common.messages import FtZero, RobotState, TickAck
from common.robot_model import load_pinocchio
from services.ft_estimator.core import SOURCE, FtEstimator, Rejected

#: At most one ``ft_behind`` warning in this many seconds [s].
SKIP_REPORT_S = 5.0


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
        # Outside the lockstep clock nothing waits for the estimate: a loaded machine would leave it ever further
        # behind the arm (5 000 states seen), so it works on the newest state and says when it skipped some.
        bus.subscribe(self.keys.state, self._on_state, latest_only=not self.ack)
        self.states_skipped = 0
        self._last_seq: int | None = None
        self._skip_reported_s: float | None = None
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
        self._note_skipped(state)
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

    def _note_skipped(self, state: RobotState) -> None:
        """Count the states the estimator fell behind on; one warning per ``SKIP_REPORT_S`` while it goes on."""
        last, self._last_seq = self._last_seq, state.seq
        if last is None or state.seq <= last + 1:  # in order, or a restarted gateway counting from 0 again
            return
        self.states_skipped += state.seq - last - 1
        now_s = time.monotonic()
        if self._skip_reported_s is None or now_s - self._skip_reported_s >= SKIP_REPORT_S:
            self._skip_reported_s = now_s
            self.events.emit("warning", "ft_behind", f"{state.seq - last - 1} robot states skipped before step "
                             f"{state.seq} ({self.states_skipped} so far): the estimator is slower than the robot "
                             "state and estimates from the newest", key=self.keys.state, seq=state.seq,
                             stamp_ns=state.stamp_ns)
