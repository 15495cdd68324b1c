"""Seeing the payloads of gets: confirmed inputs travel as a get carrying the input, not as a put.

The controller takes its inputs both ways, and scripted sessions and ``impctl`` use the confirming get,
so a recorder that only subscribed would miss them. On zenoh the recorder declares a queryable on the
session's keys that never replies: zenoh sends a get to every matching queryable (none is declared
complete), so the recorder sees the payload and the asker gets only the service's answer. The in-process
bus gets the same through ``TappedLocalBus``.
"""

from __future__ import annotations

from collections.abc import Callable

from common.bus import Bus, LocalBus

QueryTap = Callable[[str, bytes], None]


class TappedLocalBus(LocalBus):
    """The in-process bus, where gets carrying a payload are also shown to taps (before the queryables answer)."""

    def __init__(self) -> None:
        super().__init__()
        self._taps: list[tuple[str, QueryTap]] = []

    def tap_queries(self, key_expr: str, tap: QueryTap) -> None:
        self._taps.append((key_expr, tap))

    def get(self, key_expr: str, payload: bytes | None = None, timeout_s: float = 2.0) -> list[tuple[str, bytes, bool]]:
        if payload:
            from common.bus import key_matches

            for expr, tap in list(self._taps):
                if key_matches(expr, key_expr):
                    tap(key_expr, payload)
        return super().get(key_expr, payload, timeout_s)

    def close(self) -> None:
        self._taps.clear()
        super().close()


def tap_queries(bus: Bus, key_expr: str, tap: QueryTap) -> Callable[[], None] | None:
    """Show ``tap(key, payload)`` every get with a payload on ``key_expr``.

    Returns what undeclares the tap, or None where the bus cannot tap (a plain ``LocalBus``)."""
    if isinstance(bus, TappedLocalBus):
        bus.tap_queries(key_expr, tap)
        return lambda: None
    session = getattr(bus, "session", None)
    if session is None:
        return None

    def on_query(query) -> None:
        # Never reply: dropping the query at the end of this callback sends zenoh's final answer at once.
        payload = query.payload
        if payload is not None:
            data = payload.to_bytes()
            if data:
                tap(str(query.key_expr), data)

    queryable = session.declare_queryable(key_expr, on_query)
    return queryable.undeclare
