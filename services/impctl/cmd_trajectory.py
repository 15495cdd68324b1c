"""impctl commands of the trajectory service: ``goto`` through the trajectory, ``spiral``, ``circle``, ``cancel``.

Every goal is submitted with a confirming get, so a rejection (unreachable, bad limit) is printed where
the user typed, with the service's reason. ``--wait`` follows ``trajectory/status`` with a progress bar
until the goal ends, and exits 0 only when it is done. For an overlay (``spiral``, ``circle``) it waits until
the overlay has ended and reports how (finished or cancelled, both after fading out, exit 0; preempted or
replaced, exit 1) and how long it ran.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import msgspec

from common.messages import (
    TRAJECTORY_END_STATES,
    Message,
    TrajectoryCancel,
    TrajectoryOverlay,
    TrajectoryStatus,
)
from services.impctl import build, render
from services.impctl.client import open_client
from services.impctl.errors import CliError

TERMINAL = TRAJECTORY_END_STATES
OVERLAY_ENDS_OK = ("finished", "cancelled")
HINT = "start it with `impctl up` (the trajectory service runs there)"


def _finite(text: str) -> float:
    try:
        return build.finite(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_goal_options(p: argparse.ArgumentParser) -> None:
    """Options of a trajectory goal (``impctl goto``)."""
    p.add_argument("--direct", action="store_true",
                   help="send the pose straight to the controller as a step reference (no trajectory)")
    p.add_argument("--profile", choices=["trapezoid", "jerk"], help="velocity profile (default: from the service)")
    p.add_argument("--v-max", type=_finite, metavar="M_S", help="path speed limit [m/s]")
    p.add_argument("--a-max", type=_finite, metavar="M_S2", help="path acceleration limit [m/s^2]")
    p.add_argument("--j-max", type=_finite, metavar="M_S3", help="path jerk limit [m/s^3] (jerk profile)")
    p.add_argument("--omega-max", type=_finite, metavar="RAD_S", help="angular rate limit [rad/s]")
    p.add_argument("--alpha-max", type=_finite, metavar="RAD_S2", help="angular acceleration limit [rad/s^2]")
    p.add_argument("--no-sync", action="store_true", help="let translation and rotation end at their own times")
    p.add_argument("--id", dest="goal_id", default="", help="goal id (default: assigned by the service)")
    p.add_argument("--wait", action="store_true", help="block until the goal ends, with a progress bar")


def register(command) -> None:
    p = command("spiral", cmd_spiral, "add an Archimedean spiral search on top of the motion",
                "Spiral out from the current reference in a plane (normal in the tool or base frame), "
                "at a path speed, rings a set distance apart, out to a radius; optionally back in.")
    p.add_argument("--radius", type=_finite, required=True, metavar="M", help="largest radius [m]")
    p.add_argument("--spacing", type=_finite, required=True, metavar="M", help="distance between rings [m]")
    p.add_argument("--speed", type=_finite, default=0.01, metavar="M_S", help="path speed [m/s] (default: %(default)s)")
    _plane_options(p)
    p.add_argument("--back", action="store_true", help="spiral back in to the centre, then end")

    p = command("circle", cmd_circle, "add a circle on top of the motion")
    p.add_argument("--radius", type=_finite, required=True, metavar="M", help="radius [m]")
    p.add_argument("--speed", type=_finite, default=0.01, metavar="M_S", help="path speed [m/s] (default: %(default)s)")
    p.add_argument("--turns", type=_finite, metavar="N", help="number of turns (default: until cancelled)")
    _plane_options(p)

    p = command("cancel", cmd_cancel, "stop the running goal within its limits and fade overlays out")
    p.add_argument("--id", dest="goal_id", default="", help="only this goal")
    p.add_argument("--overlays-only", action="store_true", help="keep the motion, end the overlays")
    p.add_argument("--motion-only", action="store_true", help="keep the overlays, stop the motion")


def _plane_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--normal", nargs=3, type=_finite, default=[0.0, 0.0, 1.0], metavar=("NX", "NY", "NZ"),
                   help="plane normal (default: 0 0 1)")
    p.add_argument("--frame", choices=["tool", "base"], default="tool", help="frame of the normal (default: tool)")
    p.add_argument("--fade", type=_finite, default=0.5, metavar="S", help="fade in/out time [s] (default: %(default)s)")
    p.add_argument("--id", dest="overlay_id", default="", help="overlay id")
    p.add_argument("--wait", action="store_true", help="block until the overlay ends")


# -- submitting -------------------------------------------------------------------------------------


def submit(client, key: str, message: Message) -> dict[str, Any]:
    """Confirming get to the trajectory service; returns its reply or raises with the reason."""
    return client.request(key, message, "trajectory service", HINT)


def _status_queue(client):
    return client.trajectory_statuses()


def wait_for(client, statuses, goal_id: str, duration_s: float | None, *, json_out: bool,
             settle_s: float = 30.0, overlay: bool = False) -> int:
    """Follow the status of ``goal_id`` until it ends; a progress bar on stderr when it is a terminal."""
    show = sys.stderr.isatty() and not json_out

    def draw(status: TrajectoryStatus) -> None:
        if show:
            sys.stderr.write("\r" + render.progress_line(status) + ("\n" if status.state in TERMINAL else ""))
            sys.stderr.flush()

    status = client.wait_goal(statuses, goal_id, duration_s, overlay=overlay, settle_s=settle_s, on_status=draw)
    if overlay and status.last_overlay_id == goal_id:
        return _finish_overlay(status, json_out)
    return _finish(status, status.state, json_out)


def _finish_overlay(status: TrajectoryStatus, json_out: bool) -> int:
    """The end of an overlay: its id, how it ended and how long it ran, from the first status after it."""
    how, duration_s = status.last_overlay_end, status.last_overlay_duration_s
    if json_out:
        print(json.dumps({"overlay_id": status.last_overlay_id, "end": how, "duration_s": duration_s,
                          "seq": status.seq, "stamp_ns": status.stamp_ns}), flush=True)
    else:
        faded = " (faded out)" if how in OVERLAY_ENDS_OK else ""
        print(f"{how}{faded}: overlay {status.last_overlay_id} after {duration_s:.2f} s")
    return 0 if how in OVERLAY_ENDS_OK else 1


def _finish(status: TrajectoryStatus, state: str, json_out: bool) -> int:
    if json_out:
        print(json.dumps(msgspec.to_builtins(status)), flush=True)
    else:
        print(f"{state}: {render.progress_summary(status)}")
    return 0 if state == "done" else 1


def goto(args: argparse.Namespace, client) -> int:
    """``impctl goto`` through the trajectory service."""
    from impedance_stack.client import goal_message

    limits = {"v_max_m_s": args.v_max, "a_max_m_s2": args.a_max, "j_max_m_s3": args.j_max,
              "omega_max_rad_s": args.omega_max, "alpha_max_rad_s2": args.alpha_max}
    goal = goal_message(client, [args.x, args.y, args.z], args.quat, rpy=args.rpy, relative=args.relative, frame=args.frame,
                        goal_id=args.goal_id, profile=args.profile, sync=not args.no_sync, limits=limits)
    pose, frame = goal.pose, goal.frame
    statuses = _status_queue(client) if args.wait else None
    reply = submit(client, client.keys.trajectory_goal, goal)
    if args.json and not args.wait:
        print(json.dumps({"command": "goto", "key": client.keys.trajectory_goal, **reply,
                          "sent": msgspec.to_builtins(goal)}), flush=True)
    elif not args.json:
        where = f"{render.vec(pose.position_m)} m ({frame})"
        print(f"accepted: goal {reply['id']} to {where}, planned {reply.get('duration_s') or 0.0:.2f} s")
        for warning in reply.get("warnings", []):
            print(f"warning: {warning}")
    if args.wait:
        return wait_for(client, statuses, reply["id"], reply.get("duration_s"), json_out=args.json)
    return 0


def cancel_running(client) -> None:
    """Before a direct reference: stop the trajectory service writing the reference (if it runs)."""
    client.cancel_running()


def _overlay(args: argparse.Namespace, kind: str, **fields) -> int:
    message = TrajectoryOverlay(kind=kind, radius_m=args.radius, speed_m_s=args.speed, normal=list(args.normal),
                                frame=args.frame, fade_s=args.fade, overlay_id=args.overlay_id, source="impctl", **fields)
    with open_client(args) as client:
        statuses = _status_queue(client) if args.wait else None
        reply = submit(client, client.keys.trajectory_overlay, message)
        if args.json and not args.wait:
            print(json.dumps({"command": kind, "key": client.keys.trajectory_overlay, **reply}), flush=True)
        elif not args.json:
            print(f"accepted: {kind} {reply['id']}")
        if args.wait:
            return wait_for(client, statuses, reply["id"], None, json_out=args.json, settle_s=600.0, overlay=True)
    return 0


def cmd_spiral(args: argparse.Namespace) -> int:
    return _overlay(args, "spiral", ring_spacing_m=args.spacing, spiral_back=args.back)


def cmd_circle(args: argparse.Namespace) -> int:
    return _overlay(args, "circle", turns=args.turns)


def cmd_cancel(args: argparse.Namespace) -> int:
    if args.overlays_only and args.motion_only:
        raise CliError("--overlays-only and --motion-only exclude each other", code=2)
    message = TrajectoryCancel(goal_id=args.goal_id, motion=not args.overlays_only, overlays=not args.motion_only,
                               source="impctl")
    with open_client(args) as client:
        reply = submit(client, client.keys.trajectory_cancel, message)
    if args.json:
        print(json.dumps({"command": "cancel", **reply}), flush=True)
    else:
        print("accepted: cancel" + (f" {args.goal_id}" if args.goal_id else ""))
    return 0
