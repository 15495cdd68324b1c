"""Per-key counts and sequence-gap accounting of a recording, from the message headers.

Keys listed as streams carry one message per step and per source, so their ``seq`` should rise by one
each time: a jump is a gap (``missing`` counts the steps that never arrived), the same seq again is a
repeat (the lockstep gateway re-sends a state it waited too long on), a lower seq is out of order.
Other keys (inputs, events) are only counted: their ``seq`` is the step they refer to, not a counter.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import msgspec


class Header(msgspec.Struct):
    """The header every message starts with; other fields are skipped unread."""

    seq: int = 0
    stamp_ns: int = 0
    source: str = ""


_header_decoder = msgspec.json.Decoder(Header)


def read_header(payload: bytes) -> Header | None:
    """The payload's header, or None when it is not a JSON object with a valid header."""
    try:
        header = _header_decoder.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None
    return header if header.seq >= 0 and header.stamp_ns >= 0 else None


@dataclass
class SourceStream:
    """Sequence accounting of one (key, source) stream."""

    first_seq: int | None = None
    last_seq: int | None = None
    count: int = 0
    gaps: int = 0
    missing: int = 0
    repeats: int = 0
    out_of_order: int = 0

    def add(self, seq: int) -> int:
        """Account one seq; returns how many steps were missing just before it (0 when none)."""
        self.count += 1
        last = self.last_seq
        if last is None:
            self.first_seq = self.last_seq = seq
            return 0
        if seq == last + 1:
            self.last_seq = seq
            return 0
        if seq == last:
            self.repeats += 1
            return 0
        if seq < last:
            self.out_of_order += 1
            return 0
        self.gaps += 1
        self.missing += seq - last - 1
        self.last_seq = seq
        return seq - last - 1


@dataclass
class KeyStats:
    """Counts of one key, and its per-source streams when it is a stream key."""

    stream: bool
    count: int = 0
    undecodable: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    sources: dict[str, SourceStream] = field(default_factory=dict)

    def add(self, header: Header | None) -> int:
        self.count += 1
        if header is None:
            self.undecodable += 1
            return 0
        seq = header.seq
        if self.first_seq is None:
            self.first_seq = self.last_seq = seq
        elif seq > self.last_seq:  # the usual case first: one comparison per message
            self.last_seq = seq
        elif seq < self.first_seq:
            self.first_seq = seq
        if not self.stream:
            return 0
        stream = self.sources.get(header.source)
        if stream is None:
            stream = self.sources[header.source] = SourceStream()
        return stream.add(seq)

    @property
    def gaps(self) -> int:
        return sum(s.gaps for s in self.sources.values())

    @property
    def missing(self) -> int:
        return sum(s.missing for s in self.sources.values())

    @property
    def repeats(self) -> int:
        return sum(s.repeats for s in self.sources.values())

    @property
    def out_of_order(self) -> int:
        return sum(s.out_of_order for s in self.sources.values())

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"count": self.count, "first_seq": self.first_seq, "last_seq": self.last_seq,
                               "undecodable": self.undecodable, "stream": self.stream}
        if self.stream:
            out.update(gaps=self.gaps, missing=self.missing, repeats=self.repeats, out_of_order=self.out_of_order,
                       sources={name: vars(s).copy() for name, s in sorted(self.sources.items())})
        return out


class SessionStats:
    """``KeyStats`` for every relative key seen."""

    def __init__(self, stream_keys: list[str] | tuple[str, ...]) -> None:
        self.stream_keys = frozenset(stream_keys)
        self.keys: dict[str, KeyStats] = {}

    def add(self, relative_key: str, header: Header | None) -> int:
        stats = self.keys.get(relative_key)
        if stats is None:
            stats = self.keys[relative_key] = KeyStats(stream=relative_key in self.stream_keys)
        return stats.add(header)

    @property
    def messages(self) -> int:
        return sum(k.count for k in self.keys.values())

    @property
    def missing(self) -> int:
        return sum(k.missing for k in self.keys.values())

    @property
    def gaps(self) -> int:
        return sum(k.gaps for k in self.keys.values())

    def as_dict(self) -> dict[str, Any]:
        return {key: stats.as_dict() for key, stats in sorted(self.keys.items())}
