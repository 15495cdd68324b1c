"""The in-process bus with every key also on zenoh: several cores in one process that the rest of the
stack sees exactly as separate services.

Inside the process a put reaches the other cores at once, synchronously, as on ``LocalBus`` (a put made
while another is being delivered is queued behind it, so a chain state -> command -> state runs as a loop
in one thread and in order of publication). Every put is also published on zenoh, on the same key with
the same payload, before it is delivered here. From outside, puts on the keys the cores subscribe to are
delivered here as if they had been published inside (zenoh's own echo of this session's puts is refused,
so nothing arrives twice), gets reach the cores' queryables, and the liveliness tokens are zenoh's.

A get made inside the process and answered inside it carries its payload to zenoh as a put on the same
key: a zenoh get costs about 0.3 ms of CPU here, too much for the lockstep hand-off of a reference on
every step, and a recorder sees the input either way (re-runs treat puts and confirming gets alike).

Threads: deliveries run on the thread that put first (the control loop, or the FRI socket thread); samples
from zenoh are handed to a small inbox thread unless a delivery is under way, which then takes them, so a
long lockstep chain never runs on one of zenoh's threads. With ``deferred`` the zenoh side of every put
is done by an outbox thread (zenoh releases the GIL while it works, so that work overlaps the control loop's),
and a congested transport (control keys block rather than drop) never delays the control loop; the outbox keeps
at most ``outbox_limit`` puts (about 2.5 s of a 1 kHz robot's traffic) and counts those it had to drop, oldest
first; ``on_outbox_drop`` is told of each (the robot process makes it an event, so that a gap in a recording is
never silent). With ``lossless`` as well (lockstep, where nothing runs on a clock) nothing is dropped: a put that
finds the outbox full waits until the outbox thread has sent half of it.
"""

from __future__ import annotations

import collections
import os
import threading
import time
from collections.abc import Callable

from common.bus.base import Bus, Callback, Publisher, QueryHandler
from common.bus.local import LocalBus

OUTBOX_DRAIN_S = 1.0
"""At close, how long the outbox may take to send what it still holds."""

Target = Callback | None
"""One subscriber (a sample from zenoh, for the subscription it came through), or None: all that match."""


class BridgedBus(LocalBus):
    def __init__(self, remote: Bus, *, deferred: bool = False, lossless: bool = False, outbox_limit: int = 20000,
                 on_outbox_drop: Callable[[int], None] | None = None, thread_priority: int = 0) -> None:
        super().__init__()
        self.remote = remote
        self.thread_priority = thread_priority
        """1..99: the inbox and outbox threads run under SCHED_FIFO at this priority (beside a SCHED_FIFO control
        thread, so that the normal scheduler never stops one of them while it holds the interpreter the control
        thread waits for); 0: the normal scheduler. ``threads_priority_refused`` says why it was refused."""
        self.threads_priority_refused = ""
        self._lock = threading.Lock()
        self._items: collections.deque[tuple[str, bytes, Target]] = collections.deque()
        self._busy = False
        self._remote_puts: dict[str, Publisher] = {}
        self._stop = threading.Event()
        self._inbox: collections.deque[tuple[str, bytes, Target]] = collections.deque()
        self._inbox_ready = threading.Event()
        self._threads = [threading.Thread(target=self._inbox_loop, name="bus-inbox", daemon=True)]
        self.outbox_limit = outbox_limit
        self.lossless = lossless
        self.outbox_waits = 0
        """How often a put waited for room in a full outbox (``lossless``)."""
        self._outbox_room = threading.Event()
        self.outbox_dropped = 0
        self.on_outbox_drop = on_outbox_drop
        self._outbox: collections.deque[tuple[Callable[[bytes], None], bytes]] | None = None
        if deferred:
            self._outbox = collections.deque()
            self._outbox_ready = threading.Event()
            self._threads.append(threading.Thread(target=self._outbox_loop, name="bus-outbox", daemon=True))
        for thread in self._threads:
            thread.start()

    # -- publishing -----------------------------------------------------------------------------------

    def publisher(self, key: str, *, control: bool = False) -> Publisher:
        remote = self._remote_put(key, control)

        def put(payload: bytes) -> None:
            self._send(remote, payload)
            self._deliver(key, payload, None)

        return put

    def put(self, key: str, payload: bytes) -> None:
        self._send(self._remote_put(key, True), payload)
        self._deliver(key, payload, None)

    def _remote_put(self, key: str, control: bool) -> Publisher:
        put = self._remote_puts.get(key)
        if put is None:
            put = self._remote_puts[key] = self.remote.publisher(key, control=control)
        return put

    def _send(self, remote: Publisher, payload: bytes) -> None:
        if self._outbox is None:
            remote(payload)
            return
        self._outbox.append((remote, payload))
        if len(self._outbox) > self.outbox_limit and self.lossless:
            self.outbox_waits += 1
            while len(self._outbox) > self.outbox_limit // 2 and not self._stop.is_set():
                self._outbox_room.clear()
                self._outbox_ready.set()
                self._outbox_room.wait(0.05)
        elif len(self._outbox) > self.outbox_limit:
            self._outbox.popleft()
            self.outbox_dropped += 1
            if self.on_outbox_drop is not None:
                self.on_outbox_drop(self.outbox_dropped)
        self._outbox_ready.set()

    def _prioritise(self) -> None:
        if self.thread_priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.thread_priority))
            except (OSError, AttributeError) as exc:
                self.threads_priority_refused = str(exc)

    def _outbox_loop(self) -> None:
        assert self._outbox is not None
        self._prioritise()
        while not self._stop.is_set():
            self._outbox_ready.wait(0.2)
            self._outbox_ready.clear()
            while self._outbox:
                remote, payload = self._outbox.popleft()
                try:
                    remote(payload)
                except Exception:  # noqa: BLE001 - a closing session at shutdown; the cores go on
                    if self._stop.is_set():
                        return
                if self.lossless and len(self._outbox) <= self.outbox_limit // 2:
                    self._outbox_room.set()
            self._outbox_room.set()

    # -- delivering inside the process ----------------------------------------------------------------

    def _deliver(self, key: str, payload: bytes, target: Target) -> None:
        with self._lock:
            self._items.append((key, payload, target))
            if self._busy:
                return  # the thread delivering now takes it, after what it has in hand
            self._busy = True
        self._drain()

    def _drain(self) -> None:
        """Deliver the queue in order until it is empty; the caller has claimed ``_busy``."""
        try:
            while True:
                with self._lock:
                    if not self._items:
                        self._busy = False
                        return
                    k, p, target = self._items.popleft()
                if target is not None:
                    target(k, p)
                    continue
                for callback in self._matching(k):
                    callback(k, p)
        except BaseException:
            with self._lock:
                self._busy = False
            raise

    def subscribe(self, key_expr: str, callback: Callback, *, latest_only: bool = False) -> None:
        super().subscribe(key_expr, callback)
        self.remote.subscribe(key_expr, lambda k, p: self._from_remote(k, p, callback), remote_only=True,
                              latest_only=latest_only)

    def _from_remote(self, key: str, payload: bytes, target: Target) -> None:
        # Samples from outside keep their order among themselves (an input, then the clock ack that follows it,
        # must reach the gateway in that order): a delivery under way takes this one after any still in the inbox.
        with self._lock:
            if self._busy:
                self._items.extend(self._inbox)
                self._inbox.clear()
                self._items.append((key, payload, target))
                return
            self._inbox.append((key, payload, target))
        self._inbox_ready.set()

    def _inbox_loop(self) -> None:
        self._prioritise()
        while not self._stop.is_set():
            self._inbox_ready.wait(0.2)
            self._inbox_ready.clear()
            while not self._stop.is_set():
                with self._lock:
                    if not self._inbox:
                        break
                    # Handed over whole and under the lock, so nothing from outside can overtake them.
                    self._items.extend(self._inbox)
                    self._inbox.clear()
                    if self._busy:
                        break  # the thread delivering now takes them, in order
                    self._busy = True
                self._drain()

    # -- queries and liveliness -----------------------------------------------------------------------

    def queryable(self, key: str, handler: QueryHandler) -> None:
        super().queryable(key, handler)
        self.remote.queryable(key, handler, remote_only=True)

    def get(self, key_expr: str, payload: bytes | None = None, timeout_s: float = 2.0) -> list[tuple[str, bytes, bool]]:
        if not self._answering(key_expr):
            return self.remote.get(key_expr, payload, timeout_s)
        if payload:
            self._send(self._remote_put(key_expr, True), payload)
        return super().get(key_expr, payload, timeout_s)

    def declare_token(self, key: str) -> None:
        super().declare_token(key)
        self.remote.declare_token(key)

    def alive(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        return self.remote.alive(key_expr, timeout_s)

    def close(self) -> None:
        """Stop the threads and close both sides (the zenoh session too)."""
        if self._stop.is_set():
            return
        if self._outbox is not None:
            deadline = time.monotonic() + OUTBOX_DRAIN_S  # what the loop published last still goes out
            while self._outbox and time.monotonic() < deadline:
                self._outbox_ready.set()
                time.sleep(0.005)
        self._stop.set()
        self._inbox_ready.set()
        if self._outbox is not None:
            self._outbox_ready.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.remote.close()
        super().close()
