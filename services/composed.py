"""Several cores composed in one process on the in-process bus: the same nodes, no transport.

Used for speed (a deployment that cannot hold a 1 ms deadline across processes composes the
controller into the gateway's process) and for tests, which run whole sessions deterministically.
"""

from __future__ import annotations

import threading

from common.bus import Bus, LocalBus
from common.codec import InvalidMessage, decode
from common.config import StackConfig
from common.keys import Keys
from common.messages import ControllerStatus, Event, JointTorqueCommand, RobotState, SimTruth, TrajectoryStatus
from services.controller.node import ControllerNode
from services.gateway.node import GatewayNode
from services.scenario.node import ScenarioNode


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


class ComposedStack:
    """Gateway + controller (+ the trajectory generator when it is a lockstep participant, + an optional script)
    on one ``LocalBus``."""

    def __init__(self, config: StackConfig | None = None, script: dict[int, list[tuple[str, bytes]]] | None = None,
                 pin_model=None, record: tuple[str, ...] = ("robot/command", "events"), raw: bool = False) -> None:
        self.config = config or StackConfig()
        self.keys = Keys(self.config.ns, self.config.robot)
        self.bus = LocalBus()
        self.recorder = Recorder(self.bus, self.keys, record, raw=raw)
        self.controller = ControllerNode(self.bus, self.config, pin_model=pin_model)
        self.trajectory = None
        if "trajectory" in self.config.gateway.lockstep_participants:
            from services.trajectory.node import TrajectoryNode

            self.trajectory = TrajectoryNode(self.bus, self.config, pin_model=self.controller.core.law.model)
        self.scenario = ScenarioNode(self.bus, self.keys, script, ack=self.config.gateway.mode == "lockstep") \
            if script is not None else None
        self.gateway = GatewayNode(self.bus, self.config)

    def run_lockstep(self, steps: int) -> None:
        """Run (or continue) the session until the gateway has made ``steps`` steps in all."""
        self.gateway.stop_at_seq = steps
        with self.gateway._lock:
            self.gateway._publish_locked()

    def close(self) -> None:
        self.gateway.stop()
        self.bus.close()
