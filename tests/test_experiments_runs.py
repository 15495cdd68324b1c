"""Every experiment's acceptance on its short version: recorded through the composed lockstep session, reported
from the recordings alone. Each assertion is a number of the run that could come out otherwise."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.experiments import Options, get
from services.experiments.runner import report_files, run_experiment

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

_RUNS: dict[str, dict] = {}


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("experiments")


def run(root: Path, name: str) -> dict:
    if name not in _RUNS:
        outcome = run_experiment(get(name), root, Options(short=True))
        _RUNS[name] = {"document": outcome.document, "files": outcome.files, "dir": outcome.directory}
    return _RUNS[name]


def checks(document: dict) -> dict[str, dict]:
    return {c["metric"]: c for c in document["checks"]}


def test_tracking_final_error_below_1_mm_and_peaks_falling_with_stiffness(root):
    r = run(root, "tracking")
    doc = r["document"]
    assert doc["passed"], doc["checks"]
    rows = {s["stiffness_n_m"]: s for s in doc["sessions"]}
    assert max(s["final_error_m"] for s in doc["sessions"]) < 1e-3
    assert rows[250.0]["peak_error_m"] > rows[1000.0]["peak_error_m"] > 1e-3
    assert rows[250.0]["peak_error_m"] < 0.02
    for name in ("report.md", "metrics.json", "position_error.png", "position_and_stiffness.png"):
        assert (r["dir"] / name).is_file()
    assert len(r["files"]) == 2 and all(f.suffix == ".mcap" and f.parent == r["dir"] for f in r["files"])
    index = (root / "report.md").read_text()
    assert "| [tracking](tracking/" in index and "final error, all gains" in index


def test_report_regenerates_the_same_metrics_from_the_files_alone(root, tmp_path):
    r = run(root, "tracking")
    again = report_files(get("tracking"), r["files"], tmp_path).document
    assert again["sessions"] == r["document"]["sessions"]
    assert again["checks"] == r["document"]["checks"]
    assert json.loads((tmp_path / "metrics.json").read_text())["passed"] is True


def test_tracking_with_joint_friction_leaves_a_stationary_error(root):
    doc = run(root, "tracking_friction")["document"]
    rows = {s["stiffness_n_m"]: s for s in doc["sessions"]}
    assert all(s["friction"] for s in doc["sessions"])
    frictionless = {s["stiffness_n_m"]: s for s in run(root, "tracking")["document"]["sessions"]}
    assert rows[250.0]["final_error_m"] > 5e-3 > 10 * frictionless[250.0]["final_error_m"]
    assert rows[250.0]["final_error_m"] > rows[1000.0]["final_error_m"]  # the error scales like 1/K


def test_sliding_estimate_within_5_percent_of_commanded_and_contact(root):
    doc = run(root, "sliding")["document"]
    assert doc["passed"], doc["checks"]
    for s in doc["sessions"]:
        assert s["force_estimated_n"] == pytest.approx(s["force_commanded_n"], rel=0.05)
        assert s["force_estimated_n"] == pytest.approx(s["force_contact_n"], rel=0.05)
        assert s["slide_speed_m_s"] == pytest.approx(0.05, rel=0.05)


def test_translational_compliance_gives_centimetres_and_keeps_the_rotation(root):
    doc = run(root, "translational_compliance")["document"]
    assert doc["passed"], doc["checks"]
    m = doc["metrics"]
    assert m["max_position_error_m"] > 0.02 and m["max_rotation_error_deg"] < 2.0 and m["worst_estimate_error"] < 0.05


def test_rotational_compliance_gives_degrees_and_keeps_the_position(root):
    doc = run(root, "rotational_compliance")["document"]
    assert doc["passed"], doc["checks"]
    m = doc["metrics"]
    assert m["max_rotation_error_deg"] > 20.0 and m["max_position_error_m"] < 2e-3 and m["worst_estimate_error"] < 0.05


def test_nullspace_moves_the_joints_not_the_tcp_and_returns_them(root):
    doc = run(root, "nullspace")["document"]
    assert doc["passed"], doc["checks"]
    m = doc["metrics"]
    assert m["joint_change_max_rad"] > 0.3 and m["tcp_error_max_m"] < 3e-3 and m["tcp_rotation_max_deg"] < 1.0
    assert m["joint_change_final_rad"] < 0.05


def test_singularity_is_entered_held_and_left_without_oscillation(root):
    doc = run(root, "singularity")["document"]
    assert doc["passed"], doc["checks"]
    s = doc["sessions"][0]
    assert s["singular_until_s"] - s["singular_from_s"] > 1.0
    assert s["unreliable_share_while_singular"] >= 0.95 and s["finite"] and s["torque_to_limit_max"] <= 1.0 + 1e-9
    assert s["true_external_max"] == 0.0  # nothing outside the robot: every spike of the estimate is its own


def test_out_of_reach_is_stable_and_the_estimate_explains_itself(root):
    doc = run(root, "out_of_reach")["document"]
    assert doc["passed"], doc["checks"]
    s = doc["sessions"][0]
    assert s["error_x_m"] > 0.1 and s["force_spring_x_n"] == pytest.approx(500.0 * s["error_x_m"])
    assert s["sigma_min"] < 0.05 and s["reliable_share"] < 0.5  # stretched: flagged, not trusted


def test_peg_is_inserted_after_contact_and_a_spiral_search(root):
    doc = run(root, "peg_in_hole")["document"]
    assert doc["passed"], doc["checks"]
    s = doc["sessions"][0]
    assert s["inserted"] and 0.0 < s["contact_s"] < 1.0 < s["inserted_s"]  # the search started at 1 s
    assert s["depth_final_m"] >= 0.015 and 0.0 < s["start_offset_m"] <= 0.01
    assert doc["metrics"]["peg"]["success_rate"] == 1.0
    assert 0.0 < s["search_lag_m"] < 0.3 * 5.0 / 300.0 + 0.002  # under the friction lag mu F / K, plus the dynamics


def test_peg_summary_judges_the_thesis_friction_and_the_remedy_and_explains_the_rough_box():
    from services.experiments import peg

    def row(group, scene, stiffness, offset_mm, inserted):
        return {"group": group, "scene": scene, "stiffness_xy_n_m": stiffness, "friction_contact": peg.SCENES[scene],
                "start_offset_m": offset_mm * 1e-3, "inserted": inserted, "inserted_s": 5.0 if inserted else None,
                "contact_s": 0.4, "search_lag_m": 0.009 if scene == "peg_rough" else 0.003, "search_reach_m": 0.0086}

    ms = ([row("peg", "peg", 300.0, 5.0, True)] * 20 + [row("peg_rough", "peg_rough", 300.0, 3.0, True)] * 12
          + [row("peg_rough", "peg_rough", 300.0, 9.5, False)] * 8 + [row("peg_rough_k1000", "peg_rough", 1000.0, 9.5, True)] * 19
          + [row("peg_rough_k1000", "peg_rough", 1000.0, 9.9, False)])
    summary = peg.summarise([], ms)
    verdicts = {c.metric: c.passed for c in summary.checks if c.metric.startswith("inserted")}
    assert verdicts == {"inserted, contact friction 0.3, 300 N/m": True, "inserted, contact friction 0.8, 300 N/m": None,
                        "inserted, contact friction 0.8, 1000 N/m": True}
    rough = summary.metrics["peg_rough"]
    assert rough["success_rate"] == 0.6 and rough["friction_lag_m"] == pytest.approx(0.8 * 5.0 / 300.0)
    assert rough["outer_ring_reach_m"] == pytest.approx((0.015 ** 2 - (0.8 * 5.0 / 300.0) ** 2) ** 0.5)
    assert any("60 %" in n and "9.5 mm from the start" in n for n in summary.notes), summary.notes
    ms[-2] = row("peg_rough_k1000", "peg_rough", 1000.0, 9.9, False)  # 18 of 20 with the remedy: not enough
    assert not next(c for c in peg.summarise([], ms).checks if c.metric.endswith("1000 N/m")).passed


def test_delay_shrinks_or_keeps_the_stable_stiffness(root):
    doc = run(root, "delay")["document"]
    assert doc["passed"], doc["checks"]
    by = {(s["delay_ms"], s["stiffness_n_m"]): s for s in doc["sessions"]}
    assert by[(0.0, 500.0)]["stable"] and by[(0.0, 500.0)]["overshoot"] < 0.5
    assert doc["metrics"]["largest_stable_stiffness_n_m"]["inertia"]["0"] >= 500.0


def test_repeated_lockstep_runs_give_identical_commands(root):
    outcome = run_experiment(get("computation_time"), root, Options(short=True), runs=2)
    doc = outcome.document
    assert doc["commands_identical"] is True and doc["runs"] == 2
    assert doc["digests"][0] == doc["digests"][1] and len(doc["digests"][0][0]) == 64
    assert (outcome.directory / "run1").is_dir() and (outcome.directory / "run2").is_dir()
    assert "Repeatability" in outcome.report.read_text()
    law = doc["sessions"][0]["law_ms"]
    assert 0.0 < law["median"] <= law["p99"] <= law["max"]
