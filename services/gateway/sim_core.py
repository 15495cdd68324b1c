"""The simulated robot: MuJoCo behind the same state and command messages as the real arm.

Like the iiwa in torque mode, it compensates gravity itself (switchable), adds the commanded overlay
torque, and clamps the sum to the joint torque limits. One ``step`` is one control period, made of
``physics_substeps`` MuJoCo steps with the torque held. External torques and the wrench on the tool
are ground truth from the applied perturbation and the contacts.

The gravity compensation is MuJoCo's own (``body_gravcomp`` on every body the arm carries, routed through the
joints' actuators by ``jnt_actgravcomp``, so the sum is clamped by ``jnt_actfrcrange`` at the torque limits): it is
g(q) at the start of each physics step, as the robot's, at no extra pass. Each step ends with ``mj_step1`` at the
new state (kinematics, contacts, passive forces) and the next one starts with ``mj_step2`` (actuation, constraint
solve, integration): the same computation as ``mj_step`` followed by ``mj_forward``, without doing the position
and velocity stages twice. Only with a contact does the step finish the forward pass at the new state, for the
contact forces of the ground truth.
"""

from __future__ import annotations

import math

import msgspec
import mujoco
import numpy as np

from common.bounds import (
    PERTURB_DURATION_MAX_S,
    PERTURB_FORCE_MAX_N,
    PERTURB_POINT_MAX_M,
    PERTURB_TORQUE_MAX_NM,
    saturate_norm,
    saturate_symmetric,
)
from common.codec import InvalidMessage, check_finite
from common.config import GatewayConfig, ToolConfig
from common.jit import jit
from common.messages import Perturbation, Pose, RobotState, SimTruth
from common.robot_model import (
    FLANGE_SITE,
    JOINT_NAMES,
    LINK_NAMES,
    TCP_SITE,
    TOOL_BODY,
    TORQUE_LIMIT_NM,
    SimOptions,
    load_mujoco,
)
from services.gateway.delay import command_delay
from services.gateway.friction import joint_friction

SOURCE = "gateway"


class PerturbationRejected(ValueError):
    """A perturbation naming an unknown body or holding non-finite numbers."""


def _as_slice(index: np.ndarray) -> slice | np.ndarray:
    """``index`` as a slice when it is a run of consecutive integers, else unchanged."""
    if index.size and np.array_equal(index, np.arange(index[0], index[0] + index.size)):
        return slice(int(index[0]), int(index[0]) + index.size)
    return index


@jit
def clamp_torque(tau, lower, upper, out):
    """``out = clip(tau, lower, upper)`` with NaN as zero (an infinity goes to its limit), in one pass."""
    for j in range(out.shape[0]):
        x = tau[j]
        out[j] = 0.0 if math.isnan(x) else min(max(x, lower[j]), upper[j])


class SimRobot:
    """MuJoCo plant with the robot's own gravity compensation, torque limits and perturbation input."""

    #: The applied wrench while no perturbation acts (never written to: a new array replaces it).
    _NO_WRENCH = np.zeros(6)
    _NO_WRENCH.flags.writeable = False
    _NO_TORQUE = np.zeros(7)
    _NO_TORQUE.flags.writeable = False

    def __init__(self, config: GatewayConfig | None = None, tool: ToolConfig | None = None) -> None:
        self.config = config or GatewayConfig()
        period_s = 1.0 / self.config.control_rate_hz
        self.period_ns = int(round(period_s * 1e9))
        self.model = load_mujoco(
            tool,
            SimOptions(
                scene=self.config.scene,
                timestep_s=period_s / self.config.physics_substeps,
                joint_damping_nm_s_rad=self.config.joint_damping_nm_s_rad,
                joint_frictionloss_nm=self.config.joint_frictionloss_nm,
                gravity_compensation=self.config.gravity_compensation,
            ),
        )
        self.gravity_compensation = self.config.gravity_compensation
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)  # gravity evaluation at zero velocity, when MuJoCo's is off
        self._scratch.qvel[:] = 0.0
        self._gravity_nv = np.zeros(self.model.nv)
        self._torque_lower_nm = -TORQUE_LIMIT_NM
        self._quat = np.empty(4)
        self.qadr = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self.vadr = np.array([self.model.joint(n).dofadr[0] for n in JOINT_NAMES])
        # The arm's joints as slices where they are contiguous (they are in the shipped scenes): a slice is a view,
        # an index array a copy. The MjData arrays the step touches, as views kept (MjData never moves them).
        self._qs, self._vs = _as_slice(self.qadr), _as_slice(self.vadr)
        self._ctrl, self._qfrc_actuator = self.data.ctrl, self.data.qfrc_actuator
        clamp_torque(np.zeros(7), -TORQUE_LIMIT_NM, TORQUE_LIMIT_NM, np.empty(7))  # compiled now, not at a step
        self._tau_applied_nm = np.zeros(7)
        self.tcp_site = self.model.site(TCP_SITE).id
        self.flange_site = self.model.site(FLANGE_SITE).id
        self.tool_body = self.model.body(TOOL_BODY).id
        self._robot_bodies = {self.model.body(n).id for n in (*LINK_NAMES, TOOL_BODY)}
        self.friction = joint_friction(self.config.joint_friction, self.model, self.vadr)
        self.delay = command_delay(self.config.command_delay)
        self.seq = 0
        self.tau_commanded = np.zeros(7)
        self._tau_external = np.zeros(7)
        self._perturbation: Perturbation | None = None
        self._perturbation_end_ns: int | None = None
        self._pending_perturbations: list[Perturbation] = []
        self._applied_tcp_base = self._NO_WRENCH
        self._contact_tcp_base = np.zeros(6)
        self._contact_count = 0
        self.reset(np.asarray(self.config.initial_q_rad, dtype=float))

    # -- set-up ----------------------------------------------------------------------------------

    def reset(self, q_rad: np.ndarray) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.qadr] = q_rad
        if self.friction:
            self.friction.update(self.data.qvel[self.vadr])
        mujoco.mj_forward(self.model, self.data)  # everything at the new state, mj_step1's part included
        self.seq = 0
        self.tau_commanded[:] = 0.0
        self._tau_applied_nm = self.data.qfrc_actuator[self.vadr]
        self._update_truth()

    @property
    def stamp_ns(self) -> int:
        return self.seq * self.period_ns

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self.qadr].copy()

    @property
    def dq(self) -> np.ndarray:
        return self.data.qvel[self.vadr].copy()

    def gravity_torque(self) -> np.ndarray:
        """g(q) [N m] of the model, as the robot's own gravity compensation computes it."""
        if self.gravity_compensation:
            return self.data.qfrc_gravcomp[self.vadr]  # MuJoCo's, at the current state (mj_step1 computed it)
        s = self._scratch  # its velocities stay zero: rne without acceleration is then g(q) alone
        s.qpos[:] = self.data.qpos
        mujoco.mj_kinematics(self.model, s)
        mujoco.mj_comPos(self.model, s)
        mujoco.mj_rne(self.model, s, 0, self._gravity_nv)
        return self._gravity_nv[self.vadr]

    # -- perturbations ----------------------------------------------------------------------------

    def submit_perturbation(self, p: Perturbation) -> list[str]:
        """Validate and queue a perturbation; it starts at the first step after its ``seq``."""
        try:
            check_finite(p)
        except InvalidMessage as exc:
            raise PerturbationRejected(str(exc)) from None
        if p.body not in ("tcp", *LINK_NAMES, TOOL_BODY):
            raise PerturbationRejected(
                f"unknown body {p.body!r}: use 'tcp', '{TOOL_BODY}' or one of {', '.join(LINK_NAMES)}"
            )
        warnings: list[str] = []
        limits = [PERTURB_FORCE_MAX_N] * 3 + [PERTURB_TORQUE_MAX_NM] * 3
        wrench = saturate_symmetric("wrench", list(p.wrench), limits, ["N"] * 3 + ["N m"] * 3, warnings)
        # A lever arm or a duration beyond these means nothing physical (and overflowed the step's clock).
        point = saturate_norm("point_m", list(p.point_m), PERTURB_POINT_MAX_M, "m", warnings)
        duration = p.duration_s
        if duration is not None and duration > PERTURB_DURATION_MAX_S:
            warnings.append(f"duration_s = {duration:g} s saturated to {PERTURB_DURATION_MAX_S:g} s")
            duration = PERTURB_DURATION_MAX_S
        self._pending_perturbations.append(msgspec.structs.replace(p, wrench=wrench, point_m=point, duration_s=duration))
        return warnings

    def _start_pending_perturbations(self) -> None:
        keep = []
        for p in self._pending_perturbations:
            if p.seq < self.seq or p.seq == 0:
                if p.duration_s == 0.0:
                    self._perturbation, self._perturbation_end_ns = None, None
                else:
                    self._perturbation = p
                    self._perturbation_end_ns = (
                        None if p.duration_s is None else self.stamp_ns + int(round(p.duration_s * 1e9))
                    )
            else:
                keep.append(p)
        self._pending_perturbations = keep

    def _perturbation_frame(self, p: Perturbation) -> tuple[int, np.ndarray, np.ndarray]:
        """Body id, point of application (world) and the rotation of the components' frame."""
        d = self.data
        if p.body == "tcp":
            R = d.site_xmat[self.tcp_site].reshape(3, 3)
            return self.tool_body, d.site_xpos[self.tcp_site] + R @ np.asarray(p.point_m), R
        body = self.model.body(p.body).id
        R = d.xmat[body].reshape(3, 3)
        return body, d.xpos[body] + R @ np.asarray(p.point_m), R

    def _apply_perturbation(self) -> None:
        d = self.data
        p = self._perturbation
        if p is None and self._applied_tcp_base is self._NO_WRENCH:
            return  # nothing applied now or last step: qfrc_applied is still zero
        d.qfrc_applied[:] = 0.0
        self._applied_tcp_base = self._NO_WRENCH
        if p is None:
            return
        if self._perturbation_end_ns is not None and self.stamp_ns >= self._perturbation_end_ns:
            self._perturbation = None
            return
        body, point, R = self._perturbation_frame(p)
        w = np.asarray(p.wrench, dtype=float)
        force, torque = (w[:3], w[3:]) if p.frame == "base" else (R @ w[:3], R @ w[3:])
        mujoco.mj_applyFT(self.model, d, force, torque, point, body, d.qfrc_applied)
        self._applied_tcp_base = np.zeros(6)
        if p.body in ("tcp", TOOL_BODY):
            r = point - d.site_xpos[self.tcp_site]
            self._applied_tcp_base[:3] = force
            self._applied_tcp_base[3:] = torque + np.cross(r, force)

    # -- stepping ---------------------------------------------------------------------------------

    def step(self, tau_overlay_nm: np.ndarray) -> None:
        """Advance one control period with the overlay torque [N m] held; the seq advances by one."""
        # Clamped to the torque limits (an infinity to its limit), NaN to zero, in one compiled pass; contiguous
        # float64 always, so no other argument layout can make numba compile again during a run.
        tau = np.ascontiguousarray(tau_overlay_nm, dtype=float)
        if self.delay:
            commanded = np.empty(7)
            clamp_torque(tau, self._torque_lower_nm, TORQUE_LIMIT_NM, commanded)
            self.tau_commanded[:] = self.delay(commanded)
        else:
            clamp_torque(tau, self._torque_lower_nm, TORQUE_LIMIT_NM, self.tau_commanded)
        if self._pending_perturbations:
            self._start_pending_perturbations()
        d, m = self.data, self.model
        # ctrlrange is the torque limit, and MuJoCo clamps the sum with its gravity compensation (jnt_actfrcrange).
        self._ctrl[:] = self.tau_commanded
        for _ in range(self.config.physics_substeps):
            self._apply_perturbation()
            mujoco.mj_step2(m, d)  # forces at the state mj_step1 prepared, then the integration
            self._tau_applied_nm = self._qfrc_actuator[self._vs].copy()  # what the drives applied this physics step
            if self.friction:
                self.friction.update(d.qvel[self.vadr])  # the loss enters the constraints mj_step1 builds
            mujoco.mj_step1(m, d)  # kinematics, contacts and passive forces at the new state
        self.seq += 1
        if d.ncon:
            # The contact forces at the new state, for the ground truth: mj_forward's remaining stages, with the
            # actuator torque still the one just applied (what mj_forward would compute again from it).
            mujoco.mj_fwdAcceleration(m, d)
            mujoco.mj_fwdConstraint(m, d)
        self._update_truth()

    def _update_truth(self) -> None:
        d, m = self.data, self.model
        if d.ncon == 0 and self._applied_tcp_base is self._NO_WRENCH:  # the usual step: nothing acts on the arm
            self._tau_external, self._contact_tcp_base, self._contact_count = self._NO_TORQUE, self._NO_WRENCH, 0
            return
        tau_ext = d.qfrc_applied[self.vadr]  # indexing by an array copies
        contact = np.zeros(6)
        count = 0
        if d.ncon == 0:
            self._tau_external, self._contact_tcp_base, self._contact_count = tau_ext, contact, 0
            return
        qfrc = np.zeros(m.nv)
        frame_force = np.zeros(6)
        p_tcp = d.site_xpos[self.tcp_site]
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = m.geom_bodyid[c.geom[0]], m.geom_bodyid[c.geom[1]]
            on_robot = [b for b in (b1, b2) if b in self._robot_bodies]
            if not on_robot:
                continue
            count += 1
            mujoco.mj_contactForce(m, d, i, frame_force)
            # The contact frame's rows are its axes in world; the force acts on geom[1] from geom[0].
            R_c = c.frame.reshape(3, 3)
            f_world = R_c.T @ frame_force[:3]
            body = b2 if b2 in self._robot_bodies else b1
            sign = 1.0 if body == b2 else -1.0
            f_on_robot = sign * f_world
            qfrc[:] = 0.0
            mujoco.mj_applyFT(m, d, f_on_robot, np.zeros(3), c.pos, body, qfrc)
            tau_ext += qfrc[self.vadr]
            if body == self.tool_body:
                contact[:3] += f_on_robot
                contact[3:] += np.cross(c.pos - p_tcp, f_on_robot)
        self._tau_external = tau_ext
        self._contact_tcp_base = contact
        self._contact_count = count

    # -- outputs ----------------------------------------------------------------------------------

    def _pose(self, site: int) -> Pose:
        d = self.data
        # MuJoCo's conversion (C, normalised), with the stack's sign convention w >= 0 as quat_from_matrix.
        q = self._quat
        mujoco.mju_mat2Quat(q, d.site_xmat[site])
        if q[0] < 0.0:
            q *= -1.0
        return Pose(d.site_xpos[site].tolist(), q.tolist())

    def state(self, mode: str = "lockstep", holding: bool = False, counts: tuple[int, int, int] = (0, 0, 0)) -> RobotState:
        d = self.data
        return RobotState(
            seq=self.seq,
            stamp_ns=self.stamp_ns,
            source=SOURCE,
            q_rad=d.qpos[self._qs].tolist(),
            dq_rad_s=d.qvel[self._vs].tolist(),
            tau_measured_nm=self._tau_applied_nm.tolist(),
            tau_commanded_nm=self.tau_commanded.tolist(),
            tau_external_nm=self._tau_external.tolist(),
            pose_flange_base=self._pose(self.flange_site),
            pose_tool_base=self._pose(self.tcp_site),
            mode=mode,
            gravity_compensated=self.gravity_compensation,
            holding=holding,
            cycles_fresh=counts[0],
            cycles_late=counts[1],
            cycles_missed=counts[2],
            sample_time_s=self.period_ns * 1e-9,
        )

    def truth(self) -> SimTruth:
        return SimTruth(
            seq=self.seq,
            stamp_ns=self.stamp_ns,
            source=SOURCE,
            wrench_applied_tool_base=self._applied_tcp_base.tolist(),
            wrench_contact_tool_base=self._contact_tcp_base.tolist(),
            perturbation_active=self._perturbation is not None,
            contact_count=self._contact_count,
        )

