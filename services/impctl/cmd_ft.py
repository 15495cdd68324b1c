"""impctl commands of the force/torque estimator: ``impctl ft`` shows the estimate, ``--zero`` resets its bias.

Sign and frames, as everywhere in the stack: the wrench the environment applies to the tool, about the
TCP, with base-frame (``base``) or tool-frame (``tool``) components; pressing the tool down on a table
reads a positive base z force.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import msgspec

from common.codec import InvalidMessage, decode, encode
from common.messages import FtWrench, FtZero
from services.impctl import render
from services.impctl.errors import CliError

START_HINT = "is the ft_estimator running? (python -m services.ft_estimator, or check --endpoint, --ns and --robot)"
AXES = ("fx [N]", "fy [N]", "fz [N]", "tx [N m]", "ty [N m]", "tz [N m]")


def _window(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value) or value < 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number of seconds >= 0")
    return value


def _rate(text: str) -> float:
    value = _window(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def register(command) -> None:
    """Add ``impctl ft`` to impctl's parser."""
    p = command("ft", cmd_ft, "show the estimated external wrench at the TCP, or zero its bias",
                "Print the newest estimate on ft/wrench: the wrench the environment applies to the tool, about "
                "the TCP, in the base and the tool frame, with its bias and quality (Jacobian condition number). "
                "--follow prints it live until Ctrl-C; --zero resets the bias (the raw estimate averaged over "
                "--window seconds is subtracted from then on) and prints the new bias.")
    action = p.add_mutually_exclusive_group()
    action.add_argument("--zero", action="store_true", help="reset the bias to the current raw estimate")
    action.add_argument("--clear", action="store_true", help="set the bias to zero")
    action.add_argument("--follow", "-f", action="store_true", help="print the estimate live until Ctrl-C")
    p.add_argument("--window", type=_window, metavar="S",
                   help="averaging window of --zero [s] (default: the estimator's [ft] zero_window_s)")
    p.add_argument("--rate", type=_rate, default=10.0, metavar="HZ", help="lines per second with --follow (default: 10)")


# -- rendering --------------------------------------------------------------------------------------


def wrench_data(w: FtWrench) -> dict[str, Any]:
    return msgspec.to_builtins(w)


def wrench_table(w: FtWrench) -> str:
    quality = "reliable" if w.reliable else "UNRELIABLE"
    lines = [f"ft/wrench at step {w.seq} ({w.torque_source}, {quality}, condition {w.condition_number:.3g}, "
             f"sigma_min {w.sigma_min:.3g}{', zeroing' if w.zeroing else ''})",
             f"{'':<12}" + "".join(f"{a:>11}" for a in AXES)]
    rows = (("base", w.wrench_tool_base), ("tool", w.wrench_tool_tool), ("raw (base)", w.wrench_raw_tool_base),
            ("bias (base)", w.bias_tool_base))
    for name, values in rows:
        lines.append(f"{name:<12}" + "".join(f"{render._num('{:.3f}', v):>11}" for v in values))
    bias_from = f"step {w.bias_seq}" if w.bias_seq else "never zeroed"
    lines.append(f"bias from {bias_from}; residual joint torque {w.tau_residual_nm:.3f} N m")
    lines.append("sign: the wrench the environment applies to the tool, about the TCP")
    return "\n".join(lines)


def wrench_line(w: FtWrench) -> str:
    flag = "" if w.reliable else "  UNRELIABLE"
    return (f"seq {w.seq:>8}  base f {render.vec(w.wrench_tool_base[:3], '{:.3f}')} N  "
            f"t {render.vec(w.wrench_tool_base[3:], '{:.4f}')} N m  cond {w.condition_number:.3g}{flag}")


# -- the command ------------------------------------------------------------------------------------


def _newest(sampler, key: str) -> FtWrench | None:
    _, _, last = sampler.snapshot()
    if last is None:
        return None
    try:
        return decode(last[1], FtWrench)
    except InvalidMessage as exc:
        raise CliError(f"{key}: {exc}") from None


def _wait(sampler, key: str, timeout_s: float, until=lambda w: True) -> FtWrench:
    deadline = time.monotonic() + timeout_s
    while True:
        w = _newest(sampler, key)
        if w is not None and until(w):
            return w
        if time.monotonic() >= deadline:
            if w is None:
                raise CliError(f"no estimate on {key} within {timeout_s:g} s: {START_HINT}")
            raise CliError(f"the estimator on {key} did not finish zeroing within {timeout_s:g} s "
                           f"(newest estimate at step {w.seq}): is the robot state still coming?")
        time.sleep(0.01)


def _zero(args: argparse.Namespace, client) -> int:
    key = client.keys.ft_wrench
    sampler = client.sampler(key)
    before = _wait(sampler, key, args.timeout)
    request = FtZero(window_s=args.window, clear=args.clear, source="impctl")
    replies = client.bus.get(client.keys.ft_zero, payload=encode(request), timeout_s=args.timeout)
    if not replies:
        raise CliError(f"no estimator answered on {client.keys.ft_zero} within {args.timeout:g} s: {START_HINT}")
    for _, payload, ok in replies:
        if not ok:
            raise CliError(f"rejected by the estimator: {payload.decode('utf-8', errors='replace')}")
    try:
        warnings = [str(w) for w in json.loads(replies[0][1]).get("warnings", [])]
    except ValueError:
        warnings = []
    window = args.window if args.window is not None else 0.0
    after = _wait(sampler, key, args.timeout + window,
                  lambda w: w.bias_seq != before.bias_seq and not w.zeroing)
    if args.json:
        print(json.dumps({"command": "ft", "zeroed": not args.clear, "cleared": args.clear, "warnings": warnings,
                          "bias_tool_base": after.bias_tool_base, "bias_seq": after.bias_seq,
                          "wrench_tool_base": after.wrench_tool_base}), flush=True)
    else:
        what = "cleared" if args.clear else "zeroed"
        print(f"{what}: bias force {render.vec(after.bias_tool_base[:3], '{:.3f}')} N, torque "
              f"{render.vec(after.bias_tool_base[3:], '{:.4f}')} N m (base frame), from step {after.bias_seq}")
        for warning in warnings:
            print(f"warning: {warning}")
    return 0


def _follow(args: argparse.Namespace, client) -> int:
    key = client.keys.ft_wrench
    sampler = client.sampler(key)
    _wait(sampler, key, args.timeout)
    last_seq = None
    period = 1.0 / args.rate
    try:
        while True:
            w = _newest(sampler, key)
            if w is not None and w.seq != last_seq:
                last_seq = w.seq
                print(json.dumps(wrench_data(w)) if args.json else wrench_line(w), flush=True)
            time.sleep(period)
    except KeyboardInterrupt:
        pass  # the way to end --follow
    return 0


def cmd_ft(args: argparse.Namespace) -> int:
    from services.impctl.client import Client

    if args.window is not None and not args.zero:
        raise CliError("--window goes with --zero", code=2)
    with Client(args.endpoint, args.ns or "lab", args.robot or "iiwa", args.timeout) as client:
        if args.zero or args.clear:
            return _zero(args, client)
        if args.follow:
            return _follow(args, client)
        key = client.keys.ft_wrench
        w = _wait(client.sampler(key), key, args.timeout)
    print(json.dumps(wrench_data(w)) if args.json else wrench_table(w), flush=True)
    return 0
