"""fri-mock's thin node: a UDP sender on an absolute schedule, a receiver, and the bus.

Sends one monitoring message every send period to ``[fri_mock] gateway_address:gateway_port`` from its own
socket (bound to ``bind_address:bind_port``) and takes the replies on the same socket. A reply is timed from the
kernel's receive stamp, and the sender takes any reply waiting before it closes a cycle: a real controller is
hard real time, so this process's own waits for the interpreter must not count as the client's lateness. On the bus it takes
``sim/perturb`` (push the simulated arm, as with the sim gateway) and ``fri_mock/control`` (start, stop,
close, open; put or confirming get), and publishes ``sim/truth`` every cycle, ``fri_mock/status`` every
0.25 s and its events. Ready when its liveliness token ``@alive/fri_mock`` appears.
"""

from __future__ import annotations

import gc
import select
import socket
import sys
import threading
import time

from common.bus import Bus, serve_input
from common.codec import InvalidMessage, decode, encode
from common.config import StackConfig
from common.events import EventSink
from common.fri import stamps
from common.keys import Keys
from common.messages import FriMockControl
from services.fri_mock.core import SOURCE, MockController
from services.gateway.node import take_perturbation
from services.runtime import sleep_until

STATUS_INTERVAL_NS = 250_000_000


class FriMockNode:
    def __init__(self, bus: Bus, config: StackConfig) -> None:
        self.config = config
        self.cfg = config.fri_mock
        self.keys = Keys(config.ns, config.robot)
        self.core = MockController(config, epoch_ns=time.time_ns())
        self.events = EventSink(bus, self.keys, SOURCE)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        try:  # resolved once: a host name (a compose service) would otherwise be looked up on every send
            self._target = (socket.gethostbyname(self.cfg.gateway_address), self.cfg.gateway_port)
        except OSError as exc:
            raise ValueError(f"[fri_mock] gateway_address {self.cfg.gateway_address!r} does not resolve: {exc}") from None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((self.cfg.bind_address, self.cfg.bind_port))
        except OSError as exc:
            self.sock.close()
            raise ValueError(f"cannot bind UDP {self.cfg.bind_address}:{self.cfg.bind_port}: {exc.strerror or exc}") from None
        self._kernel_stamps = stamps.enable(self.sock)
        self.sock.setblocking(False)
        self._poll = select.poll()
        self._poll.register(self.sock, select.POLLIN)
        self._put_truth = bus.publisher(self.keys.sim_truth, control=True)
        self._put_status = bus.publisher(self.keys.fri_mock_status)
        bus.subscribe(self.keys.perturb, self._on_perturb)
        # A get without payload reads the emulator's status; with a request it answers whether it was done.
        serve_input(bus, self.keys.fri_mock_control, self._control, self._status)
        bus.queryable(self.keys.key("fri_mock", "config"), lambda k, p: encode(self.cfg))
        bus.declare_token(self.keys.alive(SOURCE))

    # -- bus inputs -------------------------------------------------------------------------------------

    def _on_perturb(self, key: str, payload: bytes) -> None:
        take_perturbation(self.events, self._lock, self.core.submit_perturbation, key, payload)

    def _control(self, key: str, payload: bytes) -> dict | str:
        """A session request; the reply, or the reason it was refused."""
        try:
            control = decode(payload, FriMockControl)
        except InvalidMessage as exc:
            reason = f"{exc}; nothing was done"
            self.events.emit("error", "rejected", reason, key=key)
            return reason
        with self._lock:
            ok, reason = self.core.request(control.action)
            events = self.core.drain_events()
        for event in events:
            self.events.publish(event)
        return {"accepted": True, "message": reason} if ok else reason

    def _status(self, key: str) -> bytes:
        with self._lock:
            return encode(self.core.status())

    # -- UDP --------------------------------------------------------------------------------------------

    def _send_loop(self) -> None:
        period = self.core.period_ns
        start = time.perf_counter_ns()
        next_status = start
        sent_ns = 0
        k = 0
        while not self._stop.is_set():
            # A real controller is hard real time; this process is not. When it sent the last message late, the
            # client still gets half a period to answer before the cycle is closed (else the emulator's own
            # lateness would count against the client).
            while not self.core.replied and time.perf_counter_ns() < sent_ns + period // 2:
                time.sleep(0.0001)
            with self._lock:
                self._take_replies()  # a reply that came in before this send belongs to the cycle it closes
                payload = self.core.tick(time.perf_counter_ns())
                sent_ns = time.perf_counter_ns()
                self.core.mark_sent(sent_ns)
            try:
                self.sock.sendto(payload, self._target)
            except OSError:
                pass  # nobody listens yet (ICMP unreachable): the robot keeps sending regardless
            with self._lock:
                events = self.core.drain_events()
                truth = self.core.sim.truth() if self.cfg.publish_truth else None
                status = None
                if sent_ns >= next_status:
                    status = self.core.status()
                    next_status = sent_ns + STATUS_INTERVAL_NS
            if truth is not None:
                self._put_truth(encode(truth))
            if status is not None:
                self._put_status(encode(status))
            for event in events:
                self.events.publish(event)
            k += 1
            now = time.perf_counter_ns()
            if now - (start + k * period) > 10 * period:
                # Far behind (the machine stalled this process): re-anchor instead of sending a burst.
                with self._lock:
                    self.core.overruns += (now - start) // period - k
                start, k = now, 0
            sleep_until(start + k * period)

    def _take_replies(self) -> None:
        """Hand every datagram waiting on the socket to the core, each at its kernel arrival time (on the core's
        ``perf_counter_ns`` clock); the caller holds the lock, so replies reach the core in arrival order."""
        while True:
            try:
                data, ancillary, _, _ = self.sock.recvmsg(4096, stamps.ANCILLARY_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                if self._stop.is_set():
                    return
                continue  # ICMP port unreachable from an earlier send surfaces here on Linux
            now = time.perf_counter_ns()
            age_ns = max(0, time.time_ns() - stamps.arrival_ns(ancillary)) if self._kernel_stamps else 0
            self.core.on_datagram(data, now - age_ns)

    def _recv_loop(self) -> None:
        while not self._stop.is_set():
            try:
                if not self._poll.poll(200):
                    continue
            except InterruptedError:
                continue
            with self._lock:
                self._take_replies()
                events = self.core.drain_events()
            for event in events:
                self.events.publish(event)

    # -- lifecycle --------------------------------------------------------------------------------------

    def start(self) -> None:
        gc.collect()
        gc.freeze()  # what exists now (models, modules) is never scanned again: shorter collection pauses
        sys.setswitchinterval(0.0002)  # the receiver must not wait 5 ms for the sender's thread (as the gateway)
        for target, name in ((self._recv_loop, "fri-mock-recv"), (self._send_loop, "fri-mock-send")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            self._threads.append(thread)
            thread.start()

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.sock.close()
