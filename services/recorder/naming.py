"""File names of recordings: ``<UTC start>_<session id>_<part>.mcap``, so a session's parts sort together.

Example: ``recordings/20250105T101502Z_iiwa-3fa2c1_000.mcap``; a split starts ``..._001.mcap``.
"""

from __future__ import annotations

import re
import secrets
import time
from pathlib import Path

_SESSION_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def new_session_id(robot: str) -> str:
    return f"{robot}-{secrets.token_hex(3)}"


def check_session_id(session_id: str) -> str:
    if not _SESSION_ID.match(session_id):
        raise ValueError(f"session id {session_id!r} is not valid: use 1-64 letters, digits, '_' or '-'")
    return session_id


def recording_path(directory: Path, started_unix_ns: int, session_id: str, part: int) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(started_unix_ns / 1e9))
    return directory / f"{stamp}_{session_id}_{part:03d}.mcap"
