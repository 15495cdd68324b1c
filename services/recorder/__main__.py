"""``python -m services.recorder [--out DIR] [--key EXPR ...]``: record every key of the session to MCAP.

Finalises the file on SIGINT and SIGTERM (or on a ``stop`` through ``impctl record stop`` with
``--exit-on-stop``); a file left by a killed recorder is rebuilt with ``impctl recover``.

Runs as every service does (``services.runtime``: the same options, config and one-line errors), with
two differences: its zenoh mode can be chosen apart from the session's (``--bus-mode``), and the GIL is
handed over every 0.2 ms, so the threads that take samples from zenoh never wait long behind the writer.
"""

import logging
import os
import signal
import sys
import threading

from common.memory import limit_arenas
from services.runtime import parse_args, session_config


def _extra(parser):
    parser.add_argument("--out", metavar="DIR", help="directory for the files (overrides [recorder] directory)")
    parser.add_argument("--key", action="append", metavar="EXPR",
                        help="key expression to record (repeatable; overrides [recorder] key_exprs; {prefix} = <ns>/<robot>)")
    parser.add_argument("--prefix", help="root the recorded keys are relative to (default <ns>/<robot>)")
    parser.add_argument("--session-id", help="session id in the file names (default: <robot>-<6 hex digits>); files of "
                        "that session already in --out are continued with the next part")
    parser.add_argument("--split-size-mb", type=float, help="start a new file after this many MB")
    parser.add_argument("--split-duration", type=float, metavar="S", help="start a new file after S seconds")
    parser.add_argument("--paused", action="store_true", help="wait for `impctl record start` before recording")
    parser.add_argument("--exit-on-stop", action="store_true", help="exit after `impctl record stop`")
    parser.add_argument("--bus-mode", choices=["client", "peer"], default=None,
                        help="zenoh mode of the recorder's session (default: [bus] mode)")


def _build(bus, config, args, stop: threading.Event):
    import msgspec

    from services.recorder.node import RecorderNode

    changes = {}
    if args.split_size_mb is not None:
        changes["split_size_mb"] = args.split_size_mb
    if args.split_duration is not None:
        changes["split_duration_s"] = args.split_duration
    if changes:
        recorder = msgspec.convert({**msgspec.to_builtins(config.recorder), **changes}, type(config.recorder))
        config = msgspec.structs.replace(config, recorder=recorder)
    key_exprs = None
    if args.key:
        key_exprs = [e.replace("{prefix}", f"{config.ns}/{config.robot}") for e in args.key]
    return RecorderNode(bus, config, directory=args.out, session_id=args.session_id or None, config_file=args.config,
                        key_exprs=key_exprs, prefix=args.prefix, record=not args.paused,
                        on_stop_request=stop.set if args.exit_on_stop else None)


def main(argv: list[str] | None = None) -> int:
    from common.bus import BusError, ZenohBus
    from common.config import ConfigError

    args = parse_args("recorder", argv, _extra)
    logging.basicConfig(level=args.log_level.upper(), format="recorder %(levelname)s %(message)s")
    # Hand the GIL over every 0.2 ms (not 5 ms): the pump threads stamp arrivals without waiting long.
    sys.setswitchinterval(2e-4)
    # Every message passes from zenoh's threads through a pump thread to the writer: two arenas share their holes
    # (with one per thread the soak's resident size swung by 16 MB).
    limit_arenas(2)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bus = node = None
    try:
        config = session_config(args)
        bus = ZenohBus(config.bus, mode=args.bus_mode)
        mode = args.bus_mode or config.bus.mode
        node = _build(bus, config, args, stop)
        node.start()
        print(f"recorder: recording {', '.join(node.core.key_exprs)} into {node.core.directory}/ "
              f"as {config.ns}/{config.robot} ({mode})", flush=True)
        stop.wait()
        node.stop()
        node = None
        return 0
    except (ConfigError, BusError, ValueError) as exc:
        print(f"recorder: {exc}", file=sys.stderr, flush=True)
        return 2
    finally:
        if node is not None:  # an error after the start: still finish the file
            node.stop("failed")
        if bus is not None:
            bus.close()


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.exit(main())
