"""The one model file: MuJoCo and Pinocchio agree, and its numbers are the parameter table's."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from common.config import ToolConfig
from common.robot_model import (
    JOINT_NAMES,
    LINK_MASSES_KG,
    POSITION_LIMIT_RAD,
    TCP_SITE,
    TORQUE_LIMIT_NM,
    ModelError,
    SimOptions,
    load_mujoco,
    load_pinocchio,
)

TOOLS = [ToolConfig(), ToolConfig(tcp_offset_m=[0.02, -0.01, 0.17], mass_kg=1.3, com_m=[0.0, 0.01, 0.08])]


@pytest.mark.parametrize("tool", TOOLS, ids=["default_tool", "heavy_offset_tool"])
def test_mujoco_and_pinocchio_agree_at_random_configurations(tool):
    mj_model = load_mujoco(tool, SimOptions(scene="table"))
    mj_data = mujoco.MjData(mj_model)
    pin_model = load_pinocchio(tool)
    pin_data = pin_model.createData()
    frame = pin_model.getFrameId(TCP_SITE)
    site = mj_model.site(TCP_SITE).id
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(-POSITION_LIMIT_RAD, POSITION_LIMIT_RAD)
        mj_data.qpos[:] = q
        mj_data.qvel[:] = 0.0
        mujoco.mj_forward(mj_model, mj_data)
        pin.forwardKinematics(pin_model, pin_data, q)
        pin.updateFramePlacements(pin_model, pin_data)
        oMf = pin_data.oMf[frame]
        np.testing.assert_allclose(oMf.translation, mj_data.site_xpos[site], atol=1e-9)
        np.testing.assert_allclose(oMf.rotation, mj_data.site_xmat[site].reshape(3, 3), atol=1e-9)

        jacp = np.zeros((3, 7))
        jacr = np.zeros((3, 7))
        mujoco.mj_jacSite(mj_model, mj_data, jacp, jacr, site)
        J = pin.computeFrameJacobian(pin_model, pin_data, q, frame, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(J, np.vstack([jacp, jacr]), atol=1e-9)

        M_mj = np.zeros((7, 7))
        mujoco.mj_fullM(mj_model, mj_data, M_mj)
        M_pin = pin.crba(pin_model, pin_data, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        np.testing.assert_allclose(M_pin, M_mj, atol=1e-9)

        # With zero velocity MuJoCo's bias force is gravity alone.
        g_pin = pin.computeGeneralizedGravity(pin_model, pin_data, q)
        np.testing.assert_allclose(g_pin, mj_data.qfrc_bias, atol=1e-9)

        # Coriolis and centrifugal terms too, at a random velocity.
        dq = rng.uniform(-1.0, 1.0, 7)
        mj_data.qvel[:] = dq
        mujoco.mj_forward(mj_model, mj_data)
        np.testing.assert_allclose(pin.nonLinearEffects(pin_model, pin_data, q, dq), mj_data.qfrc_bias, atol=1e-9)


def test_masses_and_limits_equal_the_parameter_table():
    model = load_mujoco(ToolConfig(mass_kg=0.0), SimOptions(scene="empty"))
    for body, mass in LINK_MASSES_KG.items():
        assert model.body(body).mass[0] == pytest.approx(mass, abs=1e-12)
    limits_deg = [170, 120, 170, 120, 170, 120, 175]
    for i, name in enumerate(JOINT_NAMES):
        lo, hi = model.joint(name).range
        assert hi == pytest.approx(np.radians(limits_deg[i]), abs=1e-5)
        assert lo == pytest.approx(-np.radians(limits_deg[i]), abs=1e-5)
        assert tuple(model.actuator(name).ctrlrange) == (-TORQUE_LIMIT_NM[i], TORQUE_LIMIT_NM[i])
    assert model.actuator("joint1").ctrlrange[1] == 320.0
    assert model.actuator("joint7").ctrlrange[1] == 40.0
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_flange_position_at_zero_configuration():
    model = load_mujoco(options=SimOptions(scene="empty"))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.site("flange").xpos, [0.0, 0.0, 1.306], atol=1e-12)
    np.testing.assert_allclose(data.site(TCP_SITE).xpos, [0.0, 0.0, 1.406], atol=1e-12)
    np.testing.assert_allclose(data.body("link7").xpos, [0.0, 0.0, 1.261], atol=1e-12)


def test_tool_mass_reaches_both_models():
    heavy = ToolConfig(mass_kg=2.0)
    mj_model = load_mujoco(heavy, SimOptions(scene="empty"))
    assert mj_model.body("tool").mass[0] == pytest.approx(2.0)
    pin_model = load_pinocchio(heavy)
    total = sum(inertia.mass for inertia in pin_model.inertias)
    assert total == pytest.approx(sum(LINK_MASSES_KG.values()) + 2.0)  # the base sits in the universe body


def test_scene_steps_under_bounded_torque_noise_without_warnings():
    model = load_mujoco()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    rng = np.random.default_rng(3)
    for _ in range(2000):
        data.ctrl[:] = rng.uniform(-0.2, 0.2, 7) * TORQUE_LIMIT_NM
        mujoco.mj_step(model, data)
    assert all(w.number == 0 for w in data.warning)
    assert np.all(np.isfinite(data.qpos))


def test_missing_model_file_is_a_clear_error(tmp_path):
    from common import robot_model

    with pytest.raises(ModelError, match="robot model not found"):
        robot_model._spec(tmp_path / "nope.xml", ToolConfig())
