"""Bad input on every input key is rejected whole, with a reason on `events`, and changes nothing."""

import json

import pytest

from common.bus import LocalBus
from common.codec import decode, encode
from common.config import StackConfig
from common.keys import Keys
from common.messages import ControllerConfig, Event
from services.composed import Recorder
from services.controller.node import ControllerNode
from tests.loop import _PIN_CACHE, Loop

KEYS = Keys()
GOOD_POSE = {"position_m": [0.5, 0.0, 0.4], "quat_wxyz": [0.0, 0.0, 1.0, 0.0]}

BAD = {
    KEYS.controller_config: {
        "malformed JSON": b'{"stiffness_translational_n_m": [1, 2',
        "wrong type": b'{"stiffness_translational_n_m": ["a", 2, 3]}',
        "wrong length": b'{"stiffness_translational_n_m": [100, 200]}',
        "NaN": b'{"stiffness_nullspace_nm_rad": NaN}',
        "inf": b'{"stiffness_nullspace_nm_rad": 1e999}',
        "negative stiffness": b'{"stiffness_rotational_nm_rad": [10, -1, 10]}',
        "unknown field": b'{"stifness_translational_n_m": [100, 100, 100]}',
    },
    KEYS.reference: {
        "malformed JSON": b"{pose_base",
        "wrong type": json.dumps({"pose_base": {"position_m": "here", "quat_wxyz": [1, 0, 0, 0]}}).encode(),
        "wrong length": json.dumps({"pose_base": {"position_m": [0.5, 0.0], "quat_wxyz": [1, 0, 0, 0]}}).encode(),
        "NaN": b'{"pose_base": {"position_m": [NaN, 0, 0.4], "quat_wxyz": [1, 0, 0, 0]}}',
        "inf": b'{"pose_base": {"position_m": [1e999, 0, 0.4], "quat_wxyz": [1, 0, 0, 0]}}',
        "zero quaternion": json.dumps({"pose_base": {"position_m": [0.5, 0, 0.4], "quat_wxyz": [0, 0, 0, 0]}}).encode(),
        "unknown field": json.dumps({"pose_base": GOOD_POSE, "speed": 1}).encode(),
    },
    KEYS.wrench: {
        "malformed JSON": b"[1, 2, 3",
        "wrong type": b'{"wrench": [1, 2, 3, 4, 5, true]}',
        "wrong length": b'{"wrench": [1, 2, 3]}',
        "NaN": b'{"wrench": [NaN, 0, 0, 0, 0, 0]}',
        "inf": b'{"wrench": [0, 0, -1e999, 0, 0, 0]}',
        "unknown frame": b'{"wrench": [0, 0, 1, 0, 0, 0], "frame": "world"}',
        "unknown field": b'{"wrench": [0, 0, 1, 0, 0, 0], "torque": 1}',
    },
}


def _node():
    bus = LocalBus()
    loop = Loop()  # fills the Pinocchio model cache
    node = ControllerNode(bus, StackConfig(), pin_model=next(iter(_PIN_CACHE.values())))
    recorder = Recorder(bus, KEYS, ("events", "robot/command"))
    return bus, node, recorder, loop


CASES = [(key, name, payload) for key, cases in BAD.items() for name, payload in cases.items()]


@pytest.mark.parametrize("key,name,payload", CASES, ids=[f"{k.rsplit('/', 1)[1]}-{n}" for k, n, _ in CASES])
def test_bad_input_is_rejected_with_a_reason_and_changes_nothing(key, name, payload):
    bus, node, recorder, loop = _node()
    before_config = encode(node.core.effective_config())
    before_reference = encode(node.core.current("reference"))
    before_wrench = encode(node.core.current("wrench"))
    bus.put(key, payload)
    events = recorder.messages["events"]
    assert len(events) == 1
    event: Event = events[0]
    assert event.level == "error" and event.code == "rejected" and event.key == key
    assert "nothing was applied" in event.message
    assert node.core._pending == []
    assert encode(node.core.effective_config()) == before_config
    assert encode(node.core.current("reference")) == before_reference
    assert encode(node.core.current("wrench")) == before_wrench
    # The node keeps working: the next state gets its command.
    bus.put(KEYS.state, encode(loop.sim.state()))
    assert len(recorder.messages["robot/command"]) == 1


def test_the_reason_names_the_field():
    bus, node, recorder, _ = _node()
    bus.put(KEYS.controller_config, b'{"stiffness_translational_n_m": [100, 200]}')
    bus.put(KEYS.controller_config, b'{"stiffness_rotational_nm_rad": [10, -1, 10]}')
    bus.put(KEYS.wrench, b'{"wrench": [NaN, 0, 0, 0, 0, 0]}')
    messages = [e.message for e in recorder.messages["events"]]
    assert "`$.stiffness_translational_n_m`" in messages[0]
    assert "stiffness_rotational_nm_rad[1] = -1 N m/rad is below its minimum 0 N m/rad" in messages[1]
    assert "malformed JSON" in messages[2]


def test_out_of_range_finite_values_are_saturated_with_a_warning():
    bus, node, recorder, loop = _node()
    bus.put(KEYS.controller_config, b'{"stiffness_translational_n_m": [100, 9000, 100], "damping_factor_nullspace": 7}')
    bus.put(KEYS.wrench, b'{"wrench": [0, 0, -500, 0, 0, 0]}')
    bus.put(KEYS.reference, json.dumps({"pose_base": {"position_m": [3.0, 0, 0.36], "quat_wxyz": [0, 0, 1, 0]}}).encode())
    bus.put(KEYS.state, encode(loop.sim.state()))
    warnings = [e for e in recorder.messages["events"] if e.code == "saturated"]
    assert [w.key for w in warnings] == [KEYS.controller_config, KEYS.controller_config, KEYS.wrench, KEYS.reference]
    assert "stiffness_translational_n_m[1] = 9000 N/m saturated to 5000 N/m" in warnings[0].message
    config = node.core.effective_config()
    assert config.stiffness_translational_n_m == [100.0, 5000.0, 100.0]
    assert config.damping_factor_nullspace == 2.0
    assert node.core.current("wrench").wrench[2] == -60.0
    assert node.core.current("reference").pose_base.position_m == pytest.approx([1.0, 0.0, 0.36])


def test_query_with_payload_confirms_or_refuses():
    bus, node, _, _ = _node()
    [(key, reply, ok)] = bus.get(KEYS.controller_config, payload=b'{"stiffness_nullspace_nm_rad": 500}')
    assert ok and json.loads(reply) == {
        "accepted": True, "warnings": ["stiffness_nullspace_nm_rad = 500 N m/rad saturated to 100 N m/rad"]}
    [(_, reply, ok)] = bus.get(KEYS.controller_config, payload=b'{"stiffness_nullspace_nm_rad": -1}')
    assert not ok and b"below its minimum" in reply
    node.core.step(Loop().sim.state())  # accepted inputs act from the next step
    [(_, reply, ok)] = bus.get(KEYS.controller_config)
    assert ok and decode(reply, ControllerConfig).stiffness_nullspace_nm_rad == 100.0


def test_partial_update_changes_only_the_given_fields():
    bus, node, _, _ = _node()
    before = node.core.effective_config()
    bus.put(KEYS.controller_config, b'{"stiffness_rotational_nm_rad": [10, 20, 30]}')
    node.core.step(Loop().sim.state())
    after = node.core.effective_config()
    assert after.stiffness_rotational_nm_rad == [10.0, 20.0, 30.0]
    for name in ControllerConfig.__struct_fields__:
        if name != "stiffness_rotational_nm_rad":
            assert getattr(after, name) == getattr(before, name), name


def test_bad_perturbation_is_rejected():
    from common.messages import Perturbation
    from services.gateway.sim_core import PerturbationRejected, SimRobot

    sim = SimRobot()
    with pytest.raises(PerturbationRejected, match="unknown body 'link9'"):
        sim.submit_perturbation(Perturbation(wrench=[0.0] * 6, body="link9"))
    with pytest.raises(PerturbationRejected, match="non-finite"):
        sim.submit_perturbation(Perturbation(wrench=[float("nan")] + [0.0] * 5))


def test_a_reference_is_normalised_and_saturated_onto_the_workspace_sphere_exactly():
    """validate_reference's arithmetic against NumPy's: q / |q| to the last bit (|q| by math.hypot, overflow-free),
    a far position put on the workspace sphere along its own direction with one warning, one inside unchanged."""
    import math

    import numpy as np

    from common.bounds import WORKSPACE_CENTRE_BASE_M, WORKSPACE_RADIUS_M
    from common.messages import Pose, PoseReference
    from services.controller.core import validate_reference

    rng = np.random.default_rng(8)
    centre = np.asarray(WORKSPACE_CENTRE_BASE_M)
    for k in range(200):
        quat = rng.normal(size=4)
        quat *= rng.uniform(0.6, 1.9) / np.linalg.norm(quat)
        offset = rng.normal(size=3)
        offset *= (0.5 if k % 2 else 3.0) * WORKSPACE_RADIUS_M / np.linalg.norm(offset)
        twist = rng.uniform(-3.0, 3.0, 6).tolist()
        warnings: list[str] = []
        out = validate_reference(PoseReference(pose_base=Pose((centre + offset).tolist(), quat.tolist()),
                                               twist_base=twist), warnings)
        assert out.pose_base.quat_wxyz == (quat / math.hypot(*quat)).tolist()
        position = np.asarray(out.pose_base.position_m)
        clipped = sum(abs(v) > limit for v, limit in zip(twist, [1.0] * 3 + [2.0] * 3, strict=True))
        if k % 2:
            assert out.pose_base.position_m == (centre + offset).tolist()
            assert len(warnings) == clipped
        else:
            assert abs(np.linalg.norm(position - centre) - WORKSPACE_RADIUS_M) <= 1e-15
            direction = (position - centre) / WORKSPACE_RADIUS_M
            assert np.max(np.abs(direction - offset / np.linalg.norm(offset))) <= 1e-15
            assert len(warnings) == clipped + 1 and "saturated to the workspace radius" in warnings[0]
        assert out.twist_base == np.clip(twist, [-1.0] * 3 + [-2.0] * 3, [1.0] * 3 + [2.0] * 3).tolist()
