"""The zenoh side of impctl: the client of ``impedance_stack`` plus what only impctl shows (``status``).

Inputs go to the controller as a get carrying the payload, so the reply says whether the input was
queued (``{"accepted": true, "warnings": [...]}``) or why it was rejected (an error reply).
"""

from __future__ import annotations

import time
from typing import Any

import msgspec
import numpy as np

from common.codec import InvalidMessage, decode
from common.geometry import rpy_from_quat
from common.messages import ControllerStatus, Event, RobotState
from impedance_stack.client import START_HINT, Robot, Sampler, SubmitResult, refused
from services.impctl.errors import CliError

__all__ = ["START_HINT", "Client", "open_client", "Sampler", "SubmitResult", "refused", "summarize_state", "summarize_status"]


def open_client(args) -> Client:
    """The client session the parsed global options name (``--endpoint``, ``--ns``, ``--robot``, ``--timeout``)."""
    return Client(args.endpoint, args.ns or "lab", args.robot or "iiwa", args.timeout)


class Client(Robot):
    """impctl's session to the router at ``endpoint``, for the robot ``<ns>/<robot>``: messages it sends say
    ``source = "impctl"``."""

    def __init__(self, endpoint: str, ns: str = "lab", robot: str = "iiwa", timeout_s: float = 2.0) -> None:
        super().__init__(endpoint, ns, robot, timeout_s, source="impctl")

    # -- status -------------------------------------------------------------------------------------

    def status(self, window_s: float = 1.0) -> dict[str, Any]:
        """Every service (alive, output rate, last error), the robot state (and its rate over ``window_s``),
        controller status and effective config."""
        state = self.sampler(self.keys.state)
        ctrl = self.sampler(self.keys.controller_status)
        outputs = {name: self.sampler(f"{self.keys.prefix}/{topic}") for name, topic in SERVICE_OUTPUTS.items()
                   if name not in ("gateway", "controller")}
        last_error: dict[str, dict[str, Any]] = {}

        def on_event(key: str, payload: bytes) -> None:
            try:
                event = decode(payload, Event)
            except InvalidMessage:
                return
            if event.level == "error":
                last_error[event.source or "?"] = {"code": event.code, "message": event.message, "seq": event.seq}

        self.bus.subscribe(self.keys.events, on_event)
        t0 = time.monotonic()
        alive = self.alive()
        config = self.effective_config()
        remaining = window_s - (time.monotonic() - t0)
        if remaining > 0:
            time.sleep(remaining)
        samplers = {"gateway": state, "controller": ctrl, **outputs}
        services = {}
        for name in sorted(set(SERVICE_OUTPUTS) | set(alive)):
            sampler = samplers.get(name)
            services[name] = {"alive": name in alive,
                              "output": SERVICE_OUTPUTS.get(name),
                              "rate_hz": _arrival_rate(*sampler.snapshot()) if sampler is not None else None,
                              "last_error": last_error.get(name)}
        out = {
            "endpoint": self.endpoint,
            "prefix": self.keys.prefix,
            "alive": alive,
            "missing": [s for s in ("gateway", "controller", "trajectory") if s not in alive],
            "services": services,
            "state": summarize_state(*state.snapshot()),
            "controller": summarize_status(*ctrl.snapshot()),
            "config": None if config is None else _without_header(msgspec.to_builtins(config)),
        }
        if not alive and out["state"] is None and out["controller"] is None and config is None:
            raise CliError(f"nothing answers for {self.keys.prefix} at {self.endpoint} (no service alive, no state): "
                           f"{START_HINT}")
        return out


#: The key each service publishes steadily, whose arrival rate ``impctl status`` shows.
SERVICE_OUTPUTS = {
    "gateway": "robot/state",
    "controller": "controller/status",
    "trajectory": "trajectory/status",
    "ft_estimator": "ft/wrench",
}


def _arrival_rate(count: int, first: tuple[float, bytes] | None, last: tuple[float, bytes] | None) -> float | None:
    if count < 2 or first is None or last is None or last[0] <= first[0]:
        return None
    return (count - 1) / (last[0] - first[0])


def _without_header(data: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in data.items() if k not in ("seq", "stamp_ns", "source")}


def summarize_state(count: int, first: tuple[float, bytes] | None, last: tuple[float, bytes] | None) -> dict | None:
    """The newest ``RobotState`` as a dict, with the rate measured between the first and last sample."""
    if last is None:
        return None
    try:
        s = decode(last[1], RobotState)
        s0 = decode(first[1], RobotState)
    except InvalidMessage as exc:
        return {"invalid": str(exc)}
    dt = last[0] - first[0]
    rate_hz = (s.seq - s0.seq) / dt if count > 1 and dt > 0 else None
    rtf = (s.stamp_ns - s0.stamp_ns) * 1e-9 / dt if count > 1 and dt > 0 else None
    tcp = s.pose_tool_base
    return {
        "seq": s.seq,
        "stamp_ns": s.stamp_ns,
        "mode": s.mode,
        "holding": s.holding,
        "gravity_compensated": s.gravity_compensated,
        "tcp": {"position_m": tcp.position_m, "quat_wxyz": tcp.quat_wxyz,
                "rpy_rad": [float(v) for v in rpy_from_quat(tcp.quat_wxyz)]},
        "q_rad": s.q_rad,
        "cycles": {"fresh": s.cycles_fresh, "late": s.cycles_late, "missed": s.cycles_missed},
        "rate_hz": rate_hz,
        "realtime_factor": rtf,
        "samples": count,
        "window_s": dt,
    }


def summarize_status(count: int, first: tuple[float, bytes] | None, last: tuple[float, bytes] | None) -> dict | None:
    """The newest ``ControllerStatus`` as a dict with the pose error norms."""
    del count, first
    if last is None:
        return None
    try:
        s = decode(last[1], ControllerStatus)
    except InvalidMessage as exc:
        return {"invalid": str(exc)}
    error = np.asarray(s.pose_error)
    return {
        "seq": s.seq,
        "pose_error_m": float(np.linalg.norm(error[:3])),
        "pose_error_rad": float(np.linalg.norm(error[3:])),
        "pose_error": s.pose_error,
        "stiffness_effective": s.stiffness_effective,
        "damping_effective": s.damping_effective,
        "stiffness_nullspace_effective": s.stiffness_nullspace_effective,
        "wrench_commanded_base": s.wrench_commanded_base,
        "rate_limited": s.rate_limited,
        "torque_limited": s.torque_limited,
        "tick_compute_us": s.tick_compute_us,
        "pose_error_true": s.pose_error_true,
        "error_clamped": s.error_clamped,
        "saturated": s.saturated,
    }
