"""The trajectory generator: profiles against the thesis' formulas, replanning, overlays, bad input, closed loop."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from common.codec import encode
from common.geometry import matrix_from_quat, orientation_error, quat_from_rpy, quat_multiply
from common.messages import Perturbation, Pose, RobotState, TrajectoryCancel, TrajectoryGoal, TrajectoryOverlay
from services.composed import ComposedStack
from services.scenario.core import load_script
from services.trajectory.core import Rejected
from services.trajectory.overlays import Overlay
from services.trajectory.plan import CartesianPlan, Limits
from services.trajectory.profiles import Trapezoid
from tests.loop import Loop, make_config

DT = 1e-3
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
# The thesis' Table 4.1: from the origin to (1, 1, 1) and roll-pitch-yaw (pi/2, 0, pi), synchronised.
TABLE_4_1 = Limits(v_max_m_s=0.3, a_max_m_s2=0.05, j_max_m_s3=0.05, omega_max_rad_s=0.3, alpha_max_rad_s2=0.05,
                   zeta_max_rad_s3=0.05)
TABLE_4_1_GOAL = (np.ones(3), quat_from_rpy(math.pi / 2, 0.0, math.pi))


def sample(plan: CartesianPlan, t_end: float | None = None, t0: float = 0.0):
    ts = np.arange(t0, (plan.duration_s if t_end is None else t_end) + DT / 2, DT)
    samples = [plan.sample(t) for t in ts]
    return (ts, np.array([s.position_m for s in samples]), np.array([s.quat_wxyz for s in samples]),
            np.array([s.twist for s in samples]), np.array([s.accel for s in samples]))


def norms(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x, axis=1)


# -- the thesis' profiles ---------------------------------------------------------------------------


def test_table_4_1_total_time_limits_and_goal():
    plan = CartesianPlan(np.zeros(3), IDENTITY, np.zeros(6), np.zeros(6), *TABLE_4_1_GOAL, TABLE_4_1, sync=True)
    length, angle = math.sqrt(3.0), math.pi  # rpy (pi/2, 0, pi) is a half turn
    assert plan.length_m == pytest.approx(length, rel=1e-12)
    assert plan.angle_rad == pytest.approx(angle, rel=1e-9)
    # Translation is triangular (sqrt(a L) = 0.294 < 0.3, eq. 2.14); rotation is a trapezoid (eq. 2.13).
    t_translation = 2.0 * math.sqrt(length / 0.05)
    t_rotation = angle / 0.3 + 0.3 / 0.05
    assert t_translation == pytest.approx(11.7713, abs=1e-4)
    assert plan.duration_s == pytest.approx(t_rotation, rel=1e-12)  # synchronised: the longer one
    ts, P, Q, V, A = sample(plan)
    tol = 1e-9
    assert norms(V[:, :3]).max() <= 0.3 + tol and norms(V[:, 3:]).max() <= 0.3 + tol
    assert norms(A[:, :3]).max() <= 0.05 + tol and norms(A[:, 3:]).max() <= 0.05 + tol
    assert norms(V[:, 3:]).max() == pytest.approx(0.3, rel=1e-9)  # the rotation reaches its speed limit
    np.testing.assert_allclose(P[-1], np.ones(3), atol=1e-12)
    assert np.linalg.norm(orientation_error(Q[-1], TABLE_4_1_GOAL[1])) < 1e-9
    # Position samples differentiate to the velocity samples (exact within a phase; a phase change inside a
    # sample interval costs at most a_max * dt).
    np.testing.assert_allclose(np.diff(P, axis=0) / DT, 0.5 * (V[1:, :3] + V[:-1, :3]), rtol=0, atol=0.05 * DT)
    # Synchronised: both move until the very end and both start at once.
    near_end = ts > plan.duration_s - 0.05
    assert norms(V[near_end, :3])[:-1].min() > 0 and norms(V[near_end, 3:])[:-1].min() > 0
    assert norms(V[1:3, :3]).min() > 0 and norms(V[1:3, 3:]).min() > 0
    # The path is the straight line.
    along = P @ (np.ones(3) / math.sqrt(3))
    np.testing.assert_allclose(P, np.outer(along, np.ones(3) / math.sqrt(3)), atol=1e-12)


def test_table_4_1_unsynchronised_ends_each_at_its_own_time():
    plan = CartesianPlan(np.zeros(3), IDENTITY, np.zeros(6), np.zeros(6), *TABLE_4_1_GOAL, TABLE_4_1, sync=False)
    t_translation = 2.0 * math.sqrt(math.sqrt(3.0) / 0.05)
    ts, P, Q, V, A = sample(plan)
    moving = ts[norms(V[:, :3]) > 1e-12]
    assert moving.max() == pytest.approx(t_translation, abs=DT)
    assert plan.duration_s == pytest.approx(math.pi / 0.3 + 6.0, rel=1e-12)
    # Triangular: the peak speed is sqrt(a L), reached at half time.
    peak = np.linalg.norm(plan.sample(t_translation / 2).twist[:3])
    assert peak == pytest.approx(math.sqrt(0.05 * math.sqrt(3.0)), rel=1e-12)
    assert norms(V[:, :3]).max() <= peak


def test_short_move_is_triangular_and_exact():
    distance, v_max, a_max = 0.01, 0.2, 0.5
    profile = Trapezoid(distance, 0.0, v_max, a_max)
    assert profile.duration_s == pytest.approx(2.0 * math.sqrt(distance / a_max), rel=1e-12)
    x_half, v_half, _ = profile.sample(profile.duration_s / 2)
    assert v_half == pytest.approx(math.sqrt(a_max * distance), rel=1e-12)
    assert x_half == pytest.approx(distance / 2, rel=1e-12)
    # Eq. 2.14 itself, sampled against the profile.
    tf = profile.duration_s
    for t in np.linspace(0.0, tf, 57):
        lam = a_max * t * t / 2 if t <= tf / 2 else \
            a_max * (tf / 2) ** 2 / 2 - a_max * (t - tf / 2) ** 2 / 2 + a_max * tf / 2 * (t - tf / 2)
        assert profile.sample(t)[0] == pytest.approx(lam, abs=1e-15)
    assert profile.sample(tf) == (distance, 0.0, 0.0)


def test_long_move_matches_eq_2_13():
    distance, v_max, a_max = 1.0, 0.2, 0.5
    p = Trapezoid(distance, 0.0, v_max, a_max)
    ts_, tf = v_max / a_max, distance / v_max + v_max / a_max
    assert p.duration_s == pytest.approx(tf, rel=1e-12)
    for t in np.linspace(0.0, tf, 101):
        if t <= ts_:
            lam = a_max * t * t / 2
        elif t <= tf - ts_:
            lam = v_max * t - v_max ** 2 / (2 * a_max)
        else:
            lam = -a_max * (t - tf) ** 2 / 2 + v_max * tf - v_max ** 2 / a_max
        assert p.sample(t)[0] == pytest.approx(lam, abs=1e-12)


@pytest.mark.parametrize("j_max", [0.02, 0.1])
def test_jerk_profile_limits_and_goal(j_max):
    limits = Limits(0.3, 0.05, j_max, 0.3, 0.05, j_max)
    plan = CartesianPlan(np.zeros(3), IDENTITY, np.zeros(6), np.zeros(6), *TABLE_4_1_GOAL, limits, profile="jerk")
    trapezoid = CartesianPlan(np.zeros(3), IDENTITY, np.zeros(6), np.zeros(6), *TABLE_4_1_GOAL, TABLE_4_1)
    assert plan.duration_s > trapezoid.duration_s  # jerk limits can only cost time
    ts, P, Q, V, A = sample(plan)
    tol = 1e-9
    assert norms(V[:, :3]).max() <= 0.3 + tol and norms(V[:, 3:]).max() <= 0.3 + tol
    assert norms(A[:, :3]).max() <= 0.05 + tol and norms(A[:, 3:]).max() <= 0.05 + tol
    jerk = np.diff(A, axis=0) / DT
    assert norms(jerk[:, :3]).max() <= j_max * (1 + 1e-6) and norms(jerk[:, 3:]).max() <= j_max * (1 + 1e-6)
    assert norms(np.diff(A, axis=0)).max() < 2 * j_max * DT  # acceleration is continuous
    np.testing.assert_allclose(P[-1], np.ones(3), atol=1e-9)
    assert np.linalg.norm(orientation_error(Q[-1], TABLE_4_1_GOAL[1])) < 1e-9


def test_jerk_profile_tends_to_the_trapezoid_with_a_large_jerk_limit():
    trapezoid = CartesianPlan(np.zeros(3), IDENTITY, np.zeros(6), np.zeros(6), *TABLE_4_1_GOAL, TABLE_4_1)
    stiff = CartesianPlan(np.zeros(3), IDENTITY, np.zeros(6), np.zeros(6), *TABLE_4_1_GOAL,
                          Limits(0.3, 0.05, 100.0, 0.3, 0.05, 100.0), profile="jerk")
    assert stiff.duration_s == pytest.approx(trapezoid.duration_s, rel=1e-3)


# -- replanning and cancelling ----------------------------------------------------------------------

LIMITS = Limits(0.2, 0.5, 5.0, 0.5, 1.0, 10.0)
DOWN = np.array([0.0, 1.0, 0.0, 0.0])


@pytest.mark.parametrize("profile", ["trapezoid", "jerk"])
@pytest.mark.parametrize("new_goal", [[0.1, 0.1, 0.05], [0.0, -0.1, 0.0], [0.0, 0.35, 0.0]])
def test_replanning_halfway_is_continuous(profile, new_goal):
    first = CartesianPlan(np.zeros(3), DOWN, np.zeros(6), np.zeros(6), np.array([0.0, 0.2, 0.0]), DOWN, LIMITS,
                          profile=profile)
    t_switch = round(first.duration_s / 2 / DT) * DT
    s = first.sample(t_switch)
    assert np.linalg.norm(s.twist[:3]) > 0.1  # really moving when the new goal comes
    second = CartesianPlan(s.position_m, s.quat_wxyz, s.twist, s.accel, np.array(new_goal), DOWN, LIMITS, profile=profile)
    _, P1, _, V1, _ = sample(first, t_switch - DT)
    _, P2, _, V2, A2 = sample(second)
    P, V = np.vstack((P1, P2)), np.vstack((V1, V2))
    assert norms(np.diff(P, axis=0)).max() <= LIMITS.v_max_m_s * DT + 1e-12  # no step above v_max dt
    assert norms(np.diff(V, axis=0)).max() <= LIMITS.a_max_m_s2 * DT + 1e-9  # no velocity jump
    assert norms(V[:, :3]).max() <= LIMITS.v_max_m_s + 1e-9
    assert norms(A2[:, :3]).max() <= LIMITS.a_max_m_s2 + 1e-9
    np.testing.assert_allclose(P2[-1], new_goal, atol=1e-9)


def test_replanning_a_rotation_keeps_the_angular_velocity():
    goal_q = quat_from_rpy(0.0, 0.0, 0.8)
    first = CartesianPlan(np.zeros(3), IDENTITY, np.zeros(6), np.zeros(6), np.zeros(3), goal_q, LIMITS)
    s = first.sample(first.duration_s / 2)
    second = CartesianPlan(s.position_m, s.quat_wxyz, s.twist, s.accel, np.zeros(3), quat_from_rpy(0.6, 0.0, 0.4), LIMITS)
    np.testing.assert_allclose(second.sample(0.0).twist, s.twist, atol=1e-12)
    _, _, Q, V, _ = sample(second)
    assert norms(V[:, 3:]).max() <= LIMITS.omega_max_rad_s + 1e-9
    assert np.linalg.norm(orientation_error(Q[-1], quat_from_rpy(0.6, 0.0, 0.4))) < 1e-9


@pytest.mark.parametrize("profile", ["trapezoid", "jerk"])
def test_cancel_stops_within_the_limits(profile):
    first = CartesianPlan(np.zeros(3), DOWN, np.zeros(6), np.zeros(6), np.array([0.0, 0.3, 0.0]), DOWN, LIMITS, profile=profile)
    s = first.sample(0.8)
    stop = CartesianPlan.stop(s.position_m, s.quat_wxyz, s.twist, s.accel, LIMITS, profile)
    _, P, _, V, A = sample(stop)
    speed = norms(V[:, :3])
    assert speed[0] == pytest.approx(np.linalg.norm(s.twist[:3]), rel=1e-9)
    assert np.all(np.diff(speed) <= 1e-12)  # only ever slower
    assert speed[-1] == 0.0 and norms(A[:, :3]).max() <= LIMITS.a_max_m_s2 + 1e-9
    v0 = float(np.linalg.norm(s.twist[:3]))
    expected = v0 ** 2 / (2 * LIMITS.a_max_m_s2) if profile == "trapezoid" else \
        0.5 * v0 * (v0 / LIMITS.a_max_m_s2 + LIMITS.a_max_m_s2 / LIMITS.j_max_m_s3)
    assert np.linalg.norm(P[-1] - s.position_m) == pytest.approx(expected, rel=1e-6)


# -- overlays ---------------------------------------------------------------------------------------


def _polar(offsets: np.ndarray, e_a: np.ndarray, e_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = offsets @ e_a, offsets @ e_b
    return np.hypot(a, b), np.unwrap(np.arctan2(b, a))


def test_spiral_geometry():
    spacing, radius, speed = 0.004, 0.02, 0.01
    normal = np.array([0.0, 0.0, 1.0])
    o = Overlay("spiral", radius, speed, normal, ring_spacing_m=spacing, spiral_back=True, fade_s=0.5)
    ts = np.arange(0.0, o.duration_s + DT / 2, DT)
    samples = [o.sample(t) for t in ts]
    offsets = np.array([s.offset_m for s in samples])
    velocity = np.array([s.velocity_m_s for s in samples])
    assert np.abs(offsets @ normal).max() < 1e-15  # in the plane
    r, phi = _polar(offsets[1:], o.e_a, o.e_b)
    out = ts[1:] < o.duration_s / 2
    # Archimedean: r = spacing * phi / (2 pi), so each turn adds one ring spacing.
    np.testing.assert_allclose(r[out], spacing * phi[out] / (2 * math.pi), atol=1e-9)
    assert r.max() == pytest.approx(radius, abs=1e-9)
    # Path speed as set once faded in (and never above it).
    cruise = (ts > 0.6) & (ts < o.duration_s / 2 - 0.6)
    np.testing.assert_allclose(norms(velocity[cruise]), speed, rtol=1e-9)
    assert norms(velocity).max() <= speed * (1 + 1e-9)
    # Position and velocity agree, through the fades and the turn at the outer ring.
    np.testing.assert_allclose(np.diff(offsets, axis=0) / DT, 0.5 * (velocity[1:] + velocity[:-1]), atol=2e-6)
    end = o.sample(o.duration_s + 1e-9)
    assert np.linalg.norm(offsets[-1]) < 1e-9 and np.linalg.norm(end.offset_m) < 1e-12 and end.state == "off"


def test_circle_and_fade_out_on_cancel():
    o = Overlay("circle", 0.01, 0.02, np.array([1.0, 0.0, 0.0]), fade_s=0.3)
    steady = np.array([o.sample(t).offset_m for t in np.arange(2.0, 3.0, DT)])
    np.testing.assert_allclose(norms(steady), 0.01, rtol=1e-12)
    assert np.abs(steady[:, 0]).max() < 1e-15  # the plane normal to x
    o.cancel(3.0)
    ts = np.arange(2.9, 3.5, DT)
    offsets = np.array([o.sample(t).offset_m for t in ts])
    velocity = np.array([o.sample(t).velocity_m_s for t in ts])
    np.testing.assert_allclose(np.diff(offsets, axis=0) / DT, 0.5 * (velocity[1:] + velocity[:-1]), atol=1e-6)
    assert o.sample(3.2999).state == "fading_out" and o.sample(3.3001).state == "off"
    assert np.linalg.norm(o.sample(3.3001).offset_m) == 0.0


# -- the core in closed loop (sim core, controller core, trajectory core) ---------------------------


def _goal(**fields) -> TrajectoryGoal:
    fields.setdefault("pose", Pose([0.0, 0.2, 0.0], [1.0, 0.0, 0.0, 0.0]))
    fields.setdefault("frame", "relative_base")
    return TrajectoryGoal(**fields)


def test_spiral_overlay_in_the_tool_plane_through_the_core():
    loop = Loop()
    loop.run(5)
    overlay = TrajectoryOverlay(kind="spiral", radius_m=0.01, speed_m_s=0.01, ring_spacing_m=0.003, normal=[0, 0, 1],
                                frame="tool", fade_s=0.2)
    loop.submit_trajectory(overlay)
    start = loop.controller.current("reference").pose_base
    tool_z = matrix_from_quat(start.quat_wxyz)[:, 2]
    loop.run(1500)
    refs = np.array([r.pose_base.position_m for r in loop.references]) - start.position_m
    # In the tool's xy plane, which (the tool pointing down) is the base's horizontal plane.
    assert np.abs(refs @ tool_z).max() < 1e-12 and abs(tool_z[2] + 1.0) < 1e-9
    assert norms(refs).max() > 0.003
    measured = loop.positions()[-1] - start.position_m
    assert np.linalg.norm(measured - refs[-2]) < 0.003


def test_the_end_of_an_overlay_is_reported_with_its_id_how_and_duration():
    loop = Loop()
    loop.run(5)
    # A circle of one turn: 2 pi 3 mm at 20 mm/s with 0.2 s ramps, then the radius fades out (0.225 s).
    circle = TrajectoryOverlay(kind="circle", radius_m=0.003, speed_m_s=0.02, turns=1.0, normal=[0, 0, 1], fade_s=0.2,
                               overlay_id="c1")
    loop.submit_trajectory(circle)
    planned = Overlay("circle", 0.003, 0.02, np.array([0.0, 0.0, 1.0]), turns=1.0, fade_s=0.2).duration_s
    loop.run(int(planned / DT) + 20)
    ended = [s for s in loop.statuses if s.last_overlay_id == "c1"]
    assert ended and ended[0].overlay_id == "" and ended[0].last_overlay_end == "finished"
    assert ended[0].last_overlay_duration_s == pytest.approx(planned, abs=2 * DT)
    assert all(s.last_overlay_id == "" for s in loop.statuses[:-len(ended)])
    # Cancelled after 0.5 s: it fades out over its 0.2 s and reports 0.7 s.
    loop.submit_trajectory(TrajectoryOverlay(kind="spiral", radius_m=0.01, speed_m_s=0.01, ring_spacing_m=0.003,
                                             normal=[0, 0, 1], fade_s=0.2, overlay_id="s1"))
    loop.run(500)
    loop.submit_trajectory(TrajectoryCancel(motion=False, overlays=True))
    loop.run(300)
    last = loop.statuses[-1]
    assert (last.last_overlay_id, last.last_overlay_end) == ("s1", "cancelled")
    assert last.last_overlay_duration_s == pytest.approx(0.7, abs=3 * DT)
    # Replaced by another overlay, then preempted by another source writing the reference.
    loop.submit_trajectory(TrajectoryOverlay(kind="circle", radius_m=0.003, speed_m_s=0.02, overlay_id="a"))
    loop.run(100)
    loop.submit_trajectory(TrajectoryOverlay(kind="circle", radius_m=0.003, speed_m_s=0.02, overlay_id="b"))
    loop.run(100)
    assert (loop.statuses[-1].last_overlay_id, loop.statuses[-1].last_overlay_end) == ("a", "replaced")
    loop.trajectory.preempt("a person wrote the reference")
    loop.run(101)  # idle statuses every 100 steps carry it too
    assert (loop.statuses[-1].last_overlay_id, loop.statuses[-1].last_overlay_end) == ("b", "preempted")
    assert loop.statuses[-1].state == "idle"


def test_done_needs_the_measured_pose_within_tolerance():
    loop = Loop(make_config(trajectory={"settle_timeout_s": 0.5}))
    loop.run(5)
    # A person holds the arm back with 30 N along -y: 6 cm of spring deflection, beyond the 1 cm tolerance.
    loop.submit(Perturbation(wrench=[0.0, -30.0, 0.0, 0.0, 0.0, 0.0], duration_s=None))
    goal_id, _, duration = loop.submit_trajectory(_goal(goal_id="held"))
    loop.run(int((duration + 0.3) / DT))
    assert loop.statuses[-1].state == "settling" and loop.statuses[-1].progress_time == 1.0
    assert loop.statuses[-1].error_position_m == pytest.approx(30.0 / 500.0, rel=0.05)
    loop.run(400)
    states = [s.state for s in loop.statuses if s.goal_id == "held"]
    assert states[-1] == "timeout" and "done" not in states


def test_replan_through_the_core_keeps_the_reference_continuous():
    loop = Loop()
    loop.run(5)
    loop.submit_trajectory(_goal())
    loop.run(700)
    _, _, duration = loop.submit_trajectory(_goal(pose=Pose([0.1, 0.0, -0.05], [1.0, 0.0, 0.0, 0.0])))
    loop.run(int(duration / DT) + 300)
    refs = np.array([r.pose_base.position_m for r in loop.references])
    assert norms(np.diff(refs, axis=0)).max() <= 0.2 * DT + 1e-12
    events = [s.state for s in loop.statuses]
    assert events.count("done") == 1  # the first goal was replaced, not finished


def test_cancel_through_the_core():
    loop = Loop()
    loop.run(5)
    loop.submit_trajectory(_goal(goal_id="long", pose=Pose([0.0, 0.3, 0.0], [1.0, 0.0, 0.0, 0.0])))
    loop.run(800)
    loop.submit_trajectory(TrajectoryCancel())
    loop.run(1000)
    states = [s.state for s in loop.statuses if s.goal_id == "long"]
    assert states[-1] == "cancelled"
    refs = np.array([r.pose_base.position_m for r in loop.references])
    assert norms(np.diff(refs, axis=0)).max() <= 0.2 * DT + 1e-12
    assert refs[-1][1] - refs[0][1] < 0.3 - 0.05  # stopped well short of the goal


# -- bad input --------------------------------------------------------------------------------------


def _composed(extra_script: str = "") -> ComposedStack:
    config = make_config(gateway={"lockstep_participants": ["trajectory"]})
    stack = ComposedStack(config, record=("robot/state", "trajectory/status", "events"))
    stack.run_lockstep(5)
    return stack


REACHABLE = {"position_m": [0.5, 0.1, 0.4], "quat_wxyz": [0, 1, 0, 0]}
BAD_GOALS = {
    "nan": (b'{"pose": {"position_m": [NaN, 0, 0], "quat_wxyz": [1, 0, 0, 0]}}', "json"),
    "infinite": (b'{"pose": {"position_m": [1e999, 0, 0], "quat_wxyz": [1, 0, 0, 0]}}', "out of range"),
    "negative_limit": ({"pose": REACHABLE, "v_max_m_s": -0.1}, "below its minimum"),
    "zero_limit": ({"pose": REACHABLE, "a_max_m_s2": 0.0}, "below its minimum"),
    "unknown_profile": ({"pose": REACHABLE, "profile": "cubic"}, "profile"),
    "outside_sphere": ({"pose": {"position_m": [1.5, 0.0, 0.4], "quat_wxyz": [0, 1, 0, 0]}}, "workspace sphere"),
    "no_ik": ({"pose": {"position_m": [0.55, 0.0, 0.85], "quat_wxyz": [0, 1, 0, 0]}}, "inverse-kinematics"),
    "zero_quat": ({"pose": {"position_m": [0.5, 0.1, 0.4], "quat_wxyz": [0, 0, 0, 0]}}, "not a rotation"),
    "malformed": (b'{"pose": ', "json"),
    "wrong_type": (b'{"pose": {"position_m": "here", "quat_wxyz": [1, 0, 0, 0]}}', "position_m"),
    "unknown_field": ({"pose": REACHABLE, "speed": 1}, "speed"),
}


@pytest.mark.parametrize("name", sorted(BAD_GOALS))
def test_bad_goals_are_rejected_with_a_reason_and_never_move_the_arm(name):
    body, needle = BAD_GOALS[name]
    stack = _composed()
    payload = body if isinstance(body, bytes) else msgspec.json.encode(body)
    replies = stack.bus.get(stack.keys.trajectory_goal, payload=payload)
    assert len(replies) == 1 and replies[0][2] is False
    assert needle.lower() in replies[0][1].decode().lower()
    before = stack.recorder.messages["robot/state"][-1]
    stack.run_lockstep(300)
    after: RobotState = stack.recorder.messages["robot/state"][-1]
    moved = np.linalg.norm(np.subtract(after.pose_tool_base.position_m, before.pose_tool_base.position_m))
    assert after.seq == 300 and moved < 1e-5
    statuses = stack.recorder.messages["trajectory/status"]
    assert any(s.state == "rejected" and needle.lower() in s.reason.lower() for s in statuses)
    assert all(s.state in ("idle", "rejected") for s in statuses)
    assert any(e.code == "rejected" and e.key == stack.keys.trajectory_goal for e in stack.recorder.messages["events"])
    stack.close()


def test_bad_overlay_and_cancel_are_rejected():
    stack = _composed()
    cases = [
        (stack.keys.trajectory_overlay, {"kind": "spiral", "radius_m": 0.01, "speed_m_s": 0.01}, "ring_spacing_m"),
        (stack.keys.trajectory_overlay, {"kind": "zigzag", "radius_m": 0.01, "speed_m_s": 0.01}, "kind"),
        (stack.keys.trajectory_overlay, {"kind": "circle", "radius_m": -0.01, "speed_m_s": 0.01}, "below its minimum"),
        (stack.keys.trajectory_overlay, {"kind": "circle", "radius_m": 0.01, "speed_m_s": 0.01, "normal": [0, 0, 0]},
         "non-zero"),
        (stack.keys.trajectory_cancel, {"goal_id": "nobody"}, "not running"),
    ]
    for key, body, needle in cases:
        (_, reply, ok), = stack.bus.get(key, payload=msgspec.json.encode(body))
        assert not ok and needle in reply.decode(), (body, reply)
    stack.close()


def test_singularity_warning_and_direct_rejection_in_the_core():
    loop = Loop()
    loop.run(5)
    goal_id, warnings, _ = loop.submit_trajectory(_goal(pose=Pose([0.22, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])))
    assert any("singularity" in w for w in warnings)
    with pytest.raises(Rejected, match="below its minimum"):
        loop.submit_trajectory(_goal(omega_max_rad_s=0.0))
    with pytest.raises(Rejected, match="position_m"):
        loop.submit_trajectory(_goal(pose=Pose([float("nan"), 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])))
    _, warnings, _ = loop.submit_trajectory(_goal(v_max_m_s=7.0))
    assert any("v_max_m_s = 7 m/s saturated to 1 m/s" in w for w in warnings)


# -- closed loop through the services: the thesis' Figures 5.1 and 5.3 --------------------------------

FIG_5_1 = [(k, z) for z in (0.7, 0.85, 1.0) for k in (250.0, 500.0, 1000.0)]
FIG_5_3 = [(100.0, 1.0), (200.0, 1.0)]


def _move_y(stiffness: float, damping: float) -> dict:
    """A 20 cm move along y with the orientation kept, through gateway, controller, trajectory and script nodes."""
    config = make_config(
        gateway={"lockstep_participants": ["scenario", "trajectory"]},
        controller={"stiffness_translational_n_m": [stiffness] * 3, "damping_factor_translational": [damping] * 3,
                    "damping_factor_rotational": [damping] * 3},
    )
    script = load_script(text="""
[[step]]
at_seq = 20
key = "trajectory/goal"
payload = { goal_id = "y20", frame = "relative_base", pose = { position_m = [0.0, 0.2, 0.0], quat_wxyz = [1.0, 0.0, 0.0, 0.0] } }
""")
    stack = ComposedStack(config, script, record=("controller/status", "trajectory/status", "robot/state"))
    stack.run_lockstep(3400)
    status = stack.recorder.messages["controller/status"]
    errors = np.array([s.pose_error[:3] for s in status])
    final = np.array(stack.recorder.messages["robot/state"][-1].pose_tool_base.position_m)
    start = np.array(stack.recorder.messages["robot/state"][0].pose_tool_base.position_m)
    done = [s for s in stack.recorder.messages["trajectory/status"] if s.state == "done"]
    stack.close()
    return {"peak": float(norms(errors).max()), "final": float(np.linalg.norm(final - start - [0.0, 0.2, 0.0])),
            "done": done[0].seq if done else None, "failures": stack.scenario.failures + stack.trajectory.failures}


def test_linear_trajectories_figures_5_1_and_5_3():
    rows = {(k, z): _move_y(k, z) for k, z in FIG_5_1 + FIG_5_3}
    print("\n  K [N/m]  damping  peak error [mm]  final error [mm]  done at step")
    for (k, z), r in sorted(rows.items()):
        print(f"  {k:7.0f}  {z:7.2f}  {r['peak'] * 1e3:15.3f}  {r['final'] * 1e3:16.4f}  {r['done']}")
    for r in rows.values():
        assert r["failures"] == [] and r["done"] is not None
        assert r["final"] < 1e-3  # below 1 mm without friction
    for z in (0.7, 0.85, 1.0):
        peaks = [rows[(k, z)]["peak"] for k in (250.0, 500.0, 1000.0)]
        assert peaks[0] > peaks[1] > peaks[2]
    assert rows[(100.0, 1.0)]["peak"] > rows[(200.0, 1.0)]["peak"] > rows[(250.0, 1.0)]["peak"]


def test_lockstep_session_with_trajectory_repeats_bit_for_bit():
    def run() -> list[bytes]:
        config = make_config(gateway={"lockstep_participants": ["scenario", "trajectory"]})
        goal = encode(_goal(seq=10, goal_id="g", source="scenario"))
        stack = ComposedStack(config, {10: [("trajectory/goal", goal)]}, record=("robot/command",), raw=True)
        stack.run_lockstep(800)
        out = list(stack.recorder.messages["robot/command"])
        stack.close()
        return out

    first, second = run(), run()
    assert len(first) == 801 and first == second  # commands for states 0..800


def test_the_scalar_sample_of_a_straight_plan_equals_the_reference():
    """A plan from rest toward a pose (the usual goal) is sampled by scalar maths; every field equals the readable
    formulation to 1e-12 over the whole plan and after it, for moves, rotations, both and neither. A plan from a moving
    reference (with a cross motion) takes the reference path itself."""
    rng = np.random.default_rng(11)
    limits = Limits(0.25, 1.0, 5.0, 0.8, 2.0, 10.0)
    straight = 0
    for case in range(40):
        p0 = rng.uniform(-0.5, 0.5, 3)
        q0 = quat_from_rpy(*rng.uniform(-3.0, 3.0, 3))
        move = rng.uniform(-0.2, 0.2, 3) * (case % 4 != 1)
        turn = quat_from_rpy(*(rng.uniform(-1.0, 1.0, 3) * (case % 4 != 2)))
        twist0 = np.zeros(6) if case % 5 else np.r_[rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.1, 0.1, 3)]
        plan = CartesianPlan(p0, q0, twist0, np.zeros(6), p0 + move, quat_multiply(turn, q0), limits)
        straight += plan._straight is not None
        for t in np.linspace(-0.1, plan.duration_s + 0.2, 57):
            fast, ref = plan.sample(float(t)), plan.sample_reference(float(t))
            for name in ("position_m", "quat_wxyz", "twist", "accel"):
                np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=0, atol=1e-12,
                                           err_msg=f"case {case}, {name} at {t:.3f} s")
            assert fast.path_s == pytest.approx(ref.path_s, abs=1e-12)
            assert fast.angle_rad == pytest.approx(ref.angle_rad, abs=1e-12)
    assert 25 <= straight < 40  # most take the scalar path; those from a moving start do not
