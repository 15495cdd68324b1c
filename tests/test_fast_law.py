"""The compiled control path equals the readable reference formulation.

The controller runs ``FastImpedanceLaw`` (Pinocchio + one numba kernel), the compiled slerp in its reference
filter and the compiled torque guard; the reference formulation (``ImpedanceLaw.compute``, ``geometry.slerp``,
``TorqueGuard.apply_reference``) stays the oracle. Two backward-stable evaluations of the same maths agree to
rounding times the condition of what they invert, so away from singularities the bound is 1e-12 relative to
the torque, and near one it is 1e-12 relative times the condition number of ``J M^-1 J^T + eps I``.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from common.config import WORKING_POSE_RAD
from common.geometry import slerp
from common.robot_limits import TORQUE_LIMIT_NM
from common.robot_model import load_pinocchio
from services.controller import kernel
from services.controller.fast_law import FastImpedanceLaw, KernelMismatch
from services.controller.law import Gains, ImpedanceLaw
from services.controller.safety import TorqueGuard

pytestmark = pytest.mark.skipif(not kernel.COMPILED, reason="numba is not installed: the controller runs the reference")

MODEL = load_pinocchio()
FAST = FastImpedanceLaw(MODEL)
REFERENCE = ImpedanceLaw(MODEL)
FIELDS = ("tau_nm", "position_tcp_base_m", "quat_tcp_base_wxyz", "pose_error", "damping_diag", "wrench_task_base",
          "pose_error_true")
OPTIONS = [(design, projector, coriolis, gravity) for design in ("inertia", "unit_mass")
           for projector in ("dynamic", "static") for coriolis in (True, False) for gravity in (True, False)]


def _gains(rng, design, projector, coriolis, gravity) -> Gains:
    return Gains(
        stiffness=np.r_[rng.uniform(0.0, 3000.0, 3), rng.uniform(0.0, 300.0, 3)],
        damping_factor=rng.uniform(0.0, 2.0, 6),
        stiffness_nullspace=float(rng.uniform(0.0, 100.0)),
        damping_factor_nullspace=float(rng.uniform(0.0, 2.0)),
        damping_nullspace_min=float(rng.uniform(0.0, 5.0)),
        damping_design=design,
        nullspace_projector=projector,
        coriolis=coriolis,
        gravity=gravity,
        error_clamp_translational_m=0.1,
        error_clamp_rotational_rad=0.5,
    )


def _args(rng, q, gains, twist: bool):
    position, quat = REFERENCE.tcp_pose(q + rng.uniform(-0.2, 0.2, 7))  # errors both inside and beyond the clamps
    return (q, rng.uniform(-1.0, 1.0, 7), position, quat, rng.uniform(-0.2, 0.2, 6) if twist else None,
            rng.uniform(-10.0, 10.0, 6), q + rng.uniform(-0.3, 0.3, 7), gains)


def _condition(q: np.ndarray) -> float:
    data = MODEL.createData()
    J = pin.computeFrameJacobian(MODEL, data, q, FAST.frame_id, pin.LOCAL_WORLD_ALIGNED)
    Minv = np.linalg.inv(pin.crba(MODEL, data, q))
    eps = ImpedanceLaw.SINGULAR_EPS * np.eye(6)
    return max(np.linalg.cond(J @ Minv @ J.T + eps), np.linalg.cond(J @ J.T + eps))


def _assert_equal(fast, ref, rtol: float) -> None:
    for name in FIELDS:
        a, b = getattr(fast, name), getattr(ref, name)
        scale = 1.0 + float(np.max(np.abs(b)))
        assert np.max(np.abs(a - b)) <= rtol * scale, (name, a, b)
    if ref.tau_gravity_nm is None:
        assert fast.tau_gravity_nm is None
    else:
        np.testing.assert_array_equal(fast.tau_gravity_nm, ref.tau_gravity_nm)  # the same Pinocchio call


@pytest.mark.parametrize("design,projector,coriolis,gravity", OPTIONS)
def test_fast_law_equals_the_reference_on_random_states(design, projector, coriolis, gravity):
    rng = np.random.default_rng(OPTIONS.index((design, projector, coriolis, gravity)))
    checked = 0
    while checked < 25:
        q = np.asarray(WORKING_POSE_RAD) + rng.uniform(-0.8, 0.8, 7)
        if _condition(q) > 1e3:
            continue  # the singular neighbourhood has its own test and bound
        args = _args(rng, q, _gains(rng, design, projector, coriolis, gravity), twist=checked % 2 == 0)
        _assert_equal(FAST.compute(*args), REFERENCE.compute(*args), 1e-12)
        checked += 1


@pytest.mark.parametrize("design,projector", [(d, p) for d in ("inertia", "unit_mass") for p in ("dynamic", "static")])
@pytest.mark.parametrize("offset", [0.0, 1e-8, 1e-5, 1e-3])
def test_fast_law_equals_the_reference_near_a_singularity(design, projector, offset):
    """The stretched-out arm (q2 = q4 = q6 = 0) is singular: Lambda is bounded only by the regularisation."""
    rng = np.random.default_rng(7)
    q = np.zeros(7)
    q[[1, 3, 5]] = offset
    q[[0, 2, 4, 6]] = rng.uniform(-1.0, 1.0, 4)
    condition = _condition(q)
    assert condition > 1e5  # it is near a singularity: the test exercises what it says
    for _ in range(5):
        args = _args(rng, q, _gains(rng, design, projector, True, True), twist=True)
        fast, ref = FAST.compute(*args), REFERENCE.compute(*args)
        assert np.all(np.isfinite(fast.tau_nm))
        _assert_equal(fast, ref, 1e-12 * condition)


def test_fast_law_output_is_not_overwritten_by_the_next_call():
    rng = np.random.default_rng(3)
    q = np.asarray(WORKING_POSE_RAD)
    args = _args(rng, q, _gains(rng, "inertia", "dynamic", True, False), twist=False)
    first = FAST.compute(*args)
    kept = first.tau_nm.copy()
    FAST.compute(*_args(rng, q + 0.1, _gains(rng, "unit_mass", "static", False, False), twist=True))
    np.testing.assert_array_equal(first.tau_nm, kept)


def test_a_kernel_that_differs_from_the_reference_is_refused(monkeypatch):
    original = kernel.impedance_torque

    def off_by_a_little(*args):
        original(*args)
        args[-1][0] += 1e-6  # the first joint's torque

    monkeypatch.setattr(kernel, "impedance_torque", off_by_a_little)
    with pytest.raises(KernelMismatch, match="differs from the reference"):
        FastImpedanceLaw(MODEL)


def test_symmetric_sqrt_squares_back_and_matches_eigh():
    rng = np.random.default_rng(11)
    cases = []
    for scale in (1e-3, 1.0, 1e6):
        for _ in range(40):
            B = rng.normal(size=(6, 6))
            cases.append(scale * (B @ B.T + 1e-3 * np.eye(6)))
        B[:, 0] *= 1e-5  # one direction far stiffer than the rest, as near a singularity
        cases.append(scale * (B @ B.T + 1e-9 * np.eye(6)))
        cases += [scale * np.eye(6), np.diag(scale * rng.uniform(1.0, 2.0, 6))]  # repeated eigenvalues, diagonal
        B = rng.normal(size=(6, 3))
        cases.append(scale * (B @ B.T))  # rank 3: three zero eigenvalues
    cases.append(np.zeros((6, 6)))
    out = np.empty((6, 6))
    for A in cases:
        kernel.symmetric_sqrt(A, out)
        w, V = np.linalg.eigh(A)
        ref = (V * np.sqrt(np.maximum(w, 0.0))) @ V.T
        size = max(np.max(np.abs(ref)), 1e-300)
        condition = min(np.linalg.cond(A), 1e16) ** 0.5 if A.any() else 1.0
        assert np.max(np.abs(out - ref)) <= 1e-12 * size * condition
        assert np.max(np.abs(out @ out - A)) <= 1e-12 * max(np.max(np.abs(A)), 1e-300)
        np.testing.assert_array_equal(out, out.T)


def test_cholesky_inverse_matches_numpy():
    rng = np.random.default_rng(12)
    B = rng.normal(size=(6, 6))
    A = B @ B.T + 0.1 * np.eye(6)
    out = np.empty((6, 6))
    kernel.cholesky_inverse(A, out)
    assert np.max(np.abs(out - np.linalg.inv(A))) <= 1e-13 * np.linalg.cond(A) * np.max(np.abs(out))


def test_compiled_slerp_equals_geometry_slerp():
    rng = np.random.default_rng(13)
    out = np.empty(4)
    for i in range(500):
        q0 = rng.normal(size=4)
        # Far apart, close (the small-angle series of log and exp) and opposite hemispheres (shortest path).
        q1 = (rng.normal(size=4), q0 + rng.normal(size=4) * 10.0 ** rng.uniform(-12, -1), -q0 + 1e-3)[i % 3]
        s = float(rng.uniform(0.0, 1.0))
        kernel.slerp_into(q0, q1, s, out)
        assert np.max(np.abs(out - slerp(q0, q1, s))) <= 1e-15


def test_compiled_torque_guard_equals_the_reference():
    rng = np.random.default_rng(14)
    fast, ref = TorqueGuard(TORQUE_LIMIT_NM), TorqueGuard(TORQUE_LIMIT_NM)
    seen = set()
    for i in range(400):
        tau = rng.normal(0.0, 100.0, 7) * (3.0 if i % 7 == 0 else 1.0)
        if i % 50 == 10:
            tau[i % 7] = (np.nan, np.inf, -np.inf)[i % 3]
        ff = None if i % 3 == 0 else rng.normal(0.0, 30.0, 7)
        if ff is not None and i % 61 == 5:
            ff[2] = np.nan
        rate, dt = float(rng.uniform(100.0, 5000.0)), float(rng.uniform(0.0, 0.003))
        a = fast.apply(tau, rate, dt, ff)
        b = ref.apply_reference(tau, rate * max(dt, 0.0), ff)
        np.testing.assert_array_equal(a.tau_nm, b.tau_nm)
        np.testing.assert_array_equal(fast.last_nm, ref.last_nm)
        assert (a.rate_limited, a.torque_limited, a.non_finite) == (b.rate_limited, b.torque_limited, b.non_finite)
        seen.add((a.rate_limited, a.torque_limited, a.non_finite))
    assert {(True, True, False), (True, False, False), (True, False, True)} <= seen  # every branch was taken


def _closed_loop_torques(steps: int) -> tuple[np.ndarray, list[int]]:
    """The commanded torques of a closed loop with the simulated arm, and how many argument types each compiled
    kernel gained during the loop (after the controller's construction, which compiles or loads them)."""
    from common.messages import Pose, PoseReference
    from services.controller.core import ImpedanceController
    from services.gateway.sim_core import SimRobot

    kernels = (kernel.impedance_torque, kernel.slerp_into, kernel.torque_guard)
    sim, ctrl = SimRobot(), ImpedanceController(MODEL)
    before = [len(getattr(function, "signatures", ())) for function in kernels]
    start = sim.state().pose_tool_base
    taus = []
    for k in range(steps):
        if k == 20:  # a step reference with a turn: the filter slerps, the guard rate-limits
            ctrl.submit(PoseReference(pose_base=Pose([start.position_m[0], start.position_m[1] + 0.03,
                                                      start.position_m[2]], [0.0, 0.0, 1.0, 0.0]), seq=sim.seq))
        result = ctrl.step(sim.state())
        taus.append(result.command.tau_nm)
        sim.step(np.asarray(result.command.tau_nm))
    gained = [len(getattr(function, "signatures", ())) - n for function, n in zip(kernels, before, strict=True)]
    return np.array(taus), gained


def test_without_numba_the_controller_runs_the_reference_with_the_same_torques(monkeypatch, caplog):
    compiled, gained = _closed_loop_torques(300)
    # The controller's calls match the types compiled at construction: no compile can stall a control step.
    assert gained == [0, 0, 0]
    monkeypatch.setattr(kernel, "COMPILED", False)  # as when numba cannot be imported
    with caplog.at_level("WARNING"):
        reference, _ = _closed_loop_torques(300)
    assert "reference impedance law" in caplog.text
    assert np.max(np.abs(compiled)) > 1.0  # the arm was driven
    assert np.max(np.abs(compiled - reference)) <= 1e-12 * np.max(np.abs(reference))


def test_model_terms_leave_out_no_term_they_skip():
    """computeMinverse leaves the joint Jacobians and placements exactly as computeJointJacobians does (so the
    terms skip that pass), and C dq from the gravity-free arm is nle - g of the real one."""
    rng = np.random.default_rng(23)
    data = MODEL.createData()
    for _ in range(20):
        q, dq = rng.uniform(-2.5, 2.5, MODEL.nv), rng.uniform(-2.0, 2.0, MODEL.nv)
        pin.computeMinverse(MODEL, data, q)
        J_minv, oMi_minv = data.J.copy(), [m.homogeneous.copy() for m in data.oMi]
        pin.computeJointJacobians(MODEL, data, q)
        np.testing.assert_array_equal(J_minv, data.J)
        for a, b in zip(oMi_minv, data.oMi, strict=True):
            np.testing.assert_array_equal(a, b.homogeneous)
        for need_minv in (True, False):
            J, _, coriolis_nm, g, oMf = FAST.model_terms(q, dq, need_minv, True, True)
            pin.computeJointJacobians(MODEL, data, q)
            pin.updateFramePlacements(MODEL, data)
            np.testing.assert_array_equal(J, pin.getFrameJacobian(MODEL, data, FAST.frame_id, pin.LOCAL_WORLD_ALIGNED))
            np.testing.assert_array_equal(oMf.homogeneous, data.oMf[FAST.frame_id].homogeneous)
            g_ref = pin.computeGeneralizedGravity(MODEL, data, q).copy()
            np.testing.assert_array_equal(g, g_ref)
            c_ref = pin.nonLinearEffects(MODEL, data, q, dq) - g_ref
            assert np.max(np.abs(coriolis_nm - c_ref)) <= 1e-12 * (1.0 + np.max(np.abs(g_ref)))
        _, _, c0, g0, _ = FAST.model_terms(q, dq, True, False, False)
        assert not c0.any() and not g0.any()


def test_kernels_cache_per_version_of_all_their_sources(tmp_path):
    """A kernel compiles the kernels it calls from other files into itself, and numba checks a cache only against
    the kernel's own file: so the cache directory follows a digest of every kernel source."""
    import re
    import shutil

    import numba

    from common import jit
    from services.controller import step_kernel

    root = jit.REPO_ROOT
    users = sorted(str(path.relative_to(root)) for path in root.glob("[!.]*/**/*.py")
                   if "tests" not in path.parts and re.search(r"^from common\.jit import", path.read_text(), re.M))
    assert users and set(users) <= set(jit.KERNEL_SOURCES), set(users) - set(jit.KERNEL_SOURCES)
    for name in jit.KERNEL_SOURCES:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(root / name, tmp_path / name)
    assert jit.source_digest(tmp_path) == jit.source_digest()
    with open(tmp_path / "services/controller/kernel.py", "a") as f:
        f.write("# an edit in a kernel another kernel calls\n")
    assert jit.source_digest(tmp_path) != jit.source_digest()
    assert numba.config.CACHE_DIR == str(jit.cache_dir()) and numba.config.CACHE_DIR.endswith(jit.source_digest())
    assert step_kernel.control_step._cache._cache_path.startswith(numba.config.CACHE_DIR)
    assert str(jit.cache_dir("/opt/x")) == f"/opt/x/{jit.source_digest()}"
