"""The Python client (``impedance_stack``) driving the real processes of a stack: states, confirmed gains with
the controller's warnings and rejections, goals and overlays, a perturbation, the FT estimate and recording."""

from __future__ import annotations

import time

import numpy as np
import pytest

import impedance_stack as imp
from common.messages import ControllerConfig, ControllerStatus, FtWrench, RobotState
from services.playback.source import open_recording
from tests.procs import Stack, free_port


def test_connect_to_nothing_and_a_missing_config_file_are_one_line_errors(tmp_path):
    with pytest.raises(imp.Unreachable, match="connection refused"):
        imp.connect(f"tcp/127.0.0.1:{free_port()}")
    with pytest.raises(imp.Unreachable, match="no such file"):
        imp.connect(f"tcp/127.0.0.1:{free_port()}", zenoh_config=tmp_path / "absent.json5")


def _wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"{what} within {timeout_s} s")


@pytest.mark.slow
def test_a_script_drives_the_stack_through_the_client(tmp_path):
    stack = Stack(tmp_path, {"gateway": {"mode": "lockstep"}})
    out = tmp_path / "recordings"
    try:
        stack.start("router")
        for service in ("gateway", "controller", "trajectory", "ft_estimator"):
            stack.start(service)
        stack.start("recorder", "--out", str(out), "--paused", "--session-id", "api")
        with imp.connect(stack.endpoint, robot="iiwa", timeout_s=5.0) as robot:
            _wait(lambda: {"gateway", "controller", "trajectory", "ft_estimator", "recorder"} <= set(robot.alive()), 40,
                  "every service alive")
            state = robot.state(timeout_s=20)
            assert isinstance(state, RobotState) and len(state.q_rad) == 7

            # Every state in order: the reliable state key loses none.
            seqs = [s.seq for s in robot.states(count=50)]
            assert np.all(np.diff(seqs) == 1), seqs

            # Gains: accepted, saturated with the controller's warning, or rejected whole.
            # An accepted update takes effect at the controller's next step (under load, after the reply).
            assert robot.set_stiffness(translational=800) == []
            _wait(lambda: robot.config().stiffness_translational_n_m == [800.0] * 3, 10, "the config in force")
            status = _wait(lambda: (s := robot.controller_status()) and abs(s.stiffness_effective[0] - 800) < 8 and s, 20,
                           "the effective stiffness reaching 800 N/m")
            assert isinstance(status, ControllerStatus)
            warnings = robot.set_stiffness(translational=[9000, 800, 800])
            assert any("saturated to 5000 N/m" in w for w in warnings), warnings
            _wait(lambda: robot.config().stiffness_translational_n_m == [5000.0, 800.0, 800.0], 10, "the saturated config")
            with pytest.raises(imp.Rejected, match="minimum") as rejected:
                robot.set_stiffness(translational=-5)
            assert "minimum" in rejected.value.reason
            assert robot.config().stiffness_translational_n_m == [5000.0, 800.0, 800.0]  # nothing changed
            # configure(wait=True) is back only once the update is in force and the filtered stiffness reached it.
            assert robot.configure(stiffness_rotational_nm_rad=[80.0] * 3, stiffness_nullspace_nm_rad=12.0,
                                   wait=True) == []
            status = robot.controller_status()
            assert all(abs(k - 80.0) <= 0.8 for k in status.stiffness_effective[3:]), status.stiffness_effective
            assert abs(status.stiffness_nullspace_effective - 12.0) <= 0.12
            warnings = robot.configure(stiffness_translational_n_m=[9000.0, 700.0, 700.0], wait=True)
            assert any("saturated to 5000 N/m" in w for w in warnings), warnings  # and it waited for 5000, not 9000
            assert abs(robot.controller_status().stiffness_effective[0] - 5000.0) <= 50.0
            update = ControllerConfig(stiffness_translational_n_m=[300.0] * 3)
            robot.configure(update)
            with pytest.raises(imp.NotSettled, match="did not settle|did not take") as unsettled:
                robot.wait_gains(1e-6, timeout_s=0.05, update=update)  # 50 ms: far from 1e-6 of the step
            assert "stiffness" in str(unsettled.value)
            assert robot.set_stiffness(translational=500, wait=True) == []
            assert abs(robot.controller_status().stiffness_effective[1] - 500.0) <= 5.0

            # A goal along a trajectory, waited for: done, and the TCP is where it was sent.
            start = robot.state().pose_tool_base.position_m
            reply = robot.goto([0.0, 0.04, 0.0], relative=True, goal_id="api1")
            assert reply.id == "api1" and reply.status.state == "done" and reply.status.error_position_m < 0.01
            end = _wait(lambda: (p := robot.state().pose_tool_base.position_m) and abs(p[1] - start[1] - 0.04) < 3e-3 and p,
                        20, "the TCP reaching the goal")
            assert end[0] == pytest.approx(start[0], abs=3e-3)
            with pytest.raises(imp.Rejected, match="workspace sphere"):
                robot.goto([2.0, 0.0, 0.4], wait=False)

            spiral = robot.spiral(0.005, 0.002, overlay_id="s1")
            assert spiral.id == "s1"
            assert robot.cancel(overlays=True, motion=False)["accepted"] is True
            with pytest.raises(imp.Rejected, match="exceeds its maximum 0.2 m"):
                robot.spiral(0.5, 0.002)

            # The simulated robot: a push above the bounds is saturated, and the estimator sees it.
            warnings = robot.perturb([500.0, 0.0, 0.0], duration_s=0.05)
            assert any("saturated to 200 N" in w for w in warnings), warnings
            wrench = robot.wrench_estimate()
            assert isinstance(wrench, FtWrench) and len(wrench.wrench_tool_base) == 6

            # Recording through the recorder service.
            started = robot.start_recording()
            assert started["recording"] is True
            robot.goto([0.0, -0.02, 0.0], relative=True)
            stopped = robot.stop_recording()
        assert stopped["recording"] is False and stopped["paths"]
        with open_recording(stopped["paths"][-1]) as recording:
            states = [c for c in recording.channels.values() if c.relative_key == "robot/state"]
            assert states and recording.channel_counts[states[0].id] > 100
    finally:
        stack.stop()
