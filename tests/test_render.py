"""``impctl render`` on a recording of a composed session: the MP4 decodes with the requested size and frame
count, a frame shows the recorded pose (the arm's pixels move with the joints), the keyframe strip, and the
refusals."""

from __future__ import annotations

import json
import re
import subprocess

import imageio_ffmpeg
import matplotlib.image
import msgspec
import numpy as np
import pytest

from common.config import StackConfig
from services.composed import record_composed_session
from services.impctl import cli
from services.playback.series import load_series
from services.playback.source import open_recording
from services.playback.video import _Renderer, frame_indices, parse_size, scene_model
from services.scenario.core import load_script

SCRIPT = """
[[step]]
at_seq = 10
key = "trajectory/goal"
payload = { pose = { position_m = [0.0, 0.2, 0.0], quat_wxyz = [1.0, 0.0, 0.0, 0.0] }, frame = "relative_base" }
"""
STEPS = 600
WIDTH, HEIGHT = 320, 240


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    config = msgspec.convert({"gateway": {"lockstep_participants": ["scenario", "trajectory"]}}, StackConfig)
    (path,) = record_composed_session(config, STEPS, tmp_path_factory.mktemp("render"), script=load_script(text=SCRIPT),
                                      services=("trajectory",), session_id="render")
    return path


def _decode(path) -> tuple[dict, list[np.ndarray]]:
    """Codec, size, rate and every frame (RGB) of a video, decoded by the ffmpeg of imageio-ffmpeg."""
    result = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path), "-f", "rawvideo",
                             "-pix_fmt", "rgb24", "-"], capture_output=True, timeout=60, check=True)
    info = re.search(r"Video: (\w+).*?, (\d+)x(\d+)[ ,].*?, ([\d.]+) fps", result.stderr.decode())
    assert info, result.stderr.decode()[-1000:]
    width, height = int(info.group(2)), int(info.group(3))
    raw = np.frombuffer(result.stdout, dtype=np.uint8)
    assert raw.size % (width * height * 3) == 0
    meta = {"codec": info.group(1), "size": (width, height), "fps": float(info.group(4))}
    return meta, list(raw.reshape(-1, height, width, 3))


def _arm_pixels(image: np.ndarray) -> np.ndarray:
    """Where the (orange) arm is: red well above blue, and bright."""
    rgb = image.astype(int)
    return (rgb[..., 0] > 120) & (rgb[..., 0] - rgb[..., 2] > 80) & (rgb[..., 1] > 30)


def test_frames_are_spaced_on_the_robot_clock():
    t = np.arange(0, 1001) * 1e-3
    times, picks = frame_indices(t, 30.0)
    assert len(times) == 31 and picks[0] == 0 and picks[-1] == 1000
    assert picks[1] == 33 and picks[2] == 66  # the newest state at or before k / 30 s
    times, picks = frame_indices(t, 10.0, 0.25, 0.5)
    assert len(times) == 3 and picks.tolist() == [250, 350, 450]


def test_a_frame_shows_the_pose_and_the_arm_moves_with_the_joints(session):
    with open_recording(session) as recording:
        model, _ = scene_model(recording, [])
        q0 = load_series(recording, ["robot/state"])["robot/state"].vector("q_rad", 7)[0]
    renderer = _Renderer(model, WIDTH, HEIGHT, None)
    try:
        first, again = renderer.render(q0), renderer.render(q0)
        turned = q0.copy()
        turned[1] += 0.7  # the shoulder: the arm leans forward
        other = renderer.render(turned)
    finally:
        renderer.close()
    assert first.shape == (HEIGHT, WIDTH, 3)
    np.testing.assert_array_equal(first, again)
    arm0, arm1 = _arm_pixels(first), _arm_pixels(other)
    assert arm0.sum() > 0.02 * arm0.size and arm1.sum() > 0.02 * arm1.size
    # Where the arm was drawn, the other pose leaves background: the arm's pixels moved, not just shaded.
    assert (arm0 & ~arm1).sum() > 0.3 * arm0.sum()
    shift = np.linalg.norm(np.argwhere(arm0).mean(axis=0) - np.argwhere(arm1).mean(axis=0))
    assert shift > 10.0


def test_render_writes_an_mp4_of_the_requested_size_and_frame_count(session, tmp_path, capsys):
    out, strip = tmp_path / "arm.mp4", tmp_path / "strip.png"
    argv = ["--json", "render", str(session), "-o", str(out), "--size", f"{WIDTH}x{HEIGHT}", "--fps", "20",
            "--end", "0.5", "--strip", str(strip), "--strip-frames", "3"]
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["frames"] == 11 and report["size"] == [WIDTH, HEIGHT] and report["robot_time_s"] == pytest.approx(0.5)
    assert "11/11 frames" in captured.err  # the progress bar
    meta, frames = _decode(out)
    assert tuple(meta["size"]) == (WIDTH, HEIGHT) and meta["fps"] == pytest.approx(20.0) and meta["codec"] == "h264"
    assert len(frames) == 11
    # The first frame is the first recorded pose (within the codec's loss), the last a later one.
    with open_recording(session) as recording:
        model, _ = scene_model(recording, [])
        q = load_series(recording, ["robot/state"])["robot/state"].vector("q_rad", 7)
    renderer = _Renderer(model, WIDTH, HEIGHT, None)
    try:
        expected_first, expected_last = renderer.render(q[0]), renderer.render(q[500])
    finally:
        renderer.close()
    error_first = np.abs(frames[0].astype(int) - expected_first).mean()
    assert error_first < 4.0
    assert np.abs(frames[-1].astype(int) - expected_last).mean() < 4.0
    assert np.abs(frames[-1].astype(int) - expected_first).mean() > error_first + 0.5
    image = matplotlib.image.imread(str(strip))
    assert image.shape[1] == 3 * WIDTH and image.shape[0] > HEIGHT


def test_render_refusals_are_one_line(session, tmp_path, capsys):
    config = msgspec.convert({"recorder": {"key_exprs": ["{prefix}/controller/**", "{prefix}/events"]}}, StackConfig)
    (no_states,) = record_composed_session(config, 20, tmp_path, session_id="nostate")
    cases = [
        (["render", str(no_states), "-o", str(tmp_path / "x.mp4")], "no robot states (robot/state) to render"),
        (["render", str(session), "--start", "9"], "no robot state in the time window 9..end s"),
        (["render", str(session), "--camera", "nosuch", "-o", str(tmp_path / "y.mp4")], "the scene has no such camera"),
        (["render", str(session), "--camera", "1,2", "-o", str(tmp_path / "y.mp4")], "AZIMUTH,ELEVATION,DISTANCE"),
        (["render", str(session), "-o", str(tmp_path / "no" / "z.mp4")], "cannot write there: no folder"),
    ]
    for argv, text in cases:
        assert cli.main(argv) == 1, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and text in err and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "x.mp4").exists()
    with pytest.raises(SystemExit):
        cli.main(["render", str(session), "--size", "321x240"])
    assert "must be even" in capsys.readouterr().err
    assert parse_size("640x480") == (640, 480)
