"""A restarted gateway (its step count back at 0): the controller and trajectory start again, bumpless."""

from __future__ import annotations

import msgspec
import numpy as np

from common.bus import LocalBus
from common.codec import decode, encode
from common.keys import Keys
from common.messages import ControllerStatus, Event, JointTorqueCommand, Pose, TrajectoryGoal
from services.controller.node import ControllerNode
from services.gateway.sim_core import SimRobot
from services.trajectory.node import TrajectoryNode
from tests.loop import make_config

KEYS = Keys()


def test_controller_and_trajectory_start_again_after_the_clock_restarts():
    config = make_config()
    bus = LocalBus()
    controller = ControllerNode(bus, config)
    trajectory = TrajectoryNode(bus, config, pin_model=controller.core.law.model)
    commands: list[JointTorqueCommand] = []
    statuses: list[ControllerStatus] = []
    events: list[Event] = []
    bus.subscribe(KEYS.command, lambda k, p: commands.append(decode(p, JointTorqueCommand)))
    bus.subscribe(KEYS.controller_status, lambda k, p: statuses.append(decode(p, ControllerStatus)))
    bus.subscribe(KEYS.events, lambda k, p: events.append(decode(p, Event)))

    def run(sim: SimRobot, steps: int) -> None:
        for _ in range(steps):
            before = len(commands)
            bus.put(KEYS.state, encode(sim.state()))
            assert len(commands) == before + 1, "every state is answered"
            sim.step(np.asarray(commands[-1].tau_nm))

    first = SimRobot(config.gateway, config.tool)
    run(first, 300)
    goal = TrajectoryGoal(goal_id="long", frame="relative_base", pose=Pose([0.0, 0.2, 0.0], [1.0, 0.0, 0.0, 0.0]))
    (_, reply, ok), = bus.get(KEYS.trajectory_goal, payload=encode(goal))
    assert ok, reply
    run(first, 400)  # moving

    # A new gateway, its clock at 0, the arm elsewhere (a different start posture).
    q0 = list(config.gateway.initial_q_rad)
    q0[0] += 0.3
    second = SimRobot(msgspec.structs.replace(config.gateway, initial_q_rad=q0), config.tool)
    moved_start = np.array(second.state().pose_tool_base.position_m)
    run(second, 300)
    assert commands[-300].seq == 0 and commands[-1].seq == 299
    codes = [e.code for e in events]
    assert "clock_restarted" in codes and "preempted" in codes
    # Bumpless: the reference restarted at the new measured pose, so the error and the torque stay small.
    after = statuses[-300:]
    assert max(np.linalg.norm(s.pose_error[:3]) for s in after) < 1e-3
    assert max(np.abs(c.tau_nm).max() for c in commands[-300:]) < 1.0
    # The arm stays where the new gateway started it (the old goal is void), and the trajectory is idle.
    assert np.linalg.norm(np.array(second.state().pose_tool_base.position_m) - moved_start) < 1e-3
    assert not trajectory.core.busy
