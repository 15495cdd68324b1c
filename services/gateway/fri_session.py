"""The FRI gateway core's view of the robot's session: what each monitoring message says, checked before
anything changes, the step count and robot time from the robot's counter, and the session's transitions.
Part of ``FriGatewayCore`` (``fri_core``); pure, no sockets, no wall clock."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from common.fri import fri_messages_pb2 as pb
from common.fri import wire
from common.fri.wire import (
    COMMANDING_ACTIVE,
    COMMANDING_WAIT,
    COUNTER_MODULO,
    IDLE,
    N_JOINTS,
    FriWireError,
)

SOURCE = "gateway"
#: A counter jump larger than this (or backwards) is taken as a new robot session, not as lost messages.
MAX_COUNTER_GAP = 1000
CMD_NONE, CMD_JOINT_POSITION, CMD_WRENCH, CMD_TORQUE, CMD_CARTESIAN_POSE = range(5)
SAFETY_NORMAL = 0

Level = Literal["info", "warning", "error"]


@dataclass
class RobotReport:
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
    values = vector.value[:]  # one C call (list() iterates the container in Python's protocol: 3x the cost)
    if len(values) == N_JOINTS and wire.all_finite(values):
        return values
    return wire.joint_values(vector, field)


class SessionTracking:
    """Checks, accepts and books monitoring messages; follows the session state machine."""

    def _check(self, msg: pb.MonitoringMessage) -> tuple[list[float] | None, ...]:
        """Everything that can reject the message, before anything changes. Returns the joint vectors it read, each
        once: (q, ipo_q, measured torque, external torque, commanded torque, commanded joint position)."""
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
        tau_measured = _joints(md.measured_torque, "monitor_data.measured_torque") \
            if md.HasField("measured_torque") else None
        tau_external = _joints(md.external_torque, "monitor_data.external_torque") \
            if md.HasField("external_torque") else None
        tau_commanded = _joints(md.commanded_torque, "monitor_data.commanded_torque") \
            if md.HasField("commanded_torque") else None
        q_commanded = _joints(md.commanded_joint_position, "monitor_data.commanded_joint_position") \
            if md.HasField("commanded_joint_position") else None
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
        return q, ipo_q, tau_measured, tau_external, tau_commanded, q_commanded

    def _accept(self, msg: pb.MonitoringMessage, parsed: tuple[list[float] | None, ...], dropped: int) -> None:
        q, ipo_q, tau_measured, tau_external, tau_commanded, q_commanded = parsed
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
        r.q_commanded = q_commanded
        # Read by the check already; only the published state needs them.
        r.tau_measured, r.tau_external, r.tau_commanded = tau_measured, tau_external, tau_commanded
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
        drives = tuple(info.drive_state[:])
        if drives != r.drives:
            r.drives, r.drive = drives, _drive_summary(drives)
        r.tracking = ipo.tracking_performance if ipo.HasField("tracking_performance") else 0.0
        r.wrench = md.external_force.element[:] if md.HasField("external_force") else None
        reported = (r.session, r.quality, r.safety, r.operation_mode, r.control_mode, r.command_mode, r.drive)
        if reported == self._reported_values:
            return  # nothing the robot reports changed: no event (the common case, every message)
        previous = self._reported_values or (-1,) * len(reported)  # -1: not reported yet
        self._reported_values = reported
        commanding = r.session >= COMMANDING_WAIT
        for (label, names, level), old, value in zip((
            ("session state", wire.SESSION_STATES, "info"),
            ("connection quality", wire.QUALITIES, "warning" if r.quality < wire.GOOD and commanding else "info"),
            ("safety state", wire.SAFETY_STATES, "error" if r.safety != SAFETY_NORMAL else "info"),
            ("operation mode", wire.OPERATION_MODES, "info"),
            ("control mode", wire.CONTROL_MODES, "info"),
            ("client command mode", wire.COMMAND_MODES, "info"),
            ("drive state", None, "warning" if r.drive and r.drive != "ACTIVE" else "info"),
        ), previous, reported, strict=True):
            if old != value:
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

    def on_silence(self, now_ns: int) -> None:
        """Called by the node when no datagram came for a while: warn once per silence while a session was open."""
        if self._silent or self._last_rx_ns is None or self.robot.session == IDLE:
            return
        silent_s = (now_ns - self._last_rx_ns) * 1e-9
        if silent_s >= self.cfg.silence_warning_s:
            self._silent = True
            self._emit("warning", "fri_silent", f"no monitoring message for {silent_s:.1f} s while the session was "
                       f"{wire.name_of(wire.SESSION_STATES, self.robot.session)}: is the robot application running?")
