"""``python -m services.scenario --script FILE``: a scripted session, as a lockstep participant."""

import sys

from services.runtime import run_service


def _extra(parser):
    parser.add_argument("--script", required=True, help="scenario TOML ([[step]] at_seq, key, payload)")


def _build(bus, config, args):
    from common.keys import Keys
    from services.scenario.core import load_script
    from services.scenario.node import ScenarioNode

    return ScenarioNode(bus, Keys(config.ns, config.robot), load_script(args.script),
                        ack=config.gateway.mode == "lockstep")


if __name__ == "__main__":
    sys.exit(run_service("scenario", _build, extra=_extra))
