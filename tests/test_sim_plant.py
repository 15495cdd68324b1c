"""The simulated plant's step against its readable formulation.

``SimRobot.step`` uses MuJoCo's own gravity compensation and splits the physics step (``mj_step2`` now,
``mj_step1`` at the new state) so that no stage runs twice. The reference here is what that replaces, written
out: ``g(q)`` by recursive Newton-Euler at zero velocity on a second ``MjData``, the motor torque set to
``tau + g`` (clamped at the torque limits), ``mj_step``, then ``mj_forward`` at the new state. The two must give
the same motion, measured torques and contact forces, in free motion, in contact, with friction and with
several physics steps per control period.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common.config import GatewayConfig, JointFrictionConfig
from common.messages import Pose, PoseReference
from common.robot_model import JOINT_NAMES, SimOptions, load_mujoco
from services.controller.core import ImpedanceController
from services.gateway.friction import joint_friction
from services.gateway.sim_core import SimRobot
from tests.test_ft_estimator import PIN


class ReferencePlant:
    """The plain formulation of one control period (see the module docstring)."""

    def __init__(self, config: GatewayConfig) -> None:
        period_s = 1.0 / config.control_rate_hz
        self.config = config
        self.model = load_mujoco(None, SimOptions(scene=config.scene, timestep_s=period_s / config.physics_substeps,
                                                  joint_damping_nm_s_rad=config.joint_damping_nm_s_rad,
                                                  joint_frictionloss_nm=config.joint_frictionloss_nm))
        assert not self.model.body_gravcomp.any()
        self.data, self.scratch = mujoco.MjData(self.model), mujoco.MjData(self.model)
        self.vadr = np.array([self.model.joint(n).dofadr[0] for n in JOINT_NAMES])
        qadr = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self.friction = joint_friction(config.joint_friction, self.model, self.vadr)
        self.data.qpos[qadr] = config.initial_q_rad
        mujoco.mj_forward(self.model, self.data)

    def gravity(self) -> np.ndarray:
        s = self.scratch
        s.qpos[:] = self.data.qpos
        s.qvel[:] = 0.0
        mujoco.mj_kinematics(self.model, s)
        mujoco.mj_comPos(self.model, s)
        out = np.zeros(self.model.nv)
        mujoco.mj_rne(self.model, s, 0, out)
        return out[self.vadr]

    def step(self, tau_nm: np.ndarray) -> None:
        for _ in range(self.config.physics_substeps):
            self.data.ctrl[:] = tau_nm + self.gravity()  # ctrlrange: the torque limits
            if self.friction:
                self.friction.update(self.data.qvel[self.vadr])
            mujoco.mj_step(self.model, self.data)
        if self.friction:  # the friction level of the new speed, as the next physics step will use it
            self.friction.update(self.data.qvel[self.vadr])
        mujoco.mj_forward(self.model, self.data)


def contact_force_world(model, data) -> np.ndarray:
    """The sum of all contact forces in world axes [N] (each contact's normal and friction parts)."""
    total, frame_force = np.zeros(3), np.zeros(6)
    for i in range(data.ncon):
        mujoco.mj_contactForce(model, data, i, frame_force)
        total += data.contact[i].frame.reshape(3, 3).T @ frame_force[:3]
    return total


CASES = {
    "free motion": dict(scene="empty"),
    "pressing into the block": dict(scene="block"),
    "with joint friction": dict(scene="block", joint_friction=JointFrictionConfig(enabled=True)),
    "four physics steps per period": dict(scene="block", physics_substeps=4),
}


@pytest.mark.parametrize("case", list(CASES))
def test_the_split_step_with_mujoco_gravity_compensation_equals_the_plain_step(case):
    config = GatewayConfig(**CASES[case])
    sim, reference = SimRobot(config), ReferencePlant(config)
    controller = ImpedanceController(PIN)
    start = np.asarray(sim.state().pose_tool_base.position_m)
    quat = list(sim.state().pose_tool_base.quat_wxyz)
    worst = {"q": 0.0, "dq": 0.0, "tau": 0.0, "contact": 0.0}
    contact_steps = 0
    for k in range(1500):
        state = sim.state()
        if k == 50:  # 4 cm along +x: into the block's face (x = 0.60 m) where there is one
            controller.submit(PoseReference(pose_base=Pose([0.64, start[1], start[2]], quat)))
        tau = np.asarray(controller.step(state).command.tau_nm)
        sim.step(tau)
        reference.step(tau)
        d, r = sim.data, reference.data
        worst["q"] = max(worst["q"], float(np.abs(d.qpos - r.qpos).max()))
        worst["dq"] = max(worst["dq"], float(np.abs(d.qvel - r.qvel).max()))
        worst["tau"] = max(worst["tau"], float(np.abs(np.subtract(sim.state().tau_measured_nm,
                                                                 r.actuator_force)).max()))
        assert d.ncon == r.ncon, f"step {k}"
        if d.ncon:
            contact_steps += 1
            worst["contact"] = max(worst["contact"], float(np.abs(contact_force_world(sim.model, d)
                                                                  - contact_force_world(reference.model, r)).max()))
    # Seen: q 1e-15 rad, dq 2e-13 rad/s, tau 1e-13 N m, contact 4e-10 N (with friction) over 1 100+ contact steps.
    assert worst["q"] < 1e-12 and worst["dq"] < 1e-11, worst
    assert worst["tau"] < 1e-11 and worst["contact"] < 1e-8, worst
    if config.scene == "block":
        assert contact_steps > 500  # the arm pressed on the block for most of the run
    else:
        assert contact_steps == 0
    # The comparison can fail: the reference without its gravity compensation drifts at once.
    plain = ReferencePlant(config)
    plain.gravity = lambda: np.zeros(7)
    for _ in range(10):
        plain.step(np.zeros(7))
    assert np.abs(plain.data.qvel).max() > 1e-3


def test_gravity_compensation_off_leaves_gravity_to_the_controller():
    sim = SimRobot(GatewayConfig(scene="empty", gravity_compensation=False))
    assert not sim.model.body_gravcomp.any()
    g = sim.gravity_torque()  # the model's g(q), for whoever compensates instead
    assert abs(g[1]) > 10.0 and not sim.data.qfrc_gravcomp.any()
    sim.step(np.zeros(7))
    assert np.abs(sim.dq).max() > 1e-4  # it falls
    with_compensation = SimRobot(GatewayConfig(scene="empty"))
    np.testing.assert_allclose(with_compensation.gravity_torque(), g, rtol=0, atol=1e-12)


def test_torque_clamp_equals_clip_with_nan_as_zero():
    """The plant's one-pass clamp against NumPy's: limits, infinities to their limit, NaN to zero."""
    from common.robot_limits import TORQUE_LIMIT_NM
    from services.gateway.sim_core import clamp_torque

    rng = np.random.default_rng(5)
    for _ in range(200):
        tau = rng.uniform(-2.0, 2.0, 7) * TORQUE_LIMIT_NM
        tau[rng.integers(7)] = rng.choice([np.nan, np.inf, -np.inf, 0.0])
        expected = np.nan_to_num(np.clip(tau, -TORQUE_LIMIT_NM, TORQUE_LIMIT_NM), nan=0.0)
        out = np.empty(7)
        clamp_torque(tau, -TORQUE_LIMIT_NM, TORQUE_LIMIT_NM, out)
        assert np.array_equal(out, expected), (tau, out, expected)
    sim = SimRobot()
    sim.step([np.nan, np.inf, -np.inf, 1.0, -1.0, 0.0, 1e9])
    assert sim.tau_commanded.tolist() == [0.0, *TORQUE_LIMIT_NM[1:3] * [1, -1], 1.0, -1.0, 0.0, TORQUE_LIMIT_NM[6]]
