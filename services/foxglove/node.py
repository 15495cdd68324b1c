"""The Foxglove view's thin node: zenoh on one side, the Foxglove SDK's WebSocket server on the other.

Subscribes to every key of the robot (``<ns>/<robot>/**``) and logs each payload as it came (JSON already)
on the channel named after its key, stamped with its arrival time. On zenoh the samples wait in a ring
buffer that zenoh fills without Python (the bus's ``subscription(..., ring=RING_CAPACITY)``; when the view
falls behind, the oldest are dropped): a viewer never holds a publisher of the control loop back. The zenoh
subscription exists only while some viewer subscribes to some channel: with nobody watching, the robot's
traffic (every key at the control rate) is not sent to this process at all, which on a small machine leaves
that CPU to the stack.
Robot states, controller statuses and wrench estimates also feed the ``ArmView`` core; a worker thread turns
the newest state into the frame transforms, the wrench arrows and (when due, or when a viewer subscribes) the
geometry, at ``rate_hz`` and only while a viewer subscribes to them. Inputs sent by a confirming get
(``impctl``, scripts) are seen through the recorder's query tap (``services.recorder.taps``, ``TAPPED_INPUTS``)
and logged on their key's channel.

Foxglove parameters ``controller/<field>`` read the controller's effective config (a get on the read-only
``controller/effective_config``) and set it through the same confirming get ``impctl`` uses: a rejection or a
saturation warning comes back to the viewer as a status message and in the returned values. Foxglove
services ``<ns>/<robot>/trajectory/goal`` and ``.../trajectory/cancel`` submit a goal or a cancel the same way.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import foxglove
from foxglove import Channel, MessageSchema, Parameter, ParameterType, Schema, Service, ServiceSchema, StatusLevel
from foxglove.websocket import Capability, ServerListener

from common.bus import Bus
from common.codec import InvalidMessage, decode
from common.config import StackConfig
from common.events import EventSink
from common.keys import Keys
from common.messages import ControllerConfig, Message, RobotState, TrajectoryCancel, TrajectoryGoal
from common.robot_model import SimOptions, load_mujoco
from impedance_stack.client import confirming_get, effective_config
from services.foxglove.core import DERIVED, GEOMETRY_TOPIC, LOG_TOPIC, ArmView, channel_specs, encode_json, log_entry, schema_name
from services.foxglove.parameters import InvalidParameter, config_parameters, partial_update
from services.recorder.schemas import message_schema
from services.recorder.taps import tap_queries

SOURCE = "foxglove"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_RATE_HZ = 50.0
PARAMETER_POLL_S = 1.0
"""While a viewer watches the parameters, the effective config is read this often (others may change it)."""
APPLY_WAIT_S = 0.5
"""After an accepted update, how long to wait for the controller to apply it (it does so at its next step)."""
RING_CAPACITY = 1 << 14
"""Samples zenoh keeps for the view (a few seconds of the stack's traffic) before it drops the oldest."""
TAPPED_INPUTS = ("controller/config", "controller/wrench", "trajectory/goal", "trajectory/cancel", "trajectory/overlay",
                 "ft/zero", "gateway/resume")
"""Inputs whose confirming gets the view shows. Not ``controller/reference``: in lockstep the trajectory sends one
each step by get, and a tap would make every one of them wait for this process too."""
SERVICE_INPUTS: dict[str, type[Message]] = {"trajectory/goal": TrajectoryGoal, "trajectory/cancel": TrajectoryCancel}
_REPLY_SCHEMA = json.dumps({"title": "lab.SubmitReply", "type": "object", "properties": {
    "accepted": {"type": "boolean"}, "warnings": {"type": "array", "items": {"type": "string"}}}}).encode()
log = logging.getLogger(SOURCE)


class FoxgloveError(RuntimeError):
    """The WebSocket server could not start (typically: the port is taken)."""


def _json_schema(name: str, data: bytes) -> Schema:
    return Schema(name=name, encoding="jsonschema", data=data)


def _parameter(name: str, value: Any) -> Parameter:
    """A Foxglove parameter; float values carry their type so that 800.0 does not come back as an integer."""
    if isinstance(value, float):
        return Parameter(name, value=value, type=ParameterType.Float64)
    if isinstance(value, list) and all(isinstance(v, float) for v in value):
        return Parameter(name, value=value, type=ParameterType.Float64Array)
    return Parameter(name, value=value)


class _Listener(ServerListener):
    """The server's callbacks (on the SDK's threads), handed to the node."""

    def __init__(self, node: FoxgloveNode) -> None:
        self.node = node

    def on_subscribe(self, client, channel) -> None:
        self.node.watch(client.id, channel.id, True)
        if channel.topic == self.node.geometry_topic:
            self.node.view.resend_geometry()

    def on_unsubscribe(self, client, channel) -> None:  # also called for each channel of a client that left
        self.node.watch(client.id, channel.id, False)

    def on_get_parameters(self, client, param_names: list[str], request_id: str | None = None) -> list[Parameter]:
        return self.node.get_parameters(param_names)

    def on_set_parameters(self, client, parameters: list[Parameter], request_id: str | None = None) -> list[Parameter]:
        return self.node.set_parameters({p.name: p.get_value() for p in parameters})

    def on_parameters_subscribe(self, param_names: list[str]) -> None:
        self.node.watched_parameters.update(param_names)

    def on_parameters_unsubscribe(self, param_names: list[str]) -> None:
        self.node.watched_parameters.difference_update(param_names)


class FoxgloveNode:
    def __init__(self, bus: Bus, config: StackConfig, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 rate_hz: float = DEFAULT_RATE_HZ, timeout_s: float = 2.0) -> None:
        if not rate_hz > 0:
            raise ValueError(f"--rate must be a positive rate [Hz], got {rate_hz}")
        self.bus = bus
        self.keys = Keys(config.ns, config.robot)
        self.prefix = self.keys.prefix
        self.timeout_s = timeout_s
        self.period_s = 1.0 / rate_hz
        self.events = EventSink(bus, self.keys, SOURCE)
        self.view = ArmView(load_mujoco(config.tool, SimOptions(scene=config.gateway.scene)))
        self.geometry_topic = f"{self.prefix}/{GEOMETRY_TOPIC}"
        self.watched_parameters: set[str] = set()
        self.context = foxglove.Context()
        self.channels: dict[str, Channel] = {
            spec.topic: Channel(spec.topic, schema=_json_schema(spec.schema_name, spec.schema), message_encoding="json",
                                context=self.context)
            for spec in channel_specs(self.keys)}
        self._derived = {topic: self.channels[f"{self.prefix}/{topic}"] for topic in DERIVED}
        self._view_channels = [c for topic, c in self._derived.items() if topic != LOG_TOPIC]
        self._inputs: dict[str, bytes] = {}
        self._state: tuple[int, bytes] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.server_services = [self._service(relative, message_type) for relative, message_type in SERVICE_INPUTS.items()]
        try:
            self.server = foxglove.start_server(
                name=f"impedance-stack {self.prefix}", host=host, port=port, context=self.context,
                capabilities=[Capability.Parameters, Capability.Services], server_listener=_Listener(self),
                supported_encodings=["json"], services=self.server_services)
        except Exception as exc:  # the SDK raises a RuntimeError with the OS's reason
            raise FoxgloveError(f"cannot serve Foxglove on {host}:{port}: {exc} (choose another --port)") from None
        self.port = self.server.port
        self._end_feed: Callable[[], None] | None = None  # ends the zenoh subscription while nobody watches
        self._watched: set[tuple[int, int]] = set()  # (client id, channel id) of every viewer's subscription
        self._feed_lock = threading.Lock()
        self._subscription = getattr(bus, "subscription", None)
        if self._subscription is None:
            bus.subscribe(self.keys.all, self.on_sample)  # a bus without undeclare (in-process): always fed
        # Confirmed inputs travel as gets: tap them (never answering) so the view shows them too.
        self._untaps = [tap_queries(bus, f"{self.prefix}/{key}", self.on_sample) for key in TAPPED_INPUTS]
        bus.declare_token(self.keys.alive(SOURCE))

    # -- zenoh's threads: log the bytes, keep the newest inputs of the view ----------------------------------

    def on_sample(self, key: str, payload: bytes) -> None:
        now = time.time_ns()
        channel = self.channels.get(key)
        if channel is None:
            return  # not a key of the robot's message table (a control key, a derived topic of a replay)
        channel.log(payload, log_time=now)
        relative = key[len(self.prefix) + 1:]
        if relative == "robot/state":
            self._state = (now, payload)
        elif relative in ("controller/status", "ft/wrench"):
            self._inputs[relative] = payload
        elif relative == "events":  # rare: decoded here, for the Log panel
            entry = log_entry(payload, now)
            if entry is not None:
                self._derived[LOG_TOPIC].log(encode_json(entry), log_time=now)

    def watch(self, client_id: int, channel_id: int, subscribed: bool) -> None:
        """A viewer (un)subscribed a channel: the zenoh feed runs while anyone watches anything."""
        with self._feed_lock:
            (self._watched.add if subscribed else self._watched.discard)((client_id, channel_id))
            wanted = bool(self._watched) and not self._stop.is_set() and self._subscription is not None
            if wanted and self._end_feed is None:
                self._end_feed = self._subscription(self.keys.all, self.on_sample, ring=RING_CAPACITY)
            elif not wanted and self._end_feed is not None:
                self._close_feed()

    @property
    def fed(self) -> bool:
        """Whether the robot's keys reach this process now (always on a bus other than zenoh)."""
        return self._subscription is None or self._end_feed is not None

    def _close_feed(self) -> None:
        end, self._end_feed = self._end_feed, None
        end()

    # -- the worker: derived channels, parameter updates --------------------------------------------------

    def _run(self) -> None:
        last_state = None
        next_poll = time.monotonic()
        while not self._stop.wait(self.period_s):
            try:
                state = self._state
                if state is not None and state is not last_state and any(c.has_sinks() for c in self._view_channels):
                    last_state = state
                    self._publish_view(*state)
                if self.watched_parameters and time.monotonic() >= next_poll:
                    next_poll = time.monotonic() + PARAMETER_POLL_S
                    self.server.publish_parameter_values(self.get_parameters([]))
            except Exception as exc:  # noqa: BLE001 - the view must never take the process down
                log.warning("foxglove view: %s: %s", type(exc).__name__, exc)

    def _publish_view(self, arrival_ns: int, payload: bytes) -> None:
        for relative, data in list(self._inputs.items()):
            self.view.on_input(relative, data)
        try:
            state = decode(payload, RobotState)
        except InvalidMessage:
            return  # the gateway's own problem; the raw state channel shows it
        for topic, _, message in self.view.on_state(state, arrival_ns):
            self._derived[topic].log(encode_json(message), log_time=arrival_ns)

    # -- parameters ---------------------------------------------------------------------------------

    def effective_config(self) -> ControllerConfig | None:
        """The controller's effective config, or None when no controller answered (read on the read-only key: on a
        secured router this view's user may get it, and a get on ``controller/config`` is an update)."""
        return effective_config(self.bus, self.keys.controller_effective_config, self.timeout_s)

    def get_parameters(self, names: list[str]) -> list[Parameter]:
        config = self.effective_config()
        if config is None:
            self.server.publish_status(f"no controller answers on {self.keys.controller_effective_config}", StatusLevel.Warning,
                                       id="parameters")
            return []
        values = config_parameters(config)
        return [_parameter(n, v) for n, v in values.items() if not names or n in names]

    def set_parameters(self, values: dict[str, Any]) -> list[Parameter]:
        """Submit the changed parameters as one partial update; returns the effective values afterwards."""
        before = self.effective_config()
        try:
            update = partial_update(values)
        except InvalidParameter as exc:  # found here: said on events too (the controller never saw it)
            self.events.emit("error", "rejected", f"{exc}; nothing was applied", key=self.keys.controller_config)
            accepted, detail = False, [f"{exc}; nothing was applied"]
        else:  # the controller says on events what it rejected or saturated
            accepted, detail = self.submit(self.keys.controller_config, update)
        if not accepted:
            self.server.publish_status(f"rejected: {detail[0]}", StatusLevel.Error, id="parameters")
            return self._values(before)
        if detail:
            self.server.publish_status("; ".join(detail), StatusLevel.Warning, id="parameters")
        else:
            self.server.remove_status(["parameters"])
        after = self._applied(before)
        parameters = self._values(after)
        self.server.publish_parameter_values(parameters)
        return parameters

    def _applied(self, before: ControllerConfig | None) -> ControllerConfig | None:
        """The effective config once the controller applied an accepted update (at its next step)."""
        deadline = time.monotonic() + APPLY_WAIT_S
        after = self.effective_config()
        while after == before and time.monotonic() < deadline:
            time.sleep(0.02)
            after = self.effective_config()
        return after

    @staticmethod
    def _values(config: ControllerConfig | None) -> list[Parameter]:
        return [] if config is None else [_parameter(n, v) for n, v in config_parameters(config).items()]

    # -- inputs by confirming get (parameters and services) -------------------------------------------

    def submit(self, key: str, message: Message) -> tuple[bool, list[str]]:
        """Submit an input with a get that carries it: ``(accepted, warnings)`` or ``(False, [reason])``."""
        result = confirming_get(self.bus, key, message, self.timeout_s)
        if result is None:  # shown in the view, not raised: the view stays up without the service
            return False, [f"nobody answered on {key} within {self.timeout_s:g} s (is the service running?)"]
        return (True, result.warnings) if result.accepted else (False, [result.reason])

    def _service(self, relative: str, message_type: type[Message]) -> Service:
        key = f"{self.prefix}/{relative}"

        def handle(request) -> bytes:
            try:
                message = decode(request.payload, message_type)
            except InvalidMessage as exc:
                raise ValueError(f"{exc}; nothing was sent") from None
            accepted, detail = self.submit(key, message)
            if not accepted:
                raise ValueError(f"rejected: {detail[0]}")
            return json.dumps({"accepted": True, "warnings": detail}).encode()

        name = schema_name(message_type)
        request_schema = _json_schema(name, message_schema(message_type))
        schema = ServiceSchema(name, request=MessageSchema(encoding="json", schema=request_schema),
                               response=MessageSchema(encoding="json", schema=_json_schema("lab.SubmitReply", _REPLY_SCHEMA)))
        return Service(key, schema=schema, handler=handle)

    # -- lifecycle ----------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="foxglove-view", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        for untap in self._untaps:
            try:
                if untap is not None:
                    untap()
            except Exception:  # the session may be closing already
                pass
        with self._feed_lock:
            if self._end_feed is not None:
                self._close_feed()
        if self._thread is not None:
            self._thread.join(5.0)
        self.server.stop()
