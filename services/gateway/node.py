"""The sim gateway's thin node: owns the simulated robot and the clock.

``lockstep``: publish state k, step when the command for k (and every declared participant's ack for k)
has arrived; the step runs in the callback that completed it, so no thread hop is added. A kick thread
re-sends the current state when nothing answered for a while (start-up, a restarted controller).
``realtime``: a pacing thread on an absolute schedule; each step waits up to ``command_window`` of the
period for the command of the current state, then applies it, the previous state's, or holds; each switch
between them is a short cross-fade (``TorqueFade``), never a torque step.
"""

from __future__ import annotations

import gc
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from common.bus import Bus
from common.codec import InvalidMessage, decode, encode
from common.config import StackConfig
from common.events import EventSink
from common.keys import Keys
from common.messages import JointTorqueCommand, Perturbation, TickAck
from services.gateway.sim_core import SOURCE, PerturbationRejected, SimRobot
from services.gateway.torque_fade import TorqueFade
from services.gateway.watchdog import CommandSupervisor, hold_cause
from services.runtime import sleep_until


def take_perturbation(events: EventSink, lock, submit: Callable[[Perturbation], list[str]], key: str, payload: bytes) -> None:
    """A ``sim/perturb`` input for a simulated plant (this gateway's, or fri-mock's): applied under ``lock``,
    saturations as warnings, anything invalid rejected with an error event."""
    try:
        perturbation = decode(payload, Perturbation)
        with lock:
            warnings = submit(perturbation)
    except (InvalidMessage, PerturbationRejected) as exc:
        events.emit("error", "rejected", f"{exc}; nothing was applied", key=key)
        return
    for warning in warnings:
        events.emit("warning", "saturated", warning, key=key)


class GatewayNode:
    def __init__(self, bus: Bus, config: StackConfig) -> None:
        self.config = config
        self.gateway = config.gateway
        self.keys = Keys(config.ns, config.robot)
        self.sim = SimRobot(config.gateway, config.tool)
        self.events = EventSink(bus, self.keys, SOURCE)
        self.participants = set(config.gateway.lockstep_participants)
        self.supervisor = CommandSupervisor(config.gateway.watchdog_timeout_s, 1.0 / config.gateway.control_rate_hz)
        self._fade = TorqueFade(int(round(config.gateway.torque_fade_s * config.gateway.control_rate_hz)))
        # Re-entrant: on the in-process bus a command can arrive inside the gateway's own publish.
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._command: JointTorqueCommand | None = None
        self._command_arrived_ns = 0
        self._acks: set[str] = set()
        self._hold_q: np.ndarray | None = None
        self._last_progress = time.monotonic()
        self._stop = threading.Event()
        self.stop_at_seq: int | None = None
        """Lockstep: do not step past this seq (composed runs of a fixed length)."""
        self._threads: list[threading.Thread] = []
        self._put_state = bus.publisher(self.keys.state, control=True)
        self._put_truth = bus.publisher(self.keys.sim_truth, control=True)
        bus.subscribe(self.keys.command, self._on_command)
        bus.subscribe(self.keys.perturb, self._on_perturb)
        bus.subscribe(self.keys.clock_ack, self._on_ack)
        bus.queryable(self.keys.key("gateway", "config"), lambda k, p: encode(self.config.gateway))
        bus.declare_token(self.keys.alive(SOURCE))

    # -- inputs -------------------------------------------------------------------------------------

    def _on_command(self, key: str, payload: bytes) -> None:
        command = self.events.decode(payload, JointTorqueCommand, key, "command ignored")
        if command is None:
            return
        with self._cond:
            if self._command is None or command.seq >= self._command.seq:
                self._command = command
                self._command_arrived_ns = time.perf_counter_ns()
            if self.gateway.mode == "lockstep":
                self._try_step_locked()
            else:
                self._cond.notify_all()

    def _on_ack(self, key: str, payload: bytes) -> None:
        ack = self.events.decode(payload, TickAck, key)
        if ack is None:
            return
        with self._cond:
            if ack.seq == self.sim.seq:
                self._acks.add(ack.source)
                if self.gateway.mode == "lockstep":
                    self._try_step_locked()

    def _on_perturb(self, key: str, payload: bytes) -> None:
        take_perturbation(self.events, self._lock, self.sim.submit_perturbation, key, payload)

    # -- lockstep -----------------------------------------------------------------------------------

    def _encode_locked(self) -> tuple[bytes, bytes]:
        counts = self.supervisor.counts
        return encode(self.sim.state(self.gateway.mode, self.supervisor.holding, counts)), encode(self.sim.truth())

    def _send(self, payloads: tuple[bytes, bytes]) -> None:
        self._put_state(payloads[0])
        self._put_truth(payloads[1])

    def _publish_locked(self) -> None:
        self._send(self._encode_locked())

    def _publish(self) -> None:
        """Publish the current state without holding the lock while it is delivered: on the in-process bus
        the whole lockstep session runs inside the first publication, and inputs must still get in."""
        with self._lock:
            payloads = self._encode_locked()
        self._send(payloads)

    def _try_step_locked(self) -> None:
        command = self._command
        if command is None or command.seq != self.sim.seq or not self.participants <= self._acks:
            return
        if self._stop.is_set():
            return
        if self.stop_at_seq is not None and self.sim.seq >= self.stop_at_seq:
            return
        self.supervisor.fresh += 1
        self.sim.step(np.asarray(command.tau_nm))
        self._acks.clear()
        self._last_progress = time.monotonic()
        self._publish_locked()

    def _kick_loop(self) -> None:
        self._publish()  # the clock's first state
        warned = False
        while not self._stop.wait(0.2):
            payloads = None
            with self._lock:
                idle = time.monotonic() - self._last_progress
                if idle > 0.2:
                    payloads = self._encode_locked()  # same seq again: answered, not stepped twice
                if idle > self.gateway.lockstep_stall_warning_s and not warned:
                    waiting = sorted({"controller"} | (self.participants - self._acks))
                    self.events.emit("warning", "lockstep_waiting",
                                     f"step {self.sim.seq} waits for {', '.join(waiting)}", seq=self.sim.seq)
                    warned = True
                elif idle <= 0.2:
                    warned = False
            if payloads is not None:
                self._send(payloads)

    # -- realtime -----------------------------------------------------------------------------------

    def _hold_torque(self) -> np.ndarray:
        """Gravity compensation (by the robot) plus joint damping and a gentle pull to the hold pose."""
        q, dq = self.sim.q, self.sim.dq
        tau = self.gateway.hold_stiffness_nm_rad * (self._hold_q - q) - self.gateway.hold_damping_nm_s_rad * dq
        # Where the robot does not compensate gravity itself, the controller did: the hold must take that over.
        return tau if self.sim.gravity_compensation else tau + self.sim.gravity_torque()

    def _realtime_loop(self) -> None:
        period_ns = self.sim.period_ns
        window_ns = int(period_ns * self.gateway.command_window)
        start = time.perf_counter_ns()
        k = 0
        while not self._stop.is_set():
            deadline = start + k * period_ns
            with self._cond:
                seq = self.sim.seq
                self._publish_locked()
                while not self._stop.is_set():
                    if self._command is not None and self._command.seq == seq:
                        break
                    remaining = deadline + window_ns - time.perf_counter_ns()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining * 1e-9)
                decision = self.supervisor.select(seq, self._command)
                if decision.event == "hold":
                    self._hold_q = self.sim.q
                    newest = self._command
                    since_s = None if newest is None else (time.perf_counter_ns() - self._command_arrived_ns) * 1e-9
                    cause = hold_cause(seq, None if newest is None else newest.seq, since_s,
                                       self.gateway.watchdog_timeout_s, 1e9 / period_ns)
                    self.events.emit("warning", "watchdog_hold",
                                     f"no fresh command for {self.gateway.watchdog_timeout_s * 1e3:.0f} ms: holding the "
                                     f"arm; {cause}", seq=seq, stamp_ns=self.sim.stamp_ns)
                elif decision.event == "resume":
                    self.events.emit("info", "watchdog_resume", "fresh commands again: control resumed",
                                     seq=seq, stamp_ns=self.sim.stamp_ns)
                if decision.command is not None:
                    tau = self._fade.apply("command", np.asarray(decision.command.tau_nm))
                elif decision.hold:
                    tau = self._fade.apply("hold", self._hold_torque())
                else:
                    tau = self._fade.apply("zero", np.zeros(7))  # a stale torque is never reapplied: it fades out
                self.sim.step(tau)
            k += 1
            next_deadline = start + k * period_ns
            now = time.perf_counter_ns()
            if now - next_deadline > 50 * period_ns:
                # Far behind (the machine stalled): re-anchor the schedule instead of racing to catch up.
                start, k = now, 0
                continue
            sleep_until(next_deadline)

    # -- lifecycle ----------------------------------------------------------------------------------

    def start(self, *, background: bool = True) -> None:
        """Start the clock. ``background=False`` (lockstep on the in-process bus) runs the session
        in this call, until ``stop_at_seq``."""
        if not background:
            if self.gateway.mode == "lockstep":
                self._publish()
            else:
                self._realtime_loop()
            return
        if self.gateway.mode == "realtime":
            gc.collect()
            gc.freeze()  # what exists now (models, modules) is never scanned again: shorter collection pauses
            # Another thread holding the GIL (a zenoh callback, the bus's outbox) keeps it for up to the switch
            # interval, 5 ms by default, while the clock waits to wake: ask for a hand-over after 0.2 ms instead.
            sys.setswitchinterval(0.0002)
        target = self._kick_loop if self.gateway.mode == "lockstep" else self._realtime_loop
        thread = threading.Thread(target=target, name=f"gateway-{self.gateway.mode}", daemon=True)
        self._threads.append(thread)
        thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for thread in self._threads:
            thread.join(timeout=2.0)
