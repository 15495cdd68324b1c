"""The FRI gateway's pure core: monitoring datagrams in, command datagrams, robot states and events out.

No sockets and no wall clock: the node hands in each datagram with the time it arrived (used only to space
out repeating warnings), and the controller's commands as they come. Robot time is the robot's: its counter
and timestamp.

Reply policy, per monitoring message (section 3 of the fact sheet):
- IDLE: no reply. Other states: a reply to every ``receiveMultiplier``-th message.
- MONITORING_WAIT / _READY: header only (2.x), or the robot's ``commandedJointPosition`` echoed (1.x, as KUKA's
  client does).
- COMMANDING_WAIT: the IPO joint position mirrored, plus zero torque (TORQUE) or zero wrench (WRENCH).
- COMMANDING_ACTIVE, TORQUE: a joint position that follows the measured one (each step at most
  ``position_step_fraction * vmax * dt``) and the overlay torque: the newest controller command, scaled by the
  ramp and clamped to ``torque_limit_nm``, or zero while held. Other command modes: the stack only sends
  torques, so the IPO path is mirrored (JOINT_POSITION, CARTESIAN_POSE) or the position followed with zero
  wrench (WRENCH), with an event.

Holds (zero overlay, the joint position still follows the measurement), each announced by an event:
- ``start_guard``: the first ``start_guard_s`` of every entry into COMMANDING_ACTIVE;
- ``reentry``: after the session re-enters COMMANDING_ACTIVE, until ``resume`` (``hold_on_reentry``);
- ``velocity_limit``: a measured joint speed above ``velocity_limit_fraction * vmax``, until ``resume``;
- ``stale_command``: no controller command younger than ``stale_timeout_s`` (robot time); ends by itself;
- ``safety_state``: the robot reports a safety stop; ends by itself.
After every hold the torque ramps in over ``torque_ramp_s``.

``RobotState.seq`` is the gateway's own step count, advanced by the robot's counter difference (lost messages
show as gaps; a counter reset or wrap never makes it go backwards). The controller answers with that seq, so a
command's age is ``(seq - command.seq)`` steps of robot time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

from common.config import FriConfig
from common.fri import fri_messages_pb2 as pb
from common.fri import wire
from common.fri.wire import (
    COMMAND_MESSAGE_ID,
    COMMANDING_ACTIVE,
    COMMANDING_WAIT,
    COUNTER_MODULO,
    IDLE,
    N_JOINTS,
    FriWireError,
)
from common.messages import Event, FriResume, FriStatus, JointTorqueCommand, Pose, RobotState
from common.robot_model import VELOCITY_LIMIT_RAD_S

SOURCE = "gateway"
#: A counter jump larger than this (or backwards) is taken as a new robot session, not as lost messages.
MAX_COUNTER_GAP = 1000
CMD_NONE, CMD_JOINT_POSITION, CMD_WRENCH, CMD_TORQUE, CMD_CARTESIAN_POSE = range(5)
SAFETY_NORMAL = 0

Level = Literal["info", "warning", "error"]


class Kinematics(Protocol):
    def poses(self, q_rad: list[float]) -> tuple[Pose, Pose]:
        """Flange and tool (TCP) poses in the base frame at ``q_rad``."""
        ...


class PinocchioKinematics:
    """Forward kinematics of the same model the controller uses (sites ``flange`` and ``tcp``)."""

    def __init__(self, tool=None) -> None:
        import numpy as np
        import pinocchio as pin

        from common.geometry import quat_from_matrix
        from common.robot_model import FLANGE_SITE, TCP_SITE, load_pinocchio

        self._np, self._pin, self._quat = np, pin, quat_from_matrix
        self.model = load_pinocchio(tool)
        self.data = self.model.createData()
        self._frames = (self.model.getFrameId(FLANGE_SITE), self.model.getFrameId(TCP_SITE))

    def poses(self, q_rad: list[float]) -> tuple[Pose, Pose]:
        self._pin.framesForwardKinematics(self.model, self.data, self._np.asarray(q_rad))
        out = []
        for frame in self._frames:
            oMf = self.data.oMf[frame]
            out.append(Pose(oMf.translation.tolist(), self._quat(oMf.rotation).tolist()))
        return out[0], out[1]


@dataclass
class _Robot:
    """What the last accepted monitoring message said."""

    session: int = IDLE
    quality: int = 0
    safety: int = SAFETY_NORMAL
    operation_mode: int = -1
    control_mode: int = -1
    command_mode: int = -1
    overlay_type: int = -1
    drive: str = ""
    drives: tuple[int, ...] = ()
    send_period_s: float = 0.001
    multiplier: int = 1
    counter: int = 0
    q: list[float] | None = None
    tau_measured: list[float] | None = None
    tau_external: list[float] | None = None
    tau_commanded: list[float] | None = None
    q_commanded: list[float] | None = None
    ipo_q: list[float] | None = None
    wrench: list[float] | None = None
    tracking: float = 0.0


def _fmt(value: int | str, names: tuple[str, ...] | None) -> str:
    if value in (-1, ""):
        return "unknown"
    return wire.name_of(names, value) if names and isinstance(value, int) else str(value)


def _drive_summary(drives) -> str:
    if not drives:
        return ""
    if all(d == 2 for d in drives):
        return "ACTIVE"
    if all(d == 0 for d in drives):
        return "OFF"
    return "TRANSITIONING"


def _joints(vector: pb.JointVector, field: str) -> list[float]:
    """The 7 finite values of a joint vector (fast path; the detailed reason comes from ``wire.joint_values``)."""
    values = list(vector.value)
    if len(values) == N_JOINTS:
        total = sum(values)
        if total - total == 0.0:  # NaN and inf (also a sum overflowing to inf) fail this
            return values
    return wire.joint_values(vector, field)


class FriGatewayCore:
    """Session handling, counters, reply building and every safety rule of the FRI backend."""

    def __init__(self, config: FriConfig | None = None, kinematics: Kinematics | None = None) -> None:
        self.cfg = config or FriConfig()
        self.features = wire.features(self.cfg.version)
        self.kinematics = kinematics
        self._vmax = [float(v) for v in VELOCITY_LIMIT_RAD_S]
        self._tau_max = [float(v) for v in self.cfg.torque_limit_nm]
        self._msg = pb.MonitoringMessage()
        self._reply = pb.CommandMessage()
        self._reply.header.message_id = COMMAND_MESSAGE_ID
        self.robot = _Robot()
        self._started = False
        self.seq = 0
        self.stamp_ns = 0
        self._client_counter = 0
        self._rx_count = 0
        self.dq = [0.0] * N_JOINTS
        self._q_prev: list[float] | None = None
        self._command: JointTorqueCommand | None = None
        self._entries = 0
        self._active_since_ns = 0
        self._latched: str = ""
        self._hold_reason: str = "not_commanding"
        self._ramp_start_ns: int | None = None
        self._ramp = 0.0
        self._q_sent: list[float] | None = None
        self._q_sent_seq = 0
        self._tau_sent = [0.0] * N_JOINTS
        self._q_sent_reply: list[float] | None = None
        self._replied = False
        self._command_age_s: float | None = None
        self._mode_warned: int | None = None
        self.fresh = self.late = self.missed = 0
        self.rejected = 0
        self.lost = 0
        self.dropped = 0
        """Datagrams the node dropped unanswered after a stall (only the newest of a backlog is answered)."""
        self.latency_us = 0.0
        self._have_state = False
        self.accepted = False
        """Whether the last datagram was accepted (then ``state()`` describes it)."""
        self._silent = False
        self._last_rx_ns: int | None = None
        self._throttle: dict[str, tuple[int, int]] = {}
        self._reported: dict[str, int | str] = {}
        self._book_pending = False
        self.events: list[Event] = []

    # -- events -----------------------------------------------------------------------------------------

    def _emit(self, level: Level, code: str, text: str, now_ns: int | None = None, key: str = "") -> None:
        """Queue an event; with ``now_ns`` it is a repeating one, sent at most every ``event_interval_s``."""
        if now_ns is not None:
            last, suppressed = self._throttle.get(code, (None, 0))
            if last is not None and now_ns - last < self.cfg.event_interval_s * 1e9:
                self._throttle[code] = (last, suppressed + 1)
                return
            self._throttle[code] = (now_ns, 0)
            if suppressed:
                text = f"{text} ({suppressed} more like it since the last report)"
        self.events.append(Event(level=level, code=code, message=text, key=key, seq=self.seq, stamp_ns=self.stamp_ns,
                                 source=SOURCE))

    def drain_events(self) -> list[Event]:
        self._bookkeep()
        events, self.events = self.events, []
        return events

    # -- inputs from the stack --------------------------------------------------------------------------

    def submit_command(self, command: JointTorqueCommand, key: str = "") -> bool:
        """Take the controller's newest command (already decoded and finite). Returns False when refused."""
        if command.seq > self.seq:
            self._emit("error", "rejected", f"command for step {command.seq} is ahead of the robot's step {self.seq}: "
                       "not from this gateway's session; ignored", now_ns=self._last_rx_ns or 0, key=key)
            return False
        if self._command is None or command.seq >= self._command.seq:
            self._command = command
        return True

    def resume(self, request: FriResume | None = None, key: str = "") -> tuple[bool, str]:
        """Clear a hold that needs a person (re-entry, velocity limit). Returns (accepted, what happened)."""
        who = f" ({request.source or 'unnamed'}{': ' + request.reason if request and request.reason else ''})" if request else ""
        if not self._latched:
            text = f"nothing to resume: no re-entry or velocity hold is active (hold: {self._hold_reason or 'none'})"
            self._emit("warning", "fri_resume_refused", text + who, key=key)
            return False, text
        if self.robot.session != COMMANDING_ACTIVE:
            text = (f"cannot resume while the session is {wire.name_of(wire.SESSION_STATES, self.robot.session)}: "
                    "resume acts on a hold in COMMANDING_ACTIVE")
            self._emit("warning", "fri_resume_refused", text + who, key=key)
            return False, text
        was = self._latched
        self._latched = ""
        text = f"resumed after the {was} hold: controller torques ramp in over {self.cfg.torque_ramp_s:g} s"
        self._emit("info", "fri_resumed", text + who, key=key)
        return True, text

    # -- the monitoring datagram ------------------------------------------------------------------------

    def on_datagram(self, data: bytes, now_ns: int, dropped: int = 0) -> bytes | None:
        """Handle one datagram from the robot; returns the reply to send, or None (IDLE, skipped or rejected).

        ``dropped``: datagrams of a backlog the node skipped just before this one (not counted as lost).
        A rejected datagram changes nothing but the rejection count and an event.
        """
        self._bookkeep()  # of the previous message, before its parse is overwritten
        self._replied = False
        self.accepted = False
        try:
            msg = wire.decode_monitoring(data, self._msg, self.features)
            parsed = self._check(msg)
        except FriWireError as exc:
            self.rejected += 1
            self._emit("error", "fri_rejected", f"monitoring datagram rejected: {exc}; not answered", now_ns=now_ns)
            return None
        self._last_rx_ns = now_ns
        if self._silent:
            self._silent = False
            self._emit("info", "fri_traffic", "monitoring messages arrive again")
        self._accept(msg, parsed, dropped)
        self.accepted = True
        reply = self._build_reply(msg, now_ns)
        self._have_state = self.robot.q is not None
        return reply

    def _check(self, msg: pb.MonitoringMessage) -> tuple[list[float] | None, list[float] | None]:
        """Everything that can reject the message, before anything changes. Returns (q, ipo_q)."""
        if not msg.HasField("connection_info"):
            raise FriWireError("no connection_info: the session state is unknown")
        session = msg.connection_info.session_state
        counter = msg.header.sequence_counter
        if self._started and counter == self.robot.counter:
            raise FriWireError(f"duplicate of monitoring message {counter}")
        q = None
        md = msg.monitor_data
        if md.HasField("measured_joint_position"):
            q = _joints(md.measured_joint_position, "monitor_data.measured_joint_position")
        elif session != IDLE:
            raise FriWireError("no monitor_data.measured_joint_position outside IDLE")
        for field in ("measured_torque", "external_torque", "commanded_torque", "commanded_joint_position"):
            if md.HasField(field):
                _joints(getattr(md, field), f"monitor_data.{field}")
        ipo_q = None
        ipo = msg.ipo_data
        if ipo.HasField("joint_position"):
            ipo_q = _joints(ipo.joint_position, "ipo_data.joint_position")
        if session in (COMMANDING_WAIT, COMMANDING_ACTIVE) and not ipo.HasField("command_mode"):
            raise FriWireError(f"{wire.SESSION_STATES[session]} without ipo_data.command_mode: what to send is unknown")
        mode = ipo.command_mode if ipo.HasField("command_mode") else CMD_NONE
        if session == COMMANDING_WAIT and mode in (CMD_JOINT_POSITION, CMD_TORQUE, CMD_WRENCH) and ipo_q is None:
            raise FriWireError("COMMANDING_WAIT without ipo_data.joint_position: nothing to mirror")
        if md.HasField("external_force") and len(md.external_force.element) != 6:
            raise FriWireError(f"monitor_data.external_force has {len(md.external_force.element)} values, not 6")
        return q, ipo_q

    def _accept(self, msg: pb.MonitoringMessage, parsed: tuple[list[float] | None, list[float] | None], dropped: int) -> None:
        q, ipo_q = parsed
        r = self.robot
        ci, md, ipo, info = msg.connection_info, msg.monitor_data, msg.ipo_data, msg.robot_info
        counter = msg.header.sequence_counter
        # Steps: the robot's counter difference, so lost messages leave gaps and a reset never goes back.
        delta = 1
        if self._started:
            delta = (counter - r.counter) % COUNTER_MODULO
            if delta > MAX_COUNTER_GAP:
                self._emit("warning", "fri_counter_jump", f"robot counter jumped from {r.counter} to {counter}: "
                           "taken as a new robot session")
                delta = 1
                self._q_prev = None
            elif delta - 1 > dropped:
                self.lost += delta - 1 - dropped
                self._emit("warning", "fri_monitoring_lost", f"{delta - 1 - dropped} monitoring message(s) lost before "
                           f"{counter}", now_ns=self._last_rx_ns)
        previous_session = r.session if self._started else None
        r.counter = counter
        self.seq += delta if self._started else 0
        r.send_period_s = (ci.send_period_ms if ci.HasField("send_period_ms") and ci.send_period_ms > 0
                           else self.cfg.default_send_period_ms) * 1e-3
        r.multiplier = ci.receive_multiplier if ci.HasField("receive_multiplier") and ci.receive_multiplier > 0 else 1
        stamp = self.stamp_ns + int(round(delta * r.send_period_s * 1e9))
        if md.HasField("timestamp"):
            robot_stamp = md.timestamp.sec * 1_000_000_000 + md.timestamp.nanosec
            if robot_stamp > self.stamp_ns or not self._started:
                stamp = robot_stamp
        self.stamp_ns = stamp
        self._started = True
        # What the reply depends on; the rest of the message is read after the reply (``_bookkeep``).
        session = ci.session_state
        r.session, r.quality = session, ci.quality
        r.safety = info.safety_state if info.HasField("safety_state") else SAFETY_NORMAL
        r.command_mode = ipo.command_mode if ipo.HasField("command_mode") else -1
        r.ipo_q = ipo_q
        r.q_commanded = list(md.commanded_joint_position.value) if md.HasField("commanded_joint_position") else None
        self._book_pending = True
        # Velocity: low-passed finite difference over the robot's own time step.
        if q is not None:
            if self._q_prev is not None:
                dt = delta * r.send_period_s
                tau_f = self.cfg.velocity_filter_s
                alpha = 1.0 if tau_f <= 0.0 else 1.0 - math.exp(-dt / tau_f)
                self.dq = [v + alpha * ((a - b) / dt - v) for v, a, b in zip(self.dq, q, self._q_prev, strict=True)]
            self._q_prev = q
            r.q = q
        # Session transitions of the commanding phase.
        if previous_session != session:
            self._on_session_change(previous_session, session)

    def _bookkeep(self) -> None:
        """After the reply: the fields only the published state needs, and an event for every change the robot
        reports (session, quality, safety, modes, drives). Reads the message parsed last."""
        if not self._book_pending:
            return
        self._book_pending = False
        r, msg = self.robot, self._msg
        md, ipo, info = msg.monitor_data, msg.ipo_data, msg.robot_info
        r.operation_mode = info.operation_mode if info.HasField("operation_mode") else -1
        r.control_mode = info.control_mode if info.HasField("control_mode") else -1
        r.overlay_type = ipo.overlay_type if ipo.HasField("overlay_type") else -1
        r.drives = tuple(info.drive_state)
        r.drive = _drive_summary(r.drives)
        r.tracking = ipo.tracking_performance if ipo.HasField("tracking_performance") else 0.0
        r.tau_measured = list(md.measured_torque.value) if md.HasField("measured_torque") else None
        r.tau_external = list(md.external_torque.value) if md.HasField("external_torque") else None
        r.tau_commanded = list(md.commanded_torque.value) if md.HasField("commanded_torque") else None
        r.wrench = list(md.external_force.element) if md.HasField("external_force") else None
        commanding = r.session >= COMMANDING_WAIT
        for label, value, names, level in (
            ("session state", r.session, wire.SESSION_STATES, "info"),
            ("connection quality", r.quality, wire.QUALITIES, "warning" if r.quality < wire.GOOD and commanding else "info"),
            ("safety state", r.safety, wire.SAFETY_STATES, "error" if r.safety != SAFETY_NORMAL else "info"),
            ("operation mode", r.operation_mode, wire.OPERATION_MODES, "info"),
            ("control mode", r.control_mode, wire.CONTROL_MODES, "info"),
            ("client command mode", r.command_mode, wire.COMMAND_MODES, "info"),
            ("drive state", r.drive, None, "warning" if r.drive and r.drive != "ACTIVE" else "info"),
        ):
            old = self._reported.get(label, -1)
            if old != value:
                self._reported[label] = value
                self._emit(level, "fri_state", f"{label}: {_fmt(old, names)} -> {_fmt(value, names)}")

    def _on_session_change(self, old: int | None, new: int) -> None:
        if new == COMMANDING_WAIT:
            self._q_sent = self.robot.ipo_q
            self._q_sent_seq = self.seq
        if new == COMMANDING_ACTIVE:
            self._entries += 1
            self._active_since_ns = self.stamp_ns
            self._ramp_start_ns = None
            if self._entries > 1 and self.cfg.hold_on_reentry:
                self._latched = "reentry"
                self._emit("warning", "fri_reentry_hold", f"the session re-entered COMMANDING_ACTIVE (entry {self._entries}): "
                           "holding with zero overlay torque until resumed (impctl resume, or put on gateway/resume)")
            elif self.cfg.start_guard_s > 0.0:
                self._emit("info", "fri_start_guard", f"commanding active: zero overlay torque for the start guard of "
                           f"{self.cfg.start_guard_s:g} s")
        elif old == COMMANDING_ACTIVE:
            self._ramp_start_ns = None
            self._emit("warning", "fri_commanding_ended", f"the robot left COMMANDING_ACTIVE for "
                       f"{wire.name_of(wire.SESSION_STATES, new)} (quality {wire.name_of(wire.QUALITIES, self.robot.quality)})")
        if new == IDLE and old is not None:
            self._emit("warning", "fri_session_closed", "the robot closed the FRI session (IDLE): no replies until it reopens")
            self._q_prev = None

    # -- the reply --------------------------------------------------------------------------------------

    def _overlay(self, now_ns: int) -> list[float]:
        """The torque to send in COMMANDING_ACTIVE / TORQUE, after every hold rule, the ramp and the clamp."""
        r = self.robot
        cmd = self._command
        age = None if cmd is None else (self.seq - cmd.seq) * r.send_period_s
        self._command_age_s = age
        fresh = age is not None and 0.0 <= age <= self.cfg.stale_timeout_s + 1e-9
        if self._latched:
            reason = self._latched
        elif r.safety != SAFETY_NORMAL:
            reason = "safety_state"
        elif self.stamp_ns - self._active_since_ns < self.cfg.start_guard_s * 1e9 - 1:
            reason = "start_guard"
        elif not fresh:
            reason = "stale_command"
        else:
            reason = ""
        previous = self._hold_reason
        if reason != previous:
            if reason == "stale_command":
                what = "none has arrived" if age is None else f"the newest is {age * 1e3:.1f} ms old"
                self._emit("warning", "fri_stale_command", f"no controller command within {self.cfg.stale_timeout_s * 1e3:g} ms "
                           f"({what}): zero overlay torque, joint position follows the measurement")
            elif reason == "velocity_limit" or reason == "safety_state":
                pass  # announced where it is detected
            elif reason == "" and previous:
                self._emit("info", "fri_applying", f"controller torques applied again (after {previous}); they ramp in over "
                           f"{self.cfg.torque_ramp_s:g} s")
        self._hold_reason = reason
        if reason:
            self._ramp_start_ns = None
            self._ramp = 0.0
            if reason == "stale_command":
                self.missed += 1
            return [0.0] * N_JOINTS
        if self._ramp_start_ns is None:
            self._ramp_start_ns = self.stamp_ns
        ramp_s = self.cfg.torque_ramp_s
        self._ramp = 1.0 if ramp_s <= 0.0 else min(1.0, (self.stamp_ns - self._ramp_start_ns) * 1e-9 / ramp_s)
        if age <= r.send_period_s * 1.0000001:
            self.fresh += 1
        else:
            self.late += 1
        out = []
        clamped = []
        for i, (t, lim) in enumerate(zip(cmd.tau_nm, self._tau_max, strict=True)):
            t *= self._ramp
            if t > lim or t < -lim:
                clamped.append(f"tau[{i}] {t:.1f} -> {math.copysign(lim, t):g} N m")
                t = math.copysign(lim, t)
            out.append(t)
        if clamped:
            self._emit("warning", "fri_torque_clamped", "overlay torque clamped: " + ", ".join(clamped), now_ns=now_ns)
        return out

    def _follow(self, q: list[float], now_ns: int) -> list[float]:
        """The measured position, each joint's step since the last sent one limited to vmax * dt."""
        prev = self._q_sent
        if prev is None:
            return q
        dt = max(1, self.seq - self._q_sent_seq) * self.robot.send_period_s
        frac = self.cfg.position_step_fraction
        out = []
        limited = []
        for i, (a, b, vmax) in enumerate(zip(q, prev, self._vmax, strict=True)):
            step = a - b
            lim = frac * vmax * dt
            if step > lim or step < -lim:
                limited.append(f"joint {i + 1} {step:+.4f} rad")
                step = math.copysign(lim, step)
            out.append(b + step)
        if limited:
            self._emit("warning", "fri_position_step_limited", f"joint position step over {frac:g} x vmax x {dt * 1e3:g} ms "
                       "limited: " + ", ".join(limited), now_ns=now_ns)
        return out

    def _check_velocity(self) -> None:
        frac = self.cfg.velocity_limit_fraction
        for i, (v, vmax) in enumerate(zip(self.dq, self._vmax, strict=True)):
            if abs(v) > frac * vmax:
                self._latched = "velocity_limit"
                self._hold_reason = "velocity_limit"
                self._emit("error", "fri_velocity_limit", f"joint {i + 1} moves at {v:+.3f} rad/s, over {frac:g} x its "
                           f"maximum {vmax:.3f} rad/s: zero overlay torque until resumed")
                return

    def _build_reply(self, msg: pb.MonitoringMessage, now_ns: int) -> bytes | None:
        r = self.robot
        self._command_age_s = None
        if r.session == IDLE:
            self._hold_reason = "not_commanding"
            return None
        self._rx_count += 1
        if (self._rx_count - 1) % r.multiplier != 0:
            return None
        reply = self._reply
        reply.header.sequence_counter = self._client_counter
        reply.header.reflected_sequence_counter = r.counter
        reply.ClearField("command_data")
        q_send: list[float] | None = None
        tau: list[float] | None = None
        wrench = False
        mode = r.command_mode
        if r.session == COMMANDING_ACTIVE:
            if mode == CMD_TORQUE:
                if not self._latched and r.safety == SAFETY_NORMAL:
                    self._check_velocity()
                tau = self._overlay(now_ns)
                q_send = self._follow(r.q, now_ns)
            else:
                self._hold_reason = "command_mode"
                if self._mode_warned != mode:
                    self._mode_warned = mode
                    self._emit("error", "fri_command_mode", f"client command mode {wire.name_of(wire.COMMAND_MODES, mode)}: "
                               "the stack commands torques only (the robot app must use TORQUE in joint impedance); "
                               "mirroring the robot's own path, the controller is not applied")
                if mode == CMD_WRENCH:
                    q_send, wrench = self._follow(r.q, now_ns), True
                elif mode == CMD_JOINT_POSITION:
                    q_send = r.ipo_q if r.ipo_q is not None else self._q_sent
                elif mode == CMD_CARTESIAN_POSE and msg.ipo_data.HasField("cartesian_pose"):
                    reply.command_data.cartesian_pose.CopyFrom(msg.ipo_data.cartesian_pose)
                    if msg.ipo_data.HasField("redundancy"):
                        reply.command_data.redundancy.CopyFrom(msg.ipo_data.redundancy)
        else:
            self._hold_reason = "not_commanding"
            if r.session == COMMANDING_WAIT:
                if mode in (CMD_JOINT_POSITION, CMD_TORQUE, CMD_WRENCH):
                    q_send = r.ipo_q
                tau = [0.0] * N_JOINTS if mode == CMD_TORQUE else None
                wrench = mode == CMD_WRENCH
                if mode == CMD_CARTESIAN_POSE and msg.ipo_data.HasField("cartesian_pose"):
                    reply.command_data.cartesian_pose.CopyFrom(msg.ipo_data.cartesian_pose)
                    if msg.ipo_data.HasField("redundancy"):
                        reply.command_data.redundancy.CopyFrom(msg.ipo_data.redundancy)
            elif self.features.commanded_joint_position and r.q_commanded is not None:
                q_send = r.q_commanded  # 1.x: what KUKA's client sends while monitoring
        if q_send is not None:
            reply.command_data.joint_position.value.extend(q_send)
        if tau is not None:
            reply.command_data.joint_torque.value.extend(tau)
        if wrench:
            reply.command_data.wrench_feed_forward.element.extend([0.0] * 6)
        try:
            data = wire.encode_command(reply, self.features)
        except FriWireError as exc:
            self._emit("error", "fri_reply_refused", f"reply not sent: {exc}", now_ns=now_ns)
            return None
        if r.session >= COMMANDING_WAIT and q_send is not None:
            self._q_sent, self._q_sent_seq = q_send, self.seq
        self._tau_sent = tau if tau is not None else [0.0] * N_JOINTS
        self._client_counter = (self._client_counter + 1) % COUNTER_MODULO
        self._replied = True
        self._q_sent_reply = q_send
        return data

    # -- silence ----------------------------------------------------------------------------------------

    def on_silence(self, now_ns: int) -> None:
        """Called by the node when no datagram came for a while: warn once per silence while a session was open."""
        if self._silent or self._last_rx_ns is None or self.robot.session == IDLE:
            return
        silent_s = (now_ns - self._last_rx_ns) * 1e-9
        if silent_s >= self.cfg.silence_warning_s:
            self._silent = True
            self._emit("warning", "fri_silent", f"no monitoring message for {silent_s:.1f} s while the session was "
                       f"{wire.name_of(wire.SESSION_STATES, self.robot.session)}: is the robot application running?")

    # -- the published state ----------------------------------------------------------------------------

    @property
    def has_state(self) -> bool:
        return self._have_state

    @property
    def holding(self) -> bool:
        return bool(self._hold_reason)

    def state(self) -> RobotState | None:
        """The robot state of the last accepted message (after its reply), or None before the first one with q."""
        self._bookkeep()
        r = self.robot
        if r.q is None:
            return None
        zeros = [0.0] * N_JOINTS
        if self.kinematics is not None:
            flange, tool = self.kinematics.poses(r.q)
        else:
            flange = tool = Pose([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
        sign = float(self.cfg.external_torque_sign)
        tau_ext = [sign * t for t in r.tau_external] if r.tau_external is not None else zeros
        fri = FriStatus(
            version=self.cfg.version,
            session_state=wire.SESSION_STATES[r.session],
            quality=wire.QUALITIES[r.quality],
            safety_state=wire.name_of(wire.SAFETY_STATES, r.safety),
            operation_mode=wire.name_of(wire.OPERATION_MODES, r.operation_mode) if r.operation_mode >= 0 else "",
            control_mode=wire.name_of(wire.CONTROL_MODES, r.control_mode) if r.control_mode >= 0 else "",
            command_mode=wire.name_of(wire.COMMAND_MODES, r.command_mode) if r.command_mode >= 0 else "",
            overlay_type=wire.name_of(wire.OVERLAY_TYPES, r.overlay_type) if r.overlay_type >= 0 else "",
            drive_state=r.drive,
            send_period_s=r.send_period_s,
            receive_multiplier=r.multiplier,
            robot_sequence_counter=r.counter,
            client_sequence_counter=(self._client_counter - 1) % COUNTER_MODULO if self._replied else self._client_counter,
            replied=self._replied,
            ipo_q_rad=r.ipo_q,
            q_commanded_sent_rad=self._q_sent_reply if self._replied else None,
            tau_commanded_robot_nm=r.tau_commanded,
            wrench_external_robot=r.wrench,
            tracking_performance=r.tracking,
            command_age_s=self._command_age_s,
            hold_reason=self._hold_reason,
            torque_ramp=self._ramp if not self._hold_reason else 0.0,
            reply_latency_us=self.latency_us,
            datagrams_rejected=self.rejected,
            monitoring_lost=self.lost,
        )
        return RobotState(
            seq=self.seq,
            stamp_ns=self.stamp_ns,
            source=SOURCE,
            q_rad=r.q,
            dq_rad_s=self.dq,
            tau_measured_nm=r.tau_measured if r.tau_measured is not None else zeros,
            tau_commanded_nm=self._tau_sent,
            tau_external_nm=tau_ext,
            pose_flange_base=flange,
            pose_tool_base=tool,
            mode="realtime",
            gravity_compensated=True,
            holding=self.holding,
            cycles_fresh=self.fresh,
            cycles_late=self.late,
            cycles_missed=self.missed,
            sample_time_s=r.send_period_s,
            fri=fri,
        )
