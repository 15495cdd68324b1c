"""Human-readable output of impctl (``--json`` prints the same data as JSON instead)."""

from __future__ import annotations

import math
from typing import Any


def vec(values: list[float] | None, fmt: str = "{:.4f}") -> str:
    if values is None:
        return "-"
    return "[" + " ".join(_num(fmt, v) for v in values) + "]"


def _num(fmt: str, v: float) -> str:
    text = fmt.format(v)
    try:
        return fmt.format(0.0) if float(text) == 0.0 else text  # no "-0.0000"
    except ValueError:
        return text


def _value(v: Any) -> str:
    if isinstance(v, list):
        return vec(v, "{:g}")
    return str(v)


def status_table(data: dict[str, Any]) -> str:
    lines = [f"{data['prefix']} at {data['endpoint']}"]
    alive = ", ".join(data["alive"]) or "none"
    missing = f"   (not alive: {', '.join(data['missing'])})" if data["missing"] else ""
    lines.append(f"{'services':<12}{alive}{missing}")
    for name, svc in data.get("services", {}).items():
        rate = "-" if svc["rate_hz"] is None else f"{svc['rate_hz']:.0f} Hz"
        error = svc["last_error"]
        said = f"  last error: {error['code']}: {error['message'][:80]}" if error else ""
        lines.append(f"{'':<12}{name:<14}{'alive' if svc['alive'] else 'NOT ALIVE':<10} "
                     f"{rate:>8} on {svc['output'] or '-'}{said}")
    s = data["state"]
    if s is None:
        lines.append(f"{'robot':<12}no state received")
    elif "invalid" in s:
        lines.append(f"{'robot':<12}invalid state: {s['invalid']}")
    else:
        rate = "-" if s["rate_hz"] is None else f"{s['rate_hz']:.0f} Hz ({s['realtime_factor']:.2f}x real time)"
        rpy = [math.degrees(v) for v in s["tcp"]["rpy_rad"]]
        c = s["cycles"]
        lines += [
            f"{'robot':<12}seq {s['seq']}  mode {s['mode']}  holding {'YES' if s['holding'] else 'no'}  "
            f"gravity compensated {'yes' if s['gravity_compensated'] else 'no'}",
            f"{'':<12}tcp {vec(s['tcp']['position_m'])} m  quat {vec(s['tcp']['quat_wxyz'])}  rpy {vec(rpy, '{:.1f}')} deg",
            f"{'':<12}cycles fresh {c['fresh']}  late {c['late']}  missed {c['missed']}  "
            f"rate {rate} over {s['window_s']:.1f} s",
        ]
    ctrl = data["controller"]
    if ctrl is None:
        lines.append(f"{'controller':<12}no status received")
    elif "invalid" in ctrl:
        lines.append(f"{'controller':<12}invalid status: {ctrl['invalid']}")
    else:
        k, d = ctrl["stiffness_effective"], ctrl["damping_effective"]
        flags = [f for f in ("rate_limited", "torque_limited") if ctrl[f]]
        lines += [
            f"{'controller':<12}|error| {ctrl['pose_error_m'] * 1e3:.2f} mm  {math.degrees(ctrl['pose_error_rad']):.2f} deg  "
            f"tick {ctrl['tick_compute_us']:.0f} us{'  ' + ', '.join(flags) if flags else ''}",
            f"{'':<12}stiffness {vec(k[:3], '{:.0f}')} N/m  {vec(k[3:], '{:.1f}')} N m/rad  "
            f"nullspace {ctrl['stiffness_nullspace_effective']:.1f} N m/rad",
            f"{'':<12}damping   {vec(d[:3], '{:.1f}')} N s/m  {vec(d[3:], '{:.2f}')} N m s/rad",
        ]
        if ctrl.get("pose_error_true") is not None:
            true = ctrl["pose_error_true"]
            flags = ("  CLAMPED" if ctrl["error_clamped"] else "") + ("  SATURATED (see events)" if ctrl["saturated"] else "")
            lines.append(f"{'':<12}true error {math.hypot(*true[:3]) * 1e3:.2f} mm  "
                         f"{math.degrees(math.hypot(*true[3:])):.2f} deg{flags}")
    config = data["config"]
    if config is None:
        lines.append(f"{'config':<12}no answer on controller/config")
    else:
        width = max(len(name) for name in config)
        for i, (name, value) in enumerate(config.items()):
            lines.append(f"{'config' if i == 0 else '':<12}{name:<{width}}  {_value(value)}")
    return "\n".join(lines)


def config_table(config: dict[str, Any]) -> str:
    width = max(len(name) for name in config)
    return "\n".join(f"{name:<{width}}  {_value(value)}" for name, value in config.items())


def event_line(event: dict[str, Any]) -> str:
    if "invalid" in event:
        return f"invalid event on {event['key']}: {event['invalid']}"
    where = f" {event['key']}" if event.get("key") else ""
    seq = f" seq {event['seq']}" if event.get("seq") else ""
    return f"{event['level']:<8}{event['code']:<18}{event['source']}{where}{seq}: {event['message']}"


def sim_line(state: dict[str, Any] | None) -> str:
    """The launcher's live status line."""
    if state is None:
        return "no robot state yet"
    if "invalid" in state:
        return f"invalid state: {state['invalid']}"
    rate = "-" if state["rate_hz"] is None else f"{state['rate_hz']:.0f} Hz ({state['realtime_factor']:.2f}x)"
    c = state["cycles"]
    cycles = f"  fresh/late/missed {c['fresh']}/{c['late']}/{c['missed']}" if state["mode"] == "realtime" else ""
    return (f"seq {state['seq']}  {rate}  tcp {vec(state['tcp']['position_m'], '{:.3f}')} m  "
            f"holding {'YES' if state['holding'] else 'no'}{cycles}")


def progress_line(status) -> str:
    """One line for a running goal: a bar of the time progress, path progress, remaining error."""
    width = 30
    filled = int(round(status.progress_time * width))
    bar = "#" * filled + "-" * (width - filled)
    return (f"{status.goal_id} [{bar}] {status.progress_time * 100:5.1f}% time, {status.progress_path * 100:5.1f}% path, "
            f"{status.time_elapsed_s:6.2f}/{status.time_total_s:.2f} s, error {status.error_position_m * 1e3:7.2f} mm "
            f"{status.error_rotation_rad:.4f} rad, {status.state:<9}")


def progress_summary(status) -> str:
    """The end of a goal in one line."""
    text = (f"goal {status.goal_id or status.overlay_id} after {status.time_elapsed_s:.2f} s (planned "
            f"{status.time_total_s:.2f} s), error {status.error_position_m * 1e3:.2f} mm, {status.error_rotation_rad:.4f} rad")
    return text + (f": {status.reason}" if status.reason else "")
