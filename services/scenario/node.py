"""The scripted session as a lockstep participant, or, anchored, beside a clock that already runs.

On state k it sends the inputs scheduled for k, waiting for the controller's confirmation of each
(a get with the input as payload), then acknowledges k on ``clock/ack``. The gateway steps only after
that ack, so every input is queued before the state it acts on: runs are bit-for-bit repeatable.

``anchor`` (realtime, or the robot through FRI): the clock has been running since the stack started, so the
script's step 0 is put ``anchor`` steps after the first state this node sees with the robot under control (not
held: through FRI, once commanding is active and the start guard is over); every input is re-stamped with its
step there, and the origin is announced once on ``events`` (``scenario_origin``, ``seq`` = the origin) so that a
recording says where its session begins. Inputs whose state never arrived (a state lost on the way)
go with the next state that does, never not at all.
"""

from __future__ import annotations

import msgspec

from common.bus import Bus
from common.codec import InvalidMessage, decode, encode
from common.events import EventSink
from common.keys import Keys
from common.messages import RobotState, TickAck
from services.scenario.core import CONFIRMED

SOURCE = "scenario"
ORIGIN_EVENT = "scenario_origin"


def anchored(script: dict[int, list[tuple[str, bytes]]], origin: int) -> dict[int, list[tuple[str, bytes]]]:
    """``script`` moved to start at step ``origin``: keys and each payload's ``seq`` shifted by it."""
    out: dict[int, list[tuple[str, bytes]]] = {}
    for seq, steps in script.items():
        moved = []
        for key, body in steps:
            payload = msgspec.json.decode(body)
            payload["seq"] = origin + seq
            moved.append((key, msgspec.json.encode(payload)))
        out[origin + seq] = moved
    return out


class ScenarioNode:
    def __init__(self, bus: Bus, keys: Keys, script: dict[int, list[tuple[str, bytes]]], *, ack: bool = True,
                 anchor: int | None = None) -> None:
        self.bus, self.keys, self.script, self.ack = bus, keys, script, ack
        self.anchor = anchor
        self.origin: int | None = None if anchor is not None else 0
        self.failures: list[str] = []
        self.last_seq = -1
        self._puts = {key: bus.publisher(f"{keys.prefix}/{key}", control=True)
                      for steps in script.values() for key, _ in steps}
        self._put_ack = bus.publisher(keys.clock_ack, control=True)
        self._events = EventSink(bus, keys, SOURCE) if anchor is not None else None
        bus.subscribe(keys.state, self._on_state)
        bus.declare_token(keys.alive(SOURCE))

    def _on_state(self, key: str, payload: bytes) -> None:
        try:
            state = decode(payload, RobotState)
        except InvalidMessage:
            return
        if self.origin is None:
            if state.holding:
                return  # not under control yet: the script waits
            self.origin = state.seq + self.anchor
            self.script = anchored(self.script, self.origin)
            self.last_seq = state.seq
            self._events.emit("info", ORIGIN_EVENT, f"the script's step 0 is step {self.origin}", seq=self.origin,
                              stamp_ns=state.stamp_ns)
        if state.seq > self.last_seq:
            # Lockstep states come one by one; on a clock a lost state must not lose the inputs scheduled for it.
            due = [s for s in self.script if self.last_seq < s <= state.seq] if self.anchor is not None \
                else [state.seq] if state.seq in self.script else []
            self.last_seq = state.seq
            for seq in sorted(due):
                self._send(seq)
        if self.ack:
            self._put_ack(encode(TickAck(seq=state.seq, source=SOURCE)))

    def _send(self, seq: int) -> None:
        for rel_key, body in self.script[seq]:
            if rel_key in CONFIRMED:
                replies = self.bus.get(f"{self.keys.prefix}/{rel_key}", payload=body, timeout_s=5.0)
                if not any(ok for _, _, ok in replies):
                    reason = replies[0][1].decode() if replies else "no reply"
                    self.failures.append(f"seq {seq} {rel_key}: {reason}")
                    if self._events is not None:  # a separate process: say it where the session recorder listens
                        self._events.emit("error", "scenario_input_refused", f"{rel_key} at step {seq}: {reason}",
                                          key=f"{self.keys.prefix}/{rel_key}", seq=seq)
            else:
                self._puts[rel_key](body)
