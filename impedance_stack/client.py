"""The client of a running stack: one zenoh session, typed messages, confirmed inputs.

Reading: the newest robot state, every state as it comes, the controller's status and effective config, the
estimated external wrench, events. Writing: every input goes as a get carrying the payload, so the reply says
whether the service queued it (with the warnings of any value it saturated to the shared bounds) or why it
rejected it whole; the high-level methods raise ``Rejected`` then, the low-level ``submit`` returns the outcome.
``impctl`` is built on this class.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from common.bus import Bus, BusError
from common.codec import InvalidMessage, decode, encode
from common.config import BusConfig
from common.keys import Keys
from common.messages import (
    TRAJECTORY_END_STATES,
    ControllerConfig,
    ControllerStatus,
    Event,
    FtWrench,
    Message,
    Perturbation,
    Pose,
    RobotState,
    TrajectoryCancel,
    TrajectoryGoal,
    TrajectoryOverlay,
    TrajectoryStatus,
    WrenchCommand,
)
from impedance_stack.errors import GoalFailed, NoAnswer, NotSettled, Rejected, StackError, Unreachable

START_HINT = "start the stack with `impctl up` (or check --endpoint/IMP_ENDPOINT, --ns and --robot)"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass
class SubmitResult:
    """The outcome of a confirmed input: accepted (with warnings) or rejected (with the reason)."""

    key: str
    accepted: bool
    warnings: list[str] = field(default_factory=list)
    reason: str = ""


@dataclass
class GoalReply:
    """The trajectory service's answer to a goal or overlay: its id, planned duration and warnings."""

    id: str
    duration_s: float | None
    warnings: list[str]
    status: TrajectoryStatus | None = None
    """The final status, when waited for."""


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


class Subscription(queue.Queue):
    """Payloads of one key from the moment it was made, decoded to ``type_`` on the reader's side (an invalid
    one arrives as a dict with the reason). Holds at most ``maxsize`` (a reader that falls behind loses the
    oldest, counted in ``dropped``); ``close`` ends it."""

    def __init__(self, fanout: _Fanout, type_: type[Message], maxsize: int) -> None:
        super().__init__(maxsize)
        self._fanout, self.type = fanout, type_
        self.dropped = 0

    def offer(self, key: str, payload: bytes) -> None:
        while True:
            try:
                self.put_nowait((key, payload))
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self.get_nowait()
                    self.dropped += 1

    def get(self, block: bool = True, timeout: float | None = None):
        """The next message (``queue.Empty`` when none comes within ``timeout``)."""
        key, payload = super().get(block, timeout)
        try:
            return decode(payload, self.type)
        except InvalidMessage as exc:
            return {"key": key, "invalid": str(exc), "payload": payload.decode("utf-8", errors="replace")}

    def close(self) -> None:
        self._fanout.remove(self)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Fanout:
    """One bus subscription of a key handing every payload to the open ``Subscription``s of it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscriptions: list[Subscription] = []

    def __call__(self, key: str, payload: bytes) -> None:
        with self._lock:
            subscriptions = list(self._subscriptions)
        for subscription in subscriptions:
            subscription.offer(key, payload)

    def add(self, subscription: Subscription) -> None:
        with self._lock:
            self._subscriptions.append(subscription)

    def remove(self, subscription: Subscription) -> None:
        with self._lock, contextlib.suppress(ValueError):
            self._subscriptions.remove(subscription)


def refused(endpoint: str) -> bool:
    """True when a ``tcp/host:port`` endpoint refuses connections now (fails fast, before zenoh's timeout)."""
    match = re.fullmatch(r"(?:tcp|tls)/\[?([^\]]+?)\]?:(\d+)", endpoint.strip())
    if not match:
        return False
    try:
        with socket.create_connection((match.group(1), int(match.group(2))), timeout=1.0):
            return False
    except ConnectionRefusedError:
        return True
    except OSError:
        return False  # unknown (a timeout, a name that does not resolve): let zenoh decide


_zenoh_config_lock = threading.Lock()


def _open_bus(endpoint: str, zenoh_config: str | Path | None):
    """A zenoh client session to ``endpoint``; with ``zenoh_config`` (a zenoh JSON5 file, e.g. one holding the
    user and password of a secured router) that file configures the session, as ``ZENOH_CONFIG`` does."""
    from common.bus import ZenohBus  # zenoh is imported only when a client connects

    if zenoh_config is None:
        return ZenohBus(BusConfig(endpoint=endpoint), mode="client")
    path = Path(zenoh_config)
    if not path.is_file():
        raise Unreachable(f"zenoh config {path}: no such file")
    with _zenoh_config_lock:  # the bus reads ZENOH_CONFIG while it opens; nothing else changes it meanwhile
        before = os.environ.get("ZENOH_CONFIG")
        os.environ["ZENOH_CONFIG"] = str(path)
        try:
            return ZenohBus(BusConfig(endpoint=endpoint), mode="client")
        finally:
            if before is None:
                os.environ.pop("ZENOH_CONFIG", None)
            else:
                os.environ["ZENOH_CONFIG"] = before


def confirming_get(bus: Bus, key: str, message: Message, timeout_s: float) -> SubmitResult | None:
    """Submit ``message`` on ``key`` with a get that carries it: the answer as accepted (with the saturation warnings)
    or rejected (with the reason), or ``None`` when nobody answered within ``timeout_s`` [s] (what that means is the
    caller's to say: the client raises, the live view shows it)."""
    replies = bus.get(key, payload=encode(message), timeout_s=timeout_s)
    if not replies:
        return None
    for _, payload, ok in replies:
        if not ok:
            return SubmitResult(key, False, reason=payload.decode("utf-8", errors="replace"))
    try:
        body = json.loads(replies[0][1])
    except ValueError:
        return SubmitResult(key, False, reason=f"unexpected reply: {replies[0][1][:200]!r}")
    return SubmitResult(key, bool(body.get("accepted", False)), [str(w) for w in body.get("warnings", [])])


def _stiffness_of(update: ControllerConfig) -> dict[str, Any]:
    """The stiffness fields ``update`` sets, as the controller holds them after saturating to its bounds."""
    from common.bounds import saturate_fields

    return saturate_fields(update, [], ("stiffness_translational_n_m", "stiffness_rotational_nm_rad",
                                        "stiffness_nullspace_nm_rad"))


def effective_config(bus: Bus, key: str, timeout_s: float) -> ControllerConfig | None:
    """The controller's effective config from a get on ``key`` (the read-only ``controller/effective_config``), or
    ``None`` if none answered."""
    for _, payload, ok in bus.get(key, timeout_s=timeout_s):
        if ok:
            try:
                return decode(payload, ControllerConfig)
            except InvalidMessage:
                continue
    return None


class Robot:
    """A client session to the router at ``endpoint``, for the robot ``<ns>/<robot>``.

    ``timeout_s`` bounds every wait for an answer or a message (each method can take its own). ``zenoh_config``:
    a zenoh config file for the session (credentials of a secured router; its endpoints then apply).
    ``source`` names this client in the header of what it sends (and so in events and recordings).
    """

    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, ns: str = "lab", robot: str = "iiwa", timeout_s: float = 2.0,
                 *, zenoh_config: str | Path | None = None, source: str = "api") -> None:
        self.endpoint = endpoint
        self.keys = Keys(ns, robot)
        self.timeout_s = timeout_s
        self.source = source
        if zenoh_config is None and refused(endpoint):
            raise Unreachable(f"cannot reach the zenoh router at {endpoint} (connection refused): {START_HINT}")
        try:
            self.bus = _open_bus(endpoint, zenoh_config)
        except BusError as exc:  # the router is there but refused us (credentials, TLS): the bus says why
            raise Unreachable(str(exc)) from None
        self._samplers: dict[str, Sampler] = {}
        self._fanouts: dict[str, _Fanout] = {}
        self._publishers: dict[str, Any] = {}

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> Robot:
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

    def subscribe(self, key: str, type_: type[Message], maxsize: int = 10000) -> Subscription:
        """Every message on ``key`` from now on (see ``Subscription``); close it when done."""
        if key not in self._fanouts:
            self._fanouts[key] = _Fanout()
            self.bus.subscribe(key, self._fanouts[key])
        subscription = Subscription(self._fanouts[key], type_, maxsize)
        self._fanouts[key].add(subscription)
        return subscription

    def _newest(self, key: str, type_: type[Message], what: str, timeout_s: float | None):
        sampler = self.sampler(key)
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        if not sampler.arrived.wait(timeout_s):
            raise NoAnswer(f"no {what} on {key} within {timeout_s:g} s: {START_HINT}")
        _, _, last = sampler.snapshot()
        try:
            return decode(last[1], type_)
        except InvalidMessage as exc:
            raise StackError(f"{key}: {exc}") from None

    def latest_state(self, timeout_s: float | None = None) -> RobotState:
        """The newest ``robot/state``; waits up to the timeout for one."""
        sampler = self.sampler(self.keys.state)
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        if not sampler.arrived.wait(timeout_s):
            raise NoAnswer(f"no robot state on {self.keys.state} within {timeout_s:g} s: is the gateway running? "
                           f"({START_HINT})")
        return self._newest(self.keys.state, RobotState, "robot state", 0.0)

    state = latest_state

    def states(self, count: int | None = None, timeout_s: float | None = None) -> Iterator[RobotState]:
        """Every robot state from now on, in order, ``count`` of them (or until the loop stops); raises
        ``NoAnswer`` when none comes within the timeout."""
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        with self.subscribe(self.keys.state, RobotState) as subscription:
            n = 0
            while count is None or n < count:
                try:
                    state = subscription.get(timeout=timeout_s)
                except queue.Empty:
                    raise NoAnswer(f"no robot state on {self.keys.state} within {timeout_s:g} s: {START_HINT}") from None
                if isinstance(state, RobotState):
                    n += 1
                    yield state

    def controller_status(self, timeout_s: float | None = None) -> ControllerStatus:
        """The newest ``controller/status``: pose error, effective gains, commanded wrench, torques."""
        return self._newest(self.keys.controller_status, ControllerStatus, "controller status", timeout_s)

    def wrench_estimate(self, timeout_s: float | None = None) -> FtWrench:
        """The newest estimate of the external wrench at the TCP (``ft/wrench``, the FT estimator's)."""
        return self._newest(self.keys.ft_wrench, FtWrench, "wrench estimate", timeout_s)

    def trajectory_status(self, timeout_s: float | None = None) -> TrajectoryStatus:
        return self._newest(self.keys.trajectory_status, TrajectoryStatus, "trajectory status", timeout_s)

    def alive(self, timeout_s: float | None = None) -> list[str]:
        """Names of the services whose liveliness tokens are up."""
        timeout_s = min(self.timeout_s, 1.0) if timeout_s is None else timeout_s
        return sorted(key.rsplit("/", 1)[-1] for key in self.bus.alive(self.keys.alive_all, timeout_s=timeout_s))

    def effective_config(self) -> ControllerConfig | None:
        """The controller's effective config, or ``None`` if none answered. Read on the read-only key, which a viewer
        may get on a secured router (a get on ``controller/config`` is an operator's: with a payload it is an update)."""
        return effective_config(self.bus, self.keys.controller_effective_config, self.timeout_s)

    def config(self) -> ControllerConfig:
        """The controller's effective config; ``NoAnswer`` when no controller answers."""
        config = self.effective_config()
        if config is None:
            raise NoAnswer(f"no controller answered on {self.keys.controller_effective_config}: {START_HINT}")
        return config

    def event_queue(self) -> Subscription:
        """Events from now on, decoded (an invalid one arrives as a dict with the reason)."""
        return self.subscribe(self.keys.events, Event)

    events = event_queue

    # -- writing: the low level ---------------------------------------------------------------------

    def _stamped(self, message: Message) -> Message:
        return msgspec.structs.replace(message, source=self.source) if not message.source else message

    def submit(self, key: str, message: Message) -> SubmitResult:
        """Submit an input with a confirming get; raises ``NoAnswer`` when nobody answers, returns the outcome."""
        result = confirming_get(self.bus, key, message, self.timeout_s)
        if result is None:
            raise NoAnswer(f"no controller answered on {key} within {self.timeout_s:g} s: {START_HINT}")
        return result

    def put(self, key: str, message: Message) -> None:
        """Publish without confirmation (inputs that have no confirming get, such as a perturbation)."""
        if key not in self._publishers:
            self._publishers[key] = self.bus.publisher(key, control=True)
        self._publishers[key](encode(message))

    def request(self, key: str, message: Message, service: str, hint: str = START_HINT) -> dict[str, Any]:
        """A confirming get to a service that answers with a JSON object; returns it, or raises ``Rejected``
        with the service's reason (``NoAnswer`` when none answers)."""
        replies = self.bus.get(key, payload=encode(message), timeout_s=self.timeout_s)
        if not replies:
            raise NoAnswer(f"no {service} answered on {key} within {self.timeout_s:g} s: {hint}")
        _, payload, ok = replies[0]
        if not ok:
            reason = payload.decode("utf-8", errors="replace")
            raise Rejected(f"rejected by the {service}: {reason}", key=key, reason=reason)
        try:
            return json.loads(payload)
        except ValueError:
            raise StackError(f"unexpected reply from {key}: {payload[:200]!r}") from None

    # -- the controller -----------------------------------------------------------------------------

    def _confirmed(self, key: str, message: Message, who: str = "controller") -> list[str]:
        result = self.submit(key, self._stamped(message))
        if not result.accepted:
            reason = result.reason or "no reason given"
            raise Rejected(f"rejected by the {who}: {reason}", key=key, reason=reason)
        return result.warnings

    def configure(self, update: ControllerConfig | None = None, *, wait: bool = False, tolerance: float = 0.01,
                  **fields: Any) -> list[str]:
        """A partial config update (a ``ControllerConfig`` or its fields by name; unset fields stay as they are).
        Returns the controller's warnings (values saturated to their bounds); raises ``Rejected``.

        ``wait``: return only once the update is in force and the filtered stiffness has reached it
        (``wait_gains``; ``stiffness_filter_s`` sets how long that takes)."""
        from services.impctl.build import config_update

        if update is None:
            update = config_update(**fields)
        elif fields:
            raise ValueError("give a ControllerConfig or fields, not both")
        warnings = self._confirmed(self.keys.controller_config, update)
        if wait:
            self.wait_gains(tolerance, update=update)
        return warnings

    def wait_gains(self, tolerance: float = 0.01, timeout_s: float | None = None, *,
                   update: ControllerConfig | None = None) -> ControllerStatus:
        """Wait until the controller's filtered stiffness has reached its config in force: each of the six Cartesian
        stiffnesses and the nullspace one within ``tolerance`` of its target (relative; 1e-9 absolute for a zero).
        With ``update`` (accepted, which the controller applies at its next step), first until the config in force
        holds its stiffness, saturated as the controller saturates it. Returns the status that showed it;
        ``NotSettled`` naming the gain farthest from its target when ``timeout_s`` (the client's) passes."""
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        expected = _stiffness_of(update) if update is not None else {}
        while True:
            config = self.config()
            held = {name: getattr(config, name) for name in expected}
            if held == expected:
                break
            if time.monotonic() > deadline:
                raise NotSettled(f"the controller's config in force did not take the update within {timeout_s:g} s "
                                 f"(it holds {held}, the update {expected})")
            time.sleep(0.01)
        names = [f"{axis} stiffness" for axis in ("x", "y", "z", "rx", "ry", "rz")] + ["nullspace stiffness"]
        target = [*config.stiffness_translational_n_m, *config.stiffness_rotational_nm_rad,
                  config.stiffness_nullspace_nm_rad]
        status = None
        while True:
            remaining = deadline - time.monotonic()
            try:
                status = self.controller_status(timeout_s=max(remaining, 0.0))
            except NoAnswer:
                status = None
            if status is not None:
                got = [*status.stiffness_effective, status.stiffness_nullspace_effective]
                gaps = [abs(g - t) / abs(t) if t else abs(g) / 1e-9 for g, t in zip(got, target, strict=True)]
                worst = max(range(len(gaps)), key=gaps.__getitem__)
                if gaps[worst] <= tolerance:
                    return status
            if remaining <= 0.0:
                where = ("no controller status arrived" if status is None else
                         f"{names[worst]} {got[worst]:.6g} of {target[worst]:.6g}")
                raise NotSettled(f"the controller's stiffness did not settle to within {tolerance:g} of its config in "
                                 f"{timeout_s:g} s: {where}", status)
            time.sleep(0.005)

    def set_stiffness(self, translational: float | Sequence[float] | None = None,
                      rotational: float | Sequence[float] | None = None, nullspace: float | None = None, *,
                      wait: bool = False) -> list[str]:
        """Cartesian stiffness [N/m], [N m/rad] (one value: all three axes) and nullspace stiffness [N m/rad];
        ``wait`` as ``configure``'s."""
        from services.impctl.build import stiffness_update

        return self.configure(stiffness_update(_axes(translational), _axes(rotational), nullspace), wait=wait)

    def set_damping(self, translational: float | Sequence[float] | None = None,
                    rotational: float | Sequence[float] | None = None, nullspace: float | None = None,
                    design: str | None = None) -> list[str]:
        """Damping factors (1 = critical) and the design (``inertia`` or ``unit_mass``)."""
        from services.impctl.build import damping_update

        return self.configure(damping_update(_axes(translational), _axes(rotational), nullspace, design))

    def set_nullspace(self, stiffness: float | None = None, target_rad: Sequence[float] | None = None,
                      damping: float | None = None, projector: str | None = None) -> list[str]:
        from services.impctl.build import nullspace_update

        return self.configure(nullspace_update(stiffness, target_rad, damping, projector))

    def set_reference(self, pose: Pose, *, cancel_trajectory: bool = True) -> list[str]:
        """A step reference straight to the controller (filtered with ``reference_filter_s``); a running
        trajectory is cancelled first, so nothing else writes the reference afterwards."""
        from services.impctl.build import pose_reference

        if cancel_trajectory:
            self.cancel_running()
        return self._confirmed(self.keys.reference, pose_reference(pose))

    def set_wrench(self, wrench: Sequence[float], frame: str = "base") -> list[str]:
        """Command a wrench at the TCP (what the robot applies to its environment): 3 forces [N] or 6 values."""
        from services.impctl.build import wrench_command

        return self._confirmed(self.keys.wrench, wrench_command(list(wrench), frame))

    def clear_wrench(self) -> list[str]:
        return self._confirmed(self.keys.wrench, WrenchCommand(wrench=[0.0] * 6))

    # -- the trajectory service ---------------------------------------------------------------------

    def trajectory_statuses(self) -> Subscription:
        return self.subscribe(self.keys.trajectory_status, TrajectoryStatus)

    def send_goal(self, goal: TrajectoryGoal | TrajectoryOverlay, *, wait: bool = False,
                  on_status: Callable[[TrajectoryStatus], None] | None = None) -> GoalReply:
        """Send a goal (or an overlay) to the trajectory service; ``Rejected`` with its reason (unreachable, a
        limit out of bounds). With ``wait``, follow its status until it ends (``GoalFailed`` unless done)."""
        overlay = isinstance(goal, TrajectoryOverlay)
        key = self.keys.trajectory_overlay if overlay else self.keys.trajectory_goal
        statuses = self.trajectory_statuses() if wait else None
        try:
            reply = self.request(key, self._stamped(goal), "trajectory service",
                                 "start it with `impctl up` (the trajectory service runs there)")
            result = GoalReply(str(reply.get("id", "")), reply.get("duration_s"), [str(w) for w in reply.get("warnings", [])])
            if statuses is not None:
                result.status = self.wait_goal(statuses, result.id, result.duration_s, overlay=overlay, on_status=on_status)
                if result.status.state != "done" and not overlay:
                    raise GoalFailed(f"goal {result.id} ended {result.status.state}"
                                     + (f": {result.status.reason}" if result.status.reason else ""), result.status)
        finally:
            if statuses is not None:
                statuses.close()
        return result

    def wait_goal(self, statuses: Subscription, goal_id: str, duration_s: float | None = None, *,
                  overlay: bool = False, settle_s: float | None = None,
                  on_status: Callable[[TrajectoryStatus], None] | None = None) -> TrajectoryStatus:
        """Follow ``statuses`` until goal (or overlay) ``goal_id`` ends; returns its last status. An overlay
        has ended at the first status that names it as the last overlay (``last_overlay_id``): that status
        says how it ended (``last_overlay_end``) and how long it ran (``last_overlay_duration_s``)."""
        settle_s = (600.0 if overlay else 30.0) if settle_s is None else settle_s
        limit = time.monotonic() + (duration_s or 0.0) * 3.0 + settle_s + self.timeout_s
        last: TrajectoryStatus | None = None
        while time.monotonic() < limit:
            try:
                status = statuses.get(timeout=0.5)
            except queue.Empty:
                continue
            if not isinstance(status, TrajectoryStatus):
                continue
            mine = status.overlay_id == goal_id if overlay else status.goal_id == goal_id
            if overlay and status.last_overlay_id == goal_id and (last is not None or not mine):
                return status  # the overlay is over
            if not mine:
                continue
            last = status
            if on_status is not None:
                on_status(status)
            if status.state in TRAJECTORY_END_STATES:
                return status
        said = f" (last state {last.state})" if last else " (no status at all: is the trajectory service running?)"
        raise NoAnswer(f"{goal_id}: no end within the expected time{said}")

    def goto(self, position_m: Sequence[float], quat_wxyz: Sequence[float] | None = None, *,
             rpy: Sequence[float] | None = None, relative: bool = False, frame: str = "base", wait: bool = True,
             goal_id: str = "", profile: str | None = None, sync: bool = True,
             on_status: Callable[[TrajectoryStatus], None] | None = None, **limits: float) -> GoalReply:
        """Move the TCP along a trajectory to ``position_m`` [m] (base frame), or by it with ``relative`` (base
        axes) or ``frame="tool"`` (tool axes). Without an orientation the current one is kept. ``limits``:
        ``v_max_m_s``, ``a_max_m_s2``, ``j_max_m_s3``, ``omega_max_rad_s``, ``alpha_max_rad_s2``."""
        goal = goal_message(self, position_m, quat_wxyz, rpy=rpy, relative=relative, frame=frame, goal_id=goal_id,
                            profile=profile, sync=sync, limits=limits)
        return self.send_goal(goal, wait=wait, on_status=on_status)

    def spiral(self, radius_m: float, spacing_m: float, speed_m_s: float = 0.01, *, normal=(0.0, 0.0, 1.0),
               frame: str = "tool", fade_s: float = 0.5, back: bool = False, overlay_id: str = "",
               wait: bool = False) -> GoalReply:
        """An Archimedean spiral search on top of the motion (rings ``spacing_m`` apart out to ``radius_m``)."""
        return self.send_goal(TrajectoryOverlay(kind="spiral", radius_m=radius_m, speed_m_s=speed_m_s, ring_spacing_m=spacing_m,
                                                normal=list(normal), frame=frame, fade_s=fade_s, spiral_back=back,
                                                overlay_id=overlay_id), wait=wait)

    def circle(self, radius_m: float, speed_m_s: float = 0.01, *, turns: float | None = None, normal=(0.0, 0.0, 1.0),
               frame: str = "tool", fade_s: float = 0.5, overlay_id: str = "", wait: bool = False) -> GoalReply:
        return self.send_goal(TrajectoryOverlay(kind="circle", radius_m=radius_m, speed_m_s=speed_m_s, turns=turns,
                                                normal=list(normal), frame=frame, fade_s=fade_s, overlay_id=overlay_id),
                              wait=wait)

    def cancel(self, goal_id: str = "", *, motion: bool = True, overlays: bool = True) -> dict[str, Any]:
        """Stop the running goal within its limits and fade overlays out."""
        return self.request(self.keys.trajectory_cancel, self._stamped(
            TrajectoryCancel(goal_id=goal_id, motion=motion, overlays=overlays)), "trajectory service",
            "start it with `impctl up` (the trajectory service runs there)")

    def cancel_running(self) -> None:
        """Before a direct reference: stop the trajectory service writing the reference (if it runs)."""
        # No service, or nothing running: either way nobody else writes the reference afterwards.
        self.bus.get(self.keys.trajectory_cancel, payload=encode(self._stamped(TrajectoryCancel())),
                     timeout_s=min(self.timeout_s, 1.0))

    # -- the simulated robot ------------------------------------------------------------------------

    def send_perturbation(self, message: Perturbation, watch_s: float = 0.3) -> SubmitResult:
        """Publish a perturbation, then watch events for ``watch_s`` for the gateway's rejection or warnings
        (perturbations have no confirming get). ``NoAnswer`` when no gateway is alive."""
        if "gateway" not in self.alive():
            raise NoAnswer(f"no gateway is alive on {self.keys.prefix}: perturbations need the simulated robot "
                           "(start it with `impctl up`)")
        key = self.keys.perturb
        with self.event_queue() as events:
            self.put(key, self._stamped(message))
            deadline = time.monotonic() + watch_s
            warnings, reason = [], None
            while (left := deadline - time.monotonic()) > 0 and reason is None:
                try:
                    event = events.get(timeout=left)
                except queue.Empty:
                    break
                if isinstance(event, Event) and event.key == key:
                    if event.code == "rejected":
                        reason = event.message
                    elif event.level == "warning":
                        warnings.append(event.message)
        return SubmitResult(key, reason is None, warnings, reason or "")

    def perturb(self, wrench: Sequence[float], duration_s: float, *, body: str = "tcp",
                point_m: Sequence[float] | None = None, frame: str = "base", watch_s: float = 0.3) -> list[str]:
        """Push the simulated robot: 3 forces [N] or 6 values at ``body`` for ``duration_s``; returns the
        gateway's warnings (saturation), raises ``Rejected``."""
        from services.impctl.build import perturbation

        result = self.send_perturbation(perturbation(list(wrench), body=body, point=point_m, frame=frame,
                                                     duration=duration_s), watch_s)
        if not result.accepted:
            raise Rejected(f"rejected by the gateway: {result.reason}", key=result.key, reason=result.reason)
        return result.warnings

    # -- the recorder -------------------------------------------------------------------------------

    def recorder_control(self, action: str, timeout_s: float | None = None) -> dict[str, Any]:
        """``start``, ``stop``, ``split`` or ``status`` of the running recorder service; returns its status
        (``recording``, ``path``, ``paths``, counts)."""
        control = self.keys.key("recorder", "control")
        replies = self.bus.get(control, payload=json.dumps({"action": action}).encode(),
                               timeout_s=max(self.timeout_s, 10.0) if timeout_s is None else timeout_s)
        if not replies:
            raise NoAnswer(f"the recorder did not answer on {control}")
        _, payload, ok = replies[0]
        if not ok:
            reason = payload.decode(errors="replace")
            raise Rejected(f"the recorder refused {action}: {reason}", key=control, reason=reason)
        return json.loads(payload)

    def start_recording(self) -> dict[str, Any]:
        """Start a file in the recorder service (it must be running: ``impctl record start`` launches one)."""
        return self.recorder_control("start")

    def stop_recording(self) -> dict[str, Any]:
        """Finish the file; the status's ``paths`` lists what was written."""
        return self.recorder_control("stop")


def _axes(value: float | Sequence[float] | None) -> list[float] | None:
    if value is None:
        return None
    return [float(value)] if isinstance(value, int | float) else [float(v) for v in value]


def goal_message(robot: Robot, position_m: Sequence[float], quat_wxyz: Sequence[float] | None = None, *, rpy=None,
                 relative: bool = False, frame: str = "base", goal_id: str = "", profile: str | None = None,
                 sync: bool = True, limits: dict[str, float | None] | None = None) -> TrajectoryGoal:
    """The ``TrajectoryGoal`` of a move (see ``Robot.goto``); the current TCP pose is read when needed."""
    from services.impctl import build
    limits = {k: float(v) for k, v in (limits or {}).items() if v is not None}
    unknown = sorted(set(limits) - {"v_max_m_s", "a_max_m_s2", "j_max_m_s3", "omega_max_rad_s", "alpha_max_rad_s2"})
    if unknown:
        raise ValueError(f"unknown trajectory limit {', '.join(unknown)}")
    if relative or frame == "tool":
        goal_frame = "relative_tool" if frame == "tool" else "relative_base"
        quat = build.rotation_quat(quat_wxyz, rpy)
        pose = Pose([float(v) for v in position_m], [1.0, 0.0, 0.0, 0.0] if quat is None else [float(v) for v in quat])
    else:
        goal_frame = "base"
        current = robot.latest_state().pose_tool_base if quat_wxyz is None and rpy is None else None
        pose = build.target_pose(list(position_m), quat=quat_wxyz, rpy=rpy, current=current)
    try:
        return msgspec.convert({"goal_id": goal_id, "pose": msgspec.to_builtins(pose), "frame": goal_frame, "sync": sync,
                                **({"profile": profile} if profile else {}), **limits, "source": robot.source},
                               TrajectoryGoal)
    except msgspec.ValidationError as exc:
        raise ValueError(str(exc)) from None


def connect(endpoint: str | None = None, robot: str = "iiwa", ns: str = "lab", *, timeout_s: float = 2.0,
            zenoh_config: str | Path | None = None) -> Robot:
    """Open a client of the robot ``<ns>/<robot>``; ``endpoint`` defaults to ``$IMP_ENDPOINT`` or
    ``tcp/127.0.0.1:7447``, ``zenoh_config`` to ``$ZENOH_CONFIG`` (see ``Robot``)."""
    return Robot(endpoint or os.environ.get("IMP_ENDPOINT") or DEFAULT_ENDPOINT, ns, robot, timeout_s,
                 zenoh_config=zenoh_config)
