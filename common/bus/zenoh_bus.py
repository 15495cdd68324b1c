"""The zenoh bus: one session per process, publishers declared once, no multicast scouting."""

from __future__ import annotations

import json
import os
import threading

import zenoh

from common.bus.base import Bus, BusError, Callback, Publisher, QueryHandler
from common.config import BusConfig

_log_started = False


def zenoh_config(bus: BusConfig, *, mode: str | None = None, listen: list[str] | None = None) -> zenoh.Config:
    """A zenoh config from the session's ``[bus]``; ``ZENOH_CONFIG`` (a file) replaces it when set."""
    path = os.environ.get("ZENOH_CONFIG")
    if path:
        try:
            return zenoh.Config.from_file(path)
        except Exception as exc:
            raise BusError(f"ZENOH_CONFIG={path}: cannot load zenoh config: {exc}") from None
    config = zenoh.Config()
    mode = mode or bus.mode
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
    return config


class ZenohBus(Bus):
    """A zenoh session; callbacks run on zenoh's threads."""

    def __init__(self, bus: BusConfig | None = None, *, mode: str | None = None, listen: list[str] | None = None) -> None:
        global _log_started
        if not _log_started:
            zenoh.init_log_from_env_or("error")
            _log_started = True
        self.bus_config = bus or BusConfig()
        try:
            self.session = zenoh.open(zenoh_config(self.bus_config, mode=mode, listen=listen))
        except zenoh.ZError as exc:
            raise BusError(
                f"cannot reach the zenoh router at {self.bus_config.endpoint} ({exc}): "
                "start it with `impctl up` or `python -m services.router`, or set [bus] endpoint"
            ) from None
        self._declared: list[object] = []
        self._lock = threading.Lock()
        self._closed = False

    def publisher(self, key: str, *, control: bool = False) -> Publisher:
        if control:
            pub = self.session.declare_publisher(
                key,
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                express=True,
            )
        else:
            pub = self.session.declare_publisher(
                key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.DROP
            )
        self._declared.append(pub)
        return pub.put

    def subscribe(self, key_expr: str, callback: Callback, *, remote_only: bool = False) -> None:
        """``remote_only``: samples from other sessions only (this session's own puts are not seen)."""
        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.payload.to_bytes())

        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        self._declared.append(self.session.declare_subscriber(key_expr, on_sample, allowed_origin=origin))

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
        for item in reversed(self._declared):
            try:
                item.undeclare()
            except Exception:  # already gone with the session; closing must not fail
                pass
        self._declared.clear()
        self.session.close()
