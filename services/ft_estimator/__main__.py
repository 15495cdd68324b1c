"""``python -m services.ft_estimator``: the external wrench at the TCP, on ``<ns>/<robot>/ft/wrench``."""

import sys

from services.runtime import run_service


def _build(bus, config, args):
    from services.ft_estimator.node import FtEstimatorNode

    return FtEstimatorNode(bus, config)


if __name__ == "__main__":
    sys.exit(run_service("ft_estimator", _build))
