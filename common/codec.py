"""JSON encoding of messages, with one typed decoder per type created once.

Decoding is where bytes enter the stack, so it is where types, lengths and finiteness are checked:
``decode`` raises ``InvalidMessage`` with a reason that names the field.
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
    path = _first_non_finite(message, "$")
    if path is not None:
        raise InvalidMessage(f"non-finite number at `{path}`")


def decode(payload: bytes | bytearray | memoryview, message_type: type[M]) -> M:
    """Decode JSON bytes to ``message_type``; reject malformed, mistyped, wrong-length or non-finite input."""
    try:
        message = _decoder(message_type).decode(payload)
    except msgspec.ValidationError as exc:
        raise InvalidMessage(f"invalid {message_type.__name__}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise InvalidMessage(f"malformed JSON for {message_type.__name__}: {exc}") from None
    check_finite(message)
    return message
