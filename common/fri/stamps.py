"""Kernel receive timestamps of UDP datagrams (``SO_TIMESTAMPNS``), on both ends of the FRI link.

The moment the kernel took a datagram in, not the moment a Python thread got round to it: a thread waiting
for the interpreter (another thread holding it) would otherwise count its own wait as the sender's lateness.
Stamps are on the ``time.time_ns()`` clock (``CLOCK_REALTIME``).
"""

from __future__ import annotations

import socket
import struct
import time

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
ANCILLARY_BYTES = socket.CMSG_SPACE(16)
"""The ``ancbufsize`` for ``recvmsg`` that holds one timestamp."""


def enable(sock: socket.socket) -> bool:
    """Ask the kernel to stamp every datagram ``sock`` receives; False where it cannot."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        return True
    except OSError:
        return False


def arrival_ns(ancillary: list[tuple[int, int, bytes]]) -> int:
    """The kernel's receive time from ``recvmsg``'s ancillary data, or now where it carries none."""
    for level, kind, raw in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(raw) >= 16:
            sec, nsec = struct.unpack("qq", raw[:16])
            return sec * 1_000_000_000 + nsec
    return time.time_ns()
