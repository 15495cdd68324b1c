"""What every service process does around its node: config, the bus, signals, a clean exit.

Errors a person must act on (an unreachable router, a bad config, a missing model) are printed in
one line with what to do, and the process exits non-zero instead of printing a traceback.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

# Small matrices: BLAS threads only fight the other services for the two cores.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from common.config import ConfigError, StackConfig, load_config, set_fields  # noqa: E402
from common.robot_model import ModelError  # noqa: E402


def parse_args(service: str, argv: list[str] | None, extra: Callable[[argparse.ArgumentParser], None] | None = None):
    parser = argparse.ArgumentParser(prog=f"python -m services.{service}")
    parser.add_argument("--config", help="session config (TOML); defaults apply without one")
    parser.add_argument("--endpoint", help="zenoh router endpoint, overrides [bus] endpoint")
    parser.add_argument("--ns", help="key namespace, overrides ns")
    parser.add_argument("--robot", help="robot name, overrides robot")
    parser.add_argument("--mode", choices=["lockstep", "realtime", "config"],
                        help="overrides [gateway] mode (config: keep the config file's)")
    parser.add_argument("--lockstep-participants", metavar="NAMES",
                        help="comma-separated services the lockstep clock waits for, overrides [gateway] lockstep_participants")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="override one config field (VALUE as JSON, else a string); repeatable")
    parser.add_argument("--log-level", default=os.environ.get("IMP_LOG_LEVEL", "WARNING"))
    if extra:
        extra(parser)
    return parser.parse_args(argv)


def session_config(args: argparse.Namespace) -> StackConfig:
    import msgspec

    config = load_config(args.config)
    changes: dict[str, Any] = {}
    if args.ns:
        changes["ns"] = args.ns
    if args.robot:
        changes["robot"] = args.robot
    if args.endpoint:
        changes["bus"] = msgspec.structs.replace(config.bus, endpoint=args.endpoint)
    gateway = {}
    if args.mode and args.mode != "config":
        gateway["mode"] = args.mode
    if getattr(args, "lockstep_participants", None) is not None:
        gateway["lockstep_participants"] = [n.strip() for n in args.lockstep_participants.split(",") if n.strip()]
    if gateway:
        changes["gateway"] = msgspec.structs.replace(config.gateway, **gateway)
    sets = getattr(args, "set", None) or []
    if changes or sets:
        # Round trip through validation so overrides obey the same rules as the file.
        data = msgspec.to_builtins(msgspec.structs.replace(config, **changes))
        set_fields(data, sets)
        try:
            config = msgspec.convert(data, StackConfig)
        except (msgspec.ValidationError, ValueError) as exc:
            raise ConfigError(f"command-line overrides: {exc}") from None
    return config



def run_service(service: str, build: Callable[[Any, StackConfig, argparse.Namespace], Any], argv: list[str] | None = None,
                extra: Callable[[argparse.ArgumentParser], None] | None = None,
                check: Callable[[StackConfig], None] | None = None) -> int:
    """Open the bus, build the node, run until SIGINT/SIGTERM, then stop the node and close the bus. ``check`` may
    refuse the session config (``ValueError``) before anything is opened."""
    from common.bus import BusError, ZenohBus

    args = parse_args(service, argv, extra)
    logging.basicConfig(level=args.log_level.upper(), format=f"{service} %(levelname)s %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bus = None
    try:
        config = session_config(args)
        if check is not None:
            check(config)
        bus = ZenohBus(config.bus)
        node = build(bus, config, args)
        if hasattr(node, "start"):
            node.start()
        clock = config.gateway.mode if config.gateway.backend == "sim" else f"{config.gateway.backend}, {config.gateway.mode}"
        names = getattr(node, "names", None)  # a composed process says what it runs beside its own service
        also = f" with {', '.join(names)} in this process" if names else ""
        print(f"{service}: running as {config.ns}/{config.robot} ({clock}){also}", flush=True)
        stop.wait()
        if hasattr(node, "stop"):
            node.stop()
        return 0
    except (ConfigError, ModelError, BusError, ValueError) as exc:
        print(f"{service}: {exc}", file=sys.stderr, flush=True)
        return 2
    finally:
        if bus is not None:
            bus.close()


def sleep_until(deadline_ns: int, spin_ns: int = 200_000) -> None:
    """Wait until ``deadline_ns`` (``time.perf_counter_ns`` clock): sleep most of the way, then spin the last
    ``spin_ns``, because an idle vCPU here takes tens to hundreds of microseconds to wake from a sleep."""
    import time

    remaining = deadline_ns - time.perf_counter_ns()
    if remaining > spin_ns + 100_000:
        time.sleep((remaining - spin_ns) * 1e-9)
    while time.perf_counter_ns() < deadline_ns:
        pass
