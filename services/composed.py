"""Several cores composed in one process: the same nodes, one bus. The one place that composes them.

- ``Composition``: the nodes of one robot on a given bus, the gateway (sim or FRI) built last, so that its
  clock starts with everyone listening. With the FRI backend the controller runs inside the gateway's reply
  path (``ReplyPathBus``): each reply carries the torque computed from the state it answers.
- ``robot_process``: the composed layout's robot process (``python -m services.gateway --layout composed``):
  a ``Composition`` on a ``BridgedBus``, so that every key is still published and served on zenoh and the
  recorder, ``impctl`` and the zenoh command line see the same keys and messages as with one process per
  service.
- ``ComposedStack`` and ``record_composed_session``: whole sessions in one process on the in-process bus,
  deterministic and synchronous, for tests and benchmarks.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

from common.bus import Bus, LocalBus
from common.codec import InvalidMessage, decode
from common.config import StackConfig
from common.events import EventSink
from common.keys import Keys
from common.messages import ControllerStatus, Event, JointTorqueCommand, RobotState, SimTruth, TrajectoryStatus
from common.robot_model import load_pinocchio
from services.controller.node import ControllerNode, StepOutcome
from services.scenario.node import ScenarioNode

ROBOT_SERVICES = ("controller", "trajectory", "ft_estimator")
"""What the robot process runs beside the gateway in the composed layout."""


class ReplyPathBus(Bus):
    """The bus as the controller node sees it inside the FRI gateway's reply path (the gateway's ``ReplyPath``):
    its subscription to the robot state is not made (the gateway calls ``answer`` with each state before replying,
    which hands the state object to the node's step: it is not encoded and decoded again on the reply path, and
    the command comes back as the object the step made), and the step's messages are encoded and put in
    ``release``, after the reply, as is anything the node puts while answering, so that no other core runs
    before the reply is sent. Everything else goes to the bus unchanged."""

    def __init__(self, bus: Bus, keys: Keys) -> None:
        self.bus, self.keys = bus, keys
        self.controller: ControllerNode | None = None
        """The controller node whose step answers each state, set by the composition."""
        self._outcome: StepOutcome | None = None
        self._held: list[tuple[Callable[[bytes], None], bytes]] = []
        self._answering = False

    def answer(self, state: RobotState) -> JointTorqueCommand | None:
        """The controller's command for ``state`` (None when it gave none, e.g. for an older state)."""
        self._answering = True
        try:
            self._outcome = self.controller.step_state(state)
        finally:
            self._answering = False
        return None if self._outcome is None else self._outcome.command

    def release(self) -> None:
        """Publish, in order, what the controller put during the last ``answer``, then the step's messages."""
        held, self._held = self._held, []
        for put, payload in held:
            put(payload)
        outcome, self._outcome = self._outcome, None
        if outcome is not None:
            self.controller.publish(outcome)

    def publisher(self, key: str, *, control: bool = False):
        put = self.bus.publisher(key, control=control)

        def put_or_hold(payload: bytes) -> None:
            if self._answering:  # on the reply path: after the reply
                self._held.append((put, payload))
            else:  # an input's event or confirmation (a config put, say) goes out at once
                put(payload)

        return put_or_hold

    def subscribe(self, key_expr: str, callback, *, latest_only: bool = False) -> None:
        if key_expr != self.keys.state:  # the states come through ``answer``
            self.bus.subscribe(key_expr, callback, latest_only=latest_only)

    def queryable(self, key: str, handler) -> None:
        self.bus.queryable(key, handler)

    def get(self, key_expr: str, payload: bytes | None = None, timeout_s: float = 2.0):
        return self.bus.get(key_expr, payload, timeout_s)

    def declare_token(self, key: str) -> None:
        self.bus.declare_token(key)

    def alive(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        return self.bus.alive(key_expr, timeout_s)

    def close(self) -> None:
        pass  # the bus belongs to the composition


class Composition:
    """The nodes of one robot on ``bus``: those of ``services`` (``controller``, ``trajectory``,
    ``ft_estimator``), an optional lockstep script, then the gateway of ``[gateway] backend``."""

    def __init__(self, bus: Bus, config: StackConfig, services: tuple[str, ...] = ROBOT_SERVICES, *,
                 script: dict[int, list[tuple[str, bytes]]] | None = None, pin_model=None) -> None:
        unknown = set(services) - set(ROBOT_SERVICES)
        if unknown:
            raise ValueError(f"cannot compose {', '.join(sorted(unknown))}: one of {', '.join(ROBOT_SERVICES)}")
        self.bus, self.config = bus, config
        self.keys = Keys(config.ns, config.robot)
        fri = config.gateway.backend == "fri"
        model = pin_model or load_pinocchio(config.tool)
        self.reply_path = ReplyPathBus(bus, self.keys) if fri and "controller" in services else None
        self.controller = ControllerNode(self.reply_path or bus, config, pin_model=model) \
            if "controller" in services else None
        if self.reply_path is not None:
            self.reply_path.controller = self.controller
        self.trajectory = None
        if "trajectory" in services:
            from services.trajectory.node import TrajectoryNode

            self.trajectory = TrajectoryNode(bus, config, pin_model=model)
        self.ft_estimator = None
        if "ft_estimator" in services:
            from services.ft_estimator.node import FtEstimatorNode

            self.ft_estimator = FtEstimatorNode(bus, config, pin_model=model)
        self.scenario = ScenarioNode(bus, self.keys, script, ack=config.gateway.mode == "lockstep") \
            if script is not None else None
        if fri:
            from services.gateway.fri_node import FriGatewayNode

            self.gateway = FriGatewayNode(bus, config, reply_path=self.reply_path)
        else:
            from services.gateway.node import GatewayNode

            self.gateway = GatewayNode(bus, config)

    @property
    def names(self) -> list[str]:
        return [name for name in ("controller", "trajectory", "ft_estimator") if getattr(self, name) is not None]

    def start(self) -> None:
        self.gateway.start()

    def stop(self) -> None:
        self.gateway.stop()


class RobotProcess:
    """The composed layout's robot process on ``remote`` (its zenoh session): the gateway, controller, trajectory
    generator and FT estimator on a ``BridgedBus``. Refuses to start beside a controller or gateway that already
    runs for this robot (two controllers must never command one robot)."""

    def __init__(self, remote: Bus, config: StackConfig) -> None:
        from common.bus.bridged import BridgedBus

        keys = Keys(config.ns, config.robot)
        others = [k for k in remote.alive(keys.alive_all, timeout_s=0.5)
                  if k.rsplit("/", 1)[-1] in ("gateway", *ROBOT_SERVICES)]
        if others:
            raise ValueError(f"{', '.join(others)} already run(s) as {keys.prefix}: the composed robot process runs "
                             "them itself (stop them, or use the split layout)")
        # Zenoh's side of every put runs on the bridge's outbox thread, beside the control loop. On a clock (realtime,
        # FRI) the loop must never wait for the transport: a full outbox drops its oldest (counted, an event). In
        # lockstep nothing runs on a clock and a recording must hold every step: a full outbox makes the loop wait.
        on_clock = config.gateway.mode == "realtime" or config.gateway.backend == "fri"
        if hasattr(remote, "express"):
            # Every control loop runs in here: what goes to zenoh is for observers (the recorder, impctl, viewers),
            # so it is batched (still reliable and never dropped) instead of one write per message and peer, which
            # made each put wait on zenoh's transmit queue and halved the lockstep rate of ``impctl up``.
            remote.express = False
        # Beside a SCHED_FIFO FRI thread the bus's own threads run under SCHED_FIFO one level below it: the normal
        # scheduler would otherwise stop one of them for a whole time slice (ms) while it holds the interpreter.
        fifo = config.fri.thread_priority if config.gateway.backend == "fri" else 0
        self.bus = BridgedBus(remote, deferred=True, lossless=not on_clock, outbox_limit=20000 if on_clock else 2000,
                              on_outbox_drop=self._outbox_dropped, thread_priority=max(1, fifo - 1) if fifo else 0)
        self._events = EventSink(self.bus, keys, "robot_process")
        self._drop_reported_at_s = -1e9
        self._drops_reported = 0
        self._reporting = False
        self.composition = Composition(self.bus, config)
        self.names = self.composition.names

    DROP_REPORT_PERIOD_S = 1.0

    def _outbox_dropped(self, total: int, *, final: bool = False) -> None:
        """Say that puts to zenoh were dropped (a congested transport), at most once a second and once more at the
        end: a recording's gaps are then explained by the count, and the control loop is not slowed by reports."""
        now_s = time.monotonic()
        if self._reporting or (not final and now_s - self._drop_reported_at_s < self.DROP_REPORT_PERIOD_S):
            return
        self._reporting, self._drop_reported_at_s, self._drops_reported = True, now_s, total
        try:
            self._events.emit("warning", "bus_outbox_dropped",
                              f"{total} message(s) to zenoh dropped in all: the transport is congested (a subscriber "
                              "such as the recorder does not keep up); the control loop goes on", seq=total)
        finally:
            self._reporting = False

    def start(self) -> None:
        self.composition.start()

    def stop(self) -> None:
        self.composition.stop()
        if self.bus.outbox_dropped > self._drops_reported:
            self._outbox_dropped(self.bus.outbox_dropped, final=True)
        self.bus.close()  # the bridge's threads end with the nodes (the outbox is sent first)


def robot_process(remote: Bus, config: StackConfig) -> RobotProcess:
    """``python -m services.gateway --layout composed``: see ``RobotProcess``."""
    return RobotProcess(remote, config)


# -- whole sessions in one process, for tests and benchmarks ------------------------------------------


class Recorder:
    """Keeps every message of the keys it watches, decoded, in arrival order (for tests and benchmarks)."""

    TYPES = {"robot/state": RobotState, "robot/command": JointTorqueCommand, "controller/status": ControllerStatus,
             "sim/truth": SimTruth, "events": Event, "trajectory/status": TrajectoryStatus}

    def __init__(self, bus: Bus, keys: Keys, topics: tuple[str, ...] = ("robot/command", "events"),
                 raw: bool = False) -> None:
        self.messages: dict[str, list] = {t: [] for t in topics}
        self.raw = raw
        self._lock = threading.Lock()
        for topic in topics:
            bus.subscribe(f"{keys.prefix}/{topic}", self._make(topic))

    def _make(self, topic: str):
        message_type = self.TYPES[topic]

        def on(key: str, payload: bytes) -> None:
            try:
                item = payload if self.raw else decode(payload, message_type)
            except InvalidMessage as exc:
                item = {"invalid": str(exc), "payload": payload}  # kept, so a test sees what arrived
            with self._lock:
                self.messages[topic].append(item)

        return on


def run_lockstep(gateway, steps: int) -> None:
    """Run (or continue) a lockstep session on the calling thread until the gateway has made ``steps`` steps."""
    gateway.stop_at_seq = steps
    gateway.start(background=False)


class ComposedStack:
    """Gateway + controller (+ the trajectory generator when it is a lockstep participant, + an optional script)
    on one ``LocalBus``."""

    def __init__(self, config: StackConfig | None = None, script: dict[int, list[tuple[str, bytes]]] | None = None,
                 pin_model=None, record: tuple[str, ...] = ("robot/command", "events"), raw: bool = False) -> None:
        self.config = config or StackConfig()
        self.keys = Keys(self.config.ns, self.config.robot)
        self.bus = LocalBus()
        self.recorder = Recorder(self.bus, self.keys, record, raw=raw)
        services = ("controller", "trajectory") if "trajectory" in self.config.gateway.lockstep_participants \
            else ("controller",)
        self.composition = Composition(self.bus, self.config, services, script=script, pin_model=pin_model)
        self.controller, self.trajectory = self.composition.controller, self.composition.trajectory
        self.scenario, self.gateway = self.composition.scenario, self.composition.gateway

    def run_lockstep(self, steps: int) -> None:
        """Run (or continue) the session until the gateway has made ``steps`` steps in all."""
        run_lockstep(self.gateway, steps)

    def close(self) -> None:
        self.gateway.stop()
        self.bus.close()


def record_composed_session(config: StackConfig, steps: int, directory: str | Path, *,
                            script: dict[int, list[tuple[str, bytes]]] | None = None, session_id: str | None = None,
                            services: tuple[str, ...] = (), pin_model=None) -> list[Path]:
    """A whole session recorded in one process (gateway, controller, the optional ``services``, a script, and
    the recorder on ``TappedLocalBus``), lockstep, synchronous; returns the files written, the same as the
    recorder process writes.

    ``services`` may name ``trajectory`` and ``ft_estimator``; list them (and ``scenario`` with a script)
    in ``[gateway] lockstep_participants`` for their outputs to be part of every step."""
    from services.recorder.node import RecorderNode
    from services.recorder.taps import TappedLocalBus

    bus = TappedLocalBus()
    recorder = RecorderNode(bus, config, directory=str(directory), session_id=session_id, threaded=False)
    composition = Composition(bus, config, ("controller", *services), script=script, pin_model=pin_model)
    recorder.start()
    try:
        run_lockstep(composition.gateway, steps)
        if composition.scenario is not None and composition.scenario.failures:
            raise RuntimeError(f"the script failed: {composition.scenario.failures}")
    finally:
        composition.gateway.stop()
        paths = recorder.stop("stop")
        bus.close()
    return [Path(p) for p in paths]
