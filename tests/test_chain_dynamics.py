"""The compiled rigid-body terms (``common/chain_dynamics.py``) against Pinocchio, their reference: every term on
random states of the arm (with and without a heavy tool turned off-axis), far from and near a singularity, and
the models it refuses."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from common import chain_dynamics as cd
from common.config import ToolConfig
from common.robot_model import TCP_SITE, load_pinocchio

PIN = load_pinocchio()
#: Rounding of two formulations of the same sums; the largest seen here is about 2.5e-14.
TOL = 1e-12


def _terms(model, chain, q, dq):
    kin = cd.kin_array(chain)
    cd.kinematics(chain, q, kin)
    n = model.nv
    H, J, M = np.zeros((4, 4)), np.zeros((6, n)), np.zeros((n, n))
    g, c, p, ct = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    cd.tcp_placement(kin, H)
    cd.tcp_jacobian(chain, kin, J)
    cd.mass_matrix(chain, kin, M)
    cd.gravity(chain, kin, g)
    cd.coriolis(chain, kin, dq, c)
    cd.momentum_terms(chain, kin, dq, p, ct)
    return {"oMf": H, "J": J, "M": M, "g": g, "C dq": c, "M dq": p, "C^T dq": ct}


def _reference(model, frame_id, q, dq):
    data = model.createData()
    pin.computeJointJacobians(model, data, q)
    oMf = pin.updateFramePlacement(model, data, frame_id)
    J = pin.getFrameJacobian(model, data, frame_id, pin.LOCAL_WORLD_ALIGNED)
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    g = pin.computeGeneralizedGravity(model, data, q).copy()
    coriolis = pin.nonLinearEffects(model, data, q, dq) - g
    C = pin.computeCoriolisMatrix(model, data, q, dq)
    return {"oMf": oMf.homogeneous.copy(), "J": J.copy(), "M": M, "g": g, "C dq": coriolis, "M dq": M @ dq,
            "C^T dq": C.T @ dq}


def _worst(model, states) -> dict[str, float]:
    frame_id = model.getFrameId(TCP_SITE)
    chain = cd.chain_array(model, frame_id)
    worst: dict[str, float] = {}
    for q, dq in states:
        ours, ref = _terms(model, chain, q, dq), _reference(model, frame_id, q, dq)
        for name, value in ours.items():
            error = float(np.max(np.abs(value - ref[name]))) / max(1.0, float(np.max(np.abs(ref[name]))))
            worst[name] = max(worst.get(name, 0.0), error)
    return worst


@pytest.mark.parametrize("tool", [None, ToolConfig(tcp_offset_m=[0.03, -0.02, 0.21], tcp_quat_wxyz=[0.9, 0.1, -0.3, 0.3],
                                                   mass_kg=3.5, com_m=[0.02, 0.01, 0.08])], ids=["default tool", "heavy tool"])
def test_every_term_equals_pinocchios_on_random_states(tool):
    model = PIN if tool is None else load_pinocchio(tool)
    rng = np.random.default_rng(11)
    states = [(rng.uniform(-2.9, 2.9, 7), rng.uniform(-2.5, 2.5, 7)) for _ in range(150)]
    worst = _worst(model, states)
    assert set(worst) == {"oMf", "J", "M", "g", "C dq", "M dq", "C^T dq"}
    assert max(worst.values()) <= TOL, worst


def test_near_a_singularity_and_at_rest():
    rng = np.random.default_rng(12)
    states = []
    for _ in range(40):
        q = rng.uniform(-2.0, 2.0, 7)
        q[1] = q[3] = q[5] = rng.normal(0.0, 1e-6)  # the arm stretched out: joint 1 and 7 axes nearly aligned
        states.append((q, rng.uniform(-1.0, 1.0, 7)))
        states.append((q, np.zeros(7)))
    worst = _worst(PIN, states)
    assert max(worst.values()) <= TOL, worst


def test_the_terms_can_fail():
    """The comparison sees a wrong model: 10 g more on link 4 moves M, g, and the momentum terms past the tolerance."""
    frame_id = PIN.getFrameId(TCP_SITE)
    chain = cd.chain_array(PIN, frame_id)
    chain[3, cd.C_MASS] += 0.01
    q, dq = np.full(7, 0.4), np.full(7, 0.7)
    ours, ref = _terms(PIN, chain, q, dq), _reference(PIN, frame_id, q, dq)
    for name in ("M", "g", "C dq", "M dq", "C^T dq"):
        assert np.max(np.abs(ours[name] - ref[name])) > 1e-5, name
    for name in ("oMf", "J"):  # kinematics do not depend on the masses
        assert np.max(np.abs(ours[name] - ref[name])) <= TOL, name


def test_models_it_cannot_handle_are_refused_by_name():
    model = pin.Model()
    joint = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "turn")
    model.appendBodyToJoint(joint, pin.Inertia.Random(), pin.SE3.Identity())
    slide = model.addJoint(joint, pin.JointModelPX(), pin.SE3.Identity(), "slide")
    model.appendBodyToJoint(slide, pin.Inertia.Random(), pin.SE3.Identity())
    frame = model.addFrame(pin.Frame("tip", slide, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    with pytest.raises(cd.UnsupportedChain, match="joint 'slide' is a JointModelPX"):
        cd.chain_array(model, frame)

    branched = pin.Model()
    root = branched.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "root")
    branched.addJoint(root, pin.JointModelRY(), pin.SE3.Identity(), "left")
    branched.addJoint(root, pin.JointModelRY(), pin.SE3.Identity(), "right")
    frame = branched.addFrame(pin.Frame("tip", 2, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    with pytest.raises(cd.UnsupportedChain, match="joint 'right' is not the child of the joint before it"):
        cd.chain_array(branched, frame)

    free = pin.Model()
    free.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "base")
    frame = free.addFrame(pin.Frame("tip", 1, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    with pytest.raises(cd.UnsupportedChain, match="nq=7, nv=6"):
        cd.chain_array(free, frame)


def test_a_frame_on_an_inner_joint_has_no_jacobian_columns_beyond_it():
    model = PIN.copy()
    frame_id = model.addFrame(pin.Frame("elbow", 4, pin.SE3(np.eye(3), np.array([0.01, 0.02, 0.03])), pin.FrameType.OP_FRAME))
    chain = cd.chain_array(model, frame_id)
    q = np.linspace(-1.0, 1.0, 7)
    kin = cd.kin_array(chain)
    cd.kinematics(chain, q, kin)
    J = np.full((6, 7), np.nan)
    cd.tcp_jacobian(chain, kin, J)
    data = model.createData()
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    np.testing.assert_allclose(J, pin.getFrameJacobian(model, data, frame_id, pin.LOCAL_WORLD_ALIGNED), rtol=0, atol=TOL)
    assert not J[:, 4:].any()
