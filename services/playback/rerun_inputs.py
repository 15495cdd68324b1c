"""Where each recorded input took effect live, for the re-run adapters: ``InputPlacement``.

A recording holds when each input reached the recorder, not when the service took it, and the two differ
by up to a step (an unstamped ``impctl stiffness`` lands between two states at an arbitrary moment). So
each service reports, with every step it answers, how many inputs its node had received by then
(``inputs_received`` on ``controller/status``, ``trajectory/status``, ``ft/wrench``). Before a re-run core
takes state ``seq``, the adapter submits the recorded inputs, in recording order, until as many as the
live node had are in: each input goes in between the same two states as live, whether it was recorded
before or after them. States the live service did not answer (before it started, after it stopped) are
not answered either. Inputs left over at the end (after the live service's last step) are submitted
then, for their replies and events.

Recordings without the counts (older files) keep the former behaviour: inputs act where they were
recorded, every state is answered.
"""

from __future__ import annotations

from collections.abc import Callable

import msgspec

from services.playback.source import Recording
from services.recorder.stats import read_header


class _Counted(msgspec.Struct):
    seq: int = 0
    source: str = ""
    inputs_received: int | None = None


_decode_counted = msgspec.json.Decoder(_Counted).decode
ACK_KEY = "clock/ack"


class InputPlacement:
    """The live placement of one service's inputs, read from a recording before the re-run."""

    def __init__(self, recording: Recording, *, source: str, count_key: str, answer_keys: tuple[str, ...],
                 is_input: Callable[[str, bytes, str], bool], every_step: bool = True) -> None:
        """``count_key``: the service's output carrying ``inputs_received``; ``answer_keys``: its outputs that
        show it answered a state; ``every_step``: those come for every state it answered (else, as a trajectory
        generator's outputs in realtime, only for some: then every state from the first to the last counts);
        its lockstep acknowledgements (``clock/ack``), where the recording has them, are exact in any case.
        ``is_input(canonical_key, payload, via)``: a recorded message the live node took (and counted) as an
        input."""
        self.inputs: list[tuple[str, bytes, str]] = []
        self.counts: dict[int, int] = {}
        self.answered: set[int] = set()
        acked: set[int] = set()
        answer_keys = (*answer_keys, ACK_KEY)
        for channel, message in recording.messages():
            key = channel.canonical_key
            if channel.derived or key is None:
                continue
            if key == count_key or key in answer_keys:
                header = read_header(message.data)
                if header is None or header.source != source:
                    continue
                if key == ACK_KEY:
                    acked.add(header.seq)
                elif key in answer_keys:
                    self.answered.add(header.seq)
                if key == count_key:
                    try:
                        counted = _decode_counted(message.data)
                    except (msgspec.DecodeError, msgspec.ValidationError):
                        continue
                    if counted.inputs_received is not None:
                        self.counts[counted.seq] = counted.inputs_received
            elif is_input(key, message.data, channel.via):
                self.inputs.append((key, message.data, channel.via))
        self.active = bool(self.counts)
        """The recording has the counts: place by them (else: inputs act where they were recorded)."""
        self.acks = bool(acked)
        """The live service acknowledged states (a lockstep participant, whatever the session config says)."""
        if acked:
            self.answered |= acked
            every_step = True
        self.submitted = 0
        self._last_count = 0
        self._every_step = every_step
        self._span = (min(self.answered, default=0), max(self.answered, default=-1))

    def answers(self, seq: int) -> bool:
        """Whether the live service answered state ``seq`` (always, without counts)."""
        if not self.active:
            return True
        return seq in self.answered if self._every_step else self._span[0] <= seq <= self._span[1]

    def due(self, seq: int) -> list[tuple[str, bytes, str]]:
        """The recorded inputs to submit before state ``seq``: those the live node had by then and the re-run
        has not submitted yet. A step without a recorded count (no output that step) had no new input."""
        if not self.active:
            return []
        count = self.counts.get(seq, self._last_count)
        self._last_count = count
        take = self.inputs[self.submitted:max(count, self.submitted)]
        self.submitted += len(take)
        return take

    def rest(self) -> list[tuple[str, bytes, str]]:
        """The inputs never taken before a step (after the live service's last one): for their replies."""
        if not self.active:
            return []
        take = self.inputs[self.submitted:]
        self.submitted = len(self.inputs)
        return take
