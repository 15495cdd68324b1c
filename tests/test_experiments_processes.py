"""An experiment through the real processes: ``impctl up`` and the scenario service, on the realtime sim gateway
and through the FRI path against fri-mock; the report computed from the recordings alone, as in lockstep.

Realtime on a loaded machine can lose states and miss cycles: the bounds leave room for that (the clock table of
each session is checked against generous shares) but would still fail for a session that did not track, did not
run its length, or reported the wrong clock.
"""

from __future__ import annotations

import json

import pytest

from services.experiments import Options, get
from services.experiments.recording import load_session
from services.experiments.runner import run_experiment
from services.impctl import cli

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

STEPS_S = 3.0  # tracking --short: 3 s per session


def _session_checks(document: dict, period_ms: float) -> None:
    assert document["passed"], document["checks"]
    rows = {s["stiffness_n_m"]: s for s in document["sessions"]}
    assert set(rows) == {250.0, 1000.0}
    assert max(s["final_error_m"] for s in document["sessions"]) < 1e-3
    assert rows[250.0]["peak_error_m"] > rows[1000.0]["peak_error_m"] > 1e-3 and rows[250.0]["peak_error_m"] < 0.02
    for s in document["sessions"]:
        clock = s["clock"]
        expected = int(round(STEPS_S * 1000 / period_ms)) + 1  # the session's steps, both ends included
        assert clock["period_ms"] == pytest.approx(period_ms)
        assert clock["steps"] == expected
        assert 0.9 * expected <= clock["states"] <= expected  # a few states may be lost, never more than there were
        assert clock["held_steps"] <= 0.05 * expected
        assert s["duration_s"] == pytest.approx(STEPS_S, abs=0.01)
        # The 20 cm trapezoid's 1.4 s after the goal at 0.1 s, in robot time; on a running clock the settling into
        # tolerance may take longer, since the trajectory is no participant and its references reach the controller
        # later on a loaded machine (1.715 s seen in CI on one machine, 2.012 s on one twice as slow, with every cycle
        # fresh), but not a second longer.
        assert 1.3 < s["done_s"] < 2.5


def test_tracking_realtime_twice_through_the_processes_reports_mode_robot_and_the_spread(tmp_path):
    outcome = run_experiment(get("tracking"), tmp_path, Options(short=True), runs=2, mode="realtime", robot="sim")
    doc = outcome.document
    assert (doc["mode"], doc["robot"], doc["runs"]) == ("realtime", "sim", 2)
    _session_checks(doc, 1.0)
    for k in (1, 2):
        run = json.loads((outcome.directory / f"run{k}" / "metrics.json").read_text())
        assert (run["mode"], run["robot"]) == ("realtime", "sim")
        _session_checks(run, 1.0)
    spread = doc["spread"]
    assert {"worst_final_error_m", "K250-z1.final_error_m", "K1000-z1.peak_error_m"} <= set(spread)
    for s in spread.values():
        assert s["std"] >= 0.0
    # Where no cycle went without its fresh command, the realtime sim repeats itself (headers counted from each
    # session's origin); otherwise the runs differ, but little.
    peak = spread["K250-z1.peak_error_m"]
    if doc["commands_identical"]:
        assert all(s["std"] == 0.0 for s in spread.values())
    else:
        assert peak["std"] < 0.1 * peak["mean"]
    assert (doc["digests"][0] == doc["digests"][1]) is doc["commands_identical"]
    report = outcome.report.read_text()
    assert "Mode **realtime**, robot **sim**" in report and "| metric | mean | standard deviation |" in report
    data = load_session(outcome.files[0])
    assert data.config.gateway.mode == "realtime" and data.origin_seq > 0 and data.end_seq == data.origin_seq + 3000


def test_tracking_through_fri_mock_from_the_command_line(tmp_path, capsys):
    assert cli.main(["experiment", "run", "tracking", "--short", "--robot", "fri-mock", "--root", str(tmp_path),
                     "--no-progress", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert (doc["mode"], doc["robot"]) == ("realtime", "fri-mock")
    _session_checks(doc, 4.0)  # fri-mock.toml's send period: the script moved onto 4 ms steps
    data = load_session(next(p for p in (tmp_path / "tracking").rglob("*K1000-z1_000.mcap") if p.parent.name != "discarded"))
    assert data.config.gateway.backend == "fri" and data.config.fri_mock.send_period_ms == 4
    assert len(data.truth["seq"]) > 0 and data.truth["seq"][0] >= data.origin_seq  # fri-mock's truth on the gateway's steps
    assert "Mode **realtime**, robot **fri-mock**" in (tmp_path / "tracking").joinpath(
        next(p.parent.name for p in (tmp_path / "tracking").rglob("report.md")), "report.md").read_text()


def test_singularity_through_fri_mock_enters_holds_and_leaves(tmp_path):
    """Through fri-mock the robot's own joint damping slows the creep into the straight elbow: the session gives the
    way in more time there (APPROACH_S), and the experiment passes as it does in simulation."""
    from services.experiments.singularity import APPROACH_S

    sim, fri = (get("singularity").sessions(Options(short=True, robot=r))[0] for r in ("sim", "fri-mock"))
    assert fri.steps - sim.steps == int((APPROACH_S["fri-mock"] - APPROACH_S["sim"]) * 1000)
    outcome = run_experiment(get("singularity"), tmp_path, Options(short=True), robot="fri-mock")
    doc = outcome.document
    assert (doc["mode"], doc["robot"]) == ("realtime", "fri-mock")
    assert doc["passed"], doc["checks"]
    m = load_session(outcome.files[0])
    metrics = json.loads((outcome.directory / "metrics.json").read_text())["metrics"]
    assert metrics["singular_s"] > 2.0 and metrics["hold_tcp_peak_to_peak_m"] < 5e-3
    assert m.config.gateway.backend == "fri"


def test_computation_time_through_fri_mock_reports_the_reply_latency_not_the_period_as_compute(tmp_path):
    outcome = run_experiment(get("computation_time"), tmp_path, Options(short=True), robot="fri-mock")
    doc = outcome.document
    assert doc["passed"], doc["checks"]
    metrics = json.loads((outcome.directory / "metrics.json").read_text())["metrics"]
    assert metrics["gateway_mode"] == "realtime"
    # On the robot's 4 ms clock the states are a period apart on average (the recorder's arrival times come in bursts
    # on a loaded machine: a median of 3.49 ms was seen); the reply path's own time is below the period.
    assert metrics["cycle_ms"]["mean"] == pytest.approx(4.0, rel=0.15)
    latency = metrics["reply_latency_ms"]
    assert 0.0 < latency["median"] < 4.0 and latency["median"] <= latency["p99"]
    metrics_names = [c["metric"] for c in doc["checks"]]
    assert any(n.startswith("FRI reply latency") for n in metrics_names)
    assert not any("lockstep cycle" in n for n in metrics_names)


def test_rotational_compliance_through_fri_mock_gives_way_by_more_than_20_degrees(tmp_path):
    """The robot's own joint damping slows the rotation: through fri-mock each torque is held longer."""
    from services.experiments.compliance import FRI_MOCK_HOLD_FACTOR

    sim, fri = (get("rotational_compliance").sessions(Options(short=True, robot=r))[0] for r in ("sim", "fri-mock"))
    assert fri.steps - sim.steps == int(3.0 * (FRI_MOCK_HOLD_FACTOR - 1.0) * 1000)  # one 3 s torque in --short
    outcome = run_experiment(get("rotational_compliance"), tmp_path, Options(short=True), robot="fri-mock")
    assert outcome.document["passed"], outcome.document["checks"]
    metrics = json.loads((outcome.directory / "metrics.json").read_text())["metrics"]
    assert 20.0 < metrics["max_rotation_error_deg"] < 25.8  # 0.9 N m on 2 N m/rad: 25.8 deg when fully settled
    assert metrics["max_position_error_m"] < 2e-3
