"""The Foxglove view's pure core: frames against Pinocchio, geometry against the MJCF text, arrows, parameters,
channels; and the recorder writing the same derived messages. No process, no socket."""

from __future__ import annotations

import json
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import jsonschema
import msgspec
import numpy as np
import pinocchio as pin
import pytest

from common.config import ToolConfig
from common.geometry import matrix_from_quat
from common.keys import Keys
from common.messages import ControllerConfig, ControllerStatus, Event, FtWrench, Pose, RobotState
from common.registry import KEY_TYPES
from common.robot_model import BLOCK_SCENE_XML, ROBOT_XML, SCENE_XML, SimOptions, load_mujoco, load_pinocchio
from services.foxglove.core import GEOMETRY_TOPIC, TRANSFORMS_TOPIC, WRENCH_TOPIC, ArmView, channel_specs, log_entry
from services.foxglove.frames import ARM_FRAMES, ArmFrames
from services.foxglove.parameters import InvalidParameter, config_parameters, partial_update
from services.foxglove.scene import ArrowStyle, SceneGeometry, wrench_arrows
from services.recorder.foxglove import ArmScene
from services.recorder.schemas import FRAME_TRANSFORMS, LOG, SCENE_UPDATE, message_schema

# A turned TCP whose quaternion the MJCF text (what Pinocchio reads) holds exactly.
ROOT = Path(__file__).resolve().parents[1]
TOOL = ToolConfig(tcp_offset_m=[0.01, -0.02, 0.15], tcp_quat_wxyz=[0.5, -0.5, 0.5, 0.5], mass_kg=0.5)
Q = [[0.0, 0.7854, 0.0, -1.5708, 0.0, 0.0, 0.0], [0.4, -0.9, 1.2, 1.1, -2.0, 0.7, 2.5], [-2.5, 1.9, -0.3, -2.0, 2.8, -1.9, -3.0]]


def _compose(transforms: list[dict], frame: str) -> tuple[np.ndarray, np.ndarray]:
    """A frame's rotation and position in ``base``, composing child-in-parent transforms up the tree."""
    by_child = {t["child_frame_id"]: t for t in transforms}
    R, p = np.eye(3), np.zeros(3)
    while frame != "base":
        t = by_child[frame]
        q = t["rotation"]
        R_c = matrix_from_quat([q["w"], q["x"], q["y"], q["z"]])
        p = R_c @ p + np.array([t["translation"][k] for k in "xyz"])
        R = R_c @ R
        frame = t["parent_frame_id"]
    return R, p


@pytest.mark.parametrize("q", Q)
def test_frame_transforms_equal_pinocchio_forward_kinematics(q):
    frames = ArmFrames(load_mujoco(TOOL, SimOptions(scene="table")))
    message = frames.transforms(q, 1_700_000_000_123_456_789, reference_base=([0.5, 0.1, 0.4], [0.0, 0.0, 1.0, 0.0]))
    transforms = message["transforms"]
    assert [t["child_frame_id"] for t in transforms] == [*ARM_FRAMES[1:], "reference"]
    assert all(t["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789} for t in transforms)
    model = load_pinocchio(TOOL)
    data = model.createData()
    pin.forwardKinematics(model, data, np.asarray(q))
    pin.updateFramePlacements(model, data)
    base = data.oMf[model.getFrameId("base")]
    for name in ARM_FRAMES[1:]:
        expected = base.actInv(data.oMf[model.getFrameId(name)])
        R, p = _compose(transforms, name)
        np.testing.assert_allclose(p, expected.translation, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(R, expected.rotation, atol=1e-9, err_msg=name)
    R, p = _compose(transforms, "reference")
    np.testing.assert_allclose(p, [0.5, 0.1, 0.4])
    np.testing.assert_allclose(R, np.diag([-1.0, 1.0, -1.0]), atol=1e-15)


def test_frames_refuse_a_wrong_joint_vector():
    frames = ArmFrames(load_mujoco(TOOL))
    for q in ([0.0] * 6, [0.0] * 6 + [float("nan")]):
        with pytest.raises(ValueError, match="7 finite joint positions"):
            frames.poses_base(q)


def _mjcf_geoms(*paths) -> list[tuple[str, dict]]:
    """(body name, geom attributes) of every geom in the MJCF text, parents' ``<body>`` tags followed."""
    out = []
    for path in paths:
        def walk(node, body):
            for child in node:
                if child.tag == "body":
                    walk(child, child.get("name"))
                elif child.tag == "geom":
                    out.append((body, child.attrib))
        walk(ET.parse(path).getroot().find("worldbody"), "world")
    return out


def _floats(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split()])


def _size3(prim: dict) -> list[float]:
    return [prim["size"][k] for k in "xyz"]


def _position(prim: dict) -> np.ndarray:
    return np.array([prim["pose"]["position"][k] for k in "xyz"])


@pytest.mark.parametrize("scene", ["table", "block"])
def test_scene_primitives_have_the_sizes_of_the_mjcf_geoms(scene):
    geometry = SceneGeometry(load_mujoco(TOOL, SimOptions(scene=scene)))
    declared = [(b, a) for b, a in _mjcf_geoms(ROBOT_XML, SCENE_XML if scene == "table" else BLOCK_SCENE_XML)
                if a.get("type") != "plane"]
    # The text lists the robot first, then the scene's objects, as the compiled model does.
    assert [g.body for g in geometry.geoms] == [b for b, _ in declared]
    assert geometry.skipped == []
    for g, (body, attrib) in zip(geometry.geoms, declared, strict=True):
        kind, size = attrib["type"], _floats(attrib["size"])
        where = f"{body}/{attrib.get('name', kind)}"
        if kind in ("capsule", "cylinder"):
            radius = size[0]
            if "fromto" in attrib:
                ends = _floats(attrib["fromto"]).reshape(2, 3)
                length = float(np.linalg.norm(ends[1] - ends[0]))
            else:
                length = 2.0 * size[1]
            (cylinder,) = g.cylinders
            np.testing.assert_allclose(_size3(cylinder), [2 * radius, 2 * radius, length], atol=1e-12, err_msg=where)
            if kind == "capsule":  # the caps are the capsule's ends: the fromto points, in the body frame
                assert [_size3(s) for s in g.spheres] == [[2 * radius] * 3] * 2
                np.testing.assert_allclose(sorted(map(tuple, (_position(s) for s in g.spheres))),
                                           sorted(map(tuple, ends)), atol=1e-12, err_msg=where)
            else:
                assert g.spheres == [] and g.cubes == []
        elif kind == "box":
            (cube,) = g.cubes
            np.testing.assert_allclose(_size3(cube), 2 * size, atol=1e-12, err_msg=where)
        elif kind == "sphere":
            (sphere,) = g.spheres
            np.testing.assert_allclose(_size3(sphere), [2 * size[0]] * 3, atol=1e-12, err_msg=where)
        else:
            raise AssertionError(f"{where}: a geom type the test does not know: {kind}")
    # The scene's object is fixed to the world: drawn in base where the MJCF puts it (the base sits at the origin).
    obj = geometry.geoms[-1]
    assert obj.frame == "base"
    expected = [0.6, 0.0, 0.1] if scene == "table" else [0.7, 0.0, 0.4]
    np.testing.assert_allclose(_position(obj.cubes[0]), expected, atol=1e-12)
    update = geometry.update(5)
    jsonschema.Draft202012Validator(SCENE_UPDATE).validate(update)
    by_frame = {e["frame_id"]: e for e in update["entities"]}
    assert all(e["frame_locked"] for e in update["entities"])
    assert len(by_frame["link1"]["cylinders"]) == 1 and len(by_frame["link1"]["spheres"]) == 2
    assert len(by_frame["base"]["cubes"]) == 1 and len(by_frame["base"]["cylinders"]) == 1


def _direction(arrow: dict) -> np.ndarray:
    o = arrow["pose"]["orientation"]
    return matrix_from_quat([o["w"], o["x"], o["y"], o["z"]])[:, 0]


def _length(arrow: dict) -> float:
    return arrow["shaft_length"] + arrow["head_length"]


def test_wrench_arrows_point_along_the_force_and_moment_scaled():
    style = ArrowStyle(force_scale_m_n=0.01, moment_scale_m_nm=0.05, max_length_m=0.6)
    tcp = [0.55, 0.0, 0.4]
    update = wrench_arrows(7, tcp, [0.0, 3.0, -4.0, 0.0, 0.0, 2.0], [-10.0, 0.0, 0.0, 0.0, 0.0, 0.0], style)
    jsonschema.Draft202012Validator(SCENE_UPDATE).validate(update)
    (entity,) = update["entities"]
    assert entity["frame_id"] == "base" and entity["id"] == "wrench"
    force_cmd, moment_cmd, force_est = entity["arrows"]  # the estimate's moment is zero: not drawn
    assert _length(force_cmd) == pytest.approx(0.05) and _length(moment_cmd) == pytest.approx(0.1)
    assert _length(force_est) == pytest.approx(0.1)
    np.testing.assert_allclose(_direction(force_cmd), [0.0, 0.6, -0.8], atol=1e-12)
    np.testing.assert_allclose(_direction(moment_cmd), [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(_direction(force_est), [-1.0, 0.0, 0.0], atol=1e-12)  # antiparallel to the arrow's +x
    assert all(np.allclose(_position(a), tcp) for a in entity["arrows"])
    assert force_cmd["color"]["b"] > force_cmd["color"]["r"] and force_est["color"]["r"] > force_est["color"]["b"]
    assert {m["key"]: m["value"] for m in entity["metadata"]}["commanded_force_n"] == "0.000 3.000 -4.000"
    big = wrench_arrows(7, tcp, [1000.0, 0, 0, 0, 0, 0], None, style)["entities"][0]["arrows"]
    assert [_length(a) for a in big] == [pytest.approx(0.6)]  # clamped
    assert wrench_arrows(7, tcp, [0.0] * 6, None, style)["entities"][0]["arrows"] == []


def _state(q) -> RobotState:
    zero = [0.0] * 7
    return RobotState(q_rad=list(q), dq_rad_s=zero, tau_measured_nm=zero, tau_commanded_nm=zero, tau_external_nm=zero,
                      pose_flange_base=Pose([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),
                      pose_tool_base=Pose([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]))


def test_the_arm_view_sends_geometry_when_due_and_arrows_from_the_newest_inputs():
    view = ArmView(load_mujoco(TOOL), geometry_period_ns=1_000_000_000)
    status = ControllerStatus(pose_error=[0.0] * 6, reference_base=Pose([0.5, 0.0, 0.4], [0.0, 0.0, 1.0, 0.0]),
                              stiffness_effective=[0.0] * 6, damping_effective=[0.0] * 6, stiffness_nullspace_effective=0.0,
                              wrench_commanded_base=[0.0, 0.0, 5.0, 0.0, 0.0, 0.0], tau_nm=[0.0] * 7, rate_limited=False,
                              torque_limited=False, tick_compute_us=0.0)
    assert view.on_input("controller/status", msgspec.json.encode(status))
    assert not view.on_input("ft/wrench", b'{"wrench_tool_base": [1, 2]}')  # undecodable: kept out
    topics = [t for t, _, _ in view.on_state(_state(Q[0]), 10**18)]
    assert topics == [TRANSFORMS_TOPIC, WRENCH_TOPIC, GEOMETRY_TOPIC]
    assert [t for t, _, _ in view.on_state(_state(Q[0]), 10**18 + 999_999_999)] == [TRANSFORMS_TOPIC, WRENCH_TOPIC]
    out = dict((t, m) for t, _, m in view.on_state(_state(Q[1]), 10**18 + 1_000_000_000))
    assert GEOMETRY_TOPIC in out
    jsonschema.Draft202012Validator(FRAME_TRANSFORMS).validate(out[TRANSFORMS_TOPIC])
    assert "reference" in {t["child_frame_id"] for t in out[TRANSFORMS_TOPIC]["transforms"]}
    (arrow,) = out[WRENCH_TOPIC]["entities"][0]["arrows"]
    np.testing.assert_allclose(_direction(arrow), [0.0, 0.0, 1.0], atol=1e-12)
    view.resend_geometry()
    assert GEOMETRY_TOPIC in [t for t, _, _ in view.on_state(_state(Q[1]), 10**18 + 1_000_000_001)]
    assert view.on_state(_state([float("nan")] * 7), 10**18) == []


def test_the_recorder_writes_the_view_s_messages_byte_for_byte():
    scene = ArmScene(TOOL, control_rate_hz=1000.0, rate_hz=50.0, scene="table")
    view = ArmView(load_mujoco(TOOL, SimOptions(scene="table")))
    ft = FtWrench(wrench_tool_base=[0.0, 8.0, 0.0, 0.0, 0.0, 0.0], wrench_tool_tool=[0.0] * 6,
                  wrench_raw_tool_base=[0.0] * 6, bias_tool_base=[0.0] * 6, tau_external_nm=[0.0] * 7,
                  condition_number=5.0, sigma_min=0.1, reliable=True)
    assert scene.on_input("ft/wrench", msgspec.json.encode(ft), 1) == []
    view.on_input("ft/wrench", msgspec.json.encode(ft))
    recorded = scene.on_input("robot/state", msgspec.json.encode(_state(Q[1])), 42)
    live = view.on_state(_state(Q[1]), 42)
    assert [(t, s) for t, s, _ in recorded] == [(t, s) for t, s, _ in live]
    assert [b for _, _, b in recorded] == [msgspec.json.encode(m) for _, _, m in live]
    assert scene.on_input("robot/state", b"{not json", 43) == []
    assert scene.wants(40) and not scene.wants(41)


def test_every_key_is_a_channel_with_its_schema_under_a_readable_name():
    specs = {s.topic: s for s in channel_specs(Keys("lab", "left"))}
    for key, message_type in KEY_TYPES.items():
        spec = specs[f"lab/left/{key}"]
        assert spec.schema_name == f"lab.{message_type.__name__}"
        assert spec.schema == message_schema(message_type)
    assert specs["lab/left/foxglove/transforms"].schema_name == "foxglove.FrameTransforms"
    assert specs["lab/left/foxglove/arm"].schema_name == specs["lab/left/foxglove/wrench"].schema_name == "foxglove.SceneUpdate"
    assert specs["lab/left/foxglove/log"].schema_name == "foxglove.Log"
    assert len(specs) == len(KEY_TYPES) + 4


def test_events_become_log_lines_live_and_in_recordings():
    event = Event(level="warning", code="saturated", key="lab/iiwa/controller/config", source="controller", seq=41,
                  message="stiffness_translational_n_m[0] = 9000 N/m saturated to 5000 N/m")
    scene = ArmScene(TOOL, control_rate_hz=1000.0, rate_hz=50.0)
    assert scene.wants(41, "events") and not scene.wants(41, "robot/state")  # every event, however decimated
    ((topic, schema, payload),) = scene.on_input("events", msgspec.json.encode(event), 3_000_000_001)
    entry = json.loads(payload)
    assert (topic, schema) == ("foxglove/log", "foxglove.Log")
    jsonschema.Draft202012Validator(LOG).validate(entry)
    assert entry == {"timestamp": {"sec": 3, "nsec": 1}, "level": 3, "name": "controller", "file": "", "line": 0,
                     "message": "saturated: stiffness_translational_n_m[0] = 9000 N/m saturated to 5000 N/m "
                                "[lab/iiwa/controller/config]"}
    assert log_entry(msgspec.json.encode(event), 3_000_000_001) == entry  # the live view's, from the same function
    assert scene.on_input("events", b'{"level": "loud"}', 1) == []


def test_parameters_map_the_config_and_a_bad_one_names_what_is_wrong():
    config = ControllerConfig(stiffness_translational_n_m=[800.0, 700.0, 600.0], stiffness_nullspace_nm_rad=10.0,
                              damping_design="inertia", coriolis_compensation=True)
    assert config_parameters(config) == {"controller/stiffness_translational_n_m": [800.0, 700.0, 600.0],
                                         "controller/stiffness_nullspace_nm_rad": 10.0,
                                         "controller/damping_design": "inertia",
                                         "controller/coriolis_compensation": True}
    update = partial_update({"controller/stiffness_translational_n_m": [500, 500, 500],
                             "controller/damping_design": "unit_mass"})
    assert update.stiffness_translational_n_m == [500.0, 500.0, 500.0] and update.damping_design == "unit_mass"
    assert update.stiffness_rotational_nm_rad is None  # a partial update: the rest stays as it is
    bad = {
        "unknown parameter 'stiffness'": {"stiffness": 1.0},
        "Expected `array` of length >= 3 - at `$.stiffness_translational_n_m`": {"controller/stiffness_translational_n_m": [1.0]},
        "Invalid enum value 'soft' - at `$.damping_design`": {"controller/damping_design": "soft"},
        "is not a finite value: nan": {"controller/stiffness_nullspace_nm_rad": float("nan")},
        "has no value": {"controller/stiffness_nullspace_nm_rad": None},
        "no parameter to set": {},
    }
    for needle, values in bad.items():
        with pytest.raises(InvalidParameter) as err:
            partial_update(values)
        assert needle in str(err.value)
    assert json.loads(message_schema(ControllerConfig))["title"] == "ControllerConfig"


def test_the_layout_file_is_the_builder_s_and_plots_fields_the_view_has():
    from services.foxglove.layout import KEYS, PLOTS, layout_json
    from services.foxglove.node import SERVICE_INPUTS

    assert (ROOT / "deploy" / "foxglove-layout.json").read_text() == layout_json()
    layout = json.loads(layout_json())
    specs = {s.topic: s for s in channel_specs(KEYS)}
    text = json.dumps(layout)
    for topic in ("lab/iiwa/foxglove/arm", "lab/iiwa/foxglove/wrench", "lab/iiwa/foxglove/log"):
        assert f'"{topic}"' in text and topic in specs
    assert f'"{KEYS.prefix}/trajectory/goal"' in text and "trajectory/goal" in SERVICE_INPUTS
    paths = [s.value for series in PLOTS.values() for s in series]
    assert len(paths) == 15 and all(f'"{p}"' in text for p in paths)
    for path in paths:  # <topic>.<field>[i]: the field is an array of the schema with at least i + 1 items
        topic, field = path.rsplit(".", 1)
        name, index = field[:-1].split("[")
        schema = json.loads(specs[topic].schema)
        prop = schema["properties"][name]
        assert prop["type"] == "array" and prop["minItems"] > int(index), path
    panels = [p["panelType"] for p in _panels(layout["content"])]
    assert sorted(panels) == ["Log", "Parameters", "Plot", "Plot", "Plot", "ServiceCall", "ThreeDee"]


def _panels(node: dict) -> list[dict]:
    if node["type"] == "panel":
        return [node]
    children = node.get("items") or node.get("tabs") or []
    return [p for child in children for p in _panels(child["content"])]


def test_impctl_up_leaves_the_view_out_on_request():
    from services.impctl.cmd_up import FOXGLOVE_SERVICE, without
    from services.impctl.compose import ComposeError, load_compose

    deployment = load_compose(ROOT / "deploy" / "compose.yaml", {"IMP_FOXGLOVE_PORT": "9999"})
    view = deployment.services[FOXGLOVE_SERVICE]
    assert view.command[view.command.index("--port") + 1] == "9999"
    assert view.command[view.command.index("--host") + 1] == "0.0.0.0"  # in a container; impctl up sets 127.0.0.1
    assert view.health.alive == "lab/iiwa/@alive/foxglove"
    left = without(deployment, [FOXGLOVE_SERVICE])
    assert FOXGLOVE_SERVICE not in left.services and FOXGLOVE_SERVICE not in left.order
    assert {"router", "gateway", "recorder"} <= set(left.order)
    with pytest.raises(ComposeError, match="--without nope: no such service"):
        without(load_compose(ROOT / "deploy" / "compose.yaml", {}), ["nope"])


@pytest.fixture
def composed_view():
    """The view's node on the in-process bus of a composed lockstep stack that steps in the background."""
    import threading

    from services.composed import ComposedStack
    from services.foxglove.node import FoxgloveNode
    from tests.procs import free_port

    stack = ComposedStack(record=("events",))
    node = FoxgloveNode(stack.bus, stack.config, port=free_port(), timeout_s=1.0)
    node.start()
    stop = threading.Event()

    def step() -> None:  # the controller applies a queued update at its next step
        steps = 0
        while not stop.is_set():
            steps += 1
            stack.run_lockstep(steps)
            stop.wait(0.002)

    stepper = threading.Thread(target=step, daemon=True)
    stepper.start()
    yield stack, node
    stop.set()
    stepper.join(5)
    node.stop()
    stack.close()


def _values(parameters) -> dict:
    return {p.name: p.get_value() for p in parameters}


def test_parameters_go_through_the_controllers_validation(composed_view):
    stack, node = composed_view
    name = "controller/stiffness_translational_n_m"
    assert _values(node.get_parameters([name])) == {name: [500.0, 500.0, 500.0]}
    assert _values(node.set_parameters({name: [450, 550, 650]}))[name] == [450.0, 550.0, 650.0]
    assert stack.controller.core.effective_config().stiffness_translational_n_m == [450.0, 550.0, 650.0]
    # Beyond the bound: saturated by the controller, with its warning; below the minimum: rejected, nothing changes.
    assert _values(node.set_parameters({name: [9000.0, 550.0, 650.0]}))[name] == [5000.0, 550.0, 650.0]
    assert _values(node.set_parameters({name: [-1.0, 1.0, 1.0]}))[name] == [5000.0, 550.0, 650.0]
    assert _values(node.set_parameters({"controller/damping_design": "soft"}))["controller/damping_design"] == "inertia"
    assert stack.controller.core.effective_config().stiffness_translational_n_m == [5000.0, 550.0, 650.0]
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:  # puts from this thread are delivered by the stepping one
        events = [(e.source, e.level, e.code, e.message) for e in stack.recorder.messages["events"]
                  if e.key.endswith("controller/config")]
        if len(events) >= 3:
            break
        time.sleep(0.01)
    # One event per problem, from who found it: the controller (bounds), the view (a value that does not decode).
    assert [e[:3] for e in events] == [("controller", "warning", "saturated"), ("controller", "error", "rejected"),
                                       ("foxglove", "error", "rejected")]
    assert "below its minimum" in events[1][3] and "Invalid enum value 'soft'" in events[2][3]
    # The goal service submits through the trajectory's confirming get; with no trajectory service it says so.
    handler = next(s for s in node.server_services if s.name.endswith("trajectory/goal")).handler
    with pytest.raises(ValueError, match="nobody answered on lab/iiwa/trajectory/goal"):
        handler(_Request(b'{"pose": {"position_m": [0.5, 0, 0.4], "quat_wxyz": [0, 0, 1, 0]}}'))
    with pytest.raises(ValueError, match=r"invalid TrajectoryGoal.*nothing was sent"):
        handler(_Request(b'{"pose": {"position_m": [0.5, 0, 0.4]}}'))


class _Request:
    def __init__(self, payload: bytes) -> None:
        self.payload = payload


def test_impctl_up_refuses_a_taken_view_port_in_one_line(tmp_path):
    import socket
    import subprocess
    import sys

    from tests.procs import free_port

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        result = subprocess.run([sys.executable, "-m", "services.impctl", "up", "--port", str(free_port()), "--foxglove-port",
                                 str(busy), "--state-dir", str(tmp_path / "state")], capture_output=True, text=True,
                                cwd=ROOT, timeout=60)
    assert result.returncode == 1 and result.stderr.count("\n") == 1, result.stderr
    assert f"port {busy} on 127.0.0.1 is already in use (another Foxglove live view?)" in result.stderr
    assert "--no-foxglove" in result.stderr


def test_the_view_takes_the_robots_traffic_only_while_a_viewer_watches(tmp_path):
    """Over a real router: with no viewer the view's process is not subscribed (no sample reaches it); a viewer's
    subscription to one channel starts the feed, its disconnect ends it."""
    import asyncio
    import threading

    import websockets

    from common.bus import ZenohBus
    from common.config import BusConfig, StackConfig
    from services.foxglove.node import FoxgloveNode
    from tests.procs import Stack, free_port

    stack = Stack(tmp_path)
    stack.start("router")
    producer = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
    view_bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
    node = FoxgloveNode(view_bus, StackConfig(), port=free_port(), timeout_s=0.5)
    seen: list[str] = []
    logged = node.on_sample
    node.on_sample = lambda key, payload: (seen.append(key), logged(key, payload))
    node.start()
    put = producer.publisher("lab/iiwa/sim/truth")
    stop = threading.Event()

    def publish() -> None:
        while not stop.is_set():
            put(b'{"seq": 1}')
            stop.wait(0.002)

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()

    async def watch() -> int:
        async with websockets.connect(f"ws://127.0.0.1:{node.port}", subprotocols=["foxglove.sdk.v1"]) as ws:
            channel = None
            while channel is None:
                op = json.loads(await ws.recv())
                if op.get("op") == "advertise":
                    channel = next((c["id"] for c in op["channels"] if c["topic"] == "lab/iiwa/sim/truth"), None)
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channel}]}))
            data, deadline = 0, time.monotonic() + 2.0
            while time.monotonic() < deadline:
                try:
                    message = await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
                except TimeoutError:
                    break
                data += isinstance(message, bytes) and message[0] == 1
            assert node.fed
            return data

    try:
        time.sleep(1.0)
        assert not node.fed and seen == []  # nobody watches: nothing arrives
        received = asyncio.run(watch())
        assert received > 100 and len(seen) > 100  # 2 s at up to 500 samples/s, through the feed to the viewer
        deadline = time.monotonic() + 3.0
        while node.fed and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not node.fed  # the viewer left: the subscription is undeclared
        time.sleep(0.3)
        count = len(seen)
        time.sleep(0.5)
        assert len(seen) == count
    finally:
        stop.set()
        publisher.join(5)
        node.stop()
        for bus in (producer, view_bus):
            bus.close()
        stack.stop()
