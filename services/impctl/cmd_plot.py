"""impctl commands that draw a recording: ``plot`` (PNG figures) and ``render`` (an MP4 of the arm).

Both read any finished recording of the stack; times (``--start``/``--end``) are seconds of robot time from
the first robot state. A file that cannot be used is one line on stderr and exit 1.
"""

from __future__ import annotations

import argparse
import sys

from services.impctl.errors import CliError
from services.impctl.options import non_negative, print_json
from services.playback.source import RecordingError


def _size(text: str) -> tuple[int, int]:
    from services.playback.video import parse_size

    try:
        return parse_size(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _fps(text: str) -> float:
    value = non_negative(text)
    if not 0 < value <= 240:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0 and at most 240 frames per second")
    return value


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= value <= 24:
        raise argparse.ArgumentTypeError(f"{text!r} must be between 1 and 24")
    return value


def register(command) -> None:
    """Add this module's commands to impctl's parser."""
    from services.playback.session_plot import GROUPS

    p = command("plot", cmd_plot, "plot a recording: pose, error, forces, gains, joints (one PNG per group)",
                "Write one PNG per group that the recording has data for, named after -o: out.png gives out-pose.png, "
                "out-error.png, out-forces.png, out-gains.png, out-joints.png (and out-other.png for --keys that no "
                "group shows). Events are marked on every axis. Times are robot time from the first robot state.")
    p.add_argument("file", metavar="FILE")
    p.add_argument("-o", "--output", default="plot.png", metavar="OUT.png",
                   help="base name of the PNGs (default: %(default)s -> plot-pose.png, ...)")
    p.add_argument("--keys", nargs="+", metavar="KEY",
                   help="only lines from these relative keys (patterns: * one chunk, ** any), e.g. robot/state ft/*")
    p.add_argument("--groups", nargs="+", choices=GROUPS, metavar="GROUP", help=f"which figures ({', '.join(GROUPS)})")
    p.add_argument("--start", type=non_negative, metavar="S", help="from S seconds of robot time")
    p.add_argument("--end", type=non_negative, metavar="S", help="to S seconds of robot time")

    p = command("render", cmd_render, "render the recorded arm in its MuJoCo scene to an MP4 video",
                "Set the recorded joint states into the session's own MuJoCo scene (tool and scene from the "
                "recording's config) and render them offscreen (MUJOCO_GL=egl by default, or osmesa) to H.264 MP4. "
                "Frame k shows the newest state at or before start + k / fps of robot time.")
    p.add_argument("file", metavar="FILE")
    p.add_argument("-o", "--output", default="arm.mp4", metavar="OUT.mp4", help="the video (default: %(default)s)")
    p.add_argument("--fps", type=_fps, default=30.0, help="frames per second of robot time (default: %(default)g)")
    p.add_argument("--size", type=_size, default=(640, 480), metavar="WxH", help="pixels, even (default: 640x480)")
    p.add_argument("--start", type=non_negative, metavar="S", help="from S seconds of robot time")
    p.add_argument("--end", type=non_negative, metavar="S", help="to S seconds of robot time")
    p.add_argument("--camera", metavar="NAME|AZ,EL,DIST[,X,Y,Z]",
                   help="a camera of the scene, or a free camera: azimuth, elevation [deg], distance [m], look-at [m]")
    p.add_argument("--strip", metavar="STRIP.png", help="also write evenly spaced keyframes side by side to a PNG")
    p.add_argument("--strip-frames", type=_count, default=6, metavar="N", help="keyframes in the strip (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def cmd_plot(args: argparse.Namespace) -> int:
    from services.playback.session_plot import PlotOptions, write_session_plots
    from services.playback.source import open_recording

    options = PlotOptions(keys=args.keys, groups=args.groups, start_s=args.start, end_s=args.end)
    try:
        with open_recording(args.file) as recording:
            paths = write_session_plots(recording, args.output, options)
    except RecordingError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print_json({"command": "plot", "file": args.file, "figures": {g: str(p) for g, p in paths.items()}})
    else:
        for group, path in paths.items():
            print(f"{group:<8}{path}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from pathlib import Path

    from services.playback.source import open_recording
    from services.playback.video import VideoOptions, render_video

    width, height = args.size
    options = VideoOptions(fps=args.fps, width=width, height=height, start_s=args.start, end_s=args.end,
                           camera=args.camera, strip=Path(args.strip) if args.strip else None, strip_frames=args.strip_frames)
    try:
        with open_recording(args.file) as recording:
            result = render_video(recording, args.output, options, None if args.no_progress else sys.stderr)
    except RecordingError as exc:
        raise CliError(str(exc)) from None
    for warning in result.warnings:
        print(f"impctl render: warning: {warning}", file=sys.stderr, flush=True)
    data = {"command": "render", "file": args.file, "video": str(result.path), "frames": result.frames,
            "size": [result.width, result.height], "fps": result.fps, "robot_time_s": result.seconds,
            "render_s": result.render_s, "strip": None if result.strip is None else str(result.strip)}
    if args.json:
        print_json(data)
    else:
        rate = result.frames / max(result.render_s, 1e-9)
        print(f"{result.path}: {result.frames} frames, {width}x{height} at {result.fps:g} fps, "
              f"{result.seconds:.2f} s of robot time, rendered in {result.render_s:.1f} s ({rate:.1f} frames/s)")
        if result.strip is not None:
            print(f"{result.strip}: keyframe strip")
    return 0
