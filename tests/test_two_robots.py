"""Two simulated arms under different robot names on one router and one recorder: no crosstalk."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from common.bus import ZenohBus
from common.codec import decode, encode
from common.config import BusConfig
from common.keys import Keys
from common.messages import ControllerConfig, Pose, RobotState, TrajectoryGoal
from tests.procs import Stack

LEFT, RIGHT = Keys("lab", "left"), Keys("lab", "right")


@pytest.mark.slow
def test_commands_to_one_robot_never_move_the_other(tmp_path):
    stack = Stack(tmp_path, {"gateway": {"mode": "realtime", "control_rate_hz": 250.0}})
    bus = None
    try:
        stack.start("router")
        stack.start("recorder", "--key", "lab/**", "--prefix", "lab", "--out", str(tmp_path / "rec"))
        for keys in (LEFT, RIGHT):
            for service in ("gateway", "controller", "trajectory"):
                stack.start(service, "--robot", keys.robot, name=f"{service}-{keys.robot}")
        bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        latest: dict[str, RobotState] = {}
        for keys in (LEFT, RIGHT):
            bus.subscribe(keys.state, lambda k, p, r=keys.robot: latest.__setitem__(r, decode(p, RobotState)))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (len(bus.alive("lab/*/@alive/*")) >= 7 and len(latest) == 2):
            time.sleep(0.2)
        assert len(bus.alive("lab/*/@alive/*")) == 7, bus.alive("lab/*/@alive/*")
        time.sleep(1.0)
        start = {r: np.array(s.pose_tool_base.position_m) for r, s in latest.items()}

        # Left: softer, then a 5 cm goal. Right: nothing.
        softer = ControllerConfig(stiffness_translational_n_m=[300.0] * 3)
        (_, reply, ok), = bus.get(LEFT.controller_config, payload=encode(softer))
        assert ok, reply
        goal = TrajectoryGoal(goal_id="left-only", frame="relative_base", pose=Pose([0.0, 0.05, 0.0], [1.0, 0.0, 0.0, 0.0]))
        (_, reply, ok), = bus.get(LEFT.trajectory_goal, payload=encode(goal))
        assert ok, reply
        def moved() -> dict[str, float]:
            return {r: float(np.linalg.norm(np.array(latest[r].pose_tool_base.position_m) - start[r])) for r in latest}

        # Until the left arm has settled at the goal (within 5 mm for a second): a loaded machine may hold it for a
        # while (the gateway's watchdog) and delay the goal, which must still end there.
        time.sleep(json.loads(reply)["duration_s"])
        deadline, settled_since = time.monotonic() + 30, None
        while time.monotonic() < deadline:
            near = abs(moved()["left"] - 0.05) < 0.005
            settled_since = (settled_since or time.monotonic()) if near else None
            if settled_since is not None and time.monotonic() - settled_since >= 1.0:
                break
            time.sleep(0.1)
        left = latest["left"]
        assert moved()["left"] == pytest.approx(0.05, abs=0.005), (left.cycles_fresh, left.cycles_late, left.cycles_missed)
        assert moved()["right"] < 1e-4
        right_config = json.loads(bus.get(RIGHT.controller_config)[0][1])
        left_config = json.loads(bus.get(LEFT.controller_config)[0][1])
        assert right_config["stiffness_translational_n_m"] == [500.0] * 3
        assert left_config["stiffness_translational_n_m"] == [300.0] * 3
    finally:
        if bus is not None:
            bus.close()
        # The recorder writes what it still holds before it finishes the file: on a loaded machine it runs seconds
        # behind eight processes, so it gets longer than the default 5 s before it would be killed.
        stack.stop(timeout_s=60.0)

    # One recording holds both arms, each on its own keys.
    files = sorted((tmp_path / "rec").glob("*.mcap"))
    assert len(files) == 1, stack.log("recorder")[-1500:]
    with open(files[0], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.id: c.topic for c in summary.channels.values()}
        counts = {topics[cid]: n for cid, n in summary.statistics.channel_message_counts.items()}
    for robot in ("left", "right"):
        assert counts[f"lab/{robot}/robot/state"] > 200 and counts[f"lab/{robot}/robot/command"] > 200
    # The left trajectory streamed its references on the left keys only.
    assert counts["lab/left/controller/reference"] > 50 and "lab/right/controller/reference" not in counts
