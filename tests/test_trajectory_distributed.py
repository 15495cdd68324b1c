"""The trajectory generator as its own process over a real zenoh router, against the in-process session."""

import json
import time

import pytest

from common.bus import ZenohBus
from common.codec import decode, encode
from common.config import BusConfig
from common.keys import Keys
from common.messages import Pose, TrajectoryGoal, TrajectoryStatus
from services.composed import ComposedStack
from services.scenario.core import load_script
from tests.loop import make_config
from tests.procs import Stack

KEYS = Keys()
SCRIPT = """
[[step]]
at_seq = 50
key = "trajectory/goal"
payload = { goal_id = "a", frame = "relative_base", pose = { position_m = [0.0, 0.1, 0.0], quat_wxyz = [1.0, 0.0, 0.0, 0.0] } }
[[step]]
at_seq = 500
key = "trajectory/goal"
[step.payload]
goal_id = "b"
frame = "relative_tool"
profile = "jerk"
pose = { position_m = [0.02, 0.0, 0.03], quat_wxyz = [0.995, 0.0, 0.0, 0.0998] }
[[step]]
at_seq = 1000
key = "trajectory/overlay"
payload = { kind = "circle", radius_m = 0.005, speed_m_s = 0.02, turns = 1.0, fade_s = 0.2 }
"""
STEPS = 3600
PARTICIPANTS = ["scenario", "trajectory"]


@pytest.mark.slow
def test_trajectory_process_session_matches_the_in_process_one(tmp_path):
    """Goals replanned mid-motion and an overlay, across four processes: the same commands, byte for byte."""
    config = make_config(gateway={"lockstep_participants": PARTICIPANTS})
    composed = ComposedStack(config, load_script(text=SCRIPT), raw=True, record=("robot/command", "trajectory/status"))
    composed.run_lockstep(STEPS)
    expected = composed.recorder.messages["robot/command"][: STEPS + 1]
    states = [decode(s, TrajectoryStatus) for s in composed.recorder.messages["trajectory/status"]]
    assert {s.goal_id for s in states if s.state == "done"} == {"b"}  # "a" was replaced while moving
    composed.close()

    script_path = tmp_path / "script.toml"
    script_path.write_text(SCRIPT)
    stack = Stack(tmp_path, {"gateway": {"lockstep_participants": PARTICIPANTS}})
    bus = None
    try:
        stack.start("router")
        bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        commands: list[bytes] = []
        bus.subscribe(KEYS.command, lambda k, p: commands.append(p))
        for service in ("controller", "trajectory"):
            stack.start(service)
        stack.start("scenario", "--script", str(script_path))
        deadline = time.monotonic() + 30
        while len(bus.alive(KEYS.alive_all)) < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)  # let every declaration reach every peer before the clock starts
        stack.start("gateway")
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not (commands and json.loads(commands[-1])["seq"] >= STEPS):
            time.sleep(0.1)
        got: dict[int, bytes] = {}
        for payload in commands:
            got.setdefault(json.loads(payload)["seq"], payload)
    finally:
        if bus is not None:
            bus.close()
        stack.stop()
    assert [got.get(seq) for seq in range(STEPS + 1)] == expected, stack.log("trajectory")[-2000:]


@pytest.mark.slow
def test_goal_from_a_zenoh_client_in_realtime(tmp_path):
    """Realtime clock, the trajectory not a participant: a goal by get, followed on the status key to done.

    At 250 Hz: three processes and a router answering each state within its period at 1 kHz is a benchmark
    (bench/bench_stack.py), not what this test is about; on a loaded 2-core machine with a busy hypervisor the
    controller's commands arrived more than a period late at 1 kHz and the gateway held the arm."""
    stack = Stack(tmp_path, {"gateway": {"mode": "realtime", "control_rate_hz": 250.0}})
    bus = None
    try:
        stack.start("router")
        for service in ("gateway", "controller", "trajectory"):
            stack.start(service)
        bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        statuses: list[TrajectoryStatus] = []
        bus.subscribe(KEYS.trajectory_status, lambda k, p: statuses.append(decode(p, TrajectoryStatus)))
        deadline = time.monotonic() + 30
        while len(bus.alive(KEYS.alive_all)) < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        goal = TrajectoryGoal(goal_id="rt", frame="relative_base", pose=Pose([0.0, -0.1, 0.05], [1.0, 0.0, 0.0, 0.0]))
        (_, reply, ok), = bus.get(KEYS.trajectory_goal, payload=encode(goal), timeout_s=5.0)
        assert ok, reply
        planned = json.loads(reply)["duration_s"]
        assert planned == pytest.approx(0.1118 / 0.2 + 0.2 / 0.5, rel=1e-3)  # |d| / v_max + v_max / a_max
        deadline = time.monotonic() + planned * 3 + 10
        while time.monotonic() < deadline and not any(s.goal_id == "rt" and s.state == "done" for s in statuses):
            time.sleep(0.1)
        done = [s for s in statuses if s.goal_id == "rt" and s.state == "done"]
        assert done, [s.state for s in statuses[-5:]]
        assert done[0].error_position_m < 0.01 and done[0].time_elapsed_s >= planned
        current = json.loads(bus.get(KEYS.key("trajectory", "config"))[0][1])
        assert current["v_max_m_s"] == 0.2
    finally:
        if bus is not None:
            bus.close()
        stack.stop()
