"""The zenoh bus: one session per process, publishers declared once, no multicast scouting."""

from __future__ import annotations

import json
import logging
import os
import queue
import re
import socket
import ssl
import threading
import time
from collections.abc import Callable

import zenoh

from common.bus.base import Bus, BusError, Callback, Publisher, QueryHandler
from common.bus.credentials import Credentials, from_environment
from common.config import BusConfig

_log = logging.getLogger("bus")
_log_started = False
#: zenoh's own lines about a refused handshake: the bus says it once, in one line, with what to do.
_LOG_FILTER = "error,zenoh_transport::unicast::establishment=off,zenoh::net::runtime::orchestrator=off"
_ENDPOINT = re.compile(r"^(?P<proto>tcp|tls)/(?P<host>\[[^\]]+\]|[^:/\[\]]+):(?P<port>\d{1,5})$")
ROUTER_WAIT_S = 1.0
"""How long a peer waits after opening for its router to show up before it reports that none is connected."""


def zenoh_config(bus: BusConfig, *, mode: str | None = None, listen: list[str] | None = None,
                 credentials: Credentials | None = None) -> zenoh.Config:
    """A zenoh config from the session's ``[bus]`` and the process's credentials (see ``credentials``);
    ``ZENOH_CONFIG`` (a file) replaces it when set."""
    path = os.environ.get("ZENOH_CONFIG")
    if path:
        try:
            return zenoh.Config.from_file(path)
        except Exception as exc:
            raise BusError(f"ZENOH_CONFIG={path}: cannot load zenoh config: {exc}") from None
    credentials = credentials if credentials is not None else from_environment()
    config = zenoh.Config()
    mode = mode or bus.mode
    if mode == "peer" and credentials.user is not None:
        # Peer-to-peer links would carry data past the router, whose access control is the point of credentials.
        mode = "client"
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    if mode == "router":
        config.insert_json5("listen/endpoints", json.dumps(listen or [bus.endpoint]))
    else:
        config.insert_json5("connect/endpoints", json.dumps([bus.endpoint]))
        # Fail fast when the router is not there, instead of waiting forever.
        config.insert_json5("connect/timeout_ms", json.dumps({"peer": 3000, "client": 3000, "router": -1}))
        config.insert_json5("connect/exit_on_failure", json.dumps({"peer": True, "client": True, "router": False}))
        if mode == "peer":
            # Peers meet through the router's gossip, then talk directly over loopback.
            config.insert_json5("listen/endpoints", json.dumps(listen or ["tcp/127.0.0.1:0"]))
    apply_credentials(config, credentials)
    return config


def apply_credentials(config: zenoh.Config, credentials: Credentials) -> None:
    """User/password authentication and the TLS files, as zenoh 1.x names them."""
    if credentials.user is not None:
        config.insert_json5("transport/auth/usrpwd", json.dumps({"user": credentials.user, "password": credentials.password}))
    tls = {}
    if credentials.ca is not None:
        tls["root_ca_certificate"] = credentials.ca
    if credentials.cert is not None:
        # A zenoh client presents its certificate only with enable_mtls on its side too.
        tls.update(connect_certificate=credentials.cert, connect_private_key=credentials.key, enable_mtls=True)
    for name, value in tls.items():
        config.insert_json5(f"transport/link/tls/{name}", json.dumps(value))


def refusal(endpoint: str, credentials: Credentials) -> str:
    """Why a router that is there refused this session, in one line with what to do."""
    match = _ENDPOINT.match(endpoint)
    if match is None:
        return f"cannot reach the zenoh router at {endpoint}"
    host, port = match["host"].strip("[]"), int(match["port"])
    try:
        with socket.create_connection((host, port), timeout=1.0) as sock:
            if match["proto"] == "tls":
                problem = _tls_problem(sock, host, credentials)
                if problem:
                    return f"the zenoh router at {endpoint} {problem}"
    except OSError:
        return (f"cannot reach the zenoh router at {endpoint}: start it with `impctl up` or "
                f"`python -m services.router`, or set [bus] endpoint")
    if credentials.user is None:
        return (f"the zenoh router at {endpoint} refused the session: it asks for a user and password, and none was "
                f"given (set IMP_CREDENTIALS=FILE, or IMP_USER and IMP_PASSWORD)")
    return f"the zenoh router at {endpoint} refused {credentials.who()}: wrong password or unknown user"


def _tls_problem(sock: socket.socket, host: str, credentials: Credentials) -> str | None:
    """A TLS handshake of our own, to tell an untrusted certificate from a refused login."""
    if credentials.ca is None:
        return "speaks TLS, and no certificate authority was given to check it (set ca in IMP_CREDENTIALS, or IMP_TLS_CA)"
    try:
        context = ssl.create_default_context(cafile=credentials.ca)
        if credentials.cert is not None:
            context.load_cert_chain(credentials.cert, credentials.key)
    except (OSError, ssl.SSLError) as exc:
        return f"cannot be checked: the TLS files of {credentials.origin} do not load ({exc})"
    try:
        with context.wrap_socket(sock, server_hostname=host):
            return None
    except ssl.SSLCertVerificationError as exc:
        return f"presented a certificate that {credentials.ca} does not trust ({exc.verify_message}): refused"
    except (OSError, ssl.SSLError) as exc:
        return f"refused the TLS handshake ({getattr(exc, 'reason', None) or exc}): does it ask for a client certificate?"


class _LatestSlot:
    """A keep-last-one subscription: at most one sample waits for the dispatcher, the newest."""

    def __init__(self, callback: Callback) -> None:
        self.callback = callback
        self._lock = threading.Lock()
        self._waiting: tuple[str, bytes] | None = None

    def offer(self, key: str, payload: bytes) -> bool:
        """Hold this sample; True when none was waiting (the dispatcher must then be told)."""
        with self._lock:
            empty = self._waiting is None
            self._waiting = (key, payload)
            return empty

    def deliver(self, _key: str, _payload: bytes) -> None:
        with self._lock:
            waiting, self._waiting = self._waiting, None
        if waiting is not None:
            self.callback(*waiting)


class ZenohBus(Bus):
    """A zenoh session.

    Subscriber callbacks run one at a time, in the order the samples arrived, on one dispatch thread per session.
    (zenoh-python's default runs each subscription's callbacks on a thread of its own, so an input and the clock
    ack sent after it by the same process could reach their callbacks the other way round, and a lockstep gateway
    stepped before taking the input.) zenoh's network thread only queues each sample; the callbacks never hold it
    up. Queryables keep zenoh's own threads: a handler may run while a subscriber callback waits on a get.
    """

    def __init__(self, bus: BusConfig | None = None, *, mode: str | None = None, listen: list[str] | None = None) -> None:
        global _log_started
        if not _log_started:
            zenoh.init_log_from_env_or(_LOG_FILTER)
            _log_started = True
        self.bus_config = bus or BusConfig()
        credentials = from_environment()
        config = zenoh_config(self.bus_config, mode=mode, listen=listen, credentials=credentials)
        try:
            self.session = zenoh.open(config)
        except zenoh.ZError:
            raise BusError(refusal(self.bus_config.endpoint, credentials)) from None
        if json.loads(config.get_json("mode")) != "router" and not self._router_connected():
            # A peer opens even when the router refused it (it then has no one to talk to): say so instead.
            self.session.close()
            raise BusError(refusal(self.bus_config.endpoint, credentials) + " (the session opened, with no router)")
        self._declared: list[object] = []
        self._lock = threading.Lock()
        self._closed = False
        self._samples: queue.SimpleQueue[tuple[Callback, str, bytes] | None] = queue.SimpleQueue()
        self._dispatcher: threading.Thread | None = None

    def _router_connected(self) -> bool:
        deadline = time.monotonic() + ROUTER_WAIT_S
        while True:
            if any(True for _ in self.session.info.routers_zid()):
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)

    #: Control keys skip zenoh's batching (each message written at once, to each peer): the lowest latency per
    #: message, for a control loop across processes. A process whose subscribers are observers turns it off before
    #: declaring its publishers: its messages are then batched, still reliable and never dropped.
    express = True

    def publisher(self, key: str, *, control: bool = False) -> Publisher:
        if control:
            pub = self.session.declare_publisher(
                key,
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                express=self.express,
            )
        else:
            pub = self.session.declare_publisher(
                key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.DROP
            )
        self._declared.append(pub)
        return pub.put

    def subscribe(self, key_expr: str, callback: Callback, *, remote_only: bool = False,
                  latest_only: bool = False) -> None:
        """``remote_only``: samples from other sessions only (this session's own puts are not seen).
        ``latest_only``: see ``Bus.subscribe``; the waiting sample keeps its place in the dispatch order."""
        self._subscribe(key_expr, callback, remote_only=remote_only, latest_only=latest_only)

    def _subscribe(self, key_expr: str, callback: Callback, *, remote_only: bool = False,
                   latest_only: bool = False) -> zenoh.Subscriber:
        samples = self._samples
        if latest_only:
            slot = _LatestSlot(callback)

            def on_sample(sample: zenoh.Sample) -> None:  # on zenoh's network thread: hold the newest only
                key = str(sample.key_expr)
                if slot.offer(key, sample.payload.to_bytes()):
                    samples.put((slot.deliver, key, b""))
        else:
            def on_sample(sample: zenoh.Sample) -> None:  # on zenoh's network thread: queue it, nothing more
                samples.put((callback, str(sample.key_expr), sample.payload.to_bytes()))

        with self._lock:
            if self._dispatcher is None:
                self._dispatcher = threading.Thread(target=self._dispatch, name="zenoh-dispatch", daemon=True)
                self._dispatcher.start()
        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        handler = zenoh.handlers.Callback(on_sample, indirect=False)
        subscriber = self.session.declare_subscriber(key_expr, handler, allowed_origin=origin)
        self._declared.append(subscriber)
        return subscriber

    def subscription(self, key_expr: str, callback: Callback, *, ring: int | None = None) -> Callable[[], None]:
        """``subscribe`` for a while: the returned function undeclares it (after which no callback runs for it).
        For observers that look now and then: between looks, nothing is sent to this session at all.

        ``ring``: the samples wait in a ring buffer of that many that zenoh fills without Python, and one thread
        of this subscription's own calls ``callback``, so a slow observer neither queues without bound nor holds
        the bus's dispatch back; when it falls behind, the oldest samples are dropped."""
        ended = threading.Event()
        pump = None
        if ring is None:
            def guarded(key: str, payload: bytes) -> None:
                if not ended.is_set():  # samples already queued when it ended are dropped
                    callback(key, payload)

            subscriber = self._subscribe(key_expr, guarded)
        else:
            if ring < 1:
                raise ValueError(f"ring must hold at least one sample, not {ring}")
            subscriber = self.session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(ring))
            with self._lock:
                self._declared.append(subscriber)

            def drain(handler) -> None:
                while True:
                    try:
                        sample = handler.recv()
                    except Exception:  # noqa: BLE001 - undeclared: the ring is closed, the thread ends
                        return
                    if ended.is_set():
                        return
                    callback(str(sample.key_expr), sample.payload.to_bytes())

            pump = threading.Thread(target=drain, args=(subscriber.handler,), name="zenoh-ring", daemon=True)
            pump.start()

        def end() -> None:
            if ended.is_set():
                return
            ended.set()
            with self._lock:
                if subscriber in self._declared:
                    self._declared.remove(subscriber)
            try:
                subscriber.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing already
                pass
            if pump is not None and pump is not threading.current_thread():
                pump.join(2.0)  # its recv raises once undeclared; a callback under way finishes first

        return end

    def _dispatch(self) -> None:
        while True:
            item = self._samples.get()
            if item is None or self._closed:
                return
            callback, key, payload = item
            try:
                callback(key, payload)
            except Exception:  # noqa: BLE001 - one bad callback must not end the delivery of every other sample
                _log.exception("a callback for %s raised; the next samples are still delivered", key)

    def queryable(self, key: str, handler: QueryHandler, *, remote_only: bool = False) -> None:
        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else None
            try:
                reply = handler(str(query.key_expr), payload)
            except ValueError as exc:
                query.reply_err(str(exc).encode())
                return
            query.reply(key, reply, encoding=zenoh.Encoding.APPLICATION_JSON)

        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        self._declared.append(self.session.declare_queryable(key, on_query, allowed_origin=origin))

    def get(self, key_expr: str, payload: bytes | None = None, timeout_s: float = 2.0) -> list[tuple[str, bytes, bool]]:
        out = []
        for reply in self.session.get(key_expr, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes(), True))
            else:
                out.append(("", reply.err.payload.to_bytes(), False))
        return out

    def declare_token(self, key: str) -> None:
        self._declared.append(self.session.liveliness().declare_token(key))

    def alive(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        return sorted(
            str(r.ok.key_expr) for r in self.session.liveliness().get(key_expr, timeout=timeout_s) if r.ok is not None
        )

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        # The dispatcher first: samples still queued are dropped (their node has stopped), and no callback can then
        # put on a publisher undeclared under it (a node behind by thousands of samples logged a fault for each).
        self._samples.put(None)
        dispatcher = self._dispatcher
        if dispatcher is not None and dispatcher is not threading.current_thread():
            dispatcher.join(timeout=2.0)
        for item in reversed(self._declared):
            try:
                item.undeclare()
            except Exception:  # already gone with the session; closing must not fail
                pass
        self._declared.clear()
        self.session.close()
