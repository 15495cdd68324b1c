"""Playback on recordings of composed sessions: info, the fast reader, replay onto the in-process bus, re-run of
every service core and diff with its tolerances, report and plot. Files are read back with the mcap reader."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from common.bus import LocalBus
from common.config import StackConfig
from services.composed import record_composed_session
from services.impctl import cli
from services.playback.replay import Replayer, ReplayOptions, output_key
from services.playback.rerun import rerun
from services.playback.source import open_recording
from services.scenario.core import load_script

SCRIPT = """
[[step]]
at_seq = 100
key = "controller/config"
payload = { stiffness_translational_n_m = [800.0, 300.0, 800.0], damping_factor_rotational = [0.8, 0.8, 0.8] }
[[step]]
at_seq = 250
key = "trajectory/goal"
payload = { pose = { position_m = [0.0, 0.04, 0.02], quat_wxyz = [1.0, 0.0, 0.0, 0.0] }, frame = "relative_base" }
[[step]]
at_seq = 900
key = "sim/perturb"
payload = { wrench = [0.0, 8.0, -3.0, 0.0, 0.0, 0.5], duration_s = 0.3 }
[[step]]
at_seq = 1300
key = "controller/wrench"
payload = { wrench = [0.0, 0.0, 4.0, 0.0, 0.0, 0.0], frame = "tool" }
"""
STEPS = 1600
PARTICIPANTS = ["scenario", "trajectory", "ft_estimator"]


def _read(path: Path, topic: str) -> list[bytes]:
    with Path(path).open("rb") as f:
        return [m.data for _, c, m in make_reader(f).iter_messages(topics=[topic], log_time_order=False)]


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    config = msgspec.convert({"gateway": {"lockstep_participants": PARTICIPANTS}}, StackConfig)
    (path,) = record_composed_session(config, STEPS, tmp_path_factory.mktemp("play"), script=load_script(text=SCRIPT),
                                      services=("trajectory", "ft_estimator"), session_id="play")
    return path


def test_the_fast_reader_gives_the_mcap_readers_messages(session):
    with open_recording(session) as rec:
        library = [(c.id, m.log_time, m.publish_time, m.data) for c, m in rec.messages()]
        fast = list(rec.raw_messages())
        ids = [c.id for c in rec.channels.values() if c.relative_key == "robot/command"]
        assert [m[3] for m in rec.raw_messages(ids)] == _read(session, "lab/iiwa/robot/command")
    assert fast == library and len(fast) == rec.message_count


def test_info_reports_counts_rates_and_gaps_from_the_summary_and_from_a_scan(session, capsys):
    assert cli.main(["--json", "info", str(session)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert cli.main(["--json", "info", str(session), "--scan"]) == 0
    scanned = json.loads(capsys.readouterr().out)
    with session.open("rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert info["messages"] == stats.message_count
    by_key = {(k["key"], k["via"]): k for k in info["keys"]}
    for key in ("robot/state", "robot/command", "controller/status", "ft/wrench"):
        assert by_key[(key, "put")]["messages"] == STEPS + 1
        assert (by_key[(key, "put")]["first_seq"], by_key[(key, "put")]["last_seq"]) == (0, STEPS)
        assert by_key[(key, "put")]["gaps"] == 0
    assert by_key[("clock/ack", "put")]["messages"] == 3 * (STEPS + 1)  # three participants
    assert by_key[("trajectory/goal", "query")]["messages"] == 1
    assert [(k["key"], k["messages"], k["gaps"]) for k in scanned["keys"]] == [(k["key"], k["messages"], k["gaps"])
                                                                             for k in info["keys"]]
    state = next(k for k in scanned["keys"] if k["key"] == "robot/state")
    assert state["rate_hz"] == pytest.approx(STEPS / info["duration_s"], rel=0.05)
    assert cli.main(["info", str(session)]) == 0
    assert "robot/state" in capsys.readouterr().out


@pytest.mark.parametrize("service", ["controller", "trajectory", "ft_estimator"])
def test_rerun_of_each_service_reproduces_its_recorded_outputs_exactly(session, tmp_path, capsys, service):
    out = tmp_path / f"{service}.mcap"
    assert cli.main(["--json", "rerun", str(session), "--service", service, "-o", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["outputs_new"] == result["outputs_recorded"] > STEPS
    report = tmp_path / "report.json"
    assert cli.main(["diff", str(session), str(out), "--report", str(report)]) == 0
    data = json.loads(report.read_text())
    assert data["equal"] and data["totals"]["fields_diverged"] == 0 and not data["worst"]
    outputs = {"controller": "robot/command", "trajectory": "trajectory/status", "ft_estimator": "ft/wrench"}[service]
    assert _read(out, f"lab/iiwa/{outputs}") == _read(session, f"lab/iiwa/{outputs}")  # byte for byte
    if service == "trajectory":  # the goal really ran: the generator wrote references every step for a while
        refs = [json.loads(p) for p in _read(out, "lab/iiwa/controller/reference") if b'"source":"trajectory"' in p]
        assert len(refs) > 300


@pytest.fixture(scope="module")
def changed(session, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("changed") / "stiffer.mcap"
    rerun(session, "controller", out, overrides=["controller.stiffness_nullspace_nm_rad=25.0"])
    return out


def _tau(path: Path) -> dict[int, np.ndarray]:
    return {json.loads(p)["seq"]: np.asarray(json.loads(p)["tau_nm"]) for p in _read(path, "lab/iiwa/robot/command")}


def test_a_changed_gain_fails_the_diff_and_names_the_first_divergent_seq_and_fields(session, changed, tmp_path):
    a, b = _tau(session), _tau(changed)
    first = min(seq for seq in a if not np.array_equal(a[seq], b[seq]))
    fields = sorted(f"tau_nm[{j}]" for j in range(7) if a[first][j] != b[first][j])
    report, plot = tmp_path / "r.json", tmp_path / "r.png"
    code = cli.main(["diff", str(session), str(changed), "--keys", "robot/command", "--report", str(report),
                     "--plot", str(plot)])
    assert code == 1
    data = json.loads(report.read_text())
    assert data["first_divergence"] == {"key": "robot/command", "seq": first, "fields": fields}
    entry = data["keys"]["robot/command"]
    worst = max(float(np.max(np.abs(a[s] - b[s]))) for s in a)
    assert max(f["max_abs"] for f in entry["fields"].values()) == worst
    assert entry["fields"][fields[0]]["first_divergent_seq"] == first
    assert entry["matched"] == STEPS + 1 and entry["unmatched_a"] == entry["unmatched_b"] == 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and plot.stat().st_size > 20_000


def test_diff_exit_code_follows_the_tolerances(session, changed, tmp_path, capsys):
    a, b = _tau(session), _tau(changed)
    worst = max(float(np.max(np.abs(a[s] - b[s]))) for s in a)
    args = ["diff", str(session), str(changed), "--keys", "robot/command"]
    assert cli.main([*args, "--tol", f"robot/command.tau_nm[*]={worst * 1.001!r}"]) == 0
    assert cli.main([*args, "--tol", f"robot/command.tau_nm[*]={worst * 0.999!r}"]) == 1
    assert cli.main([*args, "--abs", repr(worst * 1.001)]) == 0
    # The last matching rule wins: a general loose rule, then a tight one for joint 1 only.
    assert cli.main([*args, "--tol", "*=1e3", "--tol", "*.tau_nm[1]=0"]) == 1
    assert cli.main([*args, "--ignore", "*.tau_nm[*]"]) == 0
    tolerances = tmp_path / "tol.toml"
    tolerances.write_text(f'[[tolerance]]\nfield = "*.tau_nm[*]"\nabs = {worst * 1.001!r}\n')
    assert cli.main([*args, "--tolerances", str(tolerances)]) == 0
    capsys.readouterr()
    # Relative tolerance: within when |a - b| <= rel * max(|a|, |b|) everywhere.
    rel = max(float(np.max(np.abs(a[s] - b[s]) / np.maximum(np.maximum(np.abs(a[s]), np.abs(b[s])), 1e-300)))
              for s in a if not np.array_equal(a[s], b[s]))
    assert cli.main([*args, "--rel", repr(rel * 1.001)]) == 0
    assert cli.main([*args, "--rel", repr(rel * 0.999)]) == 1
    assert cli.main(["diff", str(session), str(changed), "--allow-missing-keys"]) == 1  # status differs as well
    assert "first divergence: " in capsys.readouterr().out


def test_diff_reports_keys_in_one_file_only_and_unmatched_messages(session, tmp_path):
    from mcap.writer import Writer

    short = tmp_path / "short.mcap"
    with open_recording(session) as rec, short.open("wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("session", rec.session)
        ids = {}
        for channel, message in rec.messages():
            if channel.relative_key == "sim/truth":
                continue  # a key left out
            if channel.relative_key == "robot/state" and json.loads(message.data)["seq"] in (10, 11, 500):
                continue  # three messages dropped
            if channel.id not in ids:
                sid = w.register_schema(channel.schema_name, channel.schema_encoding, channel.schema_data) \
                    if channel.schema_name else 0
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid, channel.metadata)
            w.add_message(ids[channel.id], message.log_time, message.data, message.publish_time)
        w.finish()
    out = tmp_path / "r.json"
    assert cli.main(["diff", str(session), str(short), "--report", str(out)]) == 1
    data = json.loads(out.read_text())
    assert data["keys_only_in_a"] == ["sim/truth"] and data["keys_only_in_b"] == []
    state = data["keys"]["robot/state"]
    assert state["unmatched_a"] == 3 and state["unmatched_a_seqs"] == [10, 11, 500] and state["unmatched_b"] == 0
    assert state["dropped_a"]["missing"] == 0 and state["dropped_b"] == {"missing": 3, "gaps": 2}
    assert cli.main(["diff", str(session), str(short), "--allow-missing-keys", "--allow-unmatched"]) == 0


class Collector:
    def __init__(self, bus: LocalBus, expr: str) -> None:
        self.items: list[tuple[str, bytes, float]] = []
        self._lock = threading.Lock()
        bus.subscribe(expr, self._on)

    def _on(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.items.append((key, payload, time.perf_counter()))


def test_replay_sends_every_selected_message_once_in_order_on_the_remapped_keys(session):
    bus = LocalBus()
    got = Collector(bus, "**")
    with open_recording(session) as rec:
        expected = [(c.topic, m.data) for c, m in rec.messages() if not c.derived]
        replayer = Replayer(rec, bus, ReplayOptions(rate=0.0, remap=[("lab/iiwa", "lab/shadow")], prefix="replay"))
        result = replayer.run()
    assert result.sent == len(expected) and result.loops_done == 1
    assert [(k, p) for k, p, _ in got.items] == [("replay/lab/shadow" + t[len("lab/iiwa"):], p) for t, p in expected]
    assert output_key("lab/iiwa/robot/state", [("lab/iiwa", "x/y")], "") == "x/y/robot/state"
    assert output_key("lab/iiwa2/robot/state", [("lab/iiwa", "x/y")], "") == "lab/iiwa2/robot/state"  # chunk-aligned


def test_replay_window_filters_and_loops(session):
    bus = LocalBus()
    got = Collector(bus, "**")
    with open_recording(session) as rec:
        span = rec.duration_s
        t0 = rec.start_ns
        expected = [m.data for c, m in rec.messages() if c.relative_key == "robot/command"
                    and t0 + 0.2 * span * 1e9 <= m.log_time < t0 + 0.6 * span * 1e9]
        options = ReplayOptions(rate=0.0, loops=2, start_s=0.2 * span, end_s=0.6 * span, keys=["robot/*"],
                                exclude=["robot/state"])
        result = Replayer(rec, bus, options).run()
    assert result.sent == 2 * len(expected) and len(expected) > 100
    assert [p for _, p, _ in got.items] == expected + expected


def test_replay_keeps_the_recorded_timing_scaled_by_rate_and_pauses(session):
    bus = LocalBus()
    got = Collector(bus, "**")
    with open_recording(session) as rec:
        options = ReplayOptions(rate=2.0, end_s=0.4, keys=["robot/command"])
        replayer = Replayer(rec, bus, options)
        recorded = replayer.times.copy()
        timer = threading.Timer(0.05, replayer.pause)
        resume = threading.Timer(0.25, replayer.resume)
        timer.start()
        resume.start()
        result = replayer.run()
    arrival = np.asarray([t for _, _, t in got.items])
    span = recorded[-1] * 1e-9 / 2.0
    # Paused time is left out of the wall time; a stall of this busy machine may move the schedule on (re-anchor).
    assert result.wall_s == pytest.approx(span, abs=0.1)
    assert arrival[-1] - arrival[0] == pytest.approx(span + 0.2, abs=0.1)  # the pause moved the rest
    assert 0.15 < arrival[-1] - arrival[0] - result.wall_s < 0.25
    before = arrival < arrival[0] + 0.04
    errors = np.diff(arrival[before]) - np.diff(recorded[: before.sum()]) * 1e-9 / 2.0
    assert np.median(np.abs(errors)) < 0.5e-3
    assert result.timing_error_us["median_us"] < 500


def test_rerun_for_an_unknown_service_and_missing_adapters_are_clear_errors(session, capsys, tmp_path):
    from services.playback.rerun import load_adapter
    from services.playback.source import RecordingError

    with pytest.raises(RecordingError, match="unknown service 'planner'"):
        load_adapter("planner", StackConfig())
    assert cli.main(["rerun", str(session), "--service", "controller", "-o", str(tmp_path / "x.mcap"),
                     "--set", "controller.no_such_gain=1"]) == 1
    assert "has no field 'controller.no_such_gain'" in capsys.readouterr().err
