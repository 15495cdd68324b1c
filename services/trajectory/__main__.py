"""``python -m services.trajectory``: the trajectory generator as its own process."""

from __future__ import annotations

import sys

from services.runtime import run_service


def _build(bus, config, args):
    from services.trajectory.node import TrajectoryNode

    return TrajectoryNode(bus, config)


if __name__ == "__main__":
    sys.exit(run_service("trajectory", _build))
