"""``python -m services.recorder [--out DIR] [--key EXPR ...]``: record every key of the session to MCAP.

Finalises the file on SIGINT and SIGTERM (or on a ``stop`` through ``impctl record stop`` with
``--exit-on-stop``); a file left by a killed recorder is rebuilt with ``impctl recover``.
"""

import os
import signal
import sys

from services.runtime import run_service


def _extra(parser):
    parser.add_argument("--out", metavar="DIR", help="directory for the files (overrides [recorder] directory)")
    parser.add_argument("--key", action="append", metavar="EXPR",
                        help="key expression to record (repeatable; overrides [recorder] key_exprs; {prefix} = <ns>/<robot>)")
    parser.add_argument("--prefix", help="root the recorded keys are relative to (default <ns>/<robot>)")
    parser.add_argument("--session-id", help="session id in the file names (default: <robot>-<6 hex digits>)")
    parser.add_argument("--split-size-mb", type=float, help="start a new file after this many MB")
    parser.add_argument("--split-duration", type=float, metavar="S", help="start a new file after S seconds")
    parser.add_argument("--paused", action="store_true", help="wait for `impctl record start` before recording")
    parser.add_argument("--exit-on-stop", action="store_true", help="exit after `impctl record stop`")


def _build(bus, config, args):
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
    node = RecorderNode(bus, config, directory=args.out, session_id=args.session_id, config_file=args.config,
                        key_exprs=key_exprs, prefix=args.prefix, record=not args.paused,
                        on_stop_request=(lambda: os.kill(os.getpid(), signal.SIGTERM)) if args.exit_on_stop else None)
    print(f"recorder: recording {', '.join(node.core.key_exprs)} into {node.core.directory}/", flush=True)
    return node


if __name__ == "__main__":
    sys.exit(run_service("recorder", _build, extra=_extra))
