"""The scripted session as a lockstep participant.

On state k it sends the inputs scheduled for k, waiting for the controller's confirmation of each
(a get with the input as payload), then acknowledges k on ``clock/ack``. The gateway steps only after
that ack, so every input is queued before the state it acts on: runs are bit-for-bit repeatable.
"""

from __future__ import annotations

from common.bus import Bus
from common.codec import InvalidMessage, decode, encode
from common.keys import Keys
from common.messages import RobotState, TickAck
from services.scenario.core import CONFIRMED

SOURCE = "scenario"


class ScenarioNode:
    def __init__(self, bus: Bus, keys: Keys, script: dict[int, list[tuple[str, bytes]]], *, ack: bool = True) -> None:
        self.bus, self.keys, self.script, self.ack = bus, keys, script, ack
        self.failures: list[str] = []
        self.last_seq = -1
        self._puts = {key: bus.publisher(f"{keys.prefix}/{key}", control=True)
                      for steps in script.values() for key, _ in steps}
        self._put_ack = bus.publisher(keys.clock_ack, control=True)
        bus.subscribe(keys.state, self._on_state)
        bus.declare_token(keys.alive(SOURCE))

    def _on_state(self, key: str, payload: bytes) -> None:
        try:
            state = decode(payload, RobotState)
        except InvalidMessage:
            return
        if state.seq > self.last_seq:
            self.last_seq = state.seq
            for rel_key, body in self.script.get(state.seq, []):
                if rel_key in CONFIRMED:
                    replies = self.bus.get(f"{self.keys.prefix}/{rel_key}", payload=body, timeout_s=5.0)
                    if not any(ok for _, _, ok in replies):
                        reason = replies[0][1].decode() if replies else "no reply"
                        self.failures.append(f"seq {state.seq} {rel_key}: {reason}")
                else:
                    self._puts[rel_key](body)
        if self.ack:
            self._put_ack(encode(TickAck(seq=state.seq, source=SOURCE)))
