"""JSON encoding of messages, with one typed decoder per type created once.

Decoding is where bytes enter the stack, so it is where types, lengths and finiteness are checked:
``decode`` raises ``InvalidMessage`` with a reason that names the field.

Finiteness is checked where it is cheapest. JSON has no NaN or infinity; the only spellings of a
non-finite number a sender can produce are the non-standard literals (``NaN``, ``Infinity``, ``-Infinity``)
and numbers beyond the double range (``1e999``), and msgspec's decoder rejects all of them while it parses
(malformed JSON, or "Number out of range" with the field's path). That is probed once at import
(``JSON_DECODE_REJECTS_NON_FINITE``); only if a msgspec version ever accepted one does ``decode`` walk the
decoded message as well. ``check_finite`` on a message built in Python encodes it once (msgspec writes a
non-finite float as ``null``) and walks it only when the bytes hold a ``null``, to name the field.
"""

from __future__ import annotations

import math
from functools import cache
from typing import Any, TypeVar

import msgspec

from common.messages import Message

M = TypeVar("M", bound=Message)

_encoder = msgspec.json.Encoder()


class InvalidMessage(ValueError):
    """A payload that does not decode to its key's message type, or holds non-finite numbers."""


def encode(message: msgspec.Struct) -> bytes:
    """Encode a message to JSON bytes."""
    return _encoder.encode(message)


@cache
def _decoder(message_type: type) -> msgspec.json.Decoder:
    return msgspec.json.Decoder(message_type)


def _first_non_finite(value: Any, path: str) -> str | None:
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    if isinstance(value, list | tuple):
        for i, item in enumerate(value):
            found = _first_non_finite(item, f"{path}[{i}]")
            if found:
                return found
        return None
    if isinstance(value, msgspec.Struct):
        for name in value.__struct_fields__:
            found = _first_non_finite(getattr(value, name), f"{path}.{name}")
            if found:
                return found
    return None


def check_finite(message: msgspec.Struct) -> None:
    """Raise ``InvalidMessage`` naming the first NaN or infinite number in ``message``."""
    try:
        text = _encoder.encode(message)
    except (TypeError, msgspec.EncodeError):  # a value JSON cannot hold (a NumPy array): let the walk decide
        text = b"null"
    if b"null" not in text:
        return  # every float encoded as a number: all finite
    path = _first_non_finite(message, "$")
    if path is not None:
        raise InvalidMessage(f"non-finite number at `{path}`")


def _json_rejects_non_finite() -> bool:
    """Whether msgspec's JSON decoder refuses every spelling of a non-finite number (see the module text)."""
    decoder = msgspec.json.Decoder(list[float])
    for spelling in (b"[NaN]", b"[Infinity]", b"[-Infinity]", b"[1e999]", b"[-1e999]", b"[1" + b"0" * 400 + b"]"):
        try:
            values = decoder.decode(spelling)
        except (msgspec.ValidationError, msgspec.DecodeError):
            continue
        if not all(math.isfinite(v) for v in values):
            return False
    return True


JSON_DECODE_REJECTS_NON_FINITE = _json_rejects_non_finite()


def decode(payload: bytes | bytearray | memoryview, message_type: type[M]) -> M:
    """Decode JSON bytes to ``message_type``; reject malformed, mistyped, wrong-length or non-finite input."""
    try:
        message = _decoder(message_type).decode(payload)
    except msgspec.ValidationError as exc:
        raise InvalidMessage(f"invalid {message_type.__name__}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise InvalidMessage(f"malformed JSON for {message_type.__name__}: {exc}") from None
    if not JSON_DECODE_REJECTS_NON_FINITE:
        check_finite(message)
    return message
