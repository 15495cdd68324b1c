"""Fuzzing every bus input of the controller, trajectory generator, FT estimator and gateways (hypothesis).

Each target is one input key: batches of payloads (valid with extreme values, or mutated: see
``tests/fuzz_inputs.py``) go in by put and by confirming get on the in-process bus, one lockstep step after each
batch. Every input must be rejected with an event or accepted (saturations as warnings), nothing may raise out
of a handler, the loop must keep stepping with finite states and bounded torques, and afterwards the
controller's effective config must be the fold of the accepted updates. Derandomised, so CI runs the same cases
every time; ``bench/bench_fuzz.py`` runs the same targets with many more cases and a fresh seed.
"""

from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.config import ControllerParams
from tests.fuzz_inputs import INPUTS, FuzzStack, Outcome, payloads

#: Inputs per hypothesis example (a batch between two steps) and examples per target: 5 000 cases per target.
BATCH = 20
EXAMPLES = 250


def fuzz(rel: str, examples: int, batch: int, **settings_kw) -> Outcome:
    """Run ``examples`` batches of ``batch`` fuzzed inputs on ``rel`` through a fresh ``FuzzStack``."""
    stack = FuzzStack()
    outcome = Outcome()
    message_type = INPUTS[rel]

    @settings(max_examples=examples, deadline=None, database=None, print_blob=True,
              suppress_health_check=list(HealthCheck), **settings_kw)
    @given(st.lists(st.tuples(payloads(message_type), st.booleans()), min_size=batch, max_size=batch))
    def run(cases):
        for payload, by_get in cases:
            stack.send(rel, payload, by_get, outcome)
        stack.step(outcome)
        assert not outcome.failures, "\n".join(outcome.failures[:5])

    try:
        run()
        stack.check_config(outcome)
    finally:
        stack.close()
    return outcome


@pytest.mark.parametrize("rel", sorted(INPUTS))
def test_every_input_is_rejected_with_a_reason_or_applied_and_nothing_raises(rel):
    outcome = fuzz(rel, EXAMPLES, BATCH, derandomize=True)
    assert outcome.failures == []
    assert outcome.cases >= EXAMPLES * BATCH
    # The generator reaches both sides of the contract on every key.
    assert outcome.rejected > outcome.cases // 10
    assert outcome.accepted + outcome.saturated > 0 or rel == "gateway/resume"


# -- regressions: each a case the fuzzer found --------------------------------------------------------


@pytest.fixture
def stack():
    s = FuzzStack()
    yield s
    s.close()


def _events_after(stack: FuzzStack, rel: str, payload: bytes) -> list:
    before = len(stack.events)
    stack.bus.put(stack.key(rel), payload)
    return [(e.code, e.message) for e in stack.events[before:]]


def test_a_perturbation_lasting_1e308_s_is_saturated_and_the_gateway_keeps_stepping(stack):
    # Was: OverflowError converting its end time to ns inside the gateway's step, which stopped the session.
    events = _events_after(stack, "sim/perturb", b'{"wrench": [0, 1, 0, 0, 0, 0], "duration_s": 1e308}')
    assert events == [("saturated", "duration_s = 1e+308 s saturated to 3600 s")]
    outcome = Outcome()
    stack.step(outcome)
    stack.step(outcome)
    assert outcome.failures == [] and stack.stack.gateway.sim._perturbation is not None


def test_a_perturbation_lever_arm_is_saturated_to_1_m(stack):
    # Was: a 200 N force at 1e15 m, an astronomic torque into MuJoCo.
    events = _events_after(stack, "sim/perturb", b'{"wrench": [0, 200, 0, 0, 0, 0], "point_m": [1e15, 0, 0], '
                                                 b'"duration_s": 0.002}')
    assert events == [("saturated", "point_m has length 1e+15 m, saturated to 1 m")]
    assert stack.stack.gateway.sim._pending_perturbations[-1].point_m == [1.0, 0.0, 0.0]


def test_a_huge_quaternion_is_rejected_without_overflow(stack):
    # Was: numpy's norm overflowed (a RuntimeWarning, an error under this suite's warning filter).
    (_, reply, ok), = stack.bus.get(stack.key("controller/reference"),
                                   payload=b'{"pose_base": {"position_m": [0.5, 0, 0.4], "quat_wxyz": [0, 0, 0, 1e308]}}')
    assert not ok and reply.startswith(b"pose_base.quat_wxyz has norm 1e+308: not a rotation")
    (_, reply, ok), = stack.bus.get(stack.key("trajectory/goal"),
                                   payload=b'{"pose": {"position_m": [0.5, 0, 0.4], "quat_wxyz": [1e308, 1e308, 0, 0]}}')
    assert not ok and reply.startswith(b"pose.quat_wxyz has norm 1.41e+308: not a rotation")


def test_a_reference_1e308_m_away_is_saturated_onto_the_workspace_sphere(stack):
    (_, reply, ok), = stack.bus.get(stack.key("controller/reference"), payload=(
        b'{"pose_base": {"position_m": [1.7e308, 1.7e308, 0.36], "quat_wxyz": [0, 1, 0, 0]}}'))
    assert ok and json.loads(reply)["warnings"] == [
        "pose_base.position_m is inf m from the shoulder, saturated to the workspace radius 1.0 m"]
    (_, reply, _), = stack.bus.get(stack.key("controller/reference"))
    assert json.loads(reply)["pose_base"]["position_m"] == pytest.approx([0.5**0.5, 0.5**0.5, 0.36])


@pytest.mark.parametrize("frame", ["base", "relative_base", "relative_tool"])
def test_a_goal_1e308_m_away_is_rejected_before_it_is_planned(stack, frame):
    # Was: the plan's length overflowed before the workspace check.
    (_, reply, ok), = stack.bus.get(stack.key("trajectory/goal"), payload=(
        b'{"pose": {"position_m": [1e308, 0, 0], "quat_wxyz": [1, 0, 0, 0]}, "frame": "%s"}' % frame.encode()))
    assert not ok and reply.startswith(b"pose.position_m has length 1e+308 m: in any frame outside the workspace")


def test_a_goal_ruckig_cannot_plan_is_rejected_with_a_reason_and_an_event(stack, monkeypatch):
    # Was: ruckig answered an error code its Python enum does not name (-101), and the ValueError reached the get
    # as "-101 is not a valid Result." with no event saying why (found by bench_fuzz.py over 100 000 cases, on a
    # jerk-limited goal with j_max 0.01 m/s^3). The binding's failure is reproduced here as it showed.
    import types

    from services.trajectory import profiles

    class Failing:
        def __init__(self, n):
            pass

        def calculate(self, inp, trajectory):
            raise ValueError("-101 is not a valid Result.")

    monkeypatch.setattr(profiles, "ruckig", types.SimpleNamespace(**{**vars(profiles.ruckig), "Ruckig": Failing}))
    before = len(stack.events)
    (_, reply, ok), = stack.bus.get(stack.key("trajectory/goal"), payload=(
        b'{"pose": {"position_m": [0.0, 0.02, 0.0], "quat_wxyz": [1, 0, 0, 0]}, "frame": "relative_base", '
        b'"profile": "jerk", "j_max_m_s3": 0.01}'))
    events = [(e.code, e.message) for e in stack.events[before:]]
    assert not ok and reply.startswith(b"jerk-limited profile cannot be planned: ruckig error (-101"), reply
    assert [code for code, _ in events] == ["rejected"], events
    assert "cannot be planned" in events[0][1]


def test_a_huge_overlay_normal_keeps_only_its_direction(stack):
    (_, reply, ok), = stack.bus.get(stack.key("trajectory/overlay"), payload=(
        b'{"kind": "circle", "radius_m": 0.01, "speed_m_s": 0.02, "normal": [1e308, 1e308, 0], "frame": "base"}'))
    assert ok
    outcome = Outcome()
    for _ in range(5):
        stack.step(outcome)
    assert outcome.failures == []
    assert stack.stack.trajectory.core._overlay.normal.tolist() == pytest.approx([0.5**0.5, 0.5**0.5, 0.0])


def test_a_nullspace_target_beyond_the_joint_limits_is_saturated_into_them(stack):
    # Was: accepted as is; 1e308 rad overflowed the nullspace torque and the guard then sent zero torque for good.
    (_, reply, ok), = stack.bus.get(stack.key("controller/config"),
                                   payload=b'{"nullspace_target_rad": [1e308, 0, 0, -5, 0, 0, 0]}')
    assert ok and json.loads(reply)["warnings"] == ["nullspace_target_rad[0] = 1e+308 rad saturated to 2.96706 rad",
                                                    "nullspace_target_rad[3] = -5 rad saturated to -2.0944 rad"]
    outcome = Outcome()
    stack.step(outcome)
    assert outcome.failures == [] and not any(e.code == "non_finite_torque" for e in stack.events)
    with pytest.raises(ValueError, match=r"nullspace_target_rad\[3\] = -5 rad is outside the joint limits \+-2.0944 rad"):
        ControllerParams(nullspace_target_rad=[0.0, 0.0, 0.0, -5.0, 0.0, 0.0, 0.0])
