"""``python -m services.gateway``: the robot on the bus; ``[gateway] backend`` picks the simulated robot
(MuJoCo, ``sim``) or a real one over KUKA FRI (``fri``, also what fri-mock emulates)."""

import sys

from services.runtime import run_service


def _build(bus, config, args):
    if config.gateway.backend == "fri":
        from services.gateway.fri_node import FriGatewayNode

        return FriGatewayNode(bus, config)
    from services.gateway.node import GatewayNode

    return GatewayNode(bus, config)


if __name__ == "__main__":
    sys.exit(run_service("gateway", _build))
