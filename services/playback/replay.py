"""``impctl replay``: a recording published back onto the bus, with its original timing or at a rate.

Timing: each message's send time is fixed in advance on an absolute schedule, ``t0 + (log_time -
log_time_first) / rate`` (plus the time spent paused), never "sleep the gap from now", so late messages
do not push the rest late. The replayer sleeps until shortly before the deadline, then spins the last
``spin_s`` (an idle core here takes 50-100 us to wake). Rate 0 sends as fast as the bus takes them.
The selected messages are read into memory before the clock starts, so reading and decompressing never
stall the schedule.

Selection and naming: a time window (seconds from the first message), key expressions to keep or drop
(zenoh syntax, matched against the full or the relative key), remaps ``FROM=TO`` of key prefixes, and a
prefix put in front of every key, so a replay can run beside a live robot. Every key is declared as a
reliable, blocking publisher, so nothing is dropped and order is kept per key and across keys.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.bus import Bus, key_matches
from services.playback.source import Recording, RecordingError

_FORBIDDEN = set("*$?#")
REPLAY_USER = "replay"
"""The user a replay publishes as on the secured router: it may put into the replay namespace only."""


@dataclass
class ReplayOptions:
    rate: float = 1.0
    """Speed factor on the recorded timing; 0 sends as fast as possible."""
    loops: int = 1
    """How many times to play the selection; 0 loops until stopped."""
    start_s: float | None = None
    end_s: float | None = None
    keys: list[str] = field(default_factory=list)
    exclude: list[str] = field(default_factory=list)
    remap: list[tuple[str, str]] = field(default_factory=list)
    prefix: str = ""
    queries: bool = True
    """Replay recorded get payloads (confirmed inputs) as puts on their key."""
    spin_s: float = 0.0005
    max_lag_s: float = 0.005
    """A message sent later than this moves the rest of the schedule on by its lateness (counted in the result),
    instead of sending the late ones back to back: the intervals stay as recorded, the total runs longer."""
    start_paused: bool = False


@dataclass
class ReplayResult:
    sent: int
    loops_done: int
    wall_s: float
    recorded_s: float
    """Log-time span of one pass over the selection."""
    keys: dict[str, str]
    """Recorded key -> key it was published on."""
    timing_error_us: dict[str, float] | None
    """Send time minus scheduled time (rate > 0): median, p99, max [us]."""
    stopped: bool
    reanchored: int = 0
    """Times a late message moved the rest of the schedule on."""

    @property
    def speed(self) -> float:
        """Recorded time replayed per wall second (x real time)."""
        return self.recorded_s * self.loops_done / self.wall_s if self.wall_s > 0 else float("inf")


def check_key(key: str, what: str) -> str:
    chunks = key.split("/")
    if not key or any(not c for c in chunks) or any(ch in _FORBIDDEN for ch in key):
        raise RecordingError(f"{what} {key!r} is not a valid key (no empty chunks, no '*', '$', '?' or '#')")
    return key


def parse_remap(text: str) -> tuple[str, str]:
    source, sep, target = text.partition("=")
    if not sep:
        raise RecordingError(f"--remap {text!r}: expected FROM=TO (key prefixes, e.g. lab/iiwa=lab/iiwa_replay)")
    return check_key(source.strip("/"), "remap source"), check_key(target.strip("/"), "remap target")


def outside_namespace(keys, ns: str) -> list[str]:
    """The keys (sorted) whose first chunk is not ``ns``: where a replay may not publish when it is kept to ``ns``."""
    return sorted(k for k in set(keys) if k.split("/", 1)[0] != ns)


def output_key(key: str, remap: list[tuple[str, str]], prefix: str) -> str:
    for source, target in remap:
        if key == source or key.startswith(source + "/"):
            key = target + key[len(source):]
            break
    return f"{prefix.strip('/')}/{key}" if prefix else key


class Replayer:
    """Plays a selection of a recording onto a bus; ``pause``/``resume``/``stop`` from any thread."""

    def __init__(self, recording: Recording, bus: Bus | None, options: ReplayOptions,
                 clock: Callable[[], int] = time.perf_counter_ns) -> None:
        """Select and load; ``bus`` may come later through ``bind`` (so a bad selection fails before connecting)."""
        if options.rate < 0:
            raise RecordingError(f"rate {options.rate:g} is negative: use a factor > 0, or 0 for as fast as possible")
        if options.loops < 0:
            raise RecordingError("loops must be >= 0 (0: until stopped)")
        if options.prefix:
            check_key(options.prefix.strip("/"), "prefix")
        self.recording, self.bus, self.options, self.clock = recording, bus, options, clock
        self.channels = self._select_channels()
        self.key_map = {c.topic: output_key(c.topic, options.remap, options.prefix) for c in self.channels.values()}
        for key in self.key_map.values():
            check_key(key, "output key")
        self._load()
        self._publishers: dict = {}
        self.unsubscribed: list[str] = []
        if bus is not None:
            self.bind(bus)
        self._pause = threading.Event()
        self._resume = threading.Event()
        self._stop = threading.Event()
        self._paused_ns = 0
        """How far the schedule has moved on: time paused, and lateness absorbed by re-anchoring."""
        self._pause_total_ns = 0
        if options.start_paused:
            self.pause()
        self.sent = 0
        self.reanchored = 0
        """How often the schedule was moved on after a late message (see ``ReplayOptions.max_lag_s``)."""
        self.position_ns = 0
        """Log time (from the selection's start) of the last message sent."""

    # -- selection ------------------------------------------------------------------------------------

    def _matches(self, exprs: list[str], channel) -> bool:
        return any(key_matches(e, channel.topic) or key_matches(e, channel.relative_key) for e in exprs)

    def _select_channels(self):
        o = self.options
        chosen = {}
        for cid, channel in self.recording.channels.items():
            if channel.derived or (channel.via == "query" and not o.queries):
                continue
            if o.keys and not self._matches(o.keys, channel):
                continue
            if o.exclude and self._matches(o.exclude, channel):
                continue
            chosen[cid] = channel
        if not chosen:
            keys = ", ".join(self.recording.keys()) or "none"
            raise RecordingError(f"{self.recording.path}: no key matches the selection "
                                 f"(--keys {' '.join(o.keys) or '-'}, --exclude {' '.join(o.exclude) or '-'}); keys: {keys}")
        return chosen

    def _load(self) -> None:
        o = self.options
        first = self.recording.start_ns
        lo = None if o.start_s is None else first + int(o.start_s * 1e9)
        hi = None if o.end_s is None else first + int(o.end_s * 1e9)
        if lo is not None and hi is not None and hi <= lo:
            raise RecordingError(f"time window {o.start_s:g}..{o.end_s:g} s is empty")
        times: list[int] = []
        topics: list[str] = []
        payloads: list[bytes] = []
        for channel, message in self.recording.messages(self.channels):
            t = message.log_time
            if (lo is not None and t < lo) or (hi is not None and t >= hi):
                continue
            times.append(t)
            topics.append(channel.topic)
            payloads.append(message.data)
        if not times:
            raise RecordingError(f"{self.recording.path}: no message in the time window "
                                 f"{o.start_s or 0:g}..{'end' if o.end_s is None else f'{o.end_s:g}'} s "
                                 f"(the recording lasts {self.recording.duration_s:.3f} s)")
        self.times = np.asarray(times, dtype=np.int64)
        self.times -= self.times[0]
        self.topics = topics
        self.payloads = payloads

    def bind(self, bus: Bus) -> None:
        """Declare one reliable, blocking publisher per output key.

        On zenoh at rate 0 the publishers are not ``express``: zenoh batches the samples (several per
        network message), which is what lets an as-fast-as-possible replay run well ahead of real time;
        with a timing to keep, every sample leaves at once (``express``), as the stack's control keys do."""
        self.bus = bus
        session = getattr(bus, "session", None)
        if session is None:
            self._publishers = {topic: bus.publisher(out, control=True) for topic, out in self.key_map.items()}
            return
        import zenoh

        self._declared = [session.declare_publisher(out, encoding=zenoh.Encoding.APPLICATION_JSON,
                                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                                    reliability=zenoh.Reliability.RELIABLE, express=self.options.rate > 0)
                          for out in self.key_map.values()]
        self._publishers = {topic: pub.put for topic, pub in zip(self.key_map, self._declared, strict=True)}
        self._wait_for_subscribers()

    def _wait_for_subscribers(self, timeout_s: float = 2.0, grace_s: float = 0.25) -> None:
        """Start only once zenoh knows where the samples go: a fresh session learns the subscribers' declarations
        over some milliseconds, and whatever it publishes before that reaches nobody (measured: the first ~100
        messages of a rate-0 replay). Keys that nobody subscribes to are listed in ``unsubscribed``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not all(p.matching_status.matching for p in self._declared):
            time.sleep(0.01)
        self.unsubscribed = sorted(str(p.key_expr) for p in self._declared if not p.matching_status.matching)
        time.sleep(grace_s)  # the declarations of the other subscribers of the same keys

    def close(self) -> None:
        """Undeclare the publishers (before the bus closes)."""
        for pub in getattr(self, "_declared", []):
            try:
                pub.undeclare()
            except Exception:  # the session may be closing already
                pass
        self._declared = []
        self._publishers = {}

    @property
    def duration_ns(self) -> int:
        return int(self.times[-1])

    # -- control --------------------------------------------------------------------------------------

    @property
    def paused(self) -> bool:
        return self._pause.is_set()

    def pause(self) -> None:
        self._resume.clear()
        self._pause.set()

    def resume(self) -> None:
        self._pause.clear()
        self._resume.set()

    def stop(self) -> None:
        self._stop.set()
        self._resume.set()

    def _wait_while_paused(self) -> None:
        if not self._pause.is_set():
            return
        t0 = self.clock()
        while self._pause.is_set() and not self._stop.is_set():
            self._resume.wait(0.05)
        paused = self.clock() - t0
        self._paused_ns += paused
        self._pause_total_ns += paused

    def _wait_until(self, deadline_ns: int) -> bool:
        """Sleep, then spin, until ``deadline_ns`` (moved on by any pause); False when stopped meanwhile."""
        spin_ns = int(self.options.spin_s * 1e9)
        while True:
            if self._stop.is_set():
                return False
            if self._pause.is_set():
                self._wait_while_paused()
                continue
            remaining = deadline_ns + self._paused_ns - self.clock()
            if remaining <= spin_ns:
                break
            time.sleep(min((remaining - spin_ns) * 1e-9, 0.05))  # short slices: stop and pause are seen soon
        target = deadline_ns + self._paused_ns
        while self.clock() < target:
            pass
        return True

    # -- playing --------------------------------------------------------------------------------------

    def run(self, on_progress: Callable[[Replayer], None] | None = None, progress_period_s: float = 0.1) -> ReplayResult:
        if not self._publishers:
            raise RecordingError("the replayer has no bus: bind one first")
        o = self.options
        rate = o.rate
        n = len(self.times)
        errors = np.empty(n * (o.loops if o.loops > 0 else 1), dtype=np.int64) if rate > 0 else None
        n_errors = 0
        publishers = [self._publishers[t] for t in self.topics]
        payloads = self.payloads
        times = self.times
        # One pass lasts the recorded span plus one median interval, so a loop does not send two messages at once.
        period_ns = int(times[-1] + (np.median(np.diff(times)) if n > 1 else 0))
        loops_done = 0
        self._wait_while_paused()  # start paused: the clock starts on the first resume
        self._paused_ns = self._pause_total_ns = 0
        t0 = t_start = next_progress = self.clock()
        progress_ns = int(progress_period_s * 1e9)
        max_lag_ns = int(o.max_lag_s * 1e9) if o.max_lag_s > 0 else 1 << 62
        while not self._stop.is_set() and (o.loops == 0 or loops_done < o.loops):
            base = t0 + loops_done * (int(period_ns / rate) if rate > 0 else 0)
            for i in range(n):
                if rate > 0:
                    deadline = base + int(times[i] / rate)
                    if not self._wait_until(deadline):
                        break
                    sent_at = self.clock()
                    publishers[i](payloads[i])
                    lateness = sent_at - deadline - self._paused_ns
                    if n_errors < len(errors):
                        errors[n_errors] = lateness
                        n_errors += 1
                    if lateness > max_lag_ns:  # the process was held up: re-anchor rather than race to catch up
                        self._paused_ns += lateness
                        self.reanchored += 1
                else:
                    if self._stop.is_set():
                        break
                    if self._pause.is_set():
                        self._wait_while_paused()
                    publishers[i](payloads[i])
                self.sent += 1
                self.position_ns = int(times[i])
                if on_progress is not None and (i & 63) == 0:
                    now = self.clock()
                    if now >= next_progress:
                        next_progress = now + progress_ns
                        on_progress(self)
            else:
                loops_done += 1
                continue
            break
        wall_s = (self.clock() - t_start - self._pause_total_ns) * 1e-9  # time spent paused left out
        if on_progress is not None:
            on_progress(self)
        self.errors_ns = errors[:n_errors] if errors is not None else None
        timing = None
        if errors is not None and n_errors:
            e = errors[:n_errors] * 1e-3
            timing = {"median_us": float(np.median(e)), "p99_us": float(np.percentile(e, 99)), "max_us": float(e.max()),
                      "n": int(n_errors)}
        return ReplayResult(sent=self.sent, loops_done=loops_done, wall_s=wall_s, recorded_s=period_ns * 1e-9,
                            keys=dict(self.key_map), timing_error_us=timing, stopped=self._stop.is_set(),
                            reanchored=self.reanchored)
