"""The zenoh side of impctl: one client session, confirming submits, samplers of keys, status.

Inputs go to the controller as a get carrying the payload, so the reply says whether the input was
queued (``{"accepted": true, "warnings": [...]}``) or why it was rejected (an error reply).
"""

from __future__ import annotations

import json
import queue
import re
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from common.bus import BusError
from common.codec import InvalidMessage, decode, encode
from common.config import BusConfig
from common.geometry import rpy_from_quat
from common.keys import Keys
from common.messages import ControllerConfig, ControllerStatus, Event, Message, RobotState
from services.impctl.errors import CliError

START_HINT = "start the stack with `impctl sim` (or check --endpoint/IMP_ENDPOINT, --ns and --robot)"


@dataclass
class SubmitResult:
    key: str
    accepted: bool
    warnings: list[str] = field(default_factory=list)
    reason: str = ""


class Sampler:
    """Keeps the first and the newest raw payload of a key, their wall times and a count.

    The callback runs on zenoh's thread and only stores bytes: decoding waits until asked for.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.count = 0
        self.first: tuple[float, bytes] | None = None
        self.last: tuple[float, bytes] | None = None
        self.arrived = threading.Event()

    def __call__(self, key: str, payload: bytes) -> None:
        now = time.monotonic()
        with self._lock:
            self.count += 1
            if self.first is None:
                self.first = (now, payload)
            self.last = (now, payload)
        self.arrived.set()

    def reset(self) -> None:
        with self._lock:
            self.count, self.first, self.last = 0, None, None
        self.arrived.clear()

    def snapshot(self) -> tuple[int, tuple[float, bytes] | None, tuple[float, bytes] | None]:
        with self._lock:
            return self.count, self.first, self.last


def refused(endpoint: str) -> bool:
    """True when a ``tcp/host:port`` endpoint refuses connections now (fails fast, before zenoh's timeout)."""
    match = re.fullmatch(r"tcp/\[?([^\]]+?)\]?:(\d+)", endpoint.strip())
    if not match:
        return False
    try:
        with socket.create_connection((match.group(1), int(match.group(2))), timeout=1.0):
            return False
    except ConnectionRefusedError:
        return True
    except OSError:
        return False  # unknown (a timeout, a name that does not resolve): let zenoh decide


class Client:
    """One zenoh client session to the router at ``endpoint``, for the robot ``<ns>/<robot>``."""

    def __init__(self, endpoint: str, ns: str = "lab", robot: str = "iiwa", timeout_s: float = 2.0) -> None:
        from common.bus import ZenohBus  # zenoh is imported only when a command talks to the stack

        self.endpoint = endpoint
        self.keys = Keys(ns, robot)
        self.timeout_s = timeout_s
        if refused(endpoint):
            raise CliError(f"cannot reach the zenoh router at {endpoint} (connection refused): {START_HINT}")
        try:
            self.bus = ZenohBus(BusConfig(endpoint=endpoint), mode="client")
        except BusError:
            raise CliError(f"cannot reach the zenoh router at {endpoint}: {START_HINT}") from None
        self._samplers: dict[str, Sampler] = {}
        self._publishers: dict[str, Any] = {}

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- reading ------------------------------------------------------------------------------------

    def sampler(self, key: str) -> Sampler:
        """The sampler of ``key``, subscribed on first use (subscriptions live as long as the session)."""
        if key not in self._samplers:
            self._samplers[key] = Sampler()
            self.bus.subscribe(key, self._samplers[key])
        return self._samplers[key]

    def latest_state(self, timeout_s: float | None = None) -> RobotState:
        """The newest ``robot/state``; waits up to the timeout for one."""
        sampler = self.sampler(self.keys.state)
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        if not sampler.arrived.wait(timeout_s):
            raise CliError(f"no robot state on {self.keys.state} within {timeout_s:g} s: is the gateway running? "
                           f"({START_HINT})")
        _, _, last = sampler.snapshot()
        try:
            return decode(last[1], RobotState)
        except InvalidMessage as exc:
            raise CliError(f"{self.keys.state}: {exc}") from None

    def alive(self, timeout_s: float | None = None) -> list[str]:
        """Names of the services whose liveliness tokens are up."""
        timeout_s = min(self.timeout_s, 1.0) if timeout_s is None else timeout_s
        return sorted(key.rsplit("/", 1)[-1] for key in self.bus.alive(self.keys.alive_all, timeout_s=timeout_s))

    def effective_config(self) -> ControllerConfig | None:
        """The controller's effective config (a get without payload), or ``None`` if none answered."""
        for _, payload, ok in self.bus.get(self.keys.controller_config, timeout_s=self.timeout_s):
            if ok:
                try:
                    return decode(payload, ControllerConfig)
                except InvalidMessage:
                    continue
        return None

    # -- writing ------------------------------------------------------------------------------------

    def submit(self, key: str, message: Message) -> SubmitResult:
        """Submit an input with a confirming get; raises ``CliError`` when nobody answers."""
        replies = self.bus.get(key, payload=encode(message), timeout_s=self.timeout_s)
        if not replies:
            raise CliError(f"no controller answered on {key} within {self.timeout_s:g} s: {START_HINT}")
        for _, payload, ok in replies:
            if not ok:
                return SubmitResult(key, False, reason=payload.decode("utf-8", errors="replace"))
        try:
            body = json.loads(replies[0][1])
        except ValueError:
            return SubmitResult(key, False, reason=f"unexpected reply: {replies[0][1][:200]!r}")
        return SubmitResult(key, bool(body.get("accepted", False)), [str(w) for w in body.get("warnings", [])])

    def put(self, key: str, message: Message) -> None:
        if key not in self._publishers:
            self._publishers[key] = self.bus.publisher(key, control=True)
        self._publishers[key](encode(message))

    def event_queue(self) -> queue.Queue:
        """Events from now on, decoded (an invalid one arrives as a dict with the reason)."""
        events: queue.Queue = queue.Queue()

        def on_event(key: str, payload: bytes) -> None:
            try:
                events.put(decode(payload, Event))
            except InvalidMessage as exc:
                events.put({"key": key, "invalid": str(exc), "payload": payload.decode("utf-8", errors="replace")})

        self.bus.subscribe(self.keys.events, on_event)
        return events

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
