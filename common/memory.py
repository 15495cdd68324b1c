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


def _libc_function(name: str):
    """``name`` from the C library, or None where it has none (musl, macOS: not glibc). A CDLL call releases the GIL."""
    library = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(library), name) if library else None
    except (OSError, AttributeError):
        return None


def _malloc_trim() -> Callable[[int], int] | None:
    global _trim, _looked
    if not _looked:
        _looked = True
        function = _libc_function("malloc_trim")
        if function is not None:
            function.argtypes, function.restype = [ctypes.c_size_t], ctypes.c_int
        _trim = function
    return _trim


def release_free_memory() -> bool:
    """Return the heap's free pages to the kernel; True when some were released, False when none were or the C
    library has no ``malloc_trim``."""
    trim = _malloc_trim()
    return bool(trim(0)) if trim is not None else False


M_ARENA_MAX = -8
"""glibc's ``mallopt`` parameter for the most arenas malloc keeps (malloc.h)."""


def limit_arenas(count: int) -> bool:
    """Let glibc keep at most ``count`` malloc arenas (call before threads start); True when it took the setting.

    Each thread that allocates gets an arena of its own, up to eight per core, and memory one thread frees stays in
    that arena's holes: a process whose receive threads, pump threads and writer pass every message along keeps a
    high-water mark in each. Fewer arenas share their free space."""
    mallopt = _libc_function("mallopt")
    if mallopt is None:
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_ARENA_MAX, count))
