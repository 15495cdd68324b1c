"""Joint-limit avoidance, the true pose error beside the clamped one, and the saturation events.

The closed-loop cases start from the folded configuration a 200 N shove once left the arm in (joint 6 at its
limit, the tool 0.44 m from its reference), in the composed stack with real MuJoCo, in lockstep.
"""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from common.codec import encode
from common.config import WORKING_POSE_RAD, ControllerParams, load_config
from common.messages import ControllerConfig, ControllerStatus, Perturbation, Pose, PoseReference
from common.robot_model import POSITION_LIMIT_RAD, TORQUE_LIMIT_NM
from services.composed import ComposedStack
from services.controller.core import ImpedanceController, Rejected
from services.controller.joint_limits import BarrierGains, JointLimitBarrier, barrier_torque, penetration
from services.controller.saturation import ENTER, EXIT, SaturationWatch, saturation_causes
from services.impctl import render
from services.impctl.client import summarize_status
from tests.loop import Loop, make_config

UPPER, LOWER = POSITION_LIMIT_RAD, -POSITION_LIMIT_RAD
GAINS = BarrierGains(zone_rad=0.4, torque_fraction=0.5, damping_factor=1.0)
ONES = np.ones(7)

#: Where the shove left the arm, and the gains and reference of that session.
FOLDED_Q_RAD = [0.6901, 1.9549, 0.0451, 0.9764, -0.0488, 2.0988, 0.646]
REFERENCE = PoseReference(pose_base=Pose([0.5437, 0.0610, 0.4000], [0.0, 0.0, -1.0, 0.0]))
SHOVE_GAINS = {"stiffness_translational_n_m": [5000.0, 300.0, 300.0], "stiffness_rotational_nm_rad": [80.0] * 3,
               "damping_factor_translational": [0.7] * 3, "damping_factor_rotational": [0.7] * 3}


# -- the barrier as a pure function -----------------------------------------------------------------


def test_barrier_is_zero_outside_the_zones_and_quadratic_inside():
    q = np.array(WORKING_POSE_RAD)
    assert not np.any(penetration(q, LOWER, UPPER, 0.4))
    assert np.array_equal(barrier_torque(q, ONES, LOWER, UPPER, TORQUE_LIMIT_NM, GAINS, ONES), np.zeros(7))
    # Joint 6 0.1 rad below its upper limit: s = 0.75, tau = -0.5 * 40 N m * 0.75^2; joint 2 0.3 rad above
    # its lower limit: s = 0.25, tau = +0.5 * 320 N m * 0.25^2. At rest, so no damping.
    q[5], q[1] = UPPER[5] - 0.1, LOWER[1] + 0.3
    tau = barrier_torque(q, np.zeros(7), LOWER, UPPER, TORQUE_LIMIT_NM, GAINS, ONES)
    assert tau[5] == pytest.approx(-11.25) and tau[1] == pytest.approx(10.0)
    assert np.count_nonzero(tau) == 2
    # At the limit it reaches the configured share of the torque limit; past it, it keeps growing (capped).
    q[5] = UPPER[5]
    assert barrier_torque(q, np.zeros(7), LOWER, UPPER, TORQUE_LIMIT_NM, GAINS, ONES)[5] == pytest.approx(-20.0)
    q[5] = UPPER[5] + 10.0
    assert barrier_torque(q, np.zeros(7), LOWER, UPPER, TORQUE_LIMIT_NM, GAINS, ONES)[5] == pytest.approx(-80.0)


def test_barrier_damping_is_critical_for_the_local_stiffness():
    q = np.array(WORKING_POSE_RAD)
    q[5] = UPPER[5] - 0.1  # s = 0.75: k = 2 * 20 N m * 0.75 / 0.4 rad = 75 N m/rad
    dq = np.zeros(7)
    dq[5] = 0.2
    inertia = np.full(7, 0.05)
    tau = barrier_torque(q, dq, LOWER, UPPER, TORQUE_LIMIT_NM, GAINS, inertia)
    assert tau[5] == pytest.approx(-11.25 - 2.0 * np.sqrt(75.0 * 0.05) * 0.2)
    # Entering the zone makes no torque jump: at its edge torque, stiffness and damping are all zero.
    q[5] = UPPER[5] - 0.4 + 1e-9
    assert abs(barrier_torque(q, dq, LOWER, UPPER, TORQUE_LIMIT_NM, GAINS, inertia)[5]) < 1e-4


def _one_joint_pushed_into_its_limit(damping_factor: float, push_nm: float = 10.0) -> np.ndarray:
    """Joint 6 alone (inertia 0.05 kg m^2), at rest at the zone's edge, pushed toward its upper limit by a
    constant torque, 3 s at 1 kHz (semi-implicit Euler, as MuJoCo steps)."""
    gains = BarrierGains(0.4, 0.5, damping_factor)
    q, dq, path = np.array([UPPER[5] - 0.4]), np.zeros(1), []
    for _ in range(3000):
        tau = barrier_torque(q, dq, LOWER[5:6], UPPER[5:6], TORQUE_LIMIT_NM[5:6], gains, np.array([0.05])) + push_nm
        dq = dq + tau / 0.05 * 1e-3
        q = q + dq * 1e-3
        path.append(q[0])
    return np.array(path)


def test_a_joint_pushed_into_its_limit_settles_without_overshoot():
    # Equilibrium where 20 N m * s^2 = 10 N m: s = 0.707, 0.117 rad before the limit.
    q_eq = UPPER[5] - 0.4 * (1.0 - np.sqrt(0.5))
    damped = _one_joint_pushed_into_its_limit(1.0)
    assert damped.max() - q_eq < 1e-6 and abs(damped[-1] - q_eq) < 1e-6
    # Undamped the same push overshoots past the limit itself: the damping is what stops that.
    undamped = _one_joint_pushed_into_its_limit(0.0)
    assert undamped.max() > UPPER[5] + 0.05


# -- configuration ----------------------------------------------------------------------------------


def test_avoidance_is_on_by_default_and_its_settings_are_bounded():
    params = ControllerParams()
    assert params.joint_limit_avoidance is True and params.joint_limit_zone_rad == 0.4
    assert params.saturation_event_s == 0.5
    config = load_config(text="[controller]\njoint_limit_avoidance = false\njoint_limit_zone_rad = 0.25\n")
    assert config.controller.joint_limit_avoidance is False and config.controller.joint_limit_zone_rad == 0.25
    with pytest.raises(ValueError, match="joint_limit_zone_rad = 0 rad is below its minimum 0.01 rad"):
        ControllerParams(joint_limit_zone_rad=0.0)
    core = ImpedanceController(Loop().controller.law.model)
    warnings = core.submit(ControllerConfig(joint_limit_zone_rad=3.0, joint_limit_torque_fraction=0.3))
    assert warnings == ["joint_limit_zone_rad = 3 rad saturated to 1 rad"]
    with pytest.raises(Rejected, match="saturation_event_s = -1 s is below its minimum 0 s"):
        core.submit(ControllerConfig(saturation_event_s=-1.0))


# -- the saturation watch ---------------------------------------------------------------------------


def test_saturation_sends_one_event_on_entry_and_one_on_exit_and_ignores_flicker():
    watch = SaturationWatch("controller")
    clamp = [("error_clamp", "pose error 440 mm")]
    joint = [("joint_limit", "joint 6 at 2.099 rad")]
    events = []
    ms = 1_000_000
    # 0.3 s of a cause, a break, then 0.3 s again: never 0.5 s without a break, so nothing.
    for k in range(700):
        events += watch.update(clamp if k < 300 or k > 400 else [], 0.5, k, k * ms)
    assert events == [] and not watch.saturated
    # Without a break from step 401: saturated at step 901, once, naming the cause.
    for k in range(700, 1500):
        events += watch.update(clamp + (joint if k > 1200 else []), 0.5, k, k * ms)
    assert [e.seq for e in events] == [901] and watch.saturated
    assert events[0].code == ENTER and events[0].level == "warning"
    assert events[0].message == "saturated for 0.50 s: pose error 440 mm"
    # Clear from step 1500; a blip at 1700 restarts the count: the end is sent 0.5 s after 1701, once.
    for k in range(1500, 2500):
        events += watch.update(clamp if k == 1700 else [], 0.5, k, k * ms)
    assert [e.seq for e in events] == [901, 2201] and not watch.saturated
    assert events[1].code == EXIT and events[1].message == "no longer saturated, after 1.30 s (error_clamp, joint_limit)"


def test_saturation_causes_name_the_numbers():
    error = np.array([0.03, 0.44, -0.2, 0.0, 0.0, 0.0])
    tau = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 40.0, 0.0])
    causes = saturation_causes(error, 0.1, 0.5, ["joint 6 at 2.099 rad"], tau, TORQUE_LIMIT_NM)
    assert causes == [("error_clamp", "pose error 484 mm 0.0 deg, clamped to 100 mm 28.6 deg"),
                      ("joint_limit", "joint 6 at 2.099 rad"), ("torque_limit", "torque limit on joint 6 (40.0 N m)")]
    assert saturation_causes(error * 0.1, 0.1, 0.5, [], tau * 0.5, TORQUE_LIMIT_NM) == []
    barrier = JointLimitBarrier(Loop().controller.law.model)
    q = np.array(FOLDED_Q_RAD)
    assert barrier.joints_at_limit(q, None) == ["joint 6 at 2.099 rad, 0.004 rad past its upper limit 2.094 rad"]
    # With the barrier on, near means the inner quarter of its zone (0.1 rad here): joint 2 is 0.14 rad away.
    q[5] = UPPER[5] - 0.05
    assert barrier.joints_at_limit(q, GAINS) == ["joint 6 at 2.044 rad, 0.050 rad from its upper limit 2.094 rad"]
    assert barrier.joints_at_limit(np.array(WORKING_POSE_RAD), GAINS) == []


# -- the controller core ----------------------------------------------------------------------------


def test_status_carries_the_true_error_beside_the_clamped_one():
    loop = Loop()
    loop.run(5)
    start = np.array(loop.states[-1].pose_tool_base.position_m)
    quat = list(loop.states[-1].pose_tool_base.quat_wxyz)
    # 5 cm off: inside the clamp, the two errors are the same vector and the flag is down.
    loop.submit(PoseReference(pose_base=Pose((start + [0.0, 0.05, 0.0]).tolist(), quat)))
    loop.run(150)
    status = loop.results[-1].status
    assert status.pose_error_true == pytest.approx(status.pose_error, abs=1e-12)
    assert not status.error_clamped and not status.saturated
    # 30 cm off: the spring sees 100 mm, the status says how far it really is, and that it is clamped.
    loop.submit(PoseReference(pose_base=Pose((start + [0.0, 0.3, 0.0]).tolist(), quat)))
    loop.run(150)  # the reference filter (50 ms) has arrived; the arm has not
    status = loop.results[-1].status
    true = np.array(status.pose_error_true)
    assert np.linalg.norm(status.pose_error[:3]) == pytest.approx(0.1)
    assert np.linalg.norm(true[:3]) > 0.2 and status.error_clamped
    assert np.allclose(true[:3] / np.linalg.norm(true[:3]), np.array(status.pose_error[:3]) / 0.1)
    assert status.tau_joint_limit_nm is None  # every joint far from its limits


def test_impctl_status_shows_the_true_error():
    status = ControllerStatus(pose_error=[0.1, 0, 0, 0, 0, 0], reference_base=REFERENCE.pose_base,
                              stiffness_effective=[500.0] * 6, damping_effective=[50.0] * 6,
                              stiffness_nullspace_effective=10.0, wrench_commanded_base=[0.0] * 6, tau_nm=[0.0] * 7,
                              rate_limited=False, torque_limited=False, tick_compute_us=80.0,
                              pose_error_true=[0.44, 0, 0, 0, 0, 0], error_clamped=True, saturated=True)
    ctrl = summarize_status(1, None, (1.0, encode(status)))
    table = render.status_table({"endpoint": "e", "prefix": "lab/iiwa", "alive": [], "missing": [], "state": None,
                                 "controller": ctrl, "config": None})
    assert "|error| 100.00 mm" in table
    assert "true error 440.00 mm  0.00 deg  CLAMPED  SATURATED (see events)" in table


# -- closed loop in the composed stack ----------------------------------------------------------------


def _folded_session(seconds: float, **controller) -> tuple[np.ndarray, list, list]:
    """The composed stack from the folded configuration with the session's gains and reference.
    Returns the TCP distance to the reference per step [m], the saturation events and the last status."""
    config = make_config(gateway={"initial_q_rad": FOLDED_Q_RAD, "lockstep_participants": ["scenario"]},
                         controller=SHOVE_GAINS | controller)
    stack = ComposedStack(config, {0: [("controller/reference", encode(REFERENCE))]},
                          record=("robot/state", "controller/status", "events"))
    try:
        stack.run_lockstep(int(seconds * 1000))
        assert stack.scenario.failures == []
        target = np.array(REFERENCE.pose_base.position_m)
        distance = np.array([np.linalg.norm(np.array(s.pose_tool_base.position_m) - target)
                             for s in stack.recorder.messages["robot/state"]])
        events = [e for e in stack.recorder.messages["events"] if e.code in (ENTER, EXIT)]
        return distance, events, stack.recorder.messages["controller/status"]
    finally:
        stack.close()


def test_the_arm_comes_back_from_the_folded_configuration_within_5_s():
    distance, events, status = _folded_session(5.2)
    assert distance[0] > 0.43
    back = np.flatnonzero(distance > 0.005)[-1] + 1  # the step after which it stays within 5 mm
    assert back <= 5000, f"still {distance[-1] * 1e3:.0f} mm off after 5.2 s"
    # It said what held it on the way (the clamp, joint 6 near its limit), once, and once when it was over.
    assert [e.code for e in events] == [ENTER, EXIT]
    assert "clamped to 100 mm" in events[0].message and "joint 6 at" in events[0].message
    assert events[0].seq == 500
    # The status showed the true error, not the clamped 100 mm, while it was held.
    assert np.linalg.norm(status[400].pose_error_true[:3]) > 0.43 and status[400].error_clamped
    assert np.linalg.norm(status[400].pose_error[:3]) == pytest.approx(0.1)
    assert status[600].saturated and not status[-1].saturated
    # The barrier stayed inside the torque limits (the guard bounds it like every other term).
    assert max(abs(t) for s in status for t in s.tau_nm[5:6]) <= TORQUE_LIMIT_NM[5]


def test_without_avoidance_the_arm_stays_folded_and_an_event_names_joint_6():
    distance, events, status = _folded_session(1.0, joint_limit_avoidance=False)
    assert distance[-1] > 0.43  # still stuck: this is the defect the barrier removes
    assert [e.code for e in events] == [ENTER]
    assert "joint 6 at 2.09" in events[0].message and "upper limit 2.094 rad" in events[0].message
    assert "pose error 44" in events[0].message and status[-1].saturated


def test_avoidance_off_leaves_the_law_untouched():
    loop_on, loop_off = Loop(), Loop(make_config(controller={"joint_limit_avoidance": False}))
    loop_on.run(100)
    loop_off.run(100)
    assert [r.command.tau_nm for r in loop_on.results] == [r.command.tau_nm for r in loop_off.results]
    assert msgspec.json.encode(loop_on.results[-1].command) == msgspec.json.encode(loop_off.results[-1].command)


@pytest.mark.slow
def test_the_push_that_once_folded_the_arm_now_comes_back():
    """200 N along y at the TCP for 2 s (the perturbation maximum) from the working pose, with the session's gains."""
    loop = Loop(make_config(controller=SHOVE_GAINS))
    loop.run(100)
    start = np.array(loop.states[0].pose_tool_base.position_m)
    loop.submit(Perturbation(wrench=[0.0, 200.0, 0.0, 0.0, 0.0, 0.0], duration_s=2.0))
    loop.run(5000)
    distance = np.linalg.norm(loop.positions() - start, axis=1)
    assert distance.max() > 0.5  # it really was thrown far
    assert distance[-1] < 0.005
