"""``python -m services.foxglove``: the live view, a Foxglove WebSocket server (default ``127.0.0.1:8765``)."""

import sys

from services.runtime import run_service


def _options(parser) -> None:
    from services.foxglove.node import DEFAULT_HOST, DEFAULT_PORT, DEFAULT_RATE_HZ

    parser.add_argument("--host", default=DEFAULT_HOST, help="address the WebSocket server binds (default: %(default)s)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="its TCP port (default: %(default)s; 0: any free one)")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, metavar="HZ",
                        help="rate of the frame transforms and wrench arrows [Hz] (default: %(default)s)")


def _build(bus, config, args):
    from services.foxglove.node import FoxgloveError, FoxgloveNode

    try:
        node = FoxgloveNode(bus, config, host=args.host, port=args.port, rate_hz=args.rate)
    except FoxgloveError as exc:
        raise ValueError(str(exc)) from None
    print(f"foxglove: serving ws://{args.host}:{node.port} (open it in Foxglove: Open connection, Foxglove WebSocket)",
          flush=True)
    return node


if __name__ == "__main__":
    sys.exit(run_service("foxglove", _build, extra=_options))
