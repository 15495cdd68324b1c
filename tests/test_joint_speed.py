"""Joint-speed braking: the torque's numbers, its configuration, and the arm kept under the FRI speed guard."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import ControllerParams, FriConfig
from common.messages import ControllerConfig
from common.robot_model import VELOCITY_LIMIT_RAD_S, load_pinocchio
from services.controller.core import ImpedanceController, Rejected
from services.controller.joint_speed import BrakeGains, JointSpeedBrake, brake_torque

GAINS = BrakeGains(start_fraction=0.5, full_fraction=0.7, brake_s=0.02)


def test_the_brake_is_zero_below_its_start_quadratic_on_its_ramp_and_full_beyond():
    vmax = np.ones(7)
    inertia = np.full(7, 0.4)  # kg m^2: m / T = 20 N m s/rad at full strength
    dq = np.array([0.0, 0.4, -0.5, 0.6, -0.65, 0.7, -1.5])
    tau = brake_torque(dq, vmax, inertia, GAINS)
    ramp = np.array([0.0, 0.0, 0.0, 0.5, 0.75, 1.0, 1.0])
    assert tau == pytest.approx(-(ramp ** 2) * 20.0 * dq, abs=1e-12)
    assert tau[:3].tolist() == [0.0, 0.0, 0.0] and tau[3] == pytest.approx(-3.0) and tau[6] == pytest.approx(30.0)
    assert np.all(tau * dq <= 0.0)  # it only ever takes energy out


def test_the_brake_asks_for_the_inertia_only_when_a_joint_is_fast_and_is_off_without_gains():
    asked = []
    brake = JointSpeedBrake(lambda q: asked.append(q) or np.ones(7))
    slow = 0.49 * VELOCITY_LIMIT_RAD_S
    out = brake(np.zeros(7), slow, GAINS)
    assert not out.active and out.tau_nm.tolist() == [0.0] * 7 and asked == []
    fast = slow.copy()
    fast[3] = 0.6 * VELOCITY_LIMIT_RAD_S[3]
    out = brake(np.zeros(7), fast, GAINS)
    assert out.active and len(asked) == 1 and out.tau_nm[3] < 0.0 and np.count_nonzero(out.tau_nm) == 1
    assert not brake(np.zeros(7), fast, None).active


def test_braking_is_on_by_default_under_the_fri_guard_and_a_start_above_the_full_strength_is_refused():
    params = ControllerParams()
    assert params.joint_speed_braking and params.joint_speed_full_fraction < FriConfig().velocity_limit_fraction
    with pytest.raises(ValueError, match="joint_speed_full_fraction = 0.5 must be above joint_speed_start_fraction = 0.6"):
        ControllerParams(joint_speed_start_fraction=0.6, joint_speed_full_fraction=0.5)
    core = ImpedanceController(load_pinocchio())
    with pytest.raises(Rejected, match="joint_speed_full_fraction = 0.7 must be above joint_speed_start_fraction = 0.8"):
        core.submit(ControllerConfig(joint_speed_start_fraction=0.8))
    core.submit(ControllerConfig(joint_speed_full_fraction=0.9))
    core.submit(ControllerConfig(joint_speed_start_fraction=0.8))  # under the queued full strength 0.9: accepted
    with pytest.raises(Rejected, match="joint_speed_brake_s = 0 s is below its minimum 0.002 s"):
        core.submit(ControllerConfig(joint_speed_brake_s=0.0))


@pytest.mark.parametrize("braking,below_guard", [(True, True), (False, False)])
def test_a_reference_out_of_reach_stretches_the_arm_under_the_speed_guard_only_with_braking(tmp_path, braking, below_guard):
    """The out-of-reach scenario (the arm falls into its stretched pose, where the Cartesian damping cannot see the
    elbow): 1.38 x vmax on joint 4 without braking, 0.65 x with it; the FRI gateway holds the arm above 0.8 x."""
    from dataclasses import replace

    from services.experiments import reach
    from services.experiments.recording import load_session
    from services.experiments.session import record
    from services.experiments.spec import Options

    (session,) = reach.sessions(Options(short=True))
    session = replace(session, config=_with_braking(session.config, braking))
    data = load_session(record(session, tmp_path, "reach"))
    share = float((np.abs(data.state["dq"]) / VELOCITY_LIMIT_RAD_S).max())
    assert (share < FriConfig().velocity_limit_fraction) is below_guard, share
    assert reach.analyse(data)["error_x_m"] > 0.1  # out of reach either way


def _with_braking(config, braking: bool):
    import msgspec

    return msgspec.structs.replace(config, controller=msgspec.structs.replace(config.controller, joint_speed_braking=braking))
