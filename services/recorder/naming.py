"""File names of recordings: ``<UTC start>_<session id>_<part>.mcap``, so a session's parts sort together.

Example: ``recordings/20250105T101502Z_iiwa-3fa2c1_000.mcap``; a split starts ``..._001.mcap``.
"""

from __future__ import annotations

import calendar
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


_FILE = re.compile(r"^(?P<stamp>\d{8}T\d{6}Z)_(?P<session>[A-Za-z0-9_\-]{1,64})_(?P<part>\d{3,})\.mcap$")


def last_part(directory: Path, session_id: str) -> tuple[int, int] | None:
    """``(session start in unix ns, highest part)`` of the files of ``session_id`` already in ``directory``, or None:
    a recorder restarted with the same session id goes on with the next part instead of starting over."""
    found = []
    for path in directory.glob(f"*_{session_id}_*.mcap"):
        match = _FILE.match(path.name)
        if match and match["session"] == session_id:
            started = time.strptime(match["stamp"], "%Y%m%dT%H%M%SZ")
            found.append((int(calendar.timegm(started)) * 1_000_000_000, int(match["part"])))
    return (min(f[0] for f in found), max(f[1] for f in found)) if found else None
