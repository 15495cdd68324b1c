"""The arm behaves as the Cartesian mass-spring-damper the controller promises (MuJoCo, lockstep)."""

import numpy as np
import pinocchio as pin
import pytest

from common.geometry import orientation_error
from common.messages import ControllerConfig, Perturbation, Pose, PoseReference, WrenchCommand
from common.robot_model import TORQUE_LIMIT_NM
from tests.loop import Loop, make_config


def test_hold_under_gravity_moves_less_than_1mm_in_5s():
    loop = Loop()
    p0 = loop.tcp_position
    loop.run(5000)
    drift = np.max(np.linalg.norm(loop.positions() - p0, axis=1))
    assert drift < 1e-3
    assert loop.states[-1].seq == 4999


def test_hold_with_the_controller_compensating_gravity_instead_of_the_robot():
    loop = Loop(make_config(gateway=dict(gravity_compensation=False), controller=dict(gravity_compensation=True)))
    p0 = loop.tcp_position
    loop.run(5000)
    assert np.max(np.linalg.norm(loop.positions() - p0, axis=1)) < 1e-3


@pytest.mark.parametrize("stiffness", [200.0, 500.0, 1000.0])
def test_spring_force_gives_deflection_f_over_k(stiffness):
    force = 10.0
    loop = Loop(make_config(controller=dict(stiffness_translational_n_m=[stiffness] * 3)))
    loop.run(50)
    p0 = loop.tcp_position
    loop.submit(Perturbation(wrench=[0.0, force, 0.0, 0.0, 0.0, 0.0]))
    loop.run(4000, keep=False)
    deflection = loop.tcp_position - p0
    assert deflection[1] == pytest.approx(force / stiffness, rel=0.03)
    assert abs(deflection[0]) < 0.03 * force / stiffness and abs(deflection[2]) < 0.03 * force / stiffness


@pytest.mark.parametrize("stiffness", [20.0, 50.0, 100.0])
def test_spring_torque_gives_rotation_t_over_k(stiffness):
    torque = 1.0
    loop = Loop(make_config(controller=dict(stiffness_rotational_nm_rad=[stiffness] * 3)))
    loop.run(50)
    q0 = loop.tcp_quat
    loop.submit(Perturbation(wrench=[0.0, 0.0, 0.0, 0.0, 0.0, torque]))
    loop.run(4000, keep=False)
    rotation = orientation_error(loop.tcp_quat, q0)
    assert rotation[2] == pytest.approx(torque / stiffness, rel=0.03)
    assert np.linalg.norm(rotation[:2]) < 0.03 * torque / stiffness


def _step_response(design: str, axis: int, **controller):
    loop = Loop(make_config(controller=dict(reference_filter_s=0.0, damping_design=design, **controller)))
    loop.run(50)
    p0, quat0 = loop.tcp_position, loop.tcp_quat
    step = np.zeros(3)
    step[axis] = 0.05
    loop.submit(PoseReference(pose_base=Pose((p0 + step).tolist(), quat0.tolist())))
    loop.run(3000)
    x = loop.positions()[50:, axis] - p0[axis]
    overshoot = (x.max() - 0.05) / 0.05
    outside = np.nonzero(np.abs(x - 0.05) > 0.02 * 0.05)[0]
    settling_s = (outside[-1] + 1) * 1e-3
    return loop, overshoot, settling_s, x


def test_inertia_aware_damping_factor_one_overshoots_less_than_2_percent():
    for axis in range(3):
        _, overshoot, _, x = _step_response("inertia", axis)
        assert overshoot < 0.02
        assert x[-1] == pytest.approx(0.05, abs=1e-4)


def test_unit_mass_damping_matches_second_order_model_of_the_cartesian_inertia():
    stiffness = 500.0
    # Orientation held stiffly, so the motion along y sees the Cartesian inertia Lambda_yy.
    loop, overshoot, settling_s, _ = _step_response(
        "unit_mass", 1, stiffness_translational_n_m=[stiffness] * 3, stiffness_rotational_nm_rad=[300.0] * 3,
        torque_rate_limit_nm_s=20000.0,
    )
    law = loop.controller.law
    q = np.asarray(loop.states[50].q_rad)
    J = pin.computeFrameJacobian(law.model, law.data, q, law.frame_id, pin.LOCAL_WORLD_ALIGNED)
    M = pin.crba(law.model, law.data, q)
    M = np.triu(M) + np.triu(M, 1).T
    mass = np.linalg.inv(J @ np.linalg.solve(M, J.T))[1, 1]
    damping = 2.0 * np.sqrt(stiffness)  # the thesis' design, zeta = 1 for a unit mass
    zeta = damping / (2.0 * np.sqrt(stiffness * mass))
    omega_n = np.sqrt(stiffness / mass)
    model_overshoot = np.exp(-zeta * np.pi / np.sqrt(1.0 - zeta**2))
    # Settling into the 2% band of the analytic second-order response, sampled at 1 kHz.
    t = np.arange(1, 3001) * 1e-3
    wd = omega_n * np.sqrt(1.0 - zeta**2)
    x_model = 1.0 - np.exp(-zeta * omega_n * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))
    model_settling = t[np.nonzero(np.abs(x_model - 1.0) > 0.02)[0][-1] + 1]
    assert 0.15 < model_overshoot < 0.4  # clearly underdamped: a real check of the model
    assert overshoot == pytest.approx(model_overshoot, rel=0.10)
    assert settling_s == pytest.approx(model_settling, rel=0.10)


def test_nullspace_free_elbow_moves_while_the_tool_stays():
    loop = Loop(make_config(controller=dict(stiffness_nullspace_nm_rad=0.0, stiffness_translational_n_m=[1000.0] * 3,
                                            stiffness_rotational_nm_rad=[100.0] * 3)))
    loop.run(100)
    q0, p0 = loop.sim.q, loop.tcp_position
    loop.submit(Perturbation(wrench=[0.0, 15.0, 0.0, 0.0, 0.0, 0.0], body="link4", duration_s=0.5))
    loop.run(1500)
    assert np.max(np.abs(loop.sim.q - q0)) > 0.2
    assert np.max(np.linalg.norm(loop.positions()[100:] - p0, axis=1)) < 5e-3


def test_nullspace_stiffness_returns_the_joints_to_their_target():
    loop = Loop(make_config(controller=dict(stiffness_nullspace_nm_rad=10.0, stiffness_translational_n_m=[1000.0] * 3,
                                            stiffness_rotational_nm_rad=[100.0] * 3)))
    loop.run(100)
    q0 = loop.sim.q
    loop.submit(Perturbation(wrench=[0.0, 15.0, 0.0, 0.0, 0.0, 0.0], body="link4", duration_s=0.5))
    loop.run(500, keep=False)
    assert np.max(np.abs(loop.sim.q - q0)) > 0.01  # the push did move the elbow
    loop.run(4000, keep=False)
    assert np.max(np.abs(loop.sim.q - q0)) < 1e-3


def test_nullspace_target_moves_the_joints_not_the_tool():
    loop = Loop()
    loop.run(50)
    p0 = loop.tcp_position
    q_start = loop.sim.q
    target = q_start.copy()
    target[0] += 0.1  # not reachable with the tool fixed: the nullspace goes only part of the way
    loop.submit(ControllerConfig(nullspace_target_rad=target.tolist(), stiffness_nullspace_nm_rad=50.0))
    loop.run(4000)
    assert np.max(np.linalg.norm(loop.positions() - p0, axis=1)) < 5e-3
    assert loop.sim.q[0] - q_start[0] > 0.02


def test_stiffness_step_reaches_63_percent_after_one_time_constant():
    tau_s = 0.2
    loop = Loop(make_config(controller=dict(stiffness_translational_n_m=[0.0] * 3, stiffness_filter_s=tau_s)))
    loop.run(20)
    start = loop.sim.seq
    loop.submit(ControllerConfig(stiffness_translational_n_m=[1000.0] * 3))
    loop.run(400)
    # The update stamped `start` acts from step start + 1; after tau_s more steps it is at 63.2%.
    k = [r.status.seq for r in loop.results].index(start + int(tau_s * 1000))
    effective = loop.results[k].status.stiffness_effective[0]
    assert effective == pytest.approx(1000.0 * (1 - np.exp(-1.0)), rel=0.10)
    assert loop.results[-1].status.stiffness_effective[0] > 860.0


def test_torque_rate_and_joint_torque_limits_hold_under_a_violent_push():
    rate = 500.0
    loop = Loop(make_config(controller=dict(torque_rate_limit_nm_s=rate, stiffness_translational_n_m=[5000.0] * 3,
                                            stiffness_rotational_nm_rad=[500.0] * 3, reference_filter_s=0.0)))
    loop.run(20)
    p0, quat0 = loop.tcp_position, loop.tcp_quat
    loop.submit(PoseReference(pose_base=Pose((p0 + [0.0, 0.3, -0.1]).tolist(), quat0.tolist())))
    loop.submit(Perturbation(wrench=[0.0, 0.0, -200.0, 0.0, 0.0, 30.0], duration_s=0.3))
    loop.run(1500)
    tau = np.array([r.command.tau_nm for r in loop.results])
    steps = np.abs(np.diff(tau, axis=0)) / 1e-3
    assert steps.max() <= rate * (1 + 1e-9)
    assert any(r.status.rate_limited for r in loop.results)  # the limit was really exercised
    measured = np.array([s.tau_measured_nm for s in loop.states])
    assert np.all(np.abs(measured) <= TORQUE_LIMIT_NM + 1e-9)
    assert np.all(np.abs(tau) <= TORQUE_LIMIT_NM + 1e-9)


def test_commanded_torque_never_exceeds_joint_limits_when_saturated():
    loop = Loop(make_config(controller=dict(torque_rate_limit_nm_s=20000.0, stiffness_translational_n_m=[5000.0] * 3,
                                            reference_filter_s=0.0, error_clamp_translational_m=1.0)))
    loop.run(10)
    p0, quat0 = loop.tcp_position, loop.tcp_quat
    loop.submit(PoseReference(pose_base=Pose((p0 + [0.0, 0.0, 0.5]).tolist(), quat0.tolist())))
    loop.run(30)
    tau = np.array([r.command.tau_nm for r in loop.results])
    assert any(r.status.torque_limited for r in loop.results)
    assert np.all(np.abs(tau) <= TORQUE_LIMIT_NM)


def test_start_is_bumpless():
    loop = Loop()
    loop.run(1)
    first = np.asarray(loop.results[0].command.tau_nm)
    assert np.max(np.abs(first)) < 1e-6
    assert np.allclose(loop.results[0].status.reference_base.position_m, loop.states[0].pose_tool_base.position_m)


def test_commanded_wrench_in_tool_frame_is_re_expressed_as_the_tool_turns():
    # A soft arm pushed by a tool-frame force: the force must follow the tool's axes every step.
    loop = Loop(make_config(controller=dict(wrench_filter_s=0.0)))
    loop.run(10)
    loop.submit(WrenchCommand(wrench=[0.0, 0.0, 5.0, 0.0, 0.0, 0.0], frame="tool"))
    loop.run(200)
    for state, result in zip(loop.states[20:], loop.results[20:], strict=True):
        from common.geometry import matrix_from_quat

        R = matrix_from_quat(state.pose_tool_base.quat_wxyz)
        np.testing.assert_allclose(result.status.wrench_commanded_base[:3], R @ [0.0, 0.0, 5.0], atol=1e-9)


def test_commanded_wrench_moves_the_arm_by_f_over_k():
    loop = Loop(make_config(controller=dict(stiffness_translational_n_m=[500.0] * 3)))
    loop.run(20)
    p0 = loop.tcp_position
    loop.submit(WrenchCommand(wrench=[5.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    loop.run(3000, keep=False)
    assert (loop.tcp_position - p0)[0] == pytest.approx(5.0 / 500.0, rel=0.03)
