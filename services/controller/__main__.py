"""``python -m services.controller``: the Cartesian impedance controller on the bus."""

import sys

from services.runtime import run_service


def _build(bus, config, args):
    from services.controller.node import ControllerNode

    return ControllerNode(bus, config)


if __name__ == "__main__":
    sys.exit(run_service("controller", _build))
