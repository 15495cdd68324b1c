"""impctl commands of the FRI backend: ``impctl resume`` ends a hold that needs a person; ``impctl fri`` shows the
FRI session (and, against fri-mock, starts or stops commanding).

The FRI gateway holds the arm (zero overlay torque, joint position following the measurement) after the
robot's session re-enters COMMANDING_ACTIVE and after a joint went over the velocity guard; only an explicit
resume (a confirming get on ``gateway/resume``) lets the controller's torques back in, ramped.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import msgspec

from common.codec import encode
from common.messages import FriMockControl, FriResume, FriStatus
from services.impctl.errors import CliError

START_HINT = "is the FRI gateway running? (python -m services.gateway with [gateway] backend = \"fri\")"


def register(command) -> None:
    """Add ``impctl resume`` and ``impctl fri`` to impctl's parser."""
    p = command("resume", cmd_resume, "let the controller's torques back in after an FRI hold (re-entry, velocity guard)",
                "After the robot re-enters commanding, or after a joint went too fast, the FRI gateway holds the arm "
                "with zero overlay torque until told to resume; the torques then ramp in. Refused (exit 1) when no such "
                "hold is active or the session is not commanding.")
    p.add_argument("--reason", default="", help="recorded with the resume event")
    p = command("fri", cmd_fri, "show the FRI session: state, quality, hold, command age, reply latency",
                "Print the FRI part of the newest robot state. With fri-mock, --start/--stop/--close/--open drive the "
                "emulated robot application (fri_mock/control).")
    action = p.add_mutually_exclusive_group()
    for name in ("start", "stop", "close", "open"):
        action.add_argument(f"--{name}", dest="mock_action", action="store_const", const=name,
                            help=f"fri-mock: {name} {'commanding' if name in ('start', 'stop') else 'the session'}")


def _client(args: argparse.Namespace):
    from services.impctl.client import open_client

    return open_client(args)


def _confirm(client, key: str, message, what: str) -> str:
    """A confirming get; returns the answer's message or raises ``CliError`` with the refusal."""
    replies = client.bus.get(key, payload=encode(message), timeout_s=client.timeout_s)
    if not replies:
        raise CliError(f"no {what} answered on {key} within {client.timeout_s:g} s: {START_HINT}")
    _, payload, ok = replies[0]
    text = payload.decode("utf-8", errors="replace")
    if not ok:
        raise CliError(f"refused by the {what}: {text}")
    try:
        return str(json.loads(payload).get("message", ""))
    except ValueError:
        return text


def cmd_resume(args: argparse.Namespace) -> int:
    with _client(args) as client:
        message = _confirm(client, client.keys.gateway_resume, FriResume(source="impctl", reason=args.reason), "gateway")
        key = client.keys.gateway_resume
    if args.json:
        print(json.dumps({"command": "resume", "key": key, "accepted": True, "message": message}), flush=True)
    else:
        print(f"accepted: {message}")
    return 0


def fri_lines(fri: FriStatus, holding: bool) -> list[str]:
    age = "none" if fri.command_age_s is None else f"{fri.command_age_s * 1e3:.1f} ms"
    hold = fri.hold_reason or "none (controller torques applied)"
    return [
        f"FRI {fri.version}: {fri.session_state}, quality {fri.quality}, safety {fri.safety_state}, "
        f"drives {fri.drive_state or '?'}",
        f"modes: command {fri.command_mode or '?'}, control {fri.control_mode or '?'}, operation {fri.operation_mode or '?'}",
        f"send period {fri.send_period_s * 1e3:g} ms x {fri.receive_multiplier}; robot counter {fri.robot_sequence_counter}, "
        f"client counter {fri.client_sequence_counter}",
        f"hold: {hold}{'' if holding == bool(fri.hold_reason) else ' (inconsistent)'}; torque ramp {fri.torque_ramp:.2f}; "
        f"command age {age}",
        f"reply latency {fri.reply_latency_us:.0f} us; datagrams rejected {fri.datagrams_rejected}, "
        f"monitoring messages lost {fri.monitoring_lost}",
    ]


def cmd_fri(args: argparse.Namespace) -> int:
    with _client(args) as client:
        if args.mock_action:
            message = _confirm(client, client.keys.fri_mock_control, FriMockControl(action=args.mock_action, source="impctl"),
                               "fri-mock")
            if args.json:
                print(json.dumps({"command": "fri", "action": args.mock_action, "accepted": True, "message": message}))
            else:
                print(f"accepted: {message}")
            return 0
        state = client.latest_state()
    if state.fri is None:
        raise CliError(f"the robot state on {client.keys.state} has no FRI part: the gateway runs the simulated robot")
    if args.json:
        data: dict[str, Any] = {"seq": state.seq, "holding": state.holding, "fri": msgspec.to_builtins(state.fri)}
        print(json.dumps(data), flush=True)
    else:
        print("\n".join(fri_lines(state.fri, state.holding)))
    return 0
