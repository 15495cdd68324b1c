"""The zenoh router: ``python -m services.router [--config deploy/zenoh-router.json5] [--listen ENDPOINT]``."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

import zenoh


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.router", description=__doc__)
    parser.add_argument("--config", help="zenoh router config file (JSON5)")
    parser.add_argument("--listen", default=None, help="endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    args = parser.parse_args(argv)
    zenoh.init_log_from_env_or("error")
    try:
        config = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
        config.insert_json5("mode", '"router"')
        config.insert_json5("scouting/multicast/enabled", "false")
        if args.listen or not args.config:
            config.insert_json5("listen/endpoints", f'["{args.listen or "tcp/127.0.0.1:7447"}"]')
        session = zenoh.open(config)
    except Exception as exc:
        print(f"router: cannot start ({exc}); is the port already in use?", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"router: listening ({session.zid()})", flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
