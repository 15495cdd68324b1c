"""``impctl plot`` on a recording of a composed session: the series on the robot clock, the figures per group,
their sizes and what they choose to draw, the time window and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image
import msgspec
import numpy as np
import pytest

from common.codec import encode
from common.config import StackConfig
from common.messages import Pose, RobotState
from services.composed import record_composed_session
from services.impctl import cli
from services.playback.series import load_series
from services.playback.session_plot import output_paths
from services.playback.source import open_recording
from services.recorder.writer import RecordingFile
from services.scenario.core import load_script

SCRIPT = """
[[step]]
at_seq = 100
key = "controller/config"
payload = { stiffness_translational_n_m = [800.0, 300.0, 800.0] }
[[step]]
at_seq = 150
key = "trajectory/goal"
payload = { pose = { position_m = [0.0, 0.05, -0.03], quat_wxyz = [1.0, 0.0, 0.0, 0.0] }, frame = "relative_base" }
[[step]]
at_seq = 800
key = "sim/perturb"
payload = { wrench = [0.0, 8.0, -3.0, 0.0, 0.0, 0.5], duration_s = 0.2 }
"""
STEPS = 1200
DPI = 90
FIGURE_INCHES = {"pose": (13, 6), "error": (12, 6), "forces": (13, 6), "gains": (12, 6), "joints": (12, 13)}


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    config = msgspec.convert({"gateway": {"lockstep_participants": ["scenario", "trajectory", "ft_estimator"]}}, StackConfig)
    (path,) = record_composed_session(config, STEPS, tmp_path_factory.mktemp("plot"), script=load_script(text=SCRIPT),
                                      services=("trajectory", "ft_estimator"), session_id="plot")
    return path


def _png(path) -> np.ndarray:
    return matplotlib.image.imread(str(path))


def test_series_are_on_the_robot_clock_and_events_sit_at_their_step(session):
    with open_recording(session) as recording:
        series = load_series(recording, ["robot/state", "events", "ft/wrench"])
    state = series["robot/state"]
    assert len(state) == STEPS + 1
    # 1 kHz: the state of seq k is k milliseconds of robot time after the first.
    np.testing.assert_allclose(state.t_s, state.columns.numeric["seq"] * 1e-3, atol=1e-9)
    events = series["events"]
    codes = list(events.columns.exact["code"])
    started = events.t_s[codes.index("goal_started")]
    # Events carry no stamp: they are placed at the robot time of their seq.
    seq = events.columns.numeric["seq"][codes.index("goal_started")]
    assert seq >= 150 and started == pytest.approx(seq * 1e-3, abs=1e-9)
    with open_recording(session) as recording:
        window = load_series(recording, ["robot/state"], start_s=0.5, end_s=0.7)["robot/state"]
    assert window.t_s[0] == pytest.approx(0.5) and window.t_s[-1] == pytest.approx(0.7) and len(window) == 201


def test_plot_writes_one_png_per_group_with_the_figure_size(session, tmp_path, capsys):
    out = tmp_path / "run.png"
    assert cli.main(["--json", "plot", str(session), "-o", str(out)]) == 0
    figures = json.loads(capsys.readouterr().out)["figures"]
    assert list(figures) == ["pose", "error", "forces", "gains", "joints"]
    for group, (w, h) in FIGURE_INCHES.items():
        path = tmp_path / f"run-{group}.png"
        assert figures[group] == str(path)
        image = _png(path)
        assert image.shape[:2] == (h * DPI, w * DPI), group
        # Something is drawn: many pixels are neither white nor one flat colour.
        assert np.mean(np.any(image[..., :3] < 0.9, axis=-1)) > 0.02, group


def test_keys_choose_the_groups_and_unknown_ones_get_their_own_figure(session, tmp_path, capsys):
    out = tmp_path / "k.png"
    assert cli.main(["--json", "plot", str(session), "-o", str(out), "--keys", "ft/*", "robot/command"]) == 0
    figures = json.loads(capsys.readouterr().out)["figures"]
    assert list(figures) == ["forces", "other"]
    assert _png(figures["other"]).shape[:2] == (3 * DPI, 12 * DPI)
    assert not (tmp_path / "k-pose.png").exists()
    assert cli.main(["plot", str(session), "-o", str(out), "--groups", "gains", "--start", "0.2", "--end", "0.4"]) == 0
    assert capsys.readouterr().out.split() == ["gains", str(tmp_path / "k-gains.png")]


def test_output_names():
    assert output_paths("a/b.png", ["pose", "error"]) == {"pose": Path("a/b-pose.png"), "error": Path("a/b-error.png")}
    assert output_paths("plots", ["joints"]) == {"joints": Path("plots-joints.png")}


def test_bad_input_is_one_line_and_exit_1(session, tmp_path, capsys):
    cases = [
        (["plot", str(tmp_path / "missing.mcap")], "no such file"),
        (["plot", str(session), "--keys", "nothing/here"], "no key matches --keys nothing/here"),
        (["plot", str(session), "--start", "0.5", "--end", "0.2"], "is empty"),
        (["plot", str(session), "--start", "50"], "nothing to plot in the window 50..end s"),
        (["plot", str(session), "-o", str(tmp_path / "no" / "dir" / "x.png")], "cannot write the plot"),
    ]
    for argv, text in cases:
        assert cli.main(argv) == 1, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and text in err and "Traceback" not in err, (argv, err)


def test_a_message_without_header_is_placed_by_its_arrival_among_the_states(tmp_path):
    """A put from the zenoh command line has neither stamp nor seq: its log time, between two states'."""
    pose = Pose([0.5, 0.0, 0.4], [1.0, 0.0, 0.0, 0.0])
    zeros = [0.0] * 7
    path = tmp_path / "bare.mcap"
    file = RecordingFile(path, {"prefix": "lab/iiwa"}, chunk_size=4096, compression="zstd")
    state = file.channel("lab/iiwa/robot/state", "put", "robot/state")
    config = file.channel("lab/iiwa/controller/config", "put", "controller/config")
    t0 = 1_000_000_000_000
    for k, log_ns in enumerate((t0, t0 + 10_000_000)):  # states 1 ms of robot time apart, 10 ms apart on arrival
        message = RobotState(seq=k, stamp_ns=5_000_000 + k * 1_000_000, source="gateway", q_rad=zeros, dq_rad_s=zeros,
                             tau_measured_nm=zeros, tau_commanded_nm=zeros, tau_external_nm=zeros,
                             pose_flange_base=pose, pose_tool_base=pose)
        file.add(state, log_ns, message.stamp_ns, encode(message))
    file.add(config, t0 + 7_500_000, 0, b'{"stiffness_translational_n_m": [800, 800, 800]}')
    file.finish({})
    with open_recording(path) as recording:
        series = load_series(recording, ["controller/config"])
    assert series["controller/config"].t_s.tolist() == [pytest.approx(0.75e-3)]
