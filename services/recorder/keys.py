"""How a recorded key relates to the stack's key table: relative key, message type, stream or not."""

from __future__ import annotations

from common.messages import Message
from common.registry import KEY_TYPES


def relative_key(key: str, prefix: str) -> str:
    """``lab/iiwa/robot/state`` -> ``robot/state`` for prefix ``lab/iiwa``; keys elsewhere stay whole."""
    return key[len(prefix) + 1:] if prefix and key.startswith(prefix + "/") else key


def canonical_key(relative: str) -> str | None:
    """The entry of the key table a key stands for: itself, or its last two or last chunk
    (``replay/lab/iiwa/robot/state`` is a ``robot/state``); None when none fits."""
    if relative in KEY_TYPES:
        return relative
    chunks = relative.split("/")
    for n in (2, 1):
        if len(chunks) > n and (tail := "/".join(chunks[-n:])) in KEY_TYPES:
            return tail
    return None


def message_type(relative: str) -> type[Message] | None:
    canonical = canonical_key(relative)
    return KEY_TYPES[canonical] if canonical is not None else None
