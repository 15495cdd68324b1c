"""``python -m services.scenario --script FILE``: a scripted session, as a lockstep participant (or, with
``--anchor STEPS``, beside a clock that already runs: the script starts STEPS after the first state seen under
control)."""

import sys

from services.runtime import run_service


def _extra(parser):
    parser.add_argument("--script", required=True, help="scenario TOML ([[step]] at_seq, key, payload)")
    parser.add_argument("--anchor", type=int, metavar="STEPS",
                        help="put the script's step 0 this many steps after the first robot state seen that is not "
                             "held, and announce it on events (scenario_origin): for a realtime or FRI clock that runs "
                             "already")


def _build(bus, config, args):
    from common.keys import Keys
    from services.scenario.core import load_script
    from services.scenario.node import ScenarioNode

    if args.anchor is not None and args.anchor < 1:
        raise ValueError(f"--anchor {args.anchor}: must be at least 1 step")
    return ScenarioNode(bus, Keys(config.ns, config.robot), load_script(args.script),
                        ack=config.gateway.mode == "lockstep", anchor=args.anchor)


if __name__ == "__main__":
    sys.exit(run_service("scenario", _build, extra=_extra))
