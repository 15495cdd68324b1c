"""``impctl render``: a recording's robot states set into the session's own MuJoCo scene, rendered offscreen
to an H.264 MP4 (and, optionally, a strip of keyframes as one PNG for reports).

The scene is built from the recording's metadata (its config names the tool and the scene, so the arm has
the session's TCP and the table or block it worked against); a model whose MJCF digest differs from the
recorded one is still rendered, with a warning. Frames are evenly spaced on the robot clock (see
``services.playback.series``): frame k shows the newest state at or before ``start + k / fps``. Only the
arm's joints are set: the recordings carry no poses of free scene objects.

Rendering needs an OpenGL context without a display: Mesa's EGL (software rendering when there is no
GPU) by default, or OSMesa with ``MUJOCO_GL=osmesa``. The MP4 is written by ffmpeg through ``imageio-ffmpeg``
(its wheel bundles an ffmpeg binary, so nothing else is installed).
"""

from __future__ import annotations

import hashlib
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import msgspec
import numpy as np

from services.playback.series import STATE_KEY, channel_of, load_series
from services.playback.source import Recording, RecordingError, session_config_json

DEFAULT_CAMERA = (135.0, -20.0, 1.8, 0.3, 0.0, 0.4)
"""azimuth [deg], elevation [deg], distance [m], look-at x y z [m] in the base frame: the arm and the table."""
MAX_SIZE = 3840


@dataclass
class VideoOptions:
    fps: float = 30.0
    width: int = 640
    height: int = 480
    start_s: float | None = None
    end_s: float | None = None
    camera: str | None = None
    """A camera of the model by name, or ``AZIMUTH,ELEVATION,DISTANCE[,X,Y,Z]`` for a free camera; None: default."""
    strip: Path | None = None
    """Also write this many keyframes side by side (``strip_frames``) to a PNG."""
    strip_frames: int = 6
    quality: int = 7
    """ffmpeg quality, 0 (worst) to 10 (best)."""


@dataclass
class VideoResult:
    path: Path
    frames: int
    width: int
    height: int
    fps: float
    seconds: float
    """Robot time the video covers [s]."""
    render_s: float
    """Wall time of the rendering and encoding [s]."""
    strip: Path | None = None
    warnings: list[str] = field(default_factory=list)


def parse_size(text: str) -> tuple[int, int]:
    """``640x480`` -> (640, 480): even (H.264's 4:2:0 needs it), 16 to 3840 pixels."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not match:
        raise ValueError(f"size {text!r}: expected WIDTHxHEIGHT, e.g. 640x480")
    width, height = int(match.group(1)), int(match.group(2))
    for name, v in (("width", width), ("height", height)):
        if not 16 <= v <= MAX_SIZE or v % 2:
            raise ValueError(f"size {text!r}: {name} {v} must be even and between 16 and {MAX_SIZE} pixels")
    return width, height


BACKENDS = ("egl", "osmesa")


def gl_context(width: int, height: int):
    """An offscreen OpenGL context from MuJoCo's own EGL or OSMesa wrapper: ``MUJOCO_GL`` when it names one of
    them, else EGL and then OSMesa. Made here rather than through ``mujoco.Renderer``, which takes the backend
    ``MUJOCO_GL`` named when mujoco was first imported (GLFW, which needs a display, when unset)."""
    import importlib

    wanted = os.environ.get("MUJOCO_GL", "").lower()
    order = [wanted] if wanted in BACKENDS else list(BACKENDS)
    failures = []
    for backend in order:
        try:
            context = importlib.import_module(f"mujoco.{backend}").GLContext(width, height)
            context.make_current()
            return context
        except Exception as exc:  # a missing library or no device: try the next, then say what failed
            failures.append(f"{backend}: {type(exc).__name__}: {' '.join(str(exc).split())[:200]}")
    raise RecordingError("cannot open an offscreen OpenGL context (" + "; ".join(failures) + "): install Mesa's EGL "
                         "(Debian: libegl1 libgl1-mesa-dri) or OSMesa (libosmesa6), or set MUJOCO_GL=egl|osmesa")


def scene_model(recording: Recording, warnings: list[str]):
    """The MuJoCo model of the recorded session: its tool and scene, from the config in the metadata."""
    from common.config import StackConfig
    from common.robot_model import SimOptions, load_mujoco, robot_xml

    try:
        config = msgspec.json.decode(session_config_json(recording), type=StackConfig)
    except msgspec.ValidationError as exc:
        raise RecordingError(f"{recording.path}: its session config does not fit this version of the stack: {exc}") from None
    recorded = recording.session.get("model_sha256", "")
    now = hashlib.sha256(robot_xml(config.tool).encode()).hexdigest()
    if recorded and recorded != now:
        warnings.append(f"the robot model differs from the recorded one (sha256 {recorded[:12]}... then, {now[:12]}... now): "
                        "rendered with today's model")
    return load_mujoco(config.tool, SimOptions(scene=config.gateway.scene)), config


def _camera(model, spec: str | None):
    import mujoco

    camera = mujoco.MjvCamera()
    if spec is not None and not re.fullmatch(r"[-+0-9.eE, ]+", spec):
        camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, spec)
        if camera_id < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"--camera {spec!r}: the scene has no such camera (cameras: {', '.join(names) or 'none'}; "
                             "or give AZIMUTH,ELEVATION,DISTANCE[,X,Y,Z])")
        camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        camera.fixedcamid = camera_id
        return camera
    values = list(DEFAULT_CAMERA)
    if spec is not None:
        try:
            given = [float(v) for v in spec.split(",")]
        except ValueError:
            given = []
        if len(given) not in (3, 6) or not all(np.isfinite(given)) or given[2] <= 0:
            raise ValueError(f"--camera {spec!r}: expected a camera name or AZIMUTH,ELEVATION,DISTANCE[,X,Y,Z] "
                             "(degrees, metres; distance > 0)")
        values[:len(given)] = given
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.azimuth, camera.elevation, camera.distance = values[:3]
    camera.lookat[:] = values[3:]
    return camera


def frame_indices(t_s: np.ndarray, fps: float, start_s: float | None = None,
                  end_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Frame times and, per frame, the index of the newest sample at or before it (``t_s`` sorted)."""
    t0 = t_s[0] if start_s is None else max(start_s, t_s[0])
    t1 = t_s[-1] if end_s is None else min(end_s, t_s[-1])
    count = int(np.floor((t1 - t0) * fps + 1e-9)) + 1
    times = t0 + np.arange(count) / fps
    return times, np.clip(np.searchsorted(t_s, times + 1e-12, side="right") - 1, 0, len(t_s) - 1)


class Progress:
    """A one-line bar on a stream, redrawn at most every 0.2 s."""

    def __init__(self, total: int, stream=None, width: int = 30) -> None:
        self.total, self.stream, self.width = total, stream, width
        self.started = time.monotonic()
        self._drawn = 0.0

    def __call__(self, done: int) -> None:
        if self.stream is None:
            return
        now = time.monotonic()
        if done < self.total and now - self._drawn < 0.2:
            return
        self._drawn = now
        filled = int(self.width * done / max(1, self.total))
        rate = done / max(1e-9, now - self.started)
        self.stream.write(f"\rrendering [{'#' * filled}{'-' * (self.width - filled)}] {done}/{self.total} frames "
                          f"{rate:4.1f} frames/s")
        if done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def render_video(recording: Recording, out: str | Path, options: VideoOptions | None = None,
                 progress_stream: TextIO | None = None) -> VideoResult:
    """Render the recording's robot states to ``out`` (MP4); see the module docstring. A progress bar goes to
    ``progress_stream`` when given."""
    o = options or VideoOptions()
    out = Path(out)
    for path in (out, o.strip):
        if path is not None and not Path(path).parent.is_dir():
            raise RecordingError(f"{path}: cannot write there: no folder {Path(path).parent}")
    if not (o.fps > 0 and np.isfinite(o.fps) and o.fps <= 240):
        raise ValueError(f"--fps {o.fps:g}: must be > 0 and at most 240")
    if channel_of(recording, STATE_KEY) is None:
        raise RecordingError(f"{recording.path}: no robot states ({STATE_KEY}) to render")
    states = load_series(recording, [STATE_KEY], o.start_s, o.end_s).get(STATE_KEY)
    if states is None or not len(states):
        raise RecordingError(f"{recording.path}: no robot state in the time window "
                             f"{o.start_s or 0:g}..{'end' if o.end_s is None else f'{o.end_s:g}'} s of robot time")
    q = states.vector("q_rad", 7)
    if q is None:
        raise RecordingError(f"{recording.path}: its robot states carry no joint positions (q_rad)")
    times, picks = frame_indices(states.t_s, o.fps, o.start_s, o.end_s)
    warnings: list[str] = []
    model, _ = scene_model(recording, warnings)
    frames = _Renderer(model, o.width, o.height, o.camera)
    progress = Progress(len(times), progress_stream)
    strip_at = set(np.unique(np.linspace(0, len(times) - 1, max(1, o.strip_frames)).round().astype(int)).tolist()) \
        if o.strip is not None else set()
    keyframes: list[tuple[float, np.ndarray]] = []
    started = time.monotonic()
    import imageio_ffmpeg

    try:
        writer = imageio_ffmpeg.write_frames(str(out), (o.width, o.height), fps=o.fps, codec="libx264",
                                             pix_fmt_out="yuv420p", quality=o.quality, macro_block_size=1,
                                             ffmpeg_log_level="error")
        writer.send(None)
    except OSError as exc:
        frames.close()
        raise RecordingError(f"{out}: cannot write the video: {exc}") from None
    finished = False
    try:
        for k, i in enumerate(picks.tolist()):
            image = frames.render(q[i])
            writer.send(np.ascontiguousarray(image))
            if k in strip_at:
                keyframes.append((float(times[k]), image.copy()))
            progress(k + 1)
        finished = True
    except (OSError, RuntimeError) as exc:
        raise RecordingError(f"{out}: cannot write the video: {' '.join(str(exc).split())[:300]}") from None
    finally:
        frames.close()
        try:
            writer.close()
        except (OSError, RuntimeError) as exc:
            if finished:
                finished = False
                raise RecordingError(f"{out}: cannot write the video: {' '.join(str(exc).split())[:300]}") from None
        finally:
            if not finished:
                out.unlink(missing_ok=True)  # no half-written video is left behind
    strip = write_strip(keyframes, o.strip, recording.path.name) if o.strip is not None else None
    return VideoResult(out, len(times), o.width, o.height, o.fps, float(times[-1] - times[0]),
                       time.monotonic() - started, strip, warnings)


class _Renderer:
    """MuJoCo's offscreen rendering of one model: set the arm's joints, draw the scene, read the pixels."""

    def __init__(self, model, width: int, height: int, camera: str | None) -> None:
        import mujoco

        from common.robot_model import joint_ids

        model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
        model.vis.global_.offheight = max(height, model.vis.global_.offheight)
        self.model, self.width, self.height = model, width, height
        self.data = mujoco.MjData(model)
        self.joints = joint_ids(model)
        self.camera = _camera(model, camera)
        self.context = gl_context(width, height)
        self.mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.mjr)
        self.scene = mujoco.MjvScene(model, maxgeom=2000)
        self.option, self.perturb = mujoco.MjvOption(), mujoco.MjvPerturb()
        self.viewport = mujoco.MjrRect(0, 0, width, height)
        self.pixels = np.empty((height, width, 3), dtype=np.uint8)
        self._mujoco = mujoco

    def render(self, q_rad: np.ndarray) -> np.ndarray:
        """The scene with the arm at ``q_rad``, as ``(height, width, 3)`` RGB, top row first."""
        mujoco = self._mujoco
        self.data.qpos[self.joints] = q_rad
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        mujoco.mjv_updateScene(self.model, self.data, self.option, self.perturb, self.camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        mujoco.mjr_render(self.viewport, self.scene, self.mjr)
        mujoco.mjr_readPixels(self.pixels, None, self.viewport, self.mjr)
        return np.flipud(self.pixels).copy()

    def close(self) -> None:
        self.mjr.free()
        self.context.free()


def write_strip(keyframes: list[tuple[float, np.ndarray]], out: Path, title: str) -> Path:
    """The keyframes side by side, each titled with its robot time, as one PNG."""
    from services.playback.plot import pyplot, save_figure

    plt = pyplot()
    h, w = keyframes[0][1].shape[:2]
    n = len(keyframes)
    fig, axes = plt.subplots(1, n, figsize=(n * w / 100, h / 100 + 0.5), squeeze=False)
    for ax, (t, image) in zip(axes[0], keyframes, strict=True):
        ax.imshow(image)
        ax.set_title(f"t = {t:.2f} s", fontsize=8)
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(plt, fig, Path(out), dpi=100)
    return Path(out)
