"""``impctl``: status, gains, reference, wrench, perturbations and events of a running stack; ``impctl up`` launches one.

Every command prints a table or a line for people, or JSON on stdout with ``--json``. An error a
person must act on is one line on stderr and a non-zero exit: 1 for errors and rejections, 2 for
usage errors, 130 when interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import os
import queue
import sys
import time
from typing import Any

import msgspec

from common.bus import BusError
from common.config import ConfigError
from impedance_stack.errors import StackError
from services.impctl import build, cmd_trajectory, render
from services.impctl.errors import CliError
from services.impctl.options import print_json

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Modules that add their own commands: each has ``register(command)``, where ``command(name, func, help,
#: description=None)`` returns the sub-parser to add arguments to (see ``build_parser``).
COMMAND_MODULES: tuple[str, ...] = (
    "services.impctl.cmd_trajectory",
    "services.impctl.cmd_up",
    "services.impctl.cmd_ft",
    "services.impctl.cmd_record",
    "services.impctl.cmd_fri",
    "services.impctl.cmd_plot",
    "services.impctl.cmd_experiment",
)
BODIES = ("tcp", "tool", *(f"link{i}" for i in range(1, 8)))


# -- argument types ---------------------------------------------------------------------------------


def _finite(text: str) -> float:
    try:
        return build.finite(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive(text: str) -> float:
    value = _finite(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


# -- the parser -------------------------------------------------------------------------------------


def _add_globals(parser: argparse.ArgumentParser, *, suppress: bool) -> None:
    """The global options, accepted before and after the command (after it they override)."""

    def default(value: Any) -> Any:
        return argparse.SUPPRESS if suppress else value

    group = parser.add_argument_group("global options")
    group.add_argument("--endpoint", default=default(os.environ.get("IMP_ENDPOINT") or DEFAULT_ENDPOINT),
                       help="zenoh router to connect to (default: $IMP_ENDPOINT or %(default)s)"
                       if not suppress else argparse.SUPPRESS)
    group.add_argument("--ns", default=default(None), help="key namespace (default: lab)" if not suppress else argparse.SUPPRESS)
    group.add_argument("--robot", default=default(None), help="robot name (default: iiwa)" if not suppress else argparse.SUPPRESS)
    group.add_argument("--json", action="store_true", default=default(False),
                       help="machine-readable JSON on stdout" if not suppress else argparse.SUPPRESS)
    group.add_argument("--timeout", type=_positive, default=default(2.0), metavar="S",
                       help="seconds to wait for answers (default: %(default)s)" if not suppress else argparse.SUPPRESS)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="impctl",
        description="Command line of the Cartesian impedance stack: inspect and tune a running controller, "
                    "or launch the stack with `impctl up`.",
    )
    _add_globals(parser, suppress=False)
    common = argparse.ArgumentParser(add_help=False)
    _add_globals(common, suppress=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    def command(name: str, func, help_text: str, description: str | None = None, *,
                with_globals: bool = True) -> argparse.ArgumentParser:
        p = sub.add_parser(name, parents=[common] if with_globals else [], help=help_text,
                           description=description or help_text)
        p.set_defaults(func=func)
        return p

    command("status", cmd_status, "services alive, robot state, controller status and effective config")

    p = command("stiffness", cmd_stiffness, "set Cartesian and nullspace stiffness",
                "Set stiffness (one value means all three axes). Confirmed by the controller; values above the "
                "maximum are saturated with a warning, below the minimum the whole update is rejected.")
    p.add_argument("--translational", "-t", nargs="+", type=_finite, metavar="K", help="[N/m]: X, or X Y Z")
    p.add_argument("--rotational", "-r", nargs="+", type=_finite, metavar="K", help="[N m/rad]: X, or X Y Z")
    p.add_argument("--nullspace", "-n", type=_finite, metavar="K", help="[N m/rad]")
    p.add_argument("--wait", action="store_true",
                   help="return once the update is in force and every filtered stiffness is within 1 %% of it "
                        "(stiffness_filter_s sets how long that takes; an error after --timeout)")

    p = command("damping", cmd_damping, "set damping factors and the damping design",
                "Set damping factors (1 = critical damping with the inertia design; one value means all three axes).")
    p.add_argument("--translational", "-t", nargs="+", type=_finite, metavar="D", help="factor: X, or X Y Z")
    p.add_argument("--rotational", "-r", nargs="+", type=_finite, metavar="D", help="factor: X, or X Y Z")
    p.add_argument("--nullspace", "-n", type=_finite, metavar="D", help="factor")
    p.add_argument("--design", choices=["inertia", "unit_mass"], help="inertia-shaped or the thesis' unit-mass design")

    p = command("nullspace", cmd_nullspace, "set nullspace stiffness, target posture and projector")
    p.add_argument("--stiffness", type=_finite, metavar="K", help="[N m/rad]")
    p.add_argument("--damping", type=_finite, metavar="D", help="damping factor")
    target = p.add_mutually_exclusive_group()
    target.add_argument("--target", nargs=7, type=_finite, metavar="Q", help="joint angles q1..q7 [rad]")
    target.add_argument("--current", action="store_true", help="the measured joint angles become the target")
    p.add_argument("--projector", choices=["dynamic", "static"], help="dynamically consistent or static projector")

    p = command("config", cmd_config, "show the effective controller config, or set fields",
                "Without arguments: print the effective controller config. With FIELD=VALUE: a partial update "
                "(VALUE as JSON, e.g. reference_filter_s=0.2 or stiffness_translational_n_m=[800,800,400]).")
    p.add_argument("assignments", nargs="*", metavar="FIELD=VALUE")

    p = command("goto", cmd_goto, "move the TCP to a pose along a trajectory (or directly with --direct)",
                "Send a goal to the trajectory service, which plans a straight line and a slerp within the limits "
                "from the current reference and its velocity, checks the goal is reachable, and streams the "
                "reference to the controller. --direct sends a step reference to the controller instead (filtered "
                "with reference_filter_s), cancelling a running trajectory first. Without --quat/--rpy the current "
                "TCP orientation is kept.")
    for axis in ("x", "y", "z"):
        p.add_argument(axis, type=_finite, metavar=axis.upper(), help=f"{axis} of the position or the offset [m]")
    rot = p.add_mutually_exclusive_group()
    rot.add_argument("--quat", nargs=4, type=_finite, metavar=("W", "X", "Y", "Z"), help="orientation quaternion")
    rot.add_argument("--rpy", nargs=3, type=_finite, metavar=("R", "P", "Y"), help="fixed-axis roll pitch yaw [rad]")
    p.add_argument("--relative", action="store_true", help="offset from the current reference pose")
    p.add_argument("--frame", choices=["base", "tool"], default="base",
                   help="frame of a relative offset (default: base; tool implies --relative)")
    cmd_trajectory.add_goal_options(p)

    p = command("wrench", cmd_wrench, "command a wrench at the TCP (what the robot applies to its environment)")
    p.add_argument("values", nargs="*", type=_finite, metavar="F", help="FX FY FZ [N] [TX TY TZ [N m]]")
    p.add_argument("--frame", choices=["base", "tool"], default="base", help="frame of the components (default: base)")
    p.add_argument("--clear", action="store_true", help="command zero wrench")

    p = command("perturb", cmd_perturb, "push the simulated robot (simulation only)",
                "Apply an external wrench to a body of the simulated robot for a while (on sim/perturb), then "
                "watch events for 0.3 s and report a rejection.")
    p.add_argument("values", nargs="*", type=_finite, metavar="F", help="FX FY FZ [N] [TX TY TZ [N m]]")
    p.add_argument("--body", choices=BODIES, default="tcp", help="where it acts (default: tcp)")
    p.add_argument("--point", nargs=3, type=_finite, metavar="P", help="point of application in the body frame [m]")
    p.add_argument("--frame", choices=["base", "body"], default="base", help="frame of the components (default: base)")
    p.add_argument("--duration", type=_finite, metavar="S", help="how long it lasts [s]")
    p.add_argument("--clear", action="store_true", help="end the running perturbation")

    p = command("events", cmd_events, "print events (rejections, warnings, state changes) as they come")
    p.add_argument("--follow", "-f", action="store_true", help="until Ctrl-C (default: for --timeout seconds)")

    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(command)
    return parser


# -- helpers ----------------------------------------------------------------------------------------


def _client(args: argparse.Namespace):
    from services.impctl.client import open_client

    return open_client(args)


def _report(args: argparse.Namespace, result, sent: dict[str, Any], what: str) -> int:
    """Print a submit's outcome; a rejection is an error (exit 1) with the controller's reason."""
    if args.json:
        data = {"command": args.command, "key": result.key, "accepted": result.accepted,
                "warnings": result.warnings, "sent": sent}
        if not result.accepted:
            data["reason"] = result.reason
        print_json(data)
    elif result.accepted:
        print(f"accepted: {what}")
        for warning in result.warnings:
            print(f"warning: {warning}")
    if not result.accepted:
        raise CliError(f"rejected by the controller: {result.reason or 'no reason given'}")
    return 0


def _describe(fields: dict[str, Any]) -> str:
    return ", ".join(f"{name} = {render._value(value)}" for name, value in fields.items())


def _submit_config(args: argparse.Namespace, update, client=None) -> int:
    sent = build.given_fields(update)
    if client is not None:
        return _report(args, client.submit(client.keys.controller_config, update), sent, _describe(sent))
    with _client(args) as c:
        return _report(args, c.submit(c.keys.controller_config, update), sent, _describe(sent))


# -- commands ---------------------------------------------------------------------------------------


def cmd_status(args: argparse.Namespace) -> int:
    with _client(args) as client:
        data = client.status(window_s=min(1.0, args.timeout))
    if args.json:
        print_json(data)
    else:
        print(render.status_table(data))
    return 0


def cmd_stiffness(args: argparse.Namespace) -> int:
    update = build.stiffness_update(args.translational, args.rotational, args.nullspace)
    if not args.wait:
        return _submit_config(args, update)
    with _client(args) as client:
        code = _submit_config(args, update, client)
        status = client.wait_gains(update=update)
    if not args.json:
        print("settled: stiffness " + " ".join(f"{k:.6g}" for k in status.stiffness_effective)
              + f", nullspace {status.stiffness_nullspace_effective:.6g}")
    return code


def cmd_damping(args: argparse.Namespace) -> int:
    return _submit_config(args, build.damping_update(args.translational, args.rotational, args.nullspace, args.design))


def cmd_nullspace(args: argparse.Namespace) -> int:
    if not args.current:
        return _submit_config(args, build.nullspace_update(args.stiffness, args.target, args.damping, args.projector))
    with _client(args) as client:
        q = client.latest_state().q_rad
        update = build.nullspace_update(args.stiffness, q, args.damping, args.projector)
        return _submit_config(args, update, client)


def cmd_config(args: argparse.Namespace) -> int:
    if args.assignments:
        update = build.config_update(**dict(build.parse_assignment(a) for a in args.assignments))
        return _submit_config(args, update)
    with _client(args) as client:
        config = client.effective_config()
        if config is None:
            raise CliError(f"no controller answered on {client.keys.controller_effective_config}: is it running? "
                           f"(impctl status)")
    data = build.given_fields(config)
    if args.json:
        print_json(data)
    else:
        print(render.config_table(data))
    return 0


def cmd_goto(args: argparse.Namespace) -> int:
    if not args.direct:
        with _client(args) as client:
            return cmd_trajectory.goto(args, client)
    needs_current = args.relative or args.frame == "tool" or (args.quat is None and args.rpy is None)
    with _client(args) as client:
        current = client.latest_state().pose_tool_base if needs_current else None
        pose = build.target_pose([args.x, args.y, args.z], quat=args.quat, rpy=args.rpy, relative=args.relative, frame=args.frame,
                                 current=current)
        cmd_trajectory.cancel_running(client)
        result = client.submit(client.keys.reference, build.pose_reference(pose))
    sent = {"pose_base": msgspec.to_builtins(pose)}
    what = f"reference position {render.vec(pose.position_m)} m, quat {render.vec(pose.quat_wxyz)}"
    return _report(args, result, sent, what)


def cmd_wrench(args: argparse.Namespace) -> int:
    message = build.wrench_command(args.values, args.frame, args.clear)
    with _client(args) as client:
        result = client.submit(client.keys.wrench, message)
    sent = build.given_fields(message)
    return _report(args, result, sent, f"wrench {render.vec(message.wrench, '{:g}')} in the {message.frame} frame")


def cmd_perturb(args: argparse.Namespace, watch_s: float = 0.3) -> int:
    message = build.perturbation(args.values, body=args.body, point=args.point, frame=args.frame,
                                 duration=args.duration, clear=args.clear)
    with _client(args) as client:
        result = client.send_perturbation(message, watch_s)
    key, warnings, reason = result.key, result.warnings, None if result.accepted else result.reason
    if args.json:
        data = {"command": "perturb", "key": key, "accepted": reason is None, "warnings": warnings,
                "sent": build.given_fields(message)}
        if reason is not None:
            data["reason"] = reason
        print_json(data)
    elif reason is None:
        what = "clear" if args.clear else f"{render.vec(message.wrench, '{:g}')} on {message.body} for {message.duration_s:g} s"
        print(f"sent: perturbation {what} (no rejection within {watch_s:g} s)")
        for warning in warnings:
            print(f"warning: {warning}")
    if reason is not None:
        raise CliError(f"rejected by the gateway: {reason}")
    return 0


def cmd_events(args: argparse.Namespace) -> int:
    with _client(args) as client:
        events = client.event_queue()
        started = time.monotonic()
        deadline = None if args.follow else started + args.timeout
        shown = 0
        try:
            while deadline is None or time.monotonic() < deadline:
                wait = 0.2 if deadline is None else max(0.0, min(0.2, deadline - time.monotonic()))
                try:
                    event = events.get(timeout=wait)
                except queue.Empty:
                    continue
                data = event if isinstance(event, dict) else msgspec.to_builtins(event)
                shown += 1
                if args.json:
                    print_json(data)
                else:
                    print(render.event_line(data), flush=True)
        except KeyboardInterrupt:
            pass  # the way to end --follow
        if not shown:  # silence would look like a hang or a broken command; stdout keeps JSON lines only
            print(f"no events on {client.keys.events} in {time.monotonic() - started:.1f} s",
                  file=sys.stderr if args.json else sys.stdout, flush=True)
    return 0


# -- entry point ------------------------------------------------------------------------------------


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except StackError as exc:  # CliError is one
        print(f"impctl: {_one_line(exc)}", file=sys.stderr, flush=True)
        return exc.code
    except (BusError, ConfigError, ValueError) as exc:
        print(f"impctl {args.command}: {_one_line(exc)}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        print("impctl: interrupted", file=sys.stderr, flush=True)
        return 130
    except BrokenPipeError:
        # `impctl events -f | head`: the reader went away; nothing to report.
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
