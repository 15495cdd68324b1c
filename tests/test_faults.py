"""Faults survived under ``impctl up``: the router and the recorder SIGKILLed and brought back by their restart
policies (bench/bench_faults.py runs the same scenarios and prints the figures).

Lockstep in the default layout: every service reconnects, the session resumes, the killed recording is
recoverable and the restarted recorder continues the session in its next part. Realtime, secured (every sample
through the router, at 250 Hz): the gateway holds while the router is gone, the recorder marks the gap with
``recording_gap`` and loses nothing after it, and control resumes without a torque step beyond the rate limit.
"""

from __future__ import annotations

import pytest

from bench.bench_faults import SERVICES, router_and_recorder_kill

RECONNECT_BOUND_S = 20.0
"""Every service's liveliness token is back this soon after the router listens again (figures: bench_faults)."""


def _check_common(r: dict) -> None:
    assert r["router_restart_s"] < 5.0  # unless-stopped, first back-off 0.5 s
    assert all(r["reconnect_s"][s] is not None and r["reconnect_s"][s] < RECONNECT_BOUND_S for s in SERVICES), r
    assert r["resumed"] and r["resumed_after_recorder"], r
    assert r["recorder_back_s"] is not None and r["recorder_back_s"] < 60.0
    assert r["up_exit_code"] == 0
    parts = r["recording"]["parts"]
    # The killed recorder's file is recoverable; the restarted one wrote the next part of the same session.
    assert [p["part"] for p in parts] == ["0", "1"], parts
    assert parts[0]["session_id"] == parts[1]["session_id"]
    assert parts[0]["recovered"] and parts[0]["states"] > 100 and not parts[1]["recovered"] and parts[1]["states"] > 50
    for p in parts:
        assert p["lost_after_last_gap"] == 0, p  # nothing lost after a gap
        assert (p["gap_events"] > 0) == (p["state_jumps"] > 0), p  # every gap is marked, and only gaps
    assert int(parts[1]["summary_gaps"]) >= parts[1]["state_jumps"]  # the summary counts them (every key)
    torque = r["torque_steps_nm"]
    assert torque["max_overlay"] > 0.5  # the wrench is held: a torque step would show
    assert torque["controlled"] <= r["rate_limit_step_nm"] + 1e-9, torque


@pytest.mark.slow
def test_router_and_recorder_killed_in_lockstep(tmp_path):
    r = router_and_recorder_kill(tmp_path, "lockstep")
    _check_common(r)
    # Peers keep their direct links while the router is gone: the recording has no gap at all.
    assert all(p["state_jumps"] == 0 for p in r["recording"]["parts"]), r["recording"]


@pytest.mark.slow
def test_router_killed_in_realtime_with_every_sample_through_it(tmp_path):
    r = router_and_recorder_kill(tmp_path, "realtime")
    _check_common(r)
    parts = r["recording"]["parts"]
    assert parts[0]["state_jumps"] >= 1 and parts[0]["gap_events"] >= 1, parts[0]  # the outage, marked
    assert r["holding_seen_after_outage"]  # the gateway held the arm while no command could arrive
    torque = r["torque_steps_nm"]
    assert torque["resumes"] >= 1 and torque["resume"] <= r["rate_limit_step_nm"] + 1e-9, torque


def test_control_resumes_after_a_hold_within_the_rate_limit():
    """The controller's side of a resume: after the gateway held (its own torque, no commands arriving for 0.6 s),
    the command moves at most the rate limit per sample from the torque the gateway really applied."""
    import numpy as np

    from common.messages import Pose, PoseReference
    from tests.loop import Loop, make_config

    rate_hz = 250.0
    # A low rate limit (0.2 N m per sample), so the spring torque on resume is many steps of it.
    loop = Loop(make_config(gateway={"mode": "realtime", "control_rate_hz": rate_hz},
                            controller={"torque_rate_limit_nm_s": 50.0}))
    loop.run(50)
    # A reference 5 cm away: the spring pulls hard when the link breaks, and still when it comes back.
    position = (loop.tcp_position + [0.0, 0.05, 0.0]).tolist()
    loop.submit(PoseReference(pose_base=Pose(position, loop.tcp_quat.tolist())))
    applied, command = [], np.zeros(7)
    for k in range(400):
        holding = 100 <= k < 250  # the gateway applies no overlay; the controller sees no state (as over a lost link)
        state = loop.sim.state(mode="realtime", holding=holding)
        if not holding or k == 249:  # the last held state is the first the controller gets back: its command ends the hold
            command = np.asarray(loop.controller.step(state).command.tau_nm)
            loop.sim.step(command)
        else:
            loop.sim.step(np.zeros(7))
        applied.append(np.asarray(loop.sim.state().tau_commanded_nm))
    applied = np.array(applied)
    steps = np.abs(np.diff(applied, axis=0)).max(axis=1)
    rate_step = loop.config.controller.torque_rate_limit_nm_s / rate_hz
    assert np.abs(applied[99]).max() > 2 * rate_step  # a real overlay torque when the link broke
    assert steps[249:].max() <= rate_step + 1e-9, (steps[249:].max(), rate_step)
    assert np.abs(applied[-1]).max() > 2 * rate_step  # and control is back
