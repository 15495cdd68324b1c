"""The FRI gateway's thin node: one UDP socket towards the robot controller, the bus towards the stack.

One thread owns the socket. For every monitoring datagram it asks the core for the reply and sends it at
once, before anything else; then it builds the robot state and hands it, with the events, to a publisher
thread, so the reply never waits for the bus (whose control publishers block rather than drop). The
controller's commands arrive on zenoh's thread and only replace the newest command kept in the core.
Arrival times are the kernel's receive timestamps (SO_TIMESTAMPNS), so the reply latency in
``RobotState.fri.reply_latency_us`` includes waking this thread.

Composed with the controller (``reply_path``), the command is computed inside the reply path: each accepted
monitoring message becomes a control state (the robot state without the session report, which the published
state adds after the reply), ``reply_path.answer`` turns it into the controller's command, and the reply carries
it, so every reply answers the very state it replies to. The safety rules do not change
(start guard, stale timeout, holds, ramp, clamp): the command just arrives with no age. ``robot/command`` from
the bus is then not taken (one controller). Composed, the bus never blocks (the composed layout's zenoh side is
an outbox), so after the reply the socket thread itself publishes the state, which runs the other cores
(trajectory, FT estimator) on it, then ``reply_path.release`` publishes what the controller put meanwhile:
the whole cycle on one thread, in the time until the next datagram, with no other thread of this process
competing with the next reply for the interpreter.

Inputs: ``robot/command`` (the controller), ``gateway/resume`` (put, or a confirming get that answers
``{"accepted": ..., "message": ...}`` or an error). Outputs: ``robot/state``, ``events``; gets on
``gateway/config`` answer the ``[fri]`` section. Ready when the liveliness token ``@alive/gateway`` appears.
"""

from __future__ import annotations

import collections
import gc
import os
import select
import socket
import sys
import threading
import time
from typing import Protocol

from common.bus import Bus, serve_input
from common.codec import InvalidMessage, decode, encode
from common.config import StackConfig
from common.events import EventSink
from common.fri import stamps
from common.keys import Keys
from common.messages import FriResume, JointTorqueCommand, RobotState
from services.gateway.fri_core import SOURCE, FriGatewayCore, PinocchioKinematics


def fifo_spin_cap_s(send_period_s: float) -> float:
    """The longest spin a SCHED_FIFO UDP thread may do per send period (see ``FriGatewayNode._run_under_fifo``)."""
    return 0.25 * send_period_s


class ReplyPath(Protocol):
    """The controller inside the reply path."""

    def answer(self, state: RobotState) -> JointTorqueCommand | None:
        """The controller's command for ``state`` (None: no command for this state); what the controller puts on
        the bus meanwhile is held until ``release``."""

    def release(self) -> None:
        """Publish what the controller put during the last ``answer`` (called after the reply and the state)."""


class FriGatewayNode:
    def __init__(self, bus: Bus, config: StackConfig, *, reply_path: ReplyPath | None = None) -> None:
        self.config = config
        self.reply_path = reply_path
        self.cfg = config.fri
        self.keys = Keys(config.ns, config.robot)
        self.core = FriGatewayCore(config.fri, PinocchioKinematics(config.tool))
        self.events = EventSink(bus, self.keys, SOURCE)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._allowed = self._resolve(self.cfg.controller_address) if self.cfg.controller_address else None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._kernel_stamps = stamps.enable(self.sock)
        try:
            self.sock.bind((self.cfg.bind_address, self.cfg.port))
        except OSError as exc:
            self.sock.close()
            raise ValueError(f"cannot bind the FRI port {self.cfg.bind_address}:{self.cfg.port}: {exc.strerror or exc} "
                             "(another gateway running? set [fri] port / bind_address)") from None
        self.sock.setblocking(False)
        self._poll = select.poll()
        self._poll.register(self.sock, select.POLLIN)
        self._pending: tuple[bytes, tuple, int] | None = None
        self._due_ns: int | None = None
        """When the next monitoring message is due (perf_counter_ns), for ``[fri] spin_us``."""
        self._spin_ns = int(self.cfg.spin_us * 1000)
        """The spin in force: ``spin_us``, capped under SCHED_FIFO (``_run_under_fifo``)."""
        self._outbox: collections.deque = collections.deque()
        self._out_ready = threading.Event()
        self._out_dropped = 0
        self._publisher: threading.Thread | None = None
        self._put_state = bus.publisher(self.keys.state, control=True)
        if reply_path is None:
            bus.subscribe(self.keys.command, self._on_command)
        serve_input(bus, self.keys.gateway_resume, self._resume)
        bus.queryable(self.keys.key("gateway", "config"), lambda k, p: encode(self.cfg))
        bus.declare_token(self.keys.alive(SOURCE))

    @staticmethod
    def _resolve(host: str) -> str:
        try:
            return socket.gethostbyname(host)
        except OSError as exc:
            raise ValueError(f"[fri] controller_address {host!r} does not resolve: {exc}") from None

    # -- bus inputs -------------------------------------------------------------------------------------

    def _publish_events(self) -> None:
        with self._lock:
            events = self.core.drain_events()
        for event in events:
            self.events.publish(event)

    def _on_command(self, key: str, payload: bytes) -> None:
        command = self.events.decode(payload, JointTorqueCommand, key, "command ignored")
        if command is None:
            return
        with self._lock:
            self.core.submit_command(command, key)

    def _resume(self, key: str, payload: bytes) -> dict | str:
        """Resume after a hold (an empty payload is a plain request); the reply, or the reason it was refused."""
        try:
            request = decode(payload, FriResume) if payload else FriResume()
        except InvalidMessage as exc:
            reason = f"{exc}; nothing was resumed"
            self.events.emit("error", "rejected", reason, key=key)
            return reason
        with self._lock:
            ok, message = self.core.resume(request, key)
        self._publish_events()
        return {"accepted": True, "message": message} if ok else message

    # -- UDP --------------------------------------------------------------------------------------------

    def _receive(self) -> tuple[bytes, tuple, int] | None:
        """One datagram, its sender and its arrival time (time.time_ns() clock); None after 0.2 s without one.

        With ``spin_us``, the wait for the next monitoring message ends ``spin_us`` before it is due (the last one's
        arrival plus the send period): from there the socket is read in a loop until it comes (at most ``spin_us``
        past its due time), so the reply does not wait for an idle vCPU to wake (100-300 us on this kind of VM)."""
        spin_ns = self._spin_ns
        if spin_ns and self._due_ns is not None:
            wait_s = (self._due_ns - spin_ns - time.perf_counter_ns()) * 1e-9
            if wait_s > 0.0:
                select.select((self.sock,), (), (), wait_s)  # microsecond timeout (poll's is in whole ms)
            end = max(self._due_ns, time.perf_counter_ns()) + spin_ns
            while True:
                got = self._read()
                if got is not None:
                    return got
                if time.perf_counter_ns() >= end:
                    break
        while True:
            got = self._read()
            if got is not None:
                return got
            if not self._poll.poll(200):
                self._due_ns = None  # a silence: nothing is due any more
                return None

    def _read(self) -> tuple[bytes, tuple, int] | None:
        """A waiting datagram, its sender and its arrival time, or None; notes when the next one is due."""
        try:
            data, anc, _, addr = self.sock.recvmsg(4096, stamps.ANCILLARY_BYTES)
        except (BlockingIOError, InterruptedError):
            return None
        arrived_ns = stamps.arrival_ns(anc)
        if self._spin_ns:
            period_ns = int(self.core.robot.send_period_s * 1e9) if self.core.robot.send_period_s else \
                self.cfg.default_send_period_ms * 1_000_000
            # The kernel's arrival stamp on the perf_counter clock: due one period after it, not after this read.
            self._due_ns = time.perf_counter_ns() - max(0, time.time_ns() - arrived_ns) + period_ns
        return data, addr, arrived_ns

    def _newest(self, got: tuple[bytes, tuple, int]) -> tuple[tuple[bytes, tuple, int], int]:
        """After a stall several datagrams wait: answering old ones only delays the newest, so keep the newest
        of those from the same sender and count the others."""
        dropped = 0
        while True:
            newer = self._read()
            if newer is None:
                return got, dropped
            if newer[1] == got[1]:
                dropped += 1
                got = newer
            else:
                self._pending = newer  # another sender: handled next
                return got, dropped

    def _run_under_fifo(self) -> None:
        """SCHED_FIFO for this thread (``[fri] thread_priority``), with the spin capped to a quarter of the default
        send period (``[fri] default_send_period_ms``; the robot's own period is not known before its first message,
        and a longer one only leaves more room): the kernel lets real-time threads use only ``sched_rt_runtime_us``
        of every ``sched_rt_period_us`` (95 % by default) and then stops them for the rest of that second. A thread
        that spins through most of each period reaches that budget and stands still for up to 50 ms every second,
        which ends any FRI session."""
        priority = self.cfg.thread_priority
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as exc:
            self.events.emit("warning", "fri_priority", f"SCHED_FIFO {priority} refused ({exc}): "
                             "the UDP thread runs under the normal scheduler")
            return
        text = f"UDP thread runs under SCHED_FIFO {priority}"
        cap_ns = int(fifo_spin_cap_s(self.cfg.default_send_period_ms * 1e-3) * 1e9)
        if self._spin_ns > cap_ns:
            text += (f"; spin_us {self.cfg.spin_us:g} capped to {cap_ns / 1000:g} us (a quarter of "
                     f"default_send_period_ms {self.cfg.default_send_period_ms} ms), "
                     "so that spinning never exhausts the kernel's real-time budget")
            self._spin_ns = cap_ns
        self.events.emit("info", "fri_priority", text)

    def _loop(self) -> None:
        if self.cfg.thread_priority:
            self._run_under_fifo()
        while not self._stop.is_set():
            try:
                self._cycle()
            except Exception as exc:  # noqa: BLE001 - the loop must survive anything one datagram causes
                if self._stop.is_set():
                    return
                self.events.emit("error", "fri_internal_error", f"{type(exc).__name__}: {exc}; datagram skipped")

    def _cycle(self) -> None:
        core = self.core
        got, self._pending = self._pending, None
        if got is None:
            got = self._receive()
        now = time.monotonic_ns()
        if got is None:
            with self._lock:
                core.on_silence(now)
                events = core.drain_events()
            self._hand_over(None, events)
            return
        got, dropped = self._newest(got)
        data, addr, arrived_ns = got
        if dropped:
            with self._lock:
                core.dropped += dropped
                core._emit("warning", "fri_backlog", f"{dropped} queued monitoring message(s) dropped unanswered: the "
                           "gateway fell behind and answers only the newest", now_ns=now)
        if self._allowed is not None and addr[0] != self._allowed:
            with self._lock:
                core._emit("warning", "fri_foreign_datagram", f"datagram from {addr[0]}:{addr[1]} ignored: only the "
                           f"controller at {self._allowed} is accepted", now_ns=now)
                events = core.drain_events()
            self._hand_over(None, events)
            return
        with self._lock:
            reply = self._answer(data, now, dropped) if self.reply_path is not None else core.on_datagram(data, now, dropped)
            if reply is not None:
                try:
                    self.sock.sendto(reply, addr)
                except OSError as exc:
                    core._emit("error", "fri_send_failed", f"reply to {addr[0]}:{addr[1]} not sent: {exc}", now_ns=now)
            core.latency_us = (time.time_ns() - arrived_ns) * 1e-3 if reply is not None else 0.0
            state = core.state() if core.accepted else None
            events = core.drain_events()
        self._hand_over(state, events)
        if self.reply_path is not None:
            self._release()

    def _answer(self, data: bytes, now_ns: int, dropped: int) -> bytes | None:
        """The reply path with the controller in it: take the message, compute the command from its state,
        then build the reply that carries it."""
        core = self.core
        if not core.take_datagram(data, now_ns, dropped):
            return None
        state = core.control_state()
        if state is not None:
            try:
                command = self.reply_path.answer(state)
            except Exception as exc:  # noqa: BLE001 - no command for this state: the stale rule holds the arm
                command = None
                core._emit("error", "fri_controller_failed", f"the controller failed on step {state.seq}: "
                           f"{type(exc).__name__}: {exc}", now_ns=now_ns)
            if command is not None:
                core.submit_command(command, self.keys.command)
        return core.reply(now_ns)

    def _release(self) -> None:
        try:
            self.reply_path.release()
        except Exception as exc:  # noqa: BLE001 - a core failing on the controller's outputs must not end the loop
            if not self._stop.is_set():
                self.events.emit("error", "fri_internal_error", f"publishing the controller's outputs failed: "
                                 f"{type(exc).__name__}: {exc}")

    def _publish(self, state, events) -> None:
        """Publish a state and events on this thread (composed: a bus that never blocks)."""
        try:
            if state is not None:
                self._put_state(encode(state))
            for event in events:
                self.events.publish(event)
        except Exception as exc:  # noqa: BLE001 - a closing bus at shutdown, or a core failing on the state
            if not self._stop.is_set():
                print(f"gateway: cannot publish: {type(exc).__name__}: {exc}", flush=True)

    def _hand_over(self, state, events) -> None:
        """Split layout: to the publisher thread, since a congested bus (publishers block rather than drop) must
        never hold up the next reply; beyond 500 waiting states the oldest go, counted in an event. Composed:
        published here (that bus never blocks)."""
        if state is None and not events:
            return
        if self.reply_path is not None:
            self._publish(state, events)
            return
        self._outbox.append((state, events))
        if len(self._outbox) > 500:
            self._outbox.popleft()
            self._out_dropped += 1
        self._out_ready.set()

    def _publish_loop(self) -> None:
        reported = 0
        while not self._stop.is_set():
            self._out_ready.wait(0.2)
            self._out_ready.clear()
            while self._outbox:
                state, events = self._outbox.popleft()
                try:
                    if state is not None:
                        self._put_state(encode(state))
                    for event in events:
                        self.events.publish(event)
                except Exception as exc:  # noqa: BLE001 - a closing bus at shutdown, or a transport error
                    if self._stop.is_set():
                        return
                    print(f"gateway: cannot publish: {exc}", flush=True)
            if self._out_dropped != reported:
                self.events.emit("warning", "fri_state_dropped", f"{self._out_dropped - reported} robot state(s) dropped: "
                                 "the bus did not keep up with the robot")
                reported = self._out_dropped

    # -- lifecycle --------------------------------------------------------------------------------------

    def start(self) -> None:
        gc.collect()
        gc.freeze()  # what exists now (models, modules) is never scanned again: shorter collection pauses
        # A thread that holds the GIL keeps it for up to the switch interval (5 ms by default) while the UDP thread
        # waits with a datagram in hand: ask for a hand-over after 0.2 ms instead.
        sys.setswitchinterval(0.0002)
        if self.reply_path is None:  # composed, the socket thread publishes itself
            self._publisher = threading.Thread(target=self._publish_loop, name="fri-gateway-publish", daemon=True)
            self._publisher.start()
        self._thread = threading.Thread(target=self._loop, name="fri-gateway", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._out_ready.set()
        for thread in (self._thread, self._publisher):
            if thread is not None:
                thread.join(timeout=2.0)
        self.sock.close()
