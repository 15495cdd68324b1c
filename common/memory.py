"""Handing freed heap memory back to the kernel.

glibc's malloc keeps what a process frees in its arenas (one per thread that allocated, up to eight per core)
and returns it to the kernel only from the top of each heap. A process whose queues swell for a moment and then
drain (the recorder behind a burst, zenoh's receive threads holding samples for it) keeps the high-water mark
resident for good: its RSS climbs in steps with every larger burst although nothing leaks. ``malloc_trim(0)``
releases the free pages of every arena (glibc >= 2.8, by ``madvise``), so the resident size follows the use.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable

_trim: Callable[[int], int] | None = None
_looked = False


def _malloc_trim() -> Callable[[int], int] | None:
    global _trim, _looked
    if not _looked:
        _looked = True
        name = ctypes.util.find_library("c")
        try:
            function = ctypes.CDLL(name).malloc_trim if name else None  # a CDLL call releases the GIL
        except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to trim this way
            function = None
        if function is not None:
            function.argtypes, function.restype = [ctypes.c_size_t], ctypes.c_int
        _trim = function
    return _trim


def release_free_memory() -> bool:
    """Return the heap's free pages to the kernel; True when some were released, False when none were or the C
    library has no ``malloc_trim``."""
    trim = _malloc_trim()
    return bool(trim(0)) if trim is not None else False
