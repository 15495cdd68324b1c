"""The recorder's thin node: every key of the session into the core, off zenoh's threads.

Subscribes to the configured key expressions (and taps the payloads of gets, see ``taps``); each
callback only stamps the arrival time and appends to a queue, so the recorder never holds a publisher
back. A writer thread drains the queue into ``SessionRecorder``. The recorder is no lockstep participant:
it never slows the clock, and the queue grows rather than drop anything when it falls behind.

Control by get on ``<ns>/<robot>/recorder/control`` with ``{"action": "start" | "stop" | "split" | "status"}``;
the reply is the recorder's status as JSON. Sequence gaps and finished files are reported on ``events``.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from common.bus import Bus
from common.config import StackConfig
from common.events import EventSink
from common.keys import Keys
from common.memory import release_free_memory
from services.recorder.taps import tap_queries
from services.recorder.writer import SessionRecorder

SOURCE = "recorder"
FIFO_CAPACITY = 1 << 17
"""Samples zenoh holds for the writer (about 25 s of a full-speed lockstep session) before it pushes back."""
ACTIONS = ("start", "stop", "split", "status")
GAP_EVENT_PERIOD_S = 1.0
TRIM_PERIOD_S = 1.0
"""How often the writer hands freed heap memory back to the kernel when it has caught up (see common.memory):
bursts then leave no lasting resident size behind them."""
log = logging.getLogger("recorder")


class RecorderNode:
    def __init__(self, bus: Bus, config: StackConfig, *, directory: str | None = None, session_id: str | None = None,
                 config_file: str | None = None, key_exprs: list[str] | None = None, prefix: str | None = None,
                 record: bool = True, threaded: bool = True, on_stop_request: Callable[[], None] | None = None) -> None:
        self.core = SessionRecorder(config, directory=directory, session_id=session_id, config_file=config_file,
                                    key_exprs=key_exprs, prefix=prefix)
        self.keys = Keys(config.ns, config.robot)
        self.control_key = self.keys.key("recorder", "control")
        self.events = EventSink(bus, self.keys, SOURCE)
        self.threaded = threaded
        self.record_at_start = record
        self.on_stop_request = on_stop_request
        self._queue: deque[tuple[int, str, bytes, str]] = deque()
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._gap_reports: dict[str, tuple[float, int]] = {}
        self._failed: str | None = None
        self._fifos: list = []
        self._pumps: list[threading.Thread] = []
        session = getattr(bus, "session", None)
        for expr in self.core.key_exprs:
            if threaded and session is not None:
                import zenoh

                # Samples wait in zenoh's own queue, so its receive threads never wait for the GIL (a Python
                # callback there made senders drop telemetry on a busy machine); a pump thread stamps each
                # with its arrival time as it takes it out (within the 0.2 ms GIL switch interval).
                self._fifos.append(session.declare_subscriber(expr, zenoh.handlers.FifoChannel(FIFO_CAPACITY)))
            else:
                bus.subscribe(expr, self._on_sample)
        self._untaps = []
        if config.recorder.record_queries:
            for expr in self.core.key_exprs:
                untap = tap_queries(bus, expr, self._on_query)
                if untap is not None:
                    self._untaps.append(untap)
        bus.queryable(self.control_key, self._on_control)
        bus.declare_token(self.keys.alive(SOURCE))

    # -- arrivals (zenoh's threads) ------------------------------------------------------------------

    def _on_sample(self, key: str, payload: bytes) -> None:
        if self.threaded:
            self._queue.append((time.time_ns(), key, payload, "put"))
        else:
            self._handle(time.time_ns(), key, payload, "put")

    def _on_query(self, key: str, payload: bytes) -> None:
        if key == self.control_key:
            return
        if self.threaded:
            self._queue.append((time.time_ns(), key, payload, "query"))
        else:
            self._handle(time.time_ns(), key, payload, "query")

    def _on_control(self, key: str, payload: bytes | None) -> bytes:
        try:
            request = json.loads(payload) if payload else {"action": "status"}
            action = request.get("action") if isinstance(request, dict) else None
        except ValueError:
            action = None
        if action not in ACTIONS:
            raise ValueError(f"recorder control wants {{\"action\": one of {', '.join(ACTIONS)}}}, got {payload!r}")
        if not self.threaded or self._thread is None:
            return json.dumps(self._command(action)).encode()
        done: dict[str, Any] = {}
        ready = threading.Event()
        self._commands.put((action, done, ready))
        if not ready.wait(10.0):
            raise ValueError(f"the recorder did not carry out {action!r} within 10 s")
        if "error" in done:
            raise ValueError(done["error"])
        return json.dumps(done["status"]).encode()

    # -- the writer (its own thread) -----------------------------------------------------------------

    def _handle(self, log_time_ns: int, key: str, payload: bytes, via: str) -> None:
        if self._failed:
            return
        try:
            handled = self.core.handle(log_time_ns, key, payload, via)
        except Exception as exc:  # a full disk or a vanished directory must not take the process down
            self._fail(exc)
            return
        if handled.missing:
            self._report_gap(handled.relative_key, handled.missing)

    def _fail(self, exc: Exception) -> None:
        self._failed = f"recording stopped: {exc}"
        self.events.emit("error", "recording_failed", self._failed)
        try:
            self.core.close(time.time_ns(), "failed")
        except Exception:
            self.core.file = None  # the file stays as it is; `impctl recover` rebuilds it

    def _report_gap(self, relative_key: str, missing: int) -> None:
        now = time.monotonic()
        last, pending = self._gap_reports.get(relative_key, (-1e9, 0))
        pending += missing
        if now - last >= GAP_EVENT_PERIOD_S:
            self.events.emit("warning", "recording_gap", f"{pending} step(s) missing on {relative_key}",
                             key=f"{self.keys.prefix}/{relative_key}")
            self._gap_reports[relative_key] = (now, 0)
        else:
            self._gap_reports[relative_key] = (last, pending)

    def _command(self, action: str) -> dict[str, Any]:
        now = time.time_ns()
        if action == "start" and not self.core.recording:
            self._failed = None
            self._opened(self.core.open(now))
        elif action == "split":
            if not self.core.recording:
                raise ValueError("the recorder is not recording: nothing to split (start it first)")
            previous = self.core.file.path
            self._closed_event(previous, self.core.file)
            self._opened(self.core.open(now))
        elif action == "stop" and self.core.recording:
            self._close("stop")
            if self.on_stop_request is not None:
                self.on_stop_request()
        return self.core.status()

    def _opened(self, path) -> None:
        self.events.emit("info", "recording_started", f"recording to {path}")

    def _closed_event(self, path, file) -> None:
        stats = file.stats
        level = "warning" if stats.gaps else "info"
        self.events.emit(level, "recording_closed",
                         f"{path}: {file.messages} messages, {stats.gaps} gap(s), {stats.missing} step(s) missing")

    def _close(self, reason: str) -> None:
        file = self.core.file
        if file is None:
            return
        path = self.core.close(time.time_ns(), reason)
        self._closed_event(path, file)

    def _pump(self, handler) -> None:
        """Take samples out of zenoh's queue as they come, stamped with the time they arrive."""
        append, clock = self._queue.append, time.time_ns
        while True:
            try:
                sample = handler.recv()
            except Exception:  # the subscriber was undeclared: the queue is closed
                return
            append((clock(), str(sample.key_expr), sample.payload.to_bytes(), "put"))

    def _drain(self) -> list[tuple[int, str, bytes, str]]:
        """What arrived since the last call, in arrival order."""
        return [self._queue.popleft() for _ in range(len(self._queue))]

    def _run(self) -> None:
        trimmed_at = time.monotonic()
        while True:
            stopping = self._stop.is_set()
            items = self._drain()
            backlog = len(items)
            self.core.max_backlog = max(self.core.max_backlog, backlog)
            for i, item in enumerate(items):
                self._handle(*item)
                if i & 255 == 255:
                    time.sleep(0)  # let zenoh's threads in between (see __main__: switch interval)
            while not self._commands.empty():
                action, done, ready = self._commands.get()
                try:
                    done["status"] = self._command(action)
                except ValueError as exc:
                    done["error"] = str(exc)
                ready.set()
            try:
                rotated = None if self._failed else self.core.tick(time.time_ns())
            except Exception as exc:
                self._fail(exc)
                rotated = None
            if rotated is not None:
                self._opened(rotated)
            if stopping and not backlog:
                return
            if not backlog:
                if time.monotonic() - trimmed_at >= TRIM_PERIOD_S:
                    release_free_memory()
                    trimmed_at = time.monotonic()
                time.sleep(0.001)

    def _undeclare_fifos(self) -> None:
        fifos, self._fifos = self._fifos, []
        for fifo in fifos:
            try:
                fifo.undeclare()
            except Exception:  # the session may be closing already
                pass

    # -- lifecycle -----------------------------------------------------------------------------------

    def start(self) -> None:
        if self.record_at_start:
            self._opened(self.core.open(time.time_ns()))
        if self.threaded:
            self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
            self._thread.start()
            for i, fifo in enumerate(self._fifos):
                pump = threading.Thread(target=self._pump, args=(fifo.handler,), name=f"recorder-pump-{i}", daemon=True)
                pump.start()
                self._pumps.append(pump)

    def stop(self, reason: str = "signal") -> list[str]:
        """Stop taking messages, write what is queued, finish the file; returns every file written."""
        for untap in self._untaps:
            try:
                untap()
            except Exception:  # the session may be closing already
                pass
        self._untaps.clear()
        self._undeclare_fifos()  # what zenoh still holds is pumped out, then the pumps end
        for pump in self._pumps:
            pump.join(5.0)
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if not self._failed:
            self._close(reason)
        return [str(p) for p in self.core.paths]

