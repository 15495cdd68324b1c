"""The zenoh router: ``python -m services.router [--config FILE] [--listen ENDPOINT] [--secrets DIR [--mtls]]``.

Without options it listens on ``tcp/127.0.0.1:7447``, with no authentication. ``--secrets DIR`` runs the
secured router of ``deploy/zenoh-router-secure.json5`` (TLS, user/password, access control) with the files of
``DIR`` (made by ``impctl up --secure``). With ``--robot fri`` a router that listens beyond loopback without
authentication refuses to start unless ``--insecure``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import zenoh

from services.router.config import RouterConfigError, authenticated, build, check_exposure, listen_endpoints


def _yes(text: str) -> bool:
    if text.lower() in ("yes", "true", "1"):
        return True
    if text.lower() in ("no", "false", "0", ""):
        return False
    raise argparse.ArgumentTypeError(f"{text!r}: expected yes or no")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.router", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", help="zenoh router config file (JSON5)")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 or tls/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="another router to connect to, e.g. the robot host's (repeatable)")
    parser.add_argument("--secrets", default="", metavar="DIR",
                        help="run the secured router with the CA, certificate and users of DIR (empty: not secured)")
    parser.add_argument("--mtls", nargs="?", const=True, default=False, type=_yes, metavar="yes|no",
                        help="with --secrets: also ask every client for a certificate signed by the CA (mutual TLS)")
    parser.add_argument("--robot", default="sim", choices=["sim", "fri", "fri-mock"],
                        help="the robot it serves: fri (a real arm) leaves the simulation-only rules out and refuses "
                             "unauthenticated listening beyond loopback")
    parser.add_argument("--insecure", nargs="?", const=True, default=False, type=_yes, metavar="yes|no",
                        help="allow a real robot's router beyond loopback without authentication")
    args = parser.parse_args(argv)
    zenoh.init_log_from_env_or("error")
    try:
        config = build(args.config, args.listen, args.secrets or None, mtls=args.mtls, robot=args.robot)
        if args.connect:
            config.insert_json5("connect/endpoints", json.dumps(args.connect))
        check_exposure(listen_endpoints(config), authenticated(config), args.robot, args.insecure)
    except RouterConfigError as exc:
        print(f"router: {exc}", file=sys.stderr, flush=True)
        return 2
    try:
        session = zenoh.open(config)
    except Exception as exc:
        print(f"router: cannot start ({' '.join(str(exc).split())}); is the port already in use?", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    how = "secured: TLS, user/password, access control" + (", mutual TLS" if args.mtls else "") if args.secrets else "open"
    print(f"router: listening on {', '.join(listen_endpoints(config))} ({how}; {session.zid()})", flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
