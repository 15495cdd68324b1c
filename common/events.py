"""Emitting events: every rejection, warning and state change goes to ``<ns>/<robot>/events``."""

from __future__ import annotations

import logging
from typing import Literal, TypeVar

from common.bus import Bus
from common.codec import InvalidMessage, decode, encode
from common.keys import Keys
from common.messages import Event, Message

log = logging.getLogger("events")
M = TypeVar("M", bound=Message)


class EventSink:
    """Publishes ``Event`` messages for one source and mirrors them to the process log."""

    def __init__(self, bus: Bus, keys: Keys, source: str) -> None:
        self._put = bus.publisher(keys.events, control=True)
        self.source = source

    def emit(
        self,
        level: Literal["info", "warning", "error"],
        code: str,
        message: str,
        key: str = "",
        seq: int = 0,
        stamp_ns: int = 0,
    ) -> Event:
        event = Event(level=level, code=code, key=key, message=message, seq=seq, stamp_ns=stamp_ns, source=self.source)
        self.publish(event)
        return event

    def publish(self, event: Event) -> None:
        getattr(log, "error" if event.level == "error" else event.level)("%s %s: %s", event.code, event.key, event.message)
        self._put(encode(event))

    def decode(self, payload: bytes, message_type: type[M], key: str, consequence: str = "") -> M | None:
        """``payload`` as a ``message_type``, or None after a ``rejected`` error event naming what was wrong
        (and, when given, ``consequence``: what the node does about it)."""
        try:
            return decode(payload, message_type)
        except InvalidMessage as exc:
            self.emit("error", "rejected", f"{exc}; {consequence}" if consequence else str(exc), key=key)
            return None
