"""The force/torque estimator against MuJoCo's ground truth, its parts, its inputs and its node.

Sign everywhere: the wrench the environment applies to the tool, about the TCP (``SimTruth`` uses the
same); a commanded ``WrenchCommand`` is what the robot applies, so pressing with ``-F`` reads ``+F``.
The sim tests step the gateway, controller and estimator cores directly (no bus), with their own
small loop so that they depend on nothing but those three cores.
"""

from __future__ import annotations

import json

import msgspec
import numpy as np
import pinocchio as pin
import pytest

from common.codec import InvalidMessage, decode, encode
from common.config import WORKING_POSE_RAD, FtParams, StackConfig, ToolConfig, load_config
from common.geometry import matrix_from_quat
from common.keys import Keys
from common.messages import (
    Event,
    FtWrench,
    FtZero,
    Perturbation,
    Pose,
    PoseReference,
    RobotState,
    SimTruth,
    WrenchCommand,
)
from common.registry import type_of
from common.robot_model import load_pinocchio
from services.controller.core import ImpedanceController
from services.ft_estimator.core import FtEstimator, Rejected
from services.ft_estimator.filters import LowPass, deadband
from services.ft_estimator.mapping import damping_for, wrench_from_torques, wrench_from_torques_fast
from services.gateway.sim_core import SimRobot

PIN = load_pinocchio()
DT = 1e-3


def make_config(**sections) -> StackConfig:
    return msgspec.convert(sections, StackConfig)


class FtLoop:
    """Sim, controller and estimator cores in lockstep; every (state, estimate, truth) is kept."""

    def __init__(self, config: StackConfig | None = None, estimator_tool: ToolConfig | None = None) -> None:
        self.config = config or StackConfig()
        pin_model = PIN if self.config.tool == ToolConfig() else load_pinocchio(self.config.tool)
        self.sim = SimRobot(self.config.gateway, self.config.tool)
        self.controller = ImpedanceController(pin_model, self.config.controller)
        est_model = pin_model if estimator_tool is None else load_pinocchio(estimator_tool)
        self.ft = FtEstimator(est_model, self.config.ft)
        self.log: list[tuple[RobotState, FtWrench, SimTruth]] = []
        self.events: list[Event] = []

    def submit(self, message) -> list[str]:
        message.seq = self.sim.seq
        if isinstance(message, Perturbation):
            return self.sim.submit_perturbation(message)
        if isinstance(message, FtZero):
            return self.ft.submit(message)
        return self.controller.submit(message)

    def step(self, reference: PoseReference | None = None) -> tuple[RobotState, FtWrench, SimTruth]:
        state = self.sim.state()
        if reference is not None:
            self.controller.submit(reference)  # seq 0: in force at this very step
        command = self.controller.step(state).command
        result = self.ft.step(state)
        self.events += result.events
        entry = (state, result.wrench, self.sim.truth())
        self.log.append(entry)
        self.sim.step(np.asarray(command.tau_nm))
        return entry

    def run(self, steps: int) -> None:
        for _ in range(steps):
            self.step()

    def follow(self, samples) -> None:
        """Run a reference trajectory: (position, velocity) per step, orientation held, with its twist."""
        # The orientation of the start, which the bumpless start made the reference's.
        quat = self.log[0][0].pose_tool_base.quat_wxyz if self.log else self.sim.state().pose_tool_base.quat_wxyz
        for position, velocity in samples:
            self.step(PoseReference(pose_base=Pose(list(map(float, position)), list(quat)),
                                    twist_base=[*map(float, velocity), 0.0, 0.0, 0.0]))

    @property
    def tcp_position(self) -> np.ndarray:
        return np.asarray(self.sim.state().pose_tool_base.position_m)


def min_jerk(p0, p1, duration_s: float):
    """Minimum-jerk straight line from p0 to p1 [m]: (position, velocity) every DT."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    for k in range(int(round(duration_s / DT)) + 1):
        x = k * DT / duration_s
        s = 10 * x**3 - 15 * x**4 + 6 * x**5
        ds = (30 * x**2 - 60 * x**3 + 30 * x**4) / duration_s
        yield p0 + s * (p1 - p0), ds * (p1 - p0)


def trapezoid(p0, direction, distance_m: float, speed_m_s: float, accel_m_s2: float):
    """Trapezoidal speed profile along ``direction``: (position, velocity) every DT; also returns the phases."""
    p0, u = np.asarray(p0, float), np.asarray(direction, float) / np.linalg.norm(direction)
    t_acc = speed_m_s / accel_m_s2
    total = distance_m / speed_m_s + t_acc
    samples = []
    for k in range(int(total / DT) + 1):
        t = k * DT
        if t < t_acc:
            s, ds = 0.5 * accel_m_s2 * t * t, accel_m_s2 * t
        elif t < total - t_acc:
            s, ds = 0.5 * accel_m_s2 * t_acc**2 + speed_m_s * (t - t_acc), speed_m_s
        else:
            s, ds = distance_m - 0.5 * accel_m_s2 * (total - t) ** 2, accel_m_s2 * (total - t)
        samples.append((p0 + s * u, ds * u))
    return samples, t_acc, total


def ik(position_m, quat_wxyz, q0) -> list[float]:
    """Joint angles that put the TCP at a pose (damped least squares from q0)."""
    data, frame = PIN.createData(), PIN.getFrameId("tcp")
    q, R_d = np.array(q0, float), matrix_from_quat(quat_wxyz)
    for _ in range(100):
        pin.framesForwardKinematics(PIN, data, q)
        X = data.oMf[frame]
        error = np.r_[X.translation - position_m, pin.log3(X.rotation @ R_d.T)]
        if np.linalg.norm(error) < 1e-10:
            break
        J = pin.computeFrameJacobian(PIN, data, q, frame, pin.LOCAL_WORLD_ALIGNED)
        q -= J.T @ np.linalg.solve(J @ J.T + 1e-9 * np.eye(6), error)
    return q.tolist()


def in_tool(state: RobotState, wrench_base) -> np.ndarray:
    """A wrench about the TCP re-expressed in the tool frame (same point: rotation only)."""
    R = matrix_from_quat(state.pose_tool_base.quat_wxyz)
    w = np.asarray(wrench_base, float)
    return np.r_[R.T @ w[:3], R.T @ w[3:]]


# -- accuracy against ground truth ------------------------------------------------------------------

STATIC_CASES = {
    "force_x": [10.0, 0, 0, 0, 0, 0], "force_y": [0, 10.0, 0, 0, 0, 0], "force_z": [0, 0, 10.0, 0, 0, 0],
    "force_-z": [0, 0, -10.0, 0, 0, 0],
    "torque_x": [0, 0, 0, 1.0, 0, 0], "torque_y": [0, 0, 0, 0, 1.0, 0], "torque_z": [0, 0, 0, 0, 0, 1.0],
}


@pytest.fixture(scope="module")
def static_estimates():
    """One session: each wrench applied at the TCP in turn, held 1 s; the last 50 steps of each averaged."""
    loop = FtLoop(make_config(gateway=dict(scene="empty")))
    loop.run(200)
    out = {}
    for name, wrench in STATIC_CASES.items():
        loop.submit(Perturbation(wrench=wrench))
        loop.run(1000)
        tail = loop.log[-50:]
        state = tail[-1][0]
        out[name] = dict(
            applied=np.asarray(wrench),
            truth=np.mean([t.wrench_applied_tool_base for _, _, t in tail], axis=0),
            base=np.mean([w.wrench_tool_base for _, w, _ in tail], axis=0),
            tool=np.mean([w.wrench_tool_tool for _, w, _ in tail], axis=0),
            state=state,
            reliable=all(w.reliable for _, w, _ in tail),
            condition=tail[-1][1].condition_number,
        )
    return out


@pytest.mark.parametrize("case", list(STATIC_CASES))
def test_static_wrench_is_estimated_in_base_and_tool_frames(static_estimates, case):
    r = static_estimates[case]
    np.testing.assert_allclose(r["truth"], r["applied"], atol=1e-9)  # the sign: what the environment applies
    truth_tool = in_tool(r["state"], r["truth"])
    force = r["applied"][:3].any()
    # 3% of 10 N = 0.3 N on every force component; 5% of 1 N m = 0.05 N m on every torque component.
    for estimate, truth in ((r["base"], r["truth"]), (r["tool"], truth_tool)):
        assert np.all(np.abs(estimate[:3] - truth[:3]) <= 0.3), (estimate, truth)
        assert np.all(np.abs(estimate[3:] - truth[3:]) <= 0.05), (estimate, truth)
        axis = int(np.argmax(np.abs(truth[:3] if force else truth[3:]))) + (0 if force else 3)
        assert estimate[axis] == pytest.approx(truth[axis], rel=0.03 if force else 0.05)
    assert r["reliable"] and r["condition"] < 30.0


def test_observer_follows_a_force_step_with_its_configured_bandwidth():
    gain = 50.0
    loop = FtLoop(make_config(gateway=dict(scene="empty"), ft=dict(observer_gain_1_s=gain, filter_force_s=0.0)))
    loop.run(300)
    loop.submit(Perturbation(wrench=[0, 10.0, 0, 0, 0, 0]))
    loop.run(300)
    first = next(i for i, (_, _, t) in enumerate(loop.log) if t.wrench_applied_tool_base[1] != 0.0)
    # The truth of state k is the wrench that acted over step (k-1, k]: after n such steps, 1 - exp(-K n dt).
    for n in (5, 20, 60):
        raw = loop.log[first + n - 1][1].wrench_raw_tool_base[1]
        assert raw == pytest.approx(10.0 * (1 - np.exp(-gain * n * DT)), abs=0.05)


def test_twenty_cm_move_without_contact_reads_below_1_N():
    loop = FtLoop(make_config(gateway=dict(scene="empty"), controller=dict(reference_filter_s=0.0)))
    loop.run(100)
    p0 = loop.tcp_position
    loop.follow(min_jerk(p0, p0 + [0.0, 0.2, 0.0], 1.0))  # peak 0.375 m/s, 1.15 m/s^2
    loop.run(300)
    moved = loop.tcp_position - p0
    assert moved[1] == pytest.approx(0.2, abs=0.005)
    estimate = np.array([w.wrench_tool_base for _, w, _ in loop.log])
    assert np.linalg.norm(estimate[:, :3], axis=1).max() < 1.0
    assert np.linalg.norm(estimate[:, 3:], axis=1).max() < 0.1
    assert all(t.wrench_contact_tool_base == [0.0] * 6 and t.wrench_applied_tool_base == [0.0] * 6 for _, _, t in loop.log)
    # The move is dynamic enough that this could fail: a static estimate (tau_ext = g(q) - tau) is fooled by
    # the arm's own inertia by more than 1 N.
    data, frame = PIN.createData(), PIN.getFrameId("tcp")
    static = []
    for state, _, _ in loop.log:
        q = np.asarray(state.q_rad)
        tau = pin.computeGeneralizedGravity(PIN, data, q) - np.asarray(state.tau_measured_nm)
        J = pin.computeFrameJacobian(PIN, data, q, frame, pin.LOCAL_WORLD_ALIGNED)
        static.append(np.linalg.lstsq(J.T, tau, rcond=None)[0])
    assert np.linalg.norm(np.array(static)[:, :3], axis=1).max() > 1.0


SLIDE_START_M = np.array([0.55, -0.05, 0.205])


@pytest.fixture(scope="module")
def slide_start_q():
    return ik(SLIDE_START_M, SimRobot().state().pose_tool_base.quat_wxyz, WORKING_POSE_RAD)


@pytest.mark.parametrize("force_n", [5.0, 8.0, 10.0, 12.5])
def test_sliding_on_the_table_reads_the_commanded_normal_force(slide_start_q, force_n):
    """Figure 5.5 of the thesis: low stiffness normal to the table, a commanded force, sliding along it."""
    stiffness_normal = 20.0
    loop = FtLoop(make_config(gateway=dict(initial_q_rad=slide_start_q),
                              controller=dict(stiffness_translational_n_m=[1000.0, 1000.0, stiffness_normal],
                                              reference_filter_s=0.0)))
    loop.run(1)
    on_table = SLIDE_START_M.copy()
    on_table[2] = 0.20  # the table top: the spring adds (almost) nothing to the commanded force
    loop.submit(PoseReference(pose_base=Pose(on_table.tolist(), loop.log[0][0].pose_tool_base.quat_wxyz)))
    loop.submit(WrenchCommand(wrench=[0.0, 0.0, -force_n, 0.0, 0.0, 0.0]))  # the robot presses down
    loop.run(800)
    start = len(loop.log)
    samples, t_acc, total = trapezoid(on_table, [0, 1, 0], 0.10, 0.05, 0.25)
    loop.follow(samples)
    # Steady sliding: the cruise phase at 0.05 m/s, 0.3 s after the acceleration ended.
    cruise = loop.log[start + int((t_acc + 0.3) / DT): start + int((total - t_acc) / DT)]
    estimate = np.array([w.wrench_tool_base for _, w, _ in cruise])
    estimate_tool = np.array([w.wrench_tool_tool for _, w, _ in cruise])
    contact = np.array([t.wrench_contact_tool_base for _, _, t in cruise])
    y = np.array([s.pose_tool_base.position_m[1] for s, _, _ in cruise])
    assert (y[-1] - y[0]) / (len(cruise) * DT) == pytest.approx(0.05, rel=0.05)  # it really slides
    normal, normal_contact = estimate[:, 2].mean(), contact[:, 2].mean()
    assert normal == pytest.approx(force_n, rel=0.05)  # the table pushes up: +F for a commanded -F
    assert normal == pytest.approx(normal_contact, rel=0.05)
    assert -estimate_tool[:, 2].mean() == pytest.approx(force_n, rel=0.05)  # tool z points down
    # Friction opposes the motion (-y) and is seen as such.
    assert estimate[:, 1].mean() == pytest.approx(contact[:, 1].mean(), abs=0.05 * force_n)
    assert contact[:, 1].mean() < -0.1 * force_n
    assert all(w.reliable for _, w, _ in cruise)


def test_pressing_into_a_fixed_block_reads_contact_and_spring_force():
    stiffness = 500.0
    loop = FtLoop(make_config(gateway=dict(scene="block"),
                              controller=dict(stiffness_translational_n_m=[stiffness, 1000.0, 1000.0],
                                              reference_filter_s=0.0)))
    loop.run(50)
    p0 = loop.tcp_position
    reference = p0.copy()
    reference[0] = 0.60 + 0.02  # the block's face is the plane x = 0.60 m: 2 cm inside it
    loop.follow(min_jerk(p0, reference, 0.8))
    loop.run(2000)
    tail = loop.log[-200:]
    estimate = np.mean([w.wrench_tool_base for _, w, _ in tail], axis=0)
    contact = np.mean([t.wrench_contact_tool_base for _, _, t in tail], axis=0)
    x = np.mean([s.pose_tool_base.position_m[0] for s, _, _ in tail])
    spring = stiffness * (reference[0] - x)
    assert all(t.contact_count > 0 for _, _, t in tail)
    assert spring > 5.0  # a real push, with a real remaining offset
    assert -estimate[0] == pytest.approx(-contact[0], rel=0.05)  # the block pushes back along -x
    assert -estimate[0] == pytest.approx(spring, rel=0.05)
    assert np.all(np.abs(estimate - contact) <= np.r_[[0.05 * spring] * 3, [0.05] * 3])


def test_near_a_singularity_the_estimate_stays_finite_and_is_flagged_unreliable():
    # The arm stretched upward (elbow straight): translation along the arm is lost.
    loop = FtLoop(make_config(gateway=dict(scene="empty", initial_q_rad=[0.0, 0.6, 0.0, 0.0, 0.0, 0.5, 0.0])))
    loop.run(300)
    loop.submit(Perturbation(wrench=[10.0, 0, 0, 0, 0, 0]))
    loop.run(700)
    estimates = np.array([w.wrench_tool_base + w.wrench_tool_tool + w.wrench_raw_tool_base for _, w, _ in loop.log])
    assert np.all(np.isfinite(estimates))
    assert np.linalg.norm(estimates[:, :3], axis=1).max() < 20.0  # bounded by the damping, not by 1/sigma_min
    assert not any(w.reliable for _, w, _ in loop.log)
    assert min(w.condition_number for _, w, _ in loop.log) > 30.0
    assert loop.log[0][1].condition_number == 1e12 and loop.log[0][1].damping == pytest.approx(0.05)
    assert [e.code for e in loop.events if e.code.startswith("ft_")] == ["ft_unreliable"]
    # Every message of that session encodes and decodes (finite numbers only).
    for _, w, _ in loop.log[::50]:
        assert decode(encode(w), FtWrench) == w


def test_quality_flag_through_a_singularity_and_back():
    """Synthetic states: the elbow straightens and bends again; the robot supplies tau_ext = J^T F exactly."""
    estimator = FtEstimator(PIN, FtParams(torque_source="robot", filter_force_s=0.0, filter_torque_s=0.0))
    data, frame = PIN.createData(), PIN.getFrameId("tcp")
    wrench = np.array([3.0, -2.0, 5.0, 0.2, -0.1, 0.3])
    rows = []
    for k, q4 in enumerate(np.r_[np.linspace(-0.8, 0.0, 200), np.linspace(0.0, -0.8, 200)]):
        q = np.array([0.0, 0.6, 0.0, q4, 0.0, 0.5, 0.0])
        J = pin.computeFrameJacobian(PIN, data, q, frame, pin.LOCAL_WORLD_ALIGNED)
        pose = Pose([0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0])
        state = RobotState(seq=k, stamp_ns=k * 1_000_000, q_rad=q.tolist(), dq_rad_s=[0.0] * 7, tau_measured_nm=[0.0] * 7,
                           tau_commanded_nm=[0.0] * 7, tau_external_nm=(J.T @ wrench).tolist(), pose_flange_base=pose,
                           pose_tool_base=pose)
        result = estimator.step(state)
        rows.append((q4, result.wrench, [e.code for e in result.events]))
    good = [w for q4, w, _ in rows if abs(q4) > 0.6]
    assert good and all(w.reliable and w.damping == 0.0 for w in good)
    for w in good:  # well conditioned: exact, with no bias from damping
        np.testing.assert_allclose(w.wrench_tool_base, wrench, atol=1e-9)
    singular = [w for q4, w, _ in rows if q4 == 0.0]
    assert singular and all(not w.reliable and w.condition_number > 1e6 and w.damping > 0.04 for w in singular)
    assert all(np.all(np.isfinite(w.wrench_tool_base)) and np.linalg.norm(w.wrench_tool_base) < 2 * np.linalg.norm(wrench)
               for _, w, _ in rows)
    codes = [c for _, _, cs in rows for c in cs]
    assert codes == ["ft_unreliable", "ft_reliable"]


def test_bias_reset_removes_the_offset_of_a_wrong_tool_model():
    """The thesis saw an offset with no contact: here the estimator believes the tool 0.5 kg lighter than it is."""
    loop = FtLoop(make_config(gateway=dict(scene="empty"), tool=dict(mass_kg=0.7)), estimator_tool=ToolConfig(mass_kg=0.2))
    loop.run(300)
    offset = np.array(loop.log[-1][1].wrench_tool_base)
    assert offset[2] == pytest.approx(-0.5 * 9.81, rel=0.03)  # the extra weight reads as a push down
    assert loop.log[-1][1].bias_seq == 0
    loop.submit(FtZero(window_s=0.05))
    loop.run(100)
    w = loop.log[-1][1]
    # Queued at step 300, so the window runs from step 301 over 0.05 s: the bias is set at step 351.
    assert w.bias_seq == loop.log[-100][0].seq + 51 and not w.zeroing
    assert loop.log[-99][1].zeroing
    np.testing.assert_allclose(w.bias_tool_base, offset, atol=0.01)
    assert np.linalg.norm(w.wrench_tool_base) < 0.01
    assert [e.code for e in loop.events].count("ft_zeroed") == 1
    loop.submit(Perturbation(wrench=[0, 10.0, 0, 0, 0, 0]))
    loop.run(1000)
    state, w, truth = loop.log[-1]
    assert np.all(np.abs(np.array(w.wrench_tool_base[:3]) - truth.wrench_applied_tool_base[:3]) <= 0.3)
    assert np.all(np.abs(np.array(w.wrench_tool_tool[:3]) - in_tool(state, truth.wrench_applied_tool_base)[:3]) <= 0.3)
    loop.submit(FtZero(clear=True))
    loop.run(20)
    assert loop.log[-1][1].bias_tool_base == [0.0] * 6
    assert loop.log[-1][1].wrench_tool_base[2] == pytest.approx(offset[2], abs=0.05)


def test_robot_estimate_is_used_on_request_with_the_observer_beside_it():
    # In simulation tau_external_nm is ground truth; here it stands for the robot's own estimate (FRI).
    loop = FtLoop(make_config(gateway=dict(scene="empty"), ft=dict(torque_source="robot", filter_force_s=0.0,
                                                                  filter_torque_s=0.0)))
    loop.run(100)
    loop.submit(Perturbation(wrench=[0, 0, -10.0, 0, 0.5, 0]))
    loop.run(600)
    state, w, truth = loop.log[-1]
    assert w.torque_source == "robot" and w.tau_external_nm == state.tau_external_nm
    # Exact up to the last step's motion (the sim's tau_external was applied at the pose one step earlier).
    np.testing.assert_allclose(w.wrench_tool_base, truth.wrench_applied_tool_base, atol=1e-3)
    np.testing.assert_allclose(w.tau_external_observer_nm, state.tau_external_nm, atol=0.02)
    observer_only = FtLoop(make_config(gateway=dict(scene="empty")))
    observer_only.run(5)
    assert observer_only.log[-1][1].tau_external_observer_nm is None


# -- parts ------------------------------------------------------------------------------------------


def _jacobian(rng, singular_values):
    """A 6 x 7 Jacobian with the given singular values (random singular vectors)."""
    U = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    V = np.linalg.qr(rng.normal(size=(7, 7)))[0][:, :6]
    return U @ np.diag(singular_values) @ V.T


@pytest.mark.parametrize("sigma_min", [1.0, 0.3, 0.06, 0.04, 1e-3, 1e-6, 0.0])
def test_the_compiled_mapping_equals_the_reference(sigma_min):
    """The one-sided Jacobi kernel against LAPACK's SVD: wrench, singular values, damping and residual, on random
    Jacobians from well conditioned to exactly singular, with and without damping."""
    from services.ft_estimator import kernel

    assert kernel.COMPILED
    rng = np.random.default_rng(int(sigma_min * 1e6) + 7)
    for _ in range(50):
        s = np.sort(rng.uniform(0.2, 1.5, 6))[::-1]
        s[-1] = sigma_min
        J = _jacobian(rng, s)
        tau = rng.normal(scale=5.0, size=7)
        for damping_max in (0.05, 0.0):
            fast = wrench_from_torques_fast(J, tau, 0.05, damping_max)
            ref = wrench_from_torques(J, tau, 0.05, damping_max)
            # The gain of the weakest direction is 1 / sigma_min undamped: the difference scales with it.
            gain = 1.0 / max(sigma_min, damping_max, 1e-12) if (sigma_min > 0 or damping_max > 0) else 1.0
            scale = 1e-13 * gain * gain * (1.0 + np.abs(tau).max())
            if sigma_min == 0.0 and damping_max == 0.0:
                # An unobservable direction is dropped by both; LAPACK leaves it at rounding size, not zero.
                assert ref.sigma_min < 1e-14 and fast.sigma_min < 1e-14
                continue
            np.testing.assert_allclose(fast.wrench, ref.wrench, rtol=0, atol=max(scale, 1e-12))
            assert fast.sigma_min == pytest.approx(ref.sigma_min, rel=1e-9, abs=1e-14)
            assert fast.damping == pytest.approx(ref.damping, rel=1e-9, abs=1e-15)
            assert fast.tau_residual_nm == pytest.approx(ref.tau_residual_nm, rel=1e-6, abs=1e-9)
            if sigma_min > 1e-6:
                assert fast.condition_number == pytest.approx(ref.condition_number, rel=1e-9)


def test_mapping_is_exact_when_well_conditioned_and_bounded_at_a_singularity():
    rng = np.random.default_rng(4)
    J = rng.normal(size=(6, 7))
    wrench = rng.normal(size=6)
    mapped = wrench_from_torques(J, J.T @ wrench, 0.05, 0.05)
    np.testing.assert_allclose(mapped.wrench, wrench, atol=1e-12)
    assert mapped.damping == 0.0 and mapped.tau_residual_nm < 1e-12
    singular_values = np.linalg.svd(J, compute_uv=False)
    assert mapped.condition_number == pytest.approx(singular_values[0] / singular_values[-1])
    # Rank-deficient: one direction of the wrench cannot be seen at all.
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    s[-1] = 0.0
    J_singular = U @ np.diag(s) @ Vt
    tau = rng.normal(size=7)
    mapped = wrench_from_torques(J_singular, tau, 0.05, 0.05)
    assert mapped.condition_number == 1e12 and mapped.damping == pytest.approx(0.05)
    assert np.linalg.norm(mapped.wrench) <= np.linalg.norm(tau) / min(s[-2], 2 * 0.05) + 1e-9
    # Torque along the lost direction (in the left null space of J^T) is the residual.
    lost = Vt[-1] * 2.0
    assert wrench_from_torques(J_singular, lost, 0.05, 0.05).tau_residual_nm == pytest.approx(2.0)
    # The damping grows continuously from 0 at sigma_start.
    assert damping_for(0.05, 0.05, 0.05) == 0.0
    assert damping_for(0.0499999, 0.05, 0.05) < 1e-3
    assert damping_for(0.03, 0.05, 0.05) == pytest.approx(0.04)
    assert damping_for(0.0, 0.05, 0.05) == 0.05


def test_low_pass_reaches_63_percent_after_one_time_constant_at_any_rate():
    for dt in (1e-3, 2.5e-3):
        f = LowPass(6)
        f.step(np.zeros(6), np.full(6, 0.05), dt)
        for _ in range(int(round(0.05 / dt))):
            out = f.step(np.ones(6), np.full(6, 0.05), dt)
        np.testing.assert_allclose(out, 1 - np.exp(-1.0), rtol=1e-9)
    f = LowPass(2)
    f.step(np.zeros(2), np.array([0.0, 0.1]), dt)
    np.testing.assert_allclose(f.step(np.ones(2), np.array([0.0, 0.1]), 1e-3), [1.0, -np.expm1(-0.01)])


def test_deadband_is_zero_below_continuous_and_unbiased_above_twice_its_width():
    d = 0.5
    assert np.all(deadband(np.array([0.3, 0.0, -0.3]), d) == 0.0)  # norm 0.42 < 0.5
    v = np.array([0.0, 0.0, 1.5])
    np.testing.assert_array_equal(deadband(v, d), v)  # above 2 d: untouched
    for norm in (d, d + 1e-9, 2 * d - 1e-9, 2 * d):
        out = deadband(np.array([norm, 0.0, 0.0]), d)[0]
        assert out == pytest.approx(0.0 if norm < 1.5 * d else 2 * d, abs=1e-8)
    assert deadband(np.array([0.75, 0.0, 0.0]), d)[0] == pytest.approx(0.5)
    np.testing.assert_array_equal(deadband(v, 0.0), v)


def test_deadband_and_filter_settings_act_on_the_published_estimate():
    loop = FtLoop(make_config(gateway=dict(scene="empty"), ft=dict(deadband_force_n=2.0, deadband_torque_nm=0.2)))
    loop.run(100)
    loop.submit(Perturbation(wrench=[1.5, 0, 0, 0, 0, 0.15]))
    loop.run(800)
    w = loop.log[-1][1]
    assert w.wrench_tool_base == [0.0] * 6 and w.wrench_raw_tool_base[0] == pytest.approx(1.5, abs=0.02)
    loop.submit(Perturbation(wrench=[5.0, 0, 0, 0, 0, 0.5]))
    loop.run(800)
    w = loop.log[-1][1]
    assert w.wrench_tool_base[0] == pytest.approx(5.0, abs=0.05) and w.wrench_tool_base[5] == pytest.approx(0.5, abs=0.01)


# -- inputs, timing and bad input -------------------------------------------------------------------


def _state(seq: int, stamp_ns: int | None = None) -> RobotState:
    pose = Pose([0.55, 0.0, 0.4], [0.0, 0.0, 1.0, 0.0])
    return RobotState(seq=seq, stamp_ns=seq * 1_000_000 if stamp_ns is None else stamp_ns, q_rad=list(WORKING_POSE_RAD),
                      dq_rad_s=[0.0] * 7, tau_measured_nm=[0.0] * 7, tau_commanded_nm=[0.0] * 7,
                      tau_external_nm=[0.0] * 7, pose_flange_base=pose, pose_tool_base=pose)


def test_zero_requests_are_validated():
    estimator = FtEstimator(PIN)
    with pytest.raises(Rejected, match=r"non-finite number at `\$.window_s`"):
        estimator.submit(FtZero(window_s=float("nan")))
    with pytest.raises(Rejected, match="window_s = -1 s is below its minimum 0 s"):
        estimator.submit(FtZero(window_s=-1.0))
    assert estimator.submit(FtZero(window_s=20.0)) == ["window_s = 20 s saturated to 10 s"]
    assert estimator._pending[-1].window_s == 10.0
    with pytest.raises(InvalidMessage, match="Object contains unknown field `windo_s`"):
        decode(b'{"windo_s": 0.1}', FtZero)
    with pytest.raises(InvalidMessage, match="malformed JSON"):
        decode(b'{"window_s": 0.', FtZero)


def test_repeated_states_gaps_and_a_restarted_clock():
    estimator = FtEstimator(PIN)
    first = estimator.step(_state(0))
    again = estimator.step(_state(0))
    assert again.wrench is first.wrench and again.events == []
    for k in range(1, 5):
        estimator.step(_state(k))
    gap = estimator.step(_state(5, stamp_ns=900_000_000))
    assert [e.code for e in gap.events] == ["ft_gap"] and np.all(np.isfinite(gap.wrench.wrench_tool_base))
    restarted = estimator.step(_state(0))
    assert [e.code for e in restarted.events] == ["ft_restarted"] and restarted.wrench.seq == 0
    assert not restarted.wrench.reliable  # the observer settles again


def test_ft_params_bounds_and_registry():
    with pytest.raises(ValueError, match="condition_max = 0.5 is outside 1..1e"):
        FtParams(condition_max=0.5)
    with pytest.raises(ValueError, match="observer_gain_1_s = 0 1/s is outside 0.1..10000 1/s"):
        FtParams(observer_gain_1_s=0.0)
    with pytest.raises(Exception, match=r"filter_force_s = -1 s is outside 0..10 s - at `\$.ft`"):
        load_config(text="[ft]\nfilter_force_s = -1.0\n")
    assert load_config(text="[ft]\nobserver_gain_1_s = 200.0\n").ft.observer_gain_1_s == 200.0
    keys = Keys("lab", "iiwa")
    assert keys.ft_wrench == "lab/iiwa/ft/wrench" and keys.ft_zero == "lab/iiwa/ft/zero"
    assert type_of("ft/wrench") is FtWrench and type_of("ft/zero") is FtZero
    import services.ft_estimator as package

    assert all(hasattr(package, name) for name in package.__all__)


def test_block_scene_leaves_the_other_scenes_alone():
    from common.robot_model import SimOptions, load_mujoco

    names = {}
    for scene in ("table", "empty", "block"):
        model = load_mujoco(options=SimOptions(scene=scene))
        names[scene] = {model.geom(i).name for i in range(model.ngeom)}
    assert "block_box" in names["block"] and "table_top" not in names["block"]
    assert "table_top" in names["table"] and "block_box" not in names["table"] | names["empty"]


# -- the node on the in-process bus -----------------------------------------------------------------


def test_node_publishes_every_step_acks_and_survives_bad_input():
    from services.composed import ComposedStack
    from services.ft_estimator.node import FtEstimatorNode

    config = make_config(gateway=dict(scene="empty", lockstep_participants=["ft_estimator"]))
    stack = ComposedStack(config, record=("events",))
    node = FtEstimatorNode(stack.bus, config, pin_model=PIN)
    keys = stack.keys
    wrenches: list[FtWrench] = []
    states: list[RobotState] = []
    stack.bus.subscribe(keys.ft_wrench, lambda k, p: wrenches.append(decode(p, FtWrench)))

    def on_state(key: str, payload: bytes) -> None:
        try:
            states.append(decode(payload, RobotState))
        except InvalidMessage:
            pass  # the bad one this test sends

    stack.bus.subscribe(keys.state, on_state)
    try:
        stack.run_lockstep(50)
        # Bad input never takes it down: each is rejected with a reason on events.
        stack.bus.put(keys.ft_zero, b'{"window_s": NaN}')
        stack.bus.put(keys.ft_zero, b'{"window_s": "soon"}')
        stack.bus.put(keys.ft_zero, b'{"window_s": 0.')
        stack.bus.put(keys.state, b'{"q_rad": [1, 2]}')
        replies = stack.bus.get(keys.ft_zero, payload=b'{"window_s": -2}')
        assert len(replies) == 1 and not replies[0][2] and b"below its minimum" in replies[0][1]
        replies = stack.bus.get(keys.ft_zero, payload=encode(FtZero(window_s=0.01)))
        assert replies[0][2] and json.loads(replies[0][1]) == {"accepted": True, "warnings": []}
        stack.run_lockstep(100)
    finally:
        stack.close()
    # State 50 went out twice (the second run re-publishes it): it got the same estimate again.
    assert [w.seq for w in wrenches] == [s.seq for s in states]
    assert sorted({w.seq for w in wrenches}) == list(range(101)) and len(wrenches) == 102
    assert all(w.stamp_ns == s.stamp_ns and w.source == "ft_estimator" for w, s in zip(wrenches, states, strict=True))
    rejected = [e for e in stack.recorder.messages["events"] if e.code == "rejected" and e.source == "ft_estimator"]
    assert [e.key for e in rejected] == [keys.ft_zero] * 3 + [keys.state] + [keys.ft_zero]
    assert "non-finite" in rejected[0].message or "malformed" in rejected[0].message
    assert node.steps == len(states) == 102
    zeroed = [w for w in wrenches if w.bias_seq]
    assert zeroed and zeroed[0].bias_seq == 51 + 10  # from step 51 over 0.01 s: 11 samples, the last at step 61


def test_gravity_compensated_by_the_controller_instead_of_the_robot():
    loop = FtLoop(make_config(gateway=dict(scene="empty", gravity_compensation=False),
                              controller=dict(gravity_compensation=True)))
    loop.run(200)
    assert not loop.log[-1][0].gravity_compensated
    assert np.linalg.norm(loop.log[-1][1].wrench_tool_base) < 0.05  # no gravity mistaken for contact
    loop.submit(Perturbation(wrench=[0, 0, 10.0, 0, 0, 0]))
    loop.run(1000)
    _, w, truth = loop.log[-1]
    assert np.all(np.abs(np.array(w.wrench_tool_base) - truth.wrench_applied_tool_base) <= [0.3] * 3 + [0.05] * 3)


def test_the_same_states_give_the_same_estimates():
    loop = FtLoop(make_config(gateway=dict(scene="empty")))
    loop.run(50)
    loop.submit(Perturbation(wrench=[3.0, -4.0, 5.0, 0.1, 0.0, -0.2], duration_s=0.1))
    loop.submit(FtZero(window_s=0.02))
    loop.run(250)
    again = FtEstimator(PIN, loop.config.ft)
    again.submit(FtZero(seq=50, window_s=0.02))
    assert [encode(again.step(s).wrench) for s, _, _ in loop.log] == [encode(w) for _, w, _ in loop.log]


def test_node_reports_a_failing_step_and_goes_on():
    from common.bus import LocalBus
    from services.ft_estimator.node import FtEstimatorNode

    config = make_config(gateway=dict(lockstep_participants=["ft_estimator"]))
    bus = LocalBus()
    node = FtEstimatorNode(bus, config, pin_model=PIN)
    keys = Keys()
    events, acks, wrenches = [], [], []
    bus.subscribe(keys.events, lambda k, p: events.append(decode(p, Event)))
    bus.subscribe(keys.clock_ack, lambda k, p: acks.append(json.loads(p)["seq"]))
    bus.subscribe(keys.ft_wrench, lambda k, p: wrenches.append(decode(p, FtWrench).seq))
    real_step = node.core.step

    def failing(state):
        raise np.linalg.LinAlgError("SVD did not converge")

    node.core.step = failing
    bus.put(keys.state, encode(_state(0)))
    node.core.step = real_step
    bus.put(keys.state, encode(_state(1)))
    assert [e.code for e in events] == ["ft_step_failed"] and "SVD did not converge" in events[0].message
    assert acks == [0, 1] and wrenches == [1]  # acked anyway: a lockstep session never stalls on it


def test_node_outside_the_lockstep_clock_takes_the_newest_state_and_says_how_many_it_skipped():
    from common.bus import LocalBus
    from services.ft_estimator.node import FtEstimatorNode

    subscribed = []

    class Recording(LocalBus):
        def subscribe(self, key_expr, callback, *, latest_only=False):
            subscribed.append((key_expr, latest_only))
            super().subscribe(key_expr, callback, latest_only=latest_only)

    keys = Keys()
    bus = Recording()
    FtEstimatorNode(bus, make_config(gateway=dict(lockstep_participants=["ft_estimator"])), pin_model=PIN)
    assert (keys.state, False) in subscribed  # a participant sees every state: the clock waits for it
    subscribed.clear()
    bus = Recording()
    node = FtEstimatorNode(bus, make_config(), pin_model=PIN)
    assert (keys.state, True) in subscribed
    events, wrenches = [], []
    bus.subscribe(keys.events, lambda k, p: events.append(decode(p, Event)))
    bus.subscribe(keys.ft_wrench, lambda k, p: wrenches.append(decode(p, FtWrench).seq))
    for seq in (0, 1, 2, 10, 11, 20):
        bus.put(keys.state, encode(_state(seq)))
    behind = [e for e in events if e.code == "ft_behind"]
    assert wrenches == [0, 1, 2, 10, 11, 20] and node.states_skipped == 7 + 8
    assert len(behind) == 1 and behind[0].seq == 10  # one warning per 5 s while it stays behind
    assert behind[0].message.startswith("7 robot states skipped before step 10 (7 so far)")
    bus.put(keys.state, encode(_state(0)))  # a restarted gateway counts from 0: nothing skipped
    assert node.states_skipped == 15


def test_impctl_ft_arguments_and_rendering(capsys):
    from services.impctl import cli
    from services.impctl.cmd_ft import wrench_line, wrench_table

    args = cli.build_parser().parse_args(["ft", "--zero", "--window", "0.2", "--json"])
    assert args.zero and args.window == 0.2 and args.json and not args.follow
    assert cli.main(["ft", "--window", "0.1", "--endpoint", "tcp/127.0.0.1:1"]) == 2
    assert "--window goes with --zero" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["ft", "--zero", "--window", "nan"])
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["ft", "--zero", "--follow"])
    w = FtWrench(seq=7, wrench_tool_base=[0, 0, 5.0, 0, 0, 0], wrench_tool_tool=[0, 0, -5.0, 0, 0, 0],
                 wrench_raw_tool_base=[0, 0, 6.0, 0, 0, 0], bias_tool_base=[0, 0, 1.0, 0, 0, 0], bias_seq=3,
                 tau_external_nm=[0.0] * 7, condition_number=45.0, sigma_min=0.04, reliable=False)
    table = wrench_table(w)
    assert "UNRELIABLE" in table and "bias from step 3" in table and "environment applies to the tool" in table
    assert [line.split()[-4] for line in table.splitlines()[2:6]] == ["5.000", "-5.000", "6.000", "1.000"]
    assert wrench_line(w).startswith("seq        7  base f [0.000 0.000 5.000] N") and "UNRELIABLE" in wrench_line(w)


def _random_states(rng: np.random.Generator, count: int, near_singular: bool) -> list[RobotState]:
    """A sequence of random states: q near the working pose (or with the elbow almost straight), random speeds and
    torques, 1 ms apart with one 0.2 s gap (the momentum balance restarts) and a few uneven intervals."""
    pose = Pose([0.5, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0])
    states, stamp_ns = [], 0
    for k in range(1, count + 1):
        q = np.array(WORKING_POSE_RAD) + rng.normal(0.0, 0.3, 7)
        if near_singular:
            q[3] = rng.normal(0.0, 1e-3)
            q[5] = rng.normal(0.0, 1e-3)
        stamp_ns += 200_000_000 if k == count // 2 else int(rng.choice([1_000_000, 1_000_000, 1_000_000, 700_000, 2_000_000]))
        states.append(RobotState(seq=k, stamp_ns=stamp_ns, q_rad=q.tolist(), dq_rad_s=rng.normal(0.0, 0.5, 7).tolist(),
                                 tau_measured_nm=rng.normal(0.0, 20.0, 7).tolist(), tau_commanded_nm=[0.0] * 7,
                                 tau_external_nm=rng.normal(0.0, 5.0, 7).tolist(), pose_flange_base=pose,
                                 pose_tool_base=pose))
    return states


FAST_CASES = {
    "observer": {},
    "observer, deadbands, no filter": dict(deadband_force_n=2.0, deadband_torque_nm=0.3, filter_force_s=0.0),
    "robot torques, observer beside": dict(torque_source="robot", filter_torque_s=0.05),
    "robot torques alone": dict(torque_source="robot", observer_beside_robot=False, deadband_force_n=1.0),
}


@pytest.mark.parametrize("near_singular", [False, True], ids=["regular", "near singular"])
@pytest.mark.parametrize("case", list(FAST_CASES))
def test_the_compiled_step_equals_the_reference_step(case, near_singular):
    """``FtEstimator`` with its compiled step against its readable one, on the same states and inputs (a bias
    window, a gap, a cleared bias): every number of every estimate to 1e-12 of its scale, every flag the same.

    The one exception is the condition number near a singularity. The compiled step computes its own Jacobian,
    which differs from Pinocchio's by rounding (about 1e-14 of its norm, tests/test_chain_dynamics.py). By Weyl's
    bound, that moves sigma_min by up to the same absolute amount, so the condition number moves by up to
    1e-14 of itself times itself. That is the allowance here: at a condition of 1e7, 1e-7 relative."""
    from services.ft_estimator import kernel

    assert kernel.COMPILED
    params = FtParams(**FAST_CASES[case])
    states = _random_states(np.random.default_rng(7 if near_singular else 3), 400, near_singular)
    fast, reference = FtEstimator(PIN, params, fast=True), FtEstimator(PIN, params, fast=False)
    assert fast.fast and not reference.fast
    for estimator in (fast, reference):
        estimator.submit(FtZero(seq=40, window_s=0.02))
        estimator.submit(FtZero(seq=300, clear=True))
    compared, wrenches_fast, biases = 0, [], []
    for state in states:
        a, b = fast.step(state), reference.step(state)
        assert [e.code for e in a.events] == [e.code for e in b.events]
        wa, wb = msgspec.structs.asdict(a.wrench), msgspec.structs.asdict(b.wrench)
        assert wa.keys() == wb.keys()
        for name, va in wa.items():
            vb = wb[name]
            if isinstance(va, list):
                scale = max(1.0, float(np.max(np.abs(vb))))
                np.testing.assert_allclose(va, vb, rtol=0, atol=1e-12 * scale, err_msg=f"{name} at seq {state.seq}")
                compared += len(va)
            elif isinstance(va, float):
                rel = max(1e-12, 1e-14 * vb) if name == "condition_number" else 1e-12
                assert va == pytest.approx(vb, rel=rel, abs=1e-12), f"{name} at seq {state.seq}"
                compared += 1
            else:
                assert va == vb, f"{name} at seq {state.seq}"
        wrenches_fast.append(a.wrench.wrench_tool_base)
        biases.append((a.wrench.bias_seq, any(a.wrench.bias_tool_base)))
    assert compared >= 400 * 30
    # Taken over 0.02 s from seq 41 (the intervals vary: up to 29 states), cleared at the first state after 300.
    assert any(41 < seq <= 70 and nonzero for seq, nonzero in biases) and biases[-1] == (301, False)
    # The comparison can fail: the reference with a 5 ms longer force filter differs.
    other = FtEstimator(PIN, msgspec.structs.replace(params, filter_force_s=params.filter_force_s + 0.005), fast=False)
    differences = [np.subtract(other.step(s).wrench.wrench_tool_base, w) for s, w in zip(states, wrenches_fast, strict=True)]
    assert np.abs(differences).max() > 1e-6


def test_asking_for_the_compiled_step_without_numba_is_an_error(monkeypatch):
    from services.ft_estimator import core, kernel

    monkeypatch.setattr(kernel, "COMPILED", False)
    with pytest.raises(RuntimeError, match="numba is not installed"):
        core.FtEstimator(PIN, fast=True)
    assert not core.FtEstimator(PIN).fast  # the default falls back to the reference, and says so by ``fast``


def test_one_estimator_switching_between_its_steps_mid_session_gives_the_same_estimates():
    """Both steps step one state (the observer and the filter are views into the compiled step's array): an
    estimator that alternates between them every 7 states, through a bias window, a gap and a cleared bias, gives
    the estimates of one that never switches."""
    states = _random_states(np.random.default_rng(5), 300, near_singular=False)
    steady, switching = FtEstimator(PIN, fast=True), FtEstimator(PIN, fast=True)
    for estimator in (steady, switching):
        estimator.submit(FtZero(seq=30, window_s=0.02))
        estimator.submit(FtZero(seq=250, clear=True))
    worst = 0.0
    for k, state in enumerate(states):
        switching.fast = (k // 7) % 2 == 0
        a, b = steady.step(state).wrench, switching.step(state).wrench
        for name in ("wrench_tool_base", "wrench_tool_tool", "wrench_raw_tool_base", "bias_tool_base", "tau_external_nm"):
            x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
            worst = max(worst, float(np.max(np.abs(x - y))) / max(1.0, float(np.max(np.abs(x)))))
        assert a.bias_seq == b.bias_seq
    assert worst <= 1e-12
    assert any(steady.bias_tool_base) is False and steady.bias_seq == 251


def test_the_svd_rotation_carried_between_steps_stays_orthonormal_and_changes_nothing():
    """The compiled step starts each SVD from the last step's rotation. Along 5 000 states of a smooth motion its
    wrench and singular values stay those of the readable step (which starts from the identity every time), and the
    rotation it keeps stays orthonormal to rounding; a reset starts it from the identity again."""
    from services.ft_estimator import kernel

    fast, reference = FtEstimator(PIN, fast=True), FtEstimator(PIN, fast=False)
    pose = Pose([0.5, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0])
    worst = 0.0
    for k in range(1, 5001):
        t = k * 1e-3
        q = np.array(WORKING_POSE_RAD) + 0.6 * np.sin(0.7 * t + np.arange(7))
        dq = 0.42 * np.cos(0.7 * t + np.arange(7))
        state = RobotState(seq=k, stamp_ns=k * 1_000_000, q_rad=q.tolist(), dq_rad_s=dq.tolist(),
                           tau_measured_nm=(10.0 * np.sin(t + np.arange(7))).tolist(), tau_commanded_nm=[0.0] * 7,
                           tau_external_nm=[0.0] * 7, pose_flange_base=pose, pose_tool_base=pose)
        a, b = fast.step(state).wrench, reference.step(state).wrench
        scale = max(1.0, float(np.max(np.abs(b.wrench_raw_tool_base))))
        worst = max(worst, float(np.max(np.abs(np.subtract(a.wrench_raw_tool_base, b.wrench_raw_tool_base)))) / scale,
                    abs(a.sigma_min - b.sigma_min) / b.sigma_min)
    assert worst <= 1e-12
    W = fast._work[kernel.W_ROT:kernel.W_ROT + 6, :6]
    assert fast._work[kernel.W_FLAGS, 2] == 1.0 and not np.allclose(W, np.eye(6), atol=1e-3)  # it did move
    np.testing.assert_allclose(W.T @ W, np.eye(6), rtol=0, atol=1e-14)
    fast.reset()
    assert fast._work[kernel.W_FLAGS, 2] == 0.0
