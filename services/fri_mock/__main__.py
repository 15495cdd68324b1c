"""``python -m services.fri_mock --config X``: the emulated KUKA controller, sending to ``[fri_mock] gateway_*``."""

import sys

from services.runtime import run_service


def _build(bus, config, args):
    from services.fri_mock.node import FriMockNode

    return FriMockNode(bus, config)


if __name__ == "__main__":
    sys.exit(run_service("fri_mock", _build))
