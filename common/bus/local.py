"""In-process bus: synchronous delivery in subscription order, for composed cores and tests.

A ``put`` made while another is being delivered is queued and delivered after it, by the outermost
``put``: a chain of state -> command -> state runs as a loop, never as a recursion, and the order of
delivery is the order of publication.
"""

from __future__ import annotations

from collections import deque

from common.bus.base import Bus, Callback, Publisher, QueryHandler, key_matches


class LocalBus(Bus):
    """Every ``put`` calls the matching subscribers at once, in the order they subscribed."""

    def __init__(self) -> None:
        self._subscribers: list[tuple[str, Callback]] = []
        self._queryables: list[tuple[str, QueryHandler]] = []
        self._tokens: set[str] = set()
        self._queue: deque[tuple[str, bytes]] = deque()
        self._matching_cache: dict[str, list[Callback]] = {}
        self._answering_cache: dict[str, list[tuple[str, QueryHandler]]] = {}
        self._delivering = False
        self.closed = False

    def publisher(self, key: str, *, control: bool = False) -> Publisher:
        del control  # Delivery is synchronous and lossless here.

        def put(payload: bytes) -> None:
            self.put(key, payload)

        return put

    def put(self, key: str, payload: bytes) -> None:
        self._queue.append((key, payload))
        if self._delivering:
            return
        self._delivering = True
        try:
            while self._queue:
                k, p = self._queue.popleft()
                for callback in self._matching(k):
                    callback(k, p)
        finally:
            self._delivering = False

    def _matching(self, key: str) -> list[Callback]:
        """The subscribers of ``key`` in subscription order (matched once per key: a step puts the same keys)."""
        found = self._matching_cache.get(key)
        if found is None:
            found = self._matching_cache[key] = [cb for expr, cb in self._subscribers if key_matches(expr, key)]
        return found

    def subscribe(self, key_expr: str, callback: Callback, *, latest_only: bool = False) -> None:
        del latest_only  # delivery is synchronous: never behind
        self._subscribers.append((key_expr, callback))
        self._matching_cache = {}

    def queryable(self, key: str, handler: QueryHandler) -> None:
        self._queryables.append((key, handler))
        self._answering_cache = {}

    def _answering(self, key_expr: str) -> list[tuple[str, QueryHandler]]:
        """The queryables ``key_expr`` reaches, in declaration order (matched once: a lockstep step gets the same
        keys)."""
        found = self._answering_cache.get(key_expr)
        if found is None:
            found = self._answering_cache[key_expr] = [(k, h) for k, h in self._queryables if key_matches(key_expr, k)]
        return found

    def get(self, key_expr: str, payload: bytes | None = None, timeout_s: float = 2.0) -> list[tuple[str, bytes, bool]]:
        del timeout_s
        replies = []
        for key, handler in self._answering(key_expr):
            try:
                replies.append((key, handler(key, payload), True))
            except ValueError as exc:
                replies.append((key, str(exc).encode(), False))
        return replies

    def declare_token(self, key: str) -> None:
        self._tokens.add(key)

    def alive(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        return sorted(k for k in self._tokens if key_matches(key_expr, k))

    def close(self) -> None:
        self._subscribers.clear()
        self._matching_cache = {}
        self._queryables.clear()
        self._answering_cache = {}
        self._tokens.clear()
        self.closed = True
