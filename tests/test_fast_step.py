"""The controller's compiled step equals its readable formulation, on every field of every message.

``ImpedanceController(fast=True)`` runs filters, law, barrier, brake and guard as one compiled call
(``services/controller/step_kernel.py``); ``fast=False`` runs them one object at a time. Both evaluate the same
floating-point operations in the same order, apart from the model terms: the compiled step computes its own
(``common/chain_dynamics.py``), which differ from Pinocchio's by rounding. So the bound asked of them (1e-12 of
scale) is above what they show (1e-15 to 4e-14 here), and the test shows that bound failing for a controller whose
filter is 1 ms slower.
"""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from common import chain_dynamics
from common.codec import encode
from common.config import WORKING_POSE_RAD, ControllerParams
from common.messages import ControllerConfig, ControllerStatus, Pose, PoseReference, RobotState, WrenchCommand
from common.robot_model import POSITION_LIMIT_RAD, VELOCITY_LIMIT_RAD_S, load_pinocchio
from services.controller import core, step_kernel
from services.controller.core import ImpedanceController, StepMismatch, check_fast_step
from services.gateway.sim_core import SimRobot

pytestmark = pytest.mark.skipif(not step_kernel.COMPILED, reason="numba is not installed: the controller runs the "
                                "readable step")

MODEL = load_pinocchio()
RTOL = 1e-12
STATUS_VECTORS = ("pose_error", "stiffness_effective", "damping_effective", "wrench_commanded_base", "tau_nm",
                  "pose_error_true")


def _unit_quat(rng) -> list[float]:
    quat = rng.normal(size=4)
    return (quat / np.linalg.norm(quat)).tolist()


def _params(rng) -> ControllerParams:
    """Random settings: both damping designs and projectors, compensation on and off, barrier and brake on and
    off, with and without a nullspace posture, filters from none to slow."""
    return ControllerParams(
        damping_design=str(rng.choice(["inertia", "unit_mass"])),
        nullspace_projector=str(rng.choice(["dynamic", "static"])),
        coriolis_compensation=bool(rng.integers(2)),
        gravity_compensation=bool(rng.integers(2)),
        joint_limit_avoidance=bool(rng.integers(2)),
        joint_speed_braking=bool(rng.integers(2)),
        nullspace_target_rad=None if rng.integers(2) else (np.asarray(WORKING_POSE_RAD) + 0.2).tolist(),
        stiffness_translational_n_m=rng.uniform(100.0, 3000.0, 3).tolist(),
        stiffness_rotational_nm_rad=rng.uniform(10.0, 300.0, 3).tolist(),
        damping_factor_translational=rng.uniform(0.3, 1.5, 3).tolist(),
        reference_filter_s=float(rng.choice([0.0, 0.005, 0.05])),
        stiffness_filter_s=float(rng.choice([0.0, 0.02])),
        wrench_filter_s=float(rng.choice([0.0, 0.01])),
        torque_rate_limit_nm_s=float(rng.choice([500.0, 5000.0])),
        saturation_event_s=float(rng.choice([0.01, 0.05])),
    )


def _state(rng, k: int, pose: Pose) -> RobotState:
    """A random state near the working pose; some inside a joint's limit zone, some fast, some held."""
    q = np.asarray(WORKING_POSE_RAD) + rng.uniform(-0.3, 0.3, 7)
    dq = rng.uniform(-0.5, 0.5, 7)
    if rng.uniform() < 0.2:
        j = int(rng.integers(7))
        q[j] = rng.choice([-1.0, 1.0]) * (POSITION_LIMIT_RAD[j] - rng.uniform(-0.02, 0.15))
    if rng.uniform() < 0.2:
        j = int(rng.integers(7))
        dq[j] = rng.choice([-1.0, 1.0]) * VELOCITY_LIMIT_RAD_S[j] * rng.uniform(0.6, 1.1)
    return RobotState(q_rad=q.tolist(), dq_rad_s=dq.tolist(), tau_measured_nm=[0.0] * 7,
                      tau_commanded_nm=rng.uniform(-20.0, 20.0, 7).tolist(), tau_external_nm=[0.0] * 7,
                      pose_flange_base=pose, pose_tool_base=Pose(pose.position_m, _unit_quat(rng)),
                      holding=bool(rng.uniform() < 0.1), seq=k, stamp_ns=k * 1_000_000 + int(rng.integers(-2, 3)) * 100_000,
                      source="test")


def _inputs(rng, pose: Pose) -> list:
    """Now and then a reference (with or without a twist), a wrench in either frame, or a new setting."""
    u = rng.uniform()
    position = (np.asarray(pose.position_m) + rng.uniform(-0.2, 0.2, 3)).tolist()
    if u < 0.06:
        return [PoseReference(pose_base=Pose(position, _unit_quat(rng)))]
    if u < 0.10:
        return [PoseReference(pose_base=Pose(position, list(pose.quat_wxyz)), twist_base=rng.uniform(-0.2, 0.2, 6).tolist())]
    if u < 0.14:
        return [WrenchCommand(wrench=rng.uniform(-10.0, 10.0, 6).tolist(), frame=str(rng.choice(["base", "tool"])))]
    if u < 0.16:
        return [ControllerConfig(damping_design=str(rng.choice(["inertia", "unit_mass"])),
                                 nullspace_projector=str(rng.choice(["dynamic", "static"])),
                                 stiffness_translational_n_m=rng.uniform(100.0, 3000.0, 3).tolist(),
                                 gravity_compensation=bool(rng.integers(2)))]
    return []


def _numbers(status: ControllerStatus) -> np.ndarray:
    parts = [np.asarray(getattr(status, name)) for name in STATUS_VECTORS]
    parts += [status.reference_base.position_m, status.reference_base.quat_wxyz, [status.stiffness_nullspace_effective]]
    parts.append(status.tau_joint_limit_nm or [])
    return np.concatenate([np.asarray(p, dtype=float) for p in parts])


def _assert_same(a, b, where: str) -> float:
    """Both steps' messages and events alike: every number to RTOL of its scale, every flag and event equal."""
    assert (a.status.tau_joint_limit_nm is None) == (b.status.tau_joint_limit_nm is None), where
    x, y = np.r_[a.command.tau_nm, _numbers(a.status)], np.r_[b.command.tau_nm, _numbers(b.status)]
    diff = float(np.max(np.abs(x - y))) / (1.0 + float(np.max(np.abs(y))))
    assert diff <= RTOL, f"{where}: {diff:.3g}"
    flags = ("rate_limited", "torque_limited", "error_clamped", "saturated")
    assert [getattr(a.status, f) for f in flags] == [getattr(b.status, f) for f in flags], where
    assert [(e.code, e.message) for e in a.events] == [(e.code, e.message) for e in b.events], where
    return diff


def _session(seed: int, steps: int, fast_params=None):
    """Yield (compiled result, readable result, step) for a random session of states and inputs."""
    rng = np.random.default_rng(seed)
    params = _params(rng)
    fast = ImpedanceController(MODEL, msgspec.structs.replace(params), fast=True, self_check=False)
    readable = ImpedanceController(MODEL, fast_params or msgspec.structs.replace(params), fast=False, self_check=False)
    pose = Pose(*[v.tolist() for v in fast.law.tcp_pose(np.asarray(WORKING_POSE_RAD))])
    for k in range(1, steps + 1):
        for message in _inputs(rng, pose):
            message.seq = k
            assert fast.submit(message) == readable.submit(msgspec.structs.replace(message))
        if k == steps // 2:
            fast.restart(), readable.restart()  # a restarted gateway: a new bumpless start on both
        state = _state(rng, k, pose)
        yield fast.step(state), readable.step(state), k


@pytest.mark.parametrize("seed", range(12))
def test_compiled_step_equals_the_readable_one_on_random_sessions(seed):
    for a, b, k in _session(seed, 400):
        _assert_same(a, b, f"seed {seed}, step {k}")


def test_the_sessions_reach_every_branch_of_the_step():
    seen = {"barrier": 0, "saturated": 0, "rate_limited": 0, "torque_limited": 0, "clamped": 0, "events": set()}
    for seed in range(12):
        for a, _, _ in _session(seed, 400):
            seen["barrier"] += a.status.tau_joint_limit_nm is not None
            for flag in ("saturated", "rate_limited", "torque_limited"):
                seen[flag] += getattr(a.status, flag)
            seen["clamped"] += a.status.error_clamped
            seen["events"].update(e.code for e in a.events)
    assert min(seen[k] for k in ("barrier", "saturated", "rate_limited", "torque_limited", "clamped")) > 50, seen
    assert {"started", "controller_saturated"} <= seen["events"], seen


def test_the_comparison_fails_for_a_slightly_different_controller():
    rng = np.random.default_rng(3)
    params = _params(rng)
    slower = msgspec.structs.replace(params, reference_filter_s=0.051, stiffness_filter_s=0.021, wrench_filter_s=0.011)
    with pytest.raises(AssertionError):
        for a, b, k in _session(3, 400, fast_params=slower):
            _assert_same(a, b, f"step {k}")


def test_compiled_step_in_closed_loop_with_the_simulated_arm():
    """2000 closed-loop steps (a 5 cm goal, a tool-frame wrench): the readable controller beside the compiled one,
    fed the same states, gives the same commands; the kernel compiled once (no compile can stall a step)."""
    sim = SimRobot()
    fast = ImpedanceController(MODEL, fast=True)
    readable = ImpedanceController(MODEL, fast=False, self_check=False)
    start = sim.state().pose_tool_base
    worst = 0.0
    for k in range(2000):
        if k in (100, 900):
            dy = 0.05 if k == 100 else 0.0
            messages = [PoseReference(pose_base=Pose([start.position_m[0], start.position_m[1] + dy, start.position_m[2]],
                                                     list(start.quat_wxyz)), seq=sim.seq),
                        WrenchCommand(wrench=[0.0, 0.0, -5.0 if k == 100 else 0.0, 0.0, 0.0, 0.0], frame="tool",
                                      seq=sim.seq)]
            for message in messages:
                fast.submit(message), readable.submit(msgspec.structs.replace(message))
        state = sim.state()
        a, b = fast.step(state), readable.step(state)
        worst = max(worst, _assert_same(a, b, f"step {k}"))
        sim.step(np.asarray(a.command.tau_nm))
        if k == 899:
            assert sim.state().pose_tool_base.position_m[1] - start.position_m[1] > 0.045  # it went
    assert abs(sim.state().pose_tool_base.position_m[1] - start.position_m[1]) < 1e-3  # the arm went and came back
    assert worst <= RTOL
    assert len(step_kernel.control_step.signatures) == 1, step_kernel.control_step.signatures


@pytest.mark.parametrize("name", ["control_step_chain", "control_step"])
def test_a_compiled_step_that_differs_is_refused(monkeypatch, name):
    """Either compiled step: with its own model terms (the arm), or with Pinocchio's for a model the chain kernels
    refuse."""
    if name == "control_step":
        def refuse(model, frame_id):
            raise chain_dynamics.UnsupportedChain("joint 'joint1' is a JointModelPX")

        monkeypatch.setattr(chain_dynamics, "chain_array", refuse)
    controller = ImpedanceController(MODEL)
    assert controller.terms_source == ("chain_dynamics" if name == "control_step_chain" else
                                       "pinocchio (joint 'joint1' is a JointModelPX)")
    real = getattr(step_kernel, name)

    def off_by_a_little(*args):
        flags = real(*args)
        args[-1][step_kernel.OUT_TAU[0]] += 1e-6  # one joint's torque, 1 uN m off
        return flags

    monkeypatch.setattr(step_kernel, name, off_by_a_little)
    with pytest.raises(StepMismatch, match="differs from the readable one"):
        ImpedanceController(MODEL)
    monkeypatch.setattr(step_kernel, name, real)
    # Pinocchio's terms give the readable step's numbers but for the tool-frame wrench's rotation (summed in another
    # order: 1e-19 here); the chain kernels' own terms, to rounding (4e-14).
    assert check_fast_step(MODEL, ControllerParams()) <= (1e-12 if name == "control_step_chain" else 1e-16)


def test_without_numba_the_readable_step_runs_and_the_compiled_one_cannot_be_asked_for(monkeypatch):
    monkeypatch.setattr(step_kernel, "COMPILED", False)
    assert ImpedanceController(MODEL, self_check=False).fast is False
    with pytest.raises(RuntimeError, match="needs numba"):
        ImpedanceController(MODEL, fast=True)
    assert core.sk is step_kernel


@pytest.mark.parametrize("fast", [True, False], ids=["compiled", "readable"])
def test_the_step_reads_no_pose_of_the_state(fast):
    """A tool-frame wrench turns with the TCP rotation of the controller's own kinematics at the measured q, and
    nothing else in the step reads the state's poses: with NaN poses the commands and statuses are the same, bit
    for bit, through random sessions with tool-frame wrenches (the FRI reply path relies on it: its control state
    has no poses yet)."""
    nan_pose = Pose([float("nan")] * 3, [float("nan")] * 4)
    rng = np.random.default_rng(21)
    params = _params(rng)
    a = ImpedanceController(MODEL, msgspec.structs.replace(params), fast=fast, self_check=False)
    b = ImpedanceController(MODEL, msgspec.structs.replace(params), fast=fast, self_check=False)
    pose = Pose(*[v.tolist() for v in a.law.tcp_pose(np.asarray(WORKING_POSE_RAD))])
    tool_wrenches = 0
    for k in range(1, 401):
        messages = _inputs(rng, pose)
        if k % 50 == 1:
            messages.append(WrenchCommand(wrench=rng.uniform(-10.0, 10.0, 6).tolist(), frame="tool"))
        for message in messages:
            message.seq = k
            a.submit(message), b.submit(msgspec.structs.replace(message))
        tool_wrenches += a.current("wrench").frame == "tool"
        state = _state(rng, k, pose)
        blind = msgspec.structs.replace(state, pose_flange_base=nan_pose, pose_tool_base=nan_pose)
        x, y = a.step(state), b.step(blind)
        assert encode(x.command) == encode(y.command) and encode(x.status) == encode(y.status), f"step {k}"
    assert tool_wrenches > 200
