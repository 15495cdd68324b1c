"""``python -m services.gateway``: the simulated robot (MuJoCo) on the bus."""

import sys

from services.runtime import run_service


def _build(bus, config, args):
    from services.gateway.node import GatewayNode

    return GatewayNode(bus, config)


if __name__ == "__main__":
    sys.exit(run_service("gateway", _build))
