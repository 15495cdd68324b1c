"""What the FRI gateway core sends out: the reply datagram for each monitoring message, and the robot state
published after it (with the flange and tool poses from the same model the controller uses). Part of
``FriGatewayCore`` (``fri_core``)."""

from __future__ import annotations

import math
from typing import Protocol

import msgspec

from common.fri import fri_messages_pb2 as pb
from common.fri import wire
from common.messages import FriStatus, Pose, RobotState
from services.gateway.fri_session import (
    CMD_CARTESIAN_POSE,
    CMD_JOINT_POSITION,
    CMD_TORQUE,
    CMD_WRENCH,
    SAFETY_NORMAL,
    SOURCE,
)

#: The poses of the control state: computed after the reply (``state``), NaN until then so that a reader would see it.
POSES_AFTER_REPLY = Pose([math.nan] * 3, [math.nan] * 4)
_ORIGIN = Pose([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])


class Kinematics(Protocol):
    def poses(self, q_rad: list[float]) -> tuple[Pose, Pose]:
        """Flange and tool (TCP) poses in the base frame at ``q_rad``."""
        ...


class PinocchioKinematics:
    """Forward kinematics of the same model the controller uses (sites ``flange`` and ``tcp``): the joint placements
    once, then the two frames' placements only, each rotation turned into a quaternion by the compiled
    ``common.rotation_kernel.quat_from_rotation`` (``common.geometry.quat_from_matrix``'s rules, tested equal)."""

    def __init__(self, tool=None) -> None:
        import numpy as np
        import pinocchio as pin

        from common.robot_model import FLANGE_SITE, TCP_SITE, load_pinocchio
        from common.rotation_kernel import quat_from_rotation

        self._np, self._pin, self._quat_into = np, pin, quat_from_rotation
        self.model = load_pinocchio(tool)
        self.data = self.model.createData()
        self._frames = (self.model.getFrameId(FLANGE_SITE), self.model.getFrameId(TCP_SITE))
        self._q = np.empty(4)
        quat_from_rotation(np.eye(4), self._q)  # compiled now, not at the first message

    def poses(self, q_rad: list[float]) -> tuple[Pose, Pose]:
        pin = self._pin
        pin.forwardKinematics(self.model, self.data, self._np.asarray(q_rad))
        out = []
        for frame in self._frames:
            H = pin.updateFramePlacement(self.model, self.data, frame).homogeneous  # one conversion, not two
            self._quat_into(H, self._q)  # reads the rotation block only
            out.append(Pose(H[0:3, 3].tolist(), self._q.tolist()))
        return out[0], out[1]


class ReplyAndState:
    """Builds the reply datagram and the published ``RobotState``."""

    def _build_reply(self, msg: pb.MonitoringMessage, now_ns: int) -> bytes | None:
        r = self.robot
        self._command_age_s = None
        if r.session == wire.IDLE:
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
        mirrored_pose = False
        mode = r.command_mode
        if r.session == wire.COMMANDING_ACTIVE:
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
                    mirrored_pose = True
                    if msg.ipo_data.HasField("redundancy"):
                        reply.command_data.redundancy.CopyFrom(msg.ipo_data.redundancy)
        else:
            self._hold_reason = "not_commanding"
            if r.session == wire.COMMANDING_WAIT:
                if mode in (CMD_JOINT_POSITION, CMD_TORQUE, CMD_WRENCH):
                    q_send = r.ipo_q
                tau = [0.0] * wire.N_JOINTS if mode == CMD_TORQUE else None
                wrench = mode == CMD_WRENCH
                if mode == CMD_CARTESIAN_POSE and msg.ipo_data.HasField("cartesian_pose"):
                    reply.command_data.cartesian_pose.CopyFrom(msg.ipo_data.cartesian_pose)
                    mirrored_pose = True
                    if msg.ipo_data.HasField("redundancy"):
                        reply.command_data.redundancy.CopyFrom(msg.ipo_data.redundancy)
            elif self.features.commanded_joint_position and r.q_commanded is not None:
                q_send = r.q_commanded  # 1.x: what KUKA's client sends while monitoring
        data = None
        if not (wrench or mirrored_pose):  # the usual reply: written directly, without the protobuf objects
            data = wire.encode_joint_command(self._client_counter, r.counter, q_send, tau, self.features)
        if data is None:
            if q_send is not None:
                reply.command_data.joint_position.value.extend(q_send)
            if tau is not None:
                reply.command_data.joint_torque.value.extend(tau)
            if wrench:
                reply.command_data.wrench_feed_forward.element.extend([0.0] * 6)
            try:
                data = wire.encode_command(reply, self.features)
            except wire.FriWireError as exc:
                self._emit("error", "fri_reply_refused", f"reply not sent: {exc}", now_ns=now_ns)
                return None
        if r.session >= wire.COMMANDING_WAIT and q_send is not None:
            self._q_sent, self._q_sent_seq = q_send, self.seq
        self._tau_sent = tau if tau is not None else [0.0] * wire.N_JOINTS
        self._client_counter = (self._client_counter + 1) % wire.COUNTER_MODULO
        self._replied = True
        self._q_sent_reply = q_send
        return data

    # -- the published state ----------------------------------------------------------------------------

    @property
    def has_state(self) -> bool:
        return self._have_state

    @property
    def holding(self) -> bool:
        return bool(self._hold_reason)

    def state(self) -> RobotState | None:
        """The robot state of the last accepted message (after its reply), or None before the first one with q: the
        control state completed with what the reply decided (the torque sent, the hold, the command counts), the
        session's report (``fri``) and the flange and tool poses."""
        self._bookkeep()
        base = self.control_state()
        if base is None:
            return None
        r = self.robot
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
            client_sequence_counter=(self._client_counter - 1) % wire.COUNTER_MODULO if self._replied else self._client_counter,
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
        if self.kinematics is not None:
            flange, tool = self.kinematics.poses(r.q)
        else:
            flange = tool = _ORIGIN
        return msgspec.structs.replace(base, pose_flange_base=flange, pose_tool_base=tool, tau_commanded_nm=self._tau_sent,
                                       holding=self.holding, cycles_fresh=self.fresh, cycles_late=self.late,
                                       cycles_missed=self.missed, fri=fri)

    def control_state(self) -> RobotState | None:
        """What the controller is given in the reply path, before the reply: the robot state of the last accepted
        message as the reply finds it (the torque last sent, the hold and counts so far), without the session's
        report (``fri`` is None) and the flange and tool poses (NaN, ``POSES_AFTER_REPLY``): nothing in the
        controller reads them (tests/test_fast_step.py), and ``state`` adds them after the reply. Built once per
        message; None before the first message with q."""
        r = self.robot
        if r.q is None:
            return None
        if self._control_state_of is r.q and self._control_state.seq == self.seq:
            return self._control_state
        zeros = [0.0] * wire.N_JOINTS
        sign = float(self.cfg.external_torque_sign)
        tau_ext = [sign * t for t in r.tau_external] if r.tau_external is not None else zeros
        self._control_state_of = r.q
        self._control_state = RobotState(
            seq=self.seq,
            stamp_ns=self.stamp_ns,
            source=SOURCE,
            q_rad=r.q,
            dq_rad_s=self.dq,
            tau_measured_nm=r.tau_measured if r.tau_measured is not None else zeros,
            tau_commanded_nm=self._tau_sent,
            tau_external_nm=tau_ext,
            pose_flange_base=POSES_AFTER_REPLY,
            pose_tool_base=POSES_AFTER_REPLY,
            mode="realtime",
            gravity_compensated=True,
            holding=self.holding,
            cycles_fresh=self.fresh,
            cycles_late=self.late,
            cycles_missed=self.missed,
            sample_time_s=r.send_period_s,
        )
        return self._control_state
