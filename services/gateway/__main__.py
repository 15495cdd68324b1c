"""``python -m services.gateway``: the robot on the bus; ``[gateway] backend`` picks the simulated robot
(MuJoCo, ``sim``) or a real one over KUKA FRI (``fri``, also what fri-mock emulates).

``--layout composed`` makes this the robot process of the composed layout: the gateway, the controller, the
trajectory generator and the FT estimator in one process on the in-process bus, every key still on zenoh
(``services.composed.robot_process``). ``split`` (the default of this command) runs the gateway alone.
"""

import sys

from services.runtime import run_service

LAYOUTS = ("split", "composed")


def _layout(parser) -> None:
    parser.add_argument("--layout", choices=LAYOUTS, default="split",
                        help="composed: also run the controller, trajectory generator and FT estimator in this process")


def _check(config) -> None:
    from common.keys import REPLAY_NS

    if config.ns == REPLAY_NS:  # replays publish there: a robot in that namespace would take replayed commands
        raise ValueError(f"namespace {REPLAY_NS!r} is where replays go (impctl replay --remap lab={REPLAY_NS}): no robot "
                         f"runs there; choose another --ns")


def _build(bus, config, args):
    if args.layout == "composed":
        from services.composed import robot_process

        return robot_process(bus, config)
    if config.gateway.backend == "fri":
        from services.gateway.fri_node import FriGatewayNode

        return FriGatewayNode(bus, config)
    from services.gateway.node import GatewayNode

    return GatewayNode(bus, config)


if __name__ == "__main__":
    sys.exit(run_service("gateway", _build, extra=_layout, check=_check))
