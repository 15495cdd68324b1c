"""Keys of a recording as time series on the robot clock, for plots and rendered video.

Time is the robot's own: ``stamp_ns`` of each message, in seconds from the first robot state (from the
earliest stamp when the file has no robot state). A lockstep session runs faster than real time, so its
log times say little about the motion; its stamps are the simulated time. ``--start``/``--end`` select on
the same clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.playback.flatten import Columns, flatten
from services.playback.source import ChannelInfo, Recording, RecordingError

STATE_KEY = "robot/state"


@dataclass
class Series:
    """The messages of one key inside the time window, flattened to columns."""

    key: str
    """The key relative to the session prefix (``robot/state``)."""
    t_s: np.ndarray
    """Robot time of each message [s] from the recording's first robot state."""
    columns: Columns
    payloads: list[bytes]

    def __len__(self) -> int:
        return len(self.t_s)

    def numeric(self, path: str) -> np.ndarray | None:
        """The column of a numeric field, or ``None`` when no message has it."""
        column = self.columns.numeric.get(path)
        return None if column is None or not np.any(np.isfinite(column)) else column

    def vector(self, path: str, n: int) -> np.ndarray | None:
        """``path[0..n-1]`` as an ``(len, n)`` array, or ``None`` when the field is absent."""
        parts = [self.columns.numeric.get(f"{path}[{i}]") for i in range(n)]
        if any(p is None for p in parts):
            return None
        return np.stack(parts, axis=1)


def channel_of(recording: Recording, key: str) -> ChannelInfo | None:
    """The channel recording ``key`` (relative or canonical; the session's own key wins over a remapped copy)."""
    exact = [c for c in recording.channels.values() if not c.derived and c.relative_key == key]
    if exact:
        return exact[0]
    canonical = [c for c in recording.channels.values() if not c.derived and c.canonical_key == key]
    return canonical[0] if canonical else None


def check_window(start_s: float | None, end_s: float | None) -> None:
    if start_s is not None and end_s is not None and end_s <= start_s:
        raise RecordingError(f"time window {start_s:g}..{end_s:g} s is empty (--end must be after --start)")


def load_series(recording: Recording, keys: list[str], start_s: float | None = None,
                end_s: float | None = None) -> dict[str, Series]:
    """The series of every key in ``keys`` the file holds (keys it lacks are left out), inside the window.

    A message without a stamp (``stamp_ns`` 0, as events are sent) but with a ``seq`` gets the robot time of
    the robot state of that seq, so an event shows where it happened; one with neither (a put from the zenoh
    command line) gets the robot time of the states that arrived around it."""
    check_window(start_s, end_s)
    channels = {key: c for key in dict.fromkeys([*keys, STATE_KEY]) if (c := channel_of(recording, key)) is not None}
    if not channels:
        return {}
    recording.check_schemas([c.relative_key for c in channels.values()])
    by_id = {c.id: key for key, c in channels.items()}
    payloads: dict[str, list[bytes]] = {key: [] for key in channels}
    log_ns: dict[str, list[int]] = {key: [] for key in channels}
    for channel_id, log_time, _, data in recording.raw_messages(by_id):
        payloads[by_id[channel_id]].append(data)
        log_ns[by_id[channel_id]].append(log_time)
    flat = {key: flatten(p) for key, p in payloads.items()}
    stamps = {key: _column(c, "stamp_ns") for key, c in flat.items()}
    seqs = {key: _column(c, "seq") for key, c in flat.items()}
    state_seq = state_stamp = state_log = None
    if STATE_KEY in flat:
        good = np.isfinite(stamps[STATE_KEY]) & np.isfinite(seqs[STATE_KEY])
        order = np.argsort(seqs[STATE_KEY][good], kind="stable")
        state_seq, state_stamp = seqs[STATE_KEY][good][order], stamps[STATE_KEY][good][order]
        state_log = np.asarray(log_ns[STATE_KEY], dtype=np.float64)[good][order]
    if state_stamp is not None and len(state_stamp):
        origin = float(state_stamp[0])
    else:
        known = [v[np.isfinite(v) & (v > 0)] for v in stamps.values()]
        known = [v for v in known if len(v)]
        origin = float(min(v.min() for v in known)) if known else 0.0
    out: dict[str, Series] = {}
    for key in keys:
        if key not in flat:
            continue
        columns, stamp, seq = flat[key], stamps[key].copy(), seqs[key]
        if state_seq is not None and len(state_seq):
            unstamped = ~(stamp > 0) & np.isfinite(seq) & (seq >= state_seq[0]) & (seq <= state_seq[-1])
            stamp[unstamped] = np.interp(seq[unstamped], state_seq, state_stamp)
            # No header at all (a put from the zenoh command line): its arrival time, mapped onto the robot clock.
            bare = ~np.isfinite(seq) & ~(stamp > 0)
            if np.any(bare) and np.all(np.diff(state_log) >= 0):
                stamp[bare] = np.interp(np.asarray(log_ns[key], dtype=np.float64)[bare], state_log, state_stamp)
        since_ns = stamp - origin  # whole nanoseconds, exact in float64: the window compares them, not seconds
        t = since_ns * 1e-9
        keep = np.isfinite(t)
        if start_s is not None:
            keep &= since_ns >= round(start_s * 1e9)
        if end_s is not None:
            keep &= since_ns <= round(end_s * 1e9)
        if not np.any(keep):
            continue
        index = np.flatnonzero(keep)
        order = index[np.argsort(t[index], kind="stable")]
        sub = Columns(n=len(order), numeric={p: v[order] for p, v in columns.numeric.items()},
                      exact={p: v[order] for p, v in columns.exact.items()})
        out[key] = Series(key, t[order], sub, [payloads[key][i] for i in order.tolist()])
    return out


def _column(columns: Columns, path: str) -> np.ndarray:
    column = columns.numeric.get(path)
    return np.full(columns.n, np.nan) if column is None else column
