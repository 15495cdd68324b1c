"""The bus interface every node is written against."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

Callback = Callable[[str, bytes], None]
QueryHandler = Callable[[str, bytes | None], bytes]
Publisher = Callable[[bytes], None]


Submit = Callable[[str, bytes], "str | dict"]


class BusError(RuntimeError):
    """The bus could not be opened or used (for example: the router is unreachable)."""


def key_matches(expr: str, key: str) -> bool:
    """Zenoh-style match of a concrete ``key`` against ``expr`` with ``*`` (one chunk) and ``**`` (any)."""
    return _match(expr.split("/"), key.split("/"))


def _match(e: list[str], k: list[str]) -> bool:
    if not e:
        return not k
    if e[0] == "**":
        return any(_match(e[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    if e[0] == "*" or e[0] == k[0]:
        return _match(e[1:], k[1:])
    return False


class Bus(ABC):
    """Publish, subscribe, query and liveliness on key expressions; payloads are bytes (JSON)."""

    @abstractmethod
    def publisher(self, key: str, *, control: bool = False) -> Publisher:
        """Declare a publisher once. ``control`` keys are reliable, express and never dropped."""

    @abstractmethod
    def subscribe(self, key_expr: str, callback: Callback, *, latest_only: bool = False) -> None:
        """Call ``callback(key, payload)`` for every sample; keep callbacks short.

        ``latest_only``: while the callback is behind, a newer sample replaces the one still waiting (keep-last-one),
        so a consumer slower than its producer works on the newest sample instead of falling ever further behind.
        A bus that delivers synchronously is never behind and delivers every sample."""

    @abstractmethod
    def queryable(self, key: str, handler: QueryHandler) -> None:
        """Answer gets on ``key`` with ``handler(key, payload_or_None) -> reply bytes``.

        A handler that raises ``ValueError`` answers with an error reply holding the message.
        """

    @abstractmethod
    def get(self, key_expr: str, payload: bytes | None = None, timeout_s: float = 2.0) -> list[tuple[str, bytes, bool]]:
        """Query; returns ``(key, payload, ok)`` for every reply."""

    @abstractmethod
    def declare_token(self, key: str) -> None:
        """Declare a liveliness token that lives as long as the bus."""

    @abstractmethod
    def alive(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens currently matching ``key_expr``."""

    @abstractmethod
    def close(self) -> None:
        """Undeclare everything and close; safe to call twice."""

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve_input(bus: Bus, key: str, submit: Submit, read: Callable[[str], bytes] | None = None) -> None:
    """Take an input on ``key`` by put, or by a get that carries it and waits for the answer.

    ``submit(key, payload)`` validates and queues the input; it returns the reason it was rejected (a string)
    or the reply (a dict). A put's answer is dropped (``submit`` reports rejections on ``events``); a get's is
    its JSON reply, or an error reply with the reason. A get without a payload returns ``read(key)`` when
    ``read`` is given, else submits the empty payload.
    """
    from common.codec import encode

    def on_query(k: str, payload: bytes | None) -> bytes:
        if not payload and read is not None:
            return read(k)
        result = submit(k, payload or b"")
        if isinstance(result, str):
            raise ValueError(result)
        return encode(result)

    bus.subscribe(key, submit)
    bus.queryable(key, on_query)
