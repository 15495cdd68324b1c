"""fri-mock's pure core: the robot controller's side of FRI, with the MuJoCo plant of the sim backend behind it.

The node calls ``tick`` at every send deadline (absolute schedule) and ``on_datagram`` for every reply; both take
the time as an argument, so the core has no clock of its own. One tick closes the cycle of the message sent
last, rates the connection, walks the session, steps the plant one send period and builds the next message.

Session (enum names as KUKA's):
- MONITORING_WAIT until the quality window is full and quality is GOOD or EXCELLENT, then MONITORING_READY.
- COMMANDING_WAIT on request (``start``) or ``auto_start_s`` after READY; the robot holds its position, the IPO
  position is that hold, and every reply must mirror it (plus the mode's payload). After ``commanding_wait_s``
  of valid replies: COMMANDING_ACTIVE.
- Commanding ends (back to MONITORING_WAIT, or READY when quality is still GOOD) on quality below GOOD, on an
  invalid reply, or on ``stop``; ``close`` sends IDLE, ``open`` starts over.

Quality, over the last ``quality_window`` cycles. A cycle's reply is *on time* when it arrives within
``on_time_fraction`` of the send period, *late* when after that but before the next send, *missing* when it
does not arrive before the next send, *invalid* when it breaks a rule below. Then, first rule that holds:
POOR: the last ``poor_consecutive_missing`` cycles all missing or invalid, or more than ``poor_missing_fraction``
missing or invalid; FAIR: more than ``fair_missing_fraction`` missing or invalid, or more than
``fair_late_fraction`` late; EXCELLENT: none missing or invalid and at most ``excellent_late_fraction`` late;
GOOD otherwise. (KUKA does not publish its rules; these are the emulator's.)

A reply is invalid when: it does not decode, lacks a required field or carries a wrong message id; it reflects
a counter the robot never sent, or answers a message twice; the client's counter repeats or goes back (a
reset to 0 is a new client, a forward gap means lost replies); while commanding it lacks the mode's payload
(TORQUE: joint position and joint torque; WRENCH: joint position and wrench; JOINT_POSITION: joint position),
carries another mode's payload, has other than 7 finite joint values, a torque beyond the joint's limit, a
joint position step over ``vmax * dt * (1 + position_step_tolerance)``, a joint position further than
``max_axis_delta_rad`` from the measured one, or (COMMANDING_WAIT) a joint position that is not the IPO position.

Plant, per send period: outside commanding (and in JOINT_POSITION / WRENCH modes, towards the commanded
position) a critically damped joint servo at ``hold_frequency_hz`` holds the arm, with gravity compensated. In
TORQUE mode: gravity compensation + ``K (q_cmd - q) - D dq`` (joint impedance, zero by default) + the overlay,
clamped to the joint torque limits. A missing reply keeps the last valid command. The robot's external torque
estimate is the simulated one (perturbation and contacts) in KUKA's sign (``external_torque_sign``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import msgspec
import mujoco
import numpy as np

from common.config import StackConfig
from common.fri import fri_messages_pb2 as pb
from common.fri import wire
from common.fri.wire import (
    COMMANDING_ACTIVE,
    COMMANDING_WAIT,
    COUNTER_MODULO,
    EXCELLENT,
    FAIR,
    GOOD,
    IDLE,
    MONITOR_MESSAGE_ID,
    MONITORING_READY,
    MONITORING_WAIT,
    N_JOINTS,
    POOR,
    FriWireError,
)
from common.geometry import matrix_from_quat
from common.messages import Event, FriMockStatus, Perturbation
from common.robot_model import TORQUE_LIMIT_NM, VELOCITY_LIMIT_RAD_S
from services.gateway.sim_core import SimRobot

SOURCE = "fri_mock"
MODES = {"none": 0, "joint_position": 1, "wrench": 2, "torque": 3}
CONTROL_MODE_FOR = {0: 3, 1: 0, 2: 1, 3: 2}  # command mode -> the control mode it needs (3: NO_CONTROLMODE)
OUTCOMES = ("on_time", "late", "missing", "invalid")


class Invalid(ValueError):
    """A reply that breaks a rule of the emulated controller."""


@dataclass
class _Reply:
    outcome: str
    latency_ns: int = 0
    q_cmd: list[float] | None = None
    tau: list[float] | None = None
    reason: str = ""


def _joints(vector: pb.JointVector, field: str) -> list[float]:
    try:
        return wire.joint_values(vector, field)
    except FriWireError as exc:
        raise Invalid(str(exc)) from None


class MockController:
    """The emulated KUKA controller: session, quality, reply validation and the plant."""

    def __init__(self, config: StackConfig | None = None, epoch_ns: int = 0) -> None:
        config = config or StackConfig()
        self.cfg = m = config.fri_mock
        self.features = wire.features(m.version)
        self.period_ns = m.send_period_ms * 1_000_000
        self.period_s = m.send_period_ms * 1e-3
        plant = msgspec.structs.replace(config.gateway, control_rate_hz=1000.0 / m.send_period_ms, gravity_compensation=True)
        self.sim = SimRobot(plant, config.tool)
        self.epoch_ns = epoch_ns
        self.mode = MODES[m.command_mode]
        self.session = MONITORING_WAIT
        self.quality = POOR
        self.k = 0
        """Counter of the monitoring message sent last (the robot's own sequence counter)."""
        self.cycles = 0
        self._sent_ns: dict[int, int] = {}
        self._sent_any = False
        self._reply: _Reply | None = None
        self.window: deque[str] = deque(maxlen=m.quality_window)
        self.latencies: deque[int] = deque(maxlen=m.quality_window)
        self.client_counter: int | None = None
        self.stale_replies = 0
        self.invalid_total = 0
        self.last_invalid = ""
        self.overruns = 0
        self.entries = 0
        self._since_ns = 0
        """Robot time at which the current session state began."""
        self._requests: deque[str] = deque()
        self.q_hold = self.sim.q
        self.ipo_q: list[float] | None = None
        self.q_cmd: list[float] | None = None
        self._q_cmd_k = 0
        self.tau_overlay = np.zeros(N_JOINTS)
        self._vmax = [float(v) for v in VELOCITY_LIMIT_RAD_S]
        self._tau_max = [float(v) for v in TORQUE_LIMIT_NM]
        self._full_m = np.zeros((self.sim.model.nv, self.sim.model.nv))
        self._msg = pb.MonitoringMessage()
        self._cmd = pb.CommandMessage()
        self.events: list[Event] = []

    # -- helpers ----------------------------------------------------------------------------------------

    @property
    def stamp_ns(self) -> int:
        return self.sim.stamp_ns

    def _emit(self, level: str, code: str, text: str) -> None:
        self.events.append(Event(level=level, code=code, message=text, seq=self.k, stamp_ns=self.stamp_ns, source=SOURCE))

    def drain_events(self) -> list[Event]:
        events, self.events = self.events, []
        return events

    def _set_session(self, new: int, why: str, level: str = "info") -> None:
        if new == self.session:
            return
        old = self.session
        self.session = new
        self._since_ns = self.stamp_ns
        if old == COMMANDING_ACTIVE or (old == COMMANDING_WAIT and new != COMMANDING_ACTIVE):
            self.q_hold = self.sim.q  # the robot stops and holds where it is
            self.q_cmd = None
        if new == COMMANDING_WAIT:
            self.q_hold = self.sim.q
            self.ipo_q = self.q_hold.tolist()
            self.q_cmd, self._q_cmd_k = list(self.ipo_q), self.k
            self.tau_overlay[:] = 0.0
        elif new == COMMANDING_ACTIVE:
            self.entries += 1
        elif new not in (COMMANDING_WAIT, COMMANDING_ACTIVE):
            self.ipo_q = None
            self.tau_overlay[:] = 0.0
        if new in (IDLE, MONITORING_WAIT) and old == IDLE:
            self.window.clear()
            self.latencies.clear()
        names = wire.SESSION_STATES
        self._emit(level, "fri_mock_state", f"session {names[old]} -> {names[new]}: {why}")

    # -- requests (control key) ---------------------------------------------------------------------------

    def request(self, action: str) -> tuple[bool, str]:
        """Check a control action now and queue it for the next tick. Returns (accepted, reason)."""
        s = wire.SESSION_STATES[self.session]
        allowed = {
            "start": self.session == MONITORING_READY,
            "stop": self.session in (COMMANDING_WAIT, COMMANDING_ACTIVE),
            "close": self.session != IDLE,
            "open": self.session == IDLE,
        }
        if action not in allowed:
            return False, f"unknown action {action!r}: use start, stop, close or open"
        if not allowed[action]:
            need = {"start": "MONITORING_READY (quality GOOD or better)", "stop": "COMMANDING_WAIT or COMMANDING_ACTIVE",
                    "close": "an open session", "open": "IDLE"}[action]
            reason = f"cannot {action} in {s} (quality {wire.QUALITIES[self.quality]}): needs {need}"
            self._emit("warning", "fri_mock_refused", reason)
            return False, reason
        self._requests.append(action)
        return True, f"{action} queued in {s}"

    def submit_perturbation(self, perturbation: Perturbation) -> list[str]:
        return self.sim.submit_perturbation(perturbation)

    # -- replies --------------------------------------------------------------------------------------------

    @property
    def replied(self) -> bool:
        """A reply (valid or not) to the message sent last has arrived."""
        return self._reply is not None

    def mark_sent(self, now_ns: int) -> None:
        """The node is about to send message ``k``: its send time, for the reply's latency."""
        self._sent_ns[self.k] = now_ns
        self._sent_any = True
        if len(self._sent_ns) > 64:
            for old in [c for c in self._sent_ns if (self.k - c) % COUNTER_MODULO > 32]:
                del self._sent_ns[old]

    def on_datagram(self, data: bytes, now_ns: int) -> None:
        """Validate one datagram from the client; its outcome counts for the cycle it answers."""
        if self.session == IDLE:
            return  # a closed session expects nothing
        try:
            msg = wire.decode_command(data, self._cmd, self.features)
        except FriWireError as exc:
            self._invalid(str(exc))
            return
        h = msg.header
        if h.reflected_sequence_counter != self.k:
            behind = (self.k - h.reflected_sequence_counter) % COUNTER_MODULO
            if self._sent_any and 0 < behind < min(self.cycles, 100_000):
                self.stale_replies += 1  # the answer to an older message, after its cycle closed
                self._track_counter(h.sequence_counter)
                return
            self._invalid(f"reply reflects counter {h.reflected_sequence_counter}, which the robot never sent (last {self.k})")
            return
        if self._reply is not None:
            self._invalid(f"second reply to monitoring message {self.k}")
            return
        try:
            self._track_counter(h.sequence_counter, strict=True)
            q_cmd, tau = self._validate(msg)
        except Invalid as exc:
            self._invalid(str(exc))
            return
        latency = now_ns - self._sent_ns.get(self.k, now_ns)
        outcome = "on_time" if latency <= self.cfg.on_time_fraction * self.period_ns else "late"
        self._reply = _Reply(outcome, latency, q_cmd, tau)

    def _invalid(self, reason: str) -> None:
        self.invalid_total += 1
        self.last_invalid = reason
        if self._reply is None or self._reply.outcome != "invalid":
            self._reply = _Reply("invalid", reason=reason)
            self._emit("warning", "fri_mock_invalid_reply", f"invalid reply to message {self.k}: {reason}")

    def _track_counter(self, counter: int, strict: bool = False) -> None:
        last = self.client_counter
        if last is not None and counter != (last + 1) % COUNTER_MODULO:
            gap = (counter - last) % COUNTER_MODULO
            if counter == 0:
                self._emit("info", "fri_mock_client_reset", f"client counter restarted at 0 (was {last})")
            elif 1 < gap < 1000:
                self._emit("warning", "fri_mock_replies_lost", f"client counter jumped {last} -> {counter}: "
                           f"{gap - 1} reply(ies) lost")
            elif strict:
                raise Invalid(f"client sequence counter went from {last} to {counter}")
        self.client_counter = counter

    def _validate(self, msg: pb.CommandMessage) -> tuple[list[float] | None, list[float] | None]:
        """The per-state, per-mode payload rules. Returns (joint position, torque) to apply."""
        d = msg.command_data
        has = {f: d.HasField(f) for f in ("joint_position", "joint_torque", "wrench_feed_forward", "cartesian_pose")}
        q_cmd = _joints(d.joint_position, "command_data.joint_position") if has["joint_position"] else None
        tau = _joints(d.joint_torque, "command_data.joint_torque") if has["joint_torque"] else None
        if self.session not in (COMMANDING_WAIT, COMMANDING_ACTIVE):
            return None, None  # monitoring: a header is enough, payload is not applied
        mode_name = wire.COMMAND_MODES[self.mode]
        needs = {3: ("joint_position", "joint_torque"), 2: ("joint_position", "wrench_feed_forward"), 1: ("joint_position",),
                 0: ()}[self.mode]
        for field in needs:
            if not has[field]:
                raise Invalid(f"{mode_name} mode needs command_data.{field} in {wire.SESSION_STATES[self.session]}")
        for field, present in has.items():
            if present and field not in needs:
                raise Invalid(f"command_data.{field} is not allowed in {mode_name} mode")
        if has["wrench_feed_forward"] and len(d.wrench_feed_forward.element) != 6:
            raise Invalid(f"wrench_feed_forward has {len(d.wrench_feed_forward.element)} values, not 6")
        if tau is not None:
            for i, (t, lim) in enumerate(zip(tau, self._tau_max, strict=True)):
                if abs(t) > lim:
                    raise Invalid(f"joint_torque[{i}] = {t:.1f} N m exceeds the joint's limit {lim:g} N m")
        if q_cmd is None:
            return None, tau
        if self.session == COMMANDING_WAIT:
            worst = max(abs(a - b) for a, b in zip(q_cmd, self.ipo_q, strict=True))
            if worst > self.cfg.mirror_tolerance_rad:
                raise Invalid(f"COMMANDING_WAIT: joint_position is {worst:.2e} rad off the IPO position (must mirror it)")
            return q_cmd, tau
        q = self.sim.data.qpos[self.sim.qadr]
        for i, (a, b) in enumerate(zip(q_cmd, q, strict=True)):
            if abs(a - b) > self.cfg.max_axis_delta_rad:
                raise Invalid(f"illegal axis delta: joint {i + 1} commanded {a:.4f} rad, measured {b:.4f} rad "
                              f"(more than {self.cfg.max_axis_delta_rad:g} rad apart)")
        if self.q_cmd is not None:
            dt = max(1, (self.k - self._q_cmd_k) % COUNTER_MODULO) * self.period_s
            scale = 1.0 + self.cfg.position_step_tolerance
            for i, (a, b, vmax) in enumerate(zip(q_cmd, self.q_cmd, self._vmax, strict=True)):
                if abs(a - b) > vmax * dt * scale:
                    raise Invalid(f"joint {i + 1} position step {a - b:+.5f} rad in {dt * 1e3:g} ms exceeds vmax * dt "
                                  f"({vmax * dt:.5f} rad)")
        return q_cmd, tau

    # -- quality --------------------------------------------------------------------------------------------

    def _rate(self) -> int:
        n = len(self.window)
        if n == 0:
            return POOR
        counts = {o: 0 for o in OUTCOMES}
        for o in self.window:
            counts[o] += 1
        bad = counts["missing"] + counts["invalid"]
        trailing = 0
        for o in reversed(self.window):
            if o in ("missing", "invalid"):
                trailing += 1
            else:
                break
        c = self.cfg
        if trailing >= c.poor_consecutive_missing or bad > c.poor_missing_fraction * n:
            return POOR
        if bad > c.fair_missing_fraction * n or counts["late"] > c.fair_late_fraction * n:
            return FAIR
        if bad == 0 and counts["late"] <= c.excellent_late_fraction * n:
            return EXCELLENT
        return GOOD

    # -- one send period ------------------------------------------------------------------------------------

    def tick(self, now_ns: int) -> bytes:
        """Close the cycle of message ``k``, walk the session, step the plant, build message ``k + 1``."""
        reply = self._reply
        self._reply = None
        if self._sent_any and self.session != IDLE:
            outcome = reply.outcome if reply is not None else "missing"
            self.window.append(outcome)
            if reply is not None and outcome in ("on_time", "late"):
                self.latencies.append(reply.latency_ns)
            if reply is not None and outcome in ("on_time", "late") and self.session in (COMMANDING_WAIT, COMMANDING_ACTIVE):
                if reply.q_cmd is not None:
                    self.q_cmd, self._q_cmd_k = reply.q_cmd, self.k
                if reply.tau is not None and self.session == COMMANDING_ACTIVE:
                    self.tau_overlay[:] = reply.tau
            quality = self._rate()
            if quality != self.quality:
                level = "warning" if quality < self.quality and quality < GOOD else "info"
                self._emit(level, "fri_mock_quality", f"connection quality {wire.QUALITIES[self.quality]} -> "
                           f"{wire.QUALITIES[quality]} ({self._window_text()})")
                self.quality = quality
            self._walk(reply)
        else:
            self._walk(None)
        self._step_plant()
        self.k = (self.k + 1) % COUNTER_MODULO
        self.cycles += 1
        return self._build()

    def _window_text(self) -> str:
        counts = {o: 0 for o in OUTCOMES}
        for o in self.window:
            counts[o] += 1
        return ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in counts.items()) + f" of the last {len(self.window)} cycles"

    def _walk(self, reply: _Reply | None) -> None:
        c = self.cfg
        while self._requests:
            action = self._requests.popleft()
            if action == "close" and self.session != IDLE:
                self._set_session(IDLE, "closed on request", "warning")
            elif action == "open" and self.session == IDLE:
                self.quality = POOR
                self._set_session(MONITORING_WAIT, "opened on request")
            elif action == "stop" and self.session in (COMMANDING_WAIT, COMMANDING_ACTIVE):
                self._set_session(MONITORING_READY if self.quality >= GOOD else MONITORING_WAIT, "commanding stopped on request")
            elif action == "start" and self.session == MONITORING_READY:
                self._set_session(COMMANDING_WAIT, "commanding requested")
            else:
                self._emit("warning", "fri_mock_refused", f"{action} dropped: the session is now "
                           f"{wire.SESSION_STATES[self.session]}")
        elapsed_s = (self.stamp_ns - self._since_ns) * 1e-9
        s = self.session
        if s == IDLE:
            return
        if s in (COMMANDING_WAIT, COMMANDING_ACTIVE):
            back = MONITORING_READY if self.quality >= GOOD else MONITORING_WAIT
            if reply is not None and reply.outcome == "invalid":
                self._set_session(back, f"commanding aborted: invalid reply ({reply.reason})", "error")
            elif self.quality < GOOD:
                self._set_session(MONITORING_WAIT, f"commanding aborted: quality {wire.QUALITIES[self.quality]} "
                                  f"({self._window_text()})", "error")
            elif s == COMMANDING_WAIT and elapsed_s >= c.commanding_wait_s and reply is not None:
                self._set_session(COMMANDING_ACTIVE, f"synchronised for {elapsed_s:.3f} s")
            return
        if s == MONITORING_WAIT:
            if len(self.window) >= c.quality_window and self.quality >= GOOD:
                self._set_session(MONITORING_READY, f"quality {wire.QUALITIES[self.quality]}")
            return
        # MONITORING_READY
        if self.quality < GOOD:
            self._set_session(MONITORING_WAIT, f"quality {wire.QUALITIES[self.quality]}", "warning")
        elif c.auto_start_s is not None and (self.entries == 0 or c.auto_reenter) and elapsed_s >= c.auto_start_s:
            self._set_session(COMMANDING_WAIT, f"automatic start after {elapsed_s:.2f} s in MONITORING_READY")

    def _servo(self, target: np.ndarray) -> np.ndarray:
        """The robot's own position control: every joint critically damped at ``hold_frequency_hz``.

        The PD acceleration times the full joint-space inertia M(q) (computed torque), so the joints do not couple:
        a per-joint mass (M's diagonal) let the coupling through the wrist, and at a 4 ms send period that servo
        grew any departure from rest (1e-17 rad/s to 1.6 rad/s in 35 steps)."""
        d, v = self.sim.data, self.sim.vadr
        mujoco.mj_fullM(self.sim.model, d, self._full_m)
        # The discrete servo (one torque held per send period) is well damped for w dt up to about 0.25: capped there.
        w = min(2.0 * math.pi * self.cfg.hold_frequency_hz, 0.25 / self.period_s)
        q, dq = d.qpos[self.sim.qadr], d.qvel[v]
        return self._full_m[np.ix_(v, v)] @ (w * w * (target - q) - 2.0 * w * dq)

    def _step_plant(self) -> None:
        if self.session == COMMANDING_ACTIVE and self.mode == 3:
            d = self.sim.data
            q, dq = d.qpos[self.sim.qadr], d.qvel[self.sim.vadr]
            target = np.asarray(self.q_cmd) if self.q_cmd is not None else q
            tau = (self.cfg.joint_stiffness_nm_rad * (target - q) - self.cfg.joint_damping_nm_s_rad * dq
                   + self.tau_overlay)
        elif self.session == COMMANDING_ACTIVE and self.mode in (1, 2) and self.q_cmd is not None:
            tau = self._servo(np.asarray(self.q_cmd))
        else:
            tau = self._servo(self.q_hold)
        self.sim.step(tau)

    # -- the monitoring message -----------------------------------------------------------------------------

    def _build(self) -> bytes:
        f = self.features
        m = self._msg
        m.Clear()
        m.header.message_id = MONITOR_MESSAGE_ID
        m.header.sequence_counter = self.k
        m.header.reflected_sequence_counter = self.client_counter or 0
        state = self.sim.state()
        info = m.robot_info
        info.number_of_joints = N_JOINTS
        info.safety_state = 0
        info.drive_state.extend([2] * N_JOINTS)
        info.operation_mode = 2
        info.control_mode = CONTROL_MODE_FOR[self.mode]
        md = m.monitor_data
        md.measured_joint_position.value.extend(state.q_rad)
        md.measured_torque.value.extend(state.tau_measured_nm)
        if f.commanded_joint_position:
            md.commanded_joint_position.value.extend(self.q_cmd if self.q_cmd is not None else self.q_hold.tolist())
        md.commanded_torque.value.extend(self.tau_overlay.tolist())
        sign = float(self.cfg.external_torque_sign)
        md.external_torque.value.extend([sign * t for t in state.tau_external_nm])
        if f.external_force:
            truth = self.sim.truth()
            w = np.add(truth.wrench_applied_tool_base, truth.wrench_contact_tool_base)
            R = matrix_from_quat(np.asarray(state.pose_tool_base.quat_wxyz))
            md.external_force.element.extend((sign * np.concatenate([R.T @ w[:3], R.T @ w[3:]])).tolist())
        if f.cartesian_pose:
            pose = state.pose_flange_base
            md.measured_cartesian_pose.name = ""
            md.measured_cartesian_pose.values.extend([1000.0 * x for x in pose.position_m] + list(pose.quat_wxyz))
            md.measured_redundancy.strategy = 0
            md.measured_redundancy.value = state.q_rad[2]
        stamp = self.epoch_ns + self.stamp_ns
        md.timestamp.sec = stamp // 1_000_000_000
        md.timestamp.nanosec = stamp % 1_000_000_000
        ci = m.connection_info
        ci.session_state = self.session
        ci.quality = self.quality
        ci.send_period_ms = self.cfg.send_period_ms
        ci.receive_multiplier = 1
        ipo = m.ipo_data
        if self.session in (COMMANDING_WAIT, COMMANDING_ACTIVE) and self.ipo_q is not None:
            ipo.joint_position.value.extend(self.ipo_q)
        ipo.command_mode = self.mode
        ipo.overlay_type = 1 if self.mode else 0
        on_time = sum(1 for o in self.window if o == "on_time")
        ipo.tracking_performance = on_time / len(self.window) if self.session == COMMANDING_ACTIVE and self.window else 0.0
        return wire.encode_monitoring(m, f)

    # -- status ---------------------------------------------------------------------------------------------

    def status(self) -> FriMockStatus:
        counts = {o: 0 for o in OUTCOMES}
        for o in self.window:
            counts[o] += 1
        lat = np.asarray(self.latencies, dtype=float) * 1e-3
        return FriMockStatus(
            seq=self.k, stamp_ns=self.stamp_ns, source=SOURCE,
            session_state=wire.SESSION_STATES[self.session], quality=wire.QUALITIES[self.quality],
            command_mode=wire.COMMAND_MODES[self.mode], send_period_s=self.period_s,
            window_cycles=len(self.window), on_time=counts["on_time"], late=counts["late"], missing=counts["missing"],
            invalid=counts["invalid"],
            latency_median_us=float(np.median(lat)) if lat.size else 0.0,
            latency_p99_us=float(np.percentile(lat, 99)) if lat.size else 0.0,
            cycles=self.cycles, schedule_overruns=self.overruns, last_invalid_reason=self.last_invalid,
        )
