"""The FRI gateway's pure core: monitoring datagrams in, command datagrams, robot states and events out.

One class, ``FriGatewayCore``, in parts by concern: ``fri_session`` (checking and accepting each message, the
step count, the session's transitions), ``fri_safety`` (which command a reply may carry: holds, ramp, clamps,
position following) and ``fri_output`` (the reply datagram and the published robot state); this module holds
the state they share, the events, and the two halves of handling a datagram.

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

from common.config import FriConfig
from common.fri import fri_messages_pb2 as pb
from common.fri import wire
from common.fri.wire import (
    COMMAND_MESSAGE_ID,
    N_JOINTS,
    FriWireError,
)
from common.messages import Event, JointTorqueCommand, RobotState
from common.robot_model import VELOCITY_LIMIT_RAD_S
from services.gateway.fri_output import Kinematics, PinocchioKinematics, ReplyAndState
from services.gateway.fri_safety import CommandShaping
from services.gateway.fri_session import SOURCE, Level, RobotReport, SessionTracking

__all__ = ["SOURCE", "FriGatewayCore", "Kinematics", "PinocchioKinematics"]


class FriGatewayCore(SessionTracking, CommandShaping, ReplyAndState):
    """Session handling, counters, reply building and every safety rule of the FRI backend."""

    def __init__(self, config: FriConfig | None = None, kinematics: Kinematics | None = None) -> None:
        self.cfg = config or FriConfig()
        self.features = wire.features(self.cfg.version)
        self.kinematics = kinematics
        self._vmax = [float(v) for v in VELOCITY_LIMIT_RAD_S]
        self._tau_max = [float(v) for v in self.cfg.torque_limit_nm]
        # The smallest per-joint limits: a vector within them needs no look at each joint (the common case).
        self._vmax_least = min(self._vmax)
        self._tau_max_least = min(self._tau_max)
        self._msg = pb.MonitoringMessage()
        self._taken = self._msg
        self._reply = pb.CommandMessage()
        self._reply.header.message_id = COMMAND_MESSAGE_ID
        self.robot = RobotReport()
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
        self._reported_values: tuple = ()
        """What the robot last reported (session, quality, safety, modes, drive), as ``_bookkeep`` compares it: an
        event for each value that changes; empty before the first message."""
        self._book_pending = False
        self.events: list[Event] = []
        self._control_state: RobotState | None = None
        self._control_state_of: list[float] | None = None
        """The message (its q list) ``_control_state`` was built for: once per message, before and after the reply."""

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

    # -- the monitoring datagram ------------------------------------------------------------------------

    def on_datagram(self, data: bytes, now_ns: int, dropped: int = 0) -> bytes | None:
        """Handle one datagram from the robot; returns the reply to send, or None (IDLE, skipped or rejected).

        ``dropped``: datagrams of a backlog the node skipped just before this one (not counted as lost).
        A rejected datagram changes nothing but the rejection count and an event.
        """
        if not self.take_datagram(data, now_ns, dropped):
            return None
        return self.reply(now_ns)

    def take_datagram(self, data: bytes, now_ns: int, dropped: int = 0) -> bool:
        """The first half of ``on_datagram``: check and accept the message (False: rejected, nothing changed).
        Between the halves ``control_state()`` already describes it, so a command computed from that state can be
        submitted and carried by the reply that ``reply`` then builds."""
        self._bookkeep()  # of the previous message, before its parse is overwritten
        self._replied = False
        self.accepted = False
        try:
            msg = wire.decode_monitoring(data, self._msg, self.features)
            parsed = self._check(msg)
        except FriWireError as exc:
            self.rejected += 1
            self._emit("error", "fri_rejected", f"monitoring datagram rejected: {exc}; not answered", now_ns=now_ns)
            return False
        self._last_rx_ns = now_ns
        if self._silent:
            self._silent = False
            self._emit("info", "fri_traffic", "monitoring messages arrive again")
        self._accept(msg, parsed, dropped)
        self._taken = msg
        self.accepted = True
        return True

    def reply(self, now_ns: int) -> bytes | None:
        """The second half of ``on_datagram``: the reply to the message just taken, or None (IDLE, skipped)."""
        reply = self._build_reply(self._taken, now_ns)
        self._have_state = self.robot.q is not None
        return reply
