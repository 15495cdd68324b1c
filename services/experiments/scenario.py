"""Building an experiment's session: the config and the scripted inputs, timed in robot seconds.

The inputs are the scenario service's (``services/scenario``): the same keys, message types and validation as a
``--script`` TOML file, so any experiment's script can be written out and run against processes or the robot.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import msgspec
import tomli_w

from common.config import StackConfig
from services.scenario.core import INPUT_TYPES

PARTICIPANTS = ["scenario", "trajectory", "ft_estimator"]


def session_config(**sections: Any) -> StackConfig:
    """A lockstep ``StackConfig`` with the scenario, trajectory and FT estimator in the loop, plus ``sections``
    (plain dicts per section, validated as a TOML file would be)."""
    gateway = {"lockstep_participants": list(PARTICIPANTS), **sections.pop("gateway", {})}
    recorder = {"transforms_rate_hz": 0.0, **sections.pop("recorder", {})}
    return msgspec.convert({"gateway": gateway, "recorder": recorder, **sections}, StackConfig)


class Script:
    """Inputs at robot times; ``build`` gives the scenario node's ``{seq: [(key, payload)]}``."""

    def __init__(self, period_s: float = 0.001) -> None:
        self.period_s = period_s
        self._steps: dict[int, list[tuple[str, dict[str, Any]]]] = defaultdict(list)

    def seq(self, t_s: float) -> int:
        return max(0, int(round(t_s / self.period_s)))

    def at(self, t_s: float, key: str, **payload: Any) -> Script:
        """Send ``payload`` on ``key`` (relative to ``<ns>/<robot>/``) at robot time ``t_s``; it acts from the next step."""
        if key not in INPUT_TYPES:
            raise ValueError(f"{key!r} is not a scenario input: use one of {', '.join(INPUT_TYPES)}")
        self._steps[self.seq(t_s)].append((key, payload))
        return self

    def build(self) -> dict[int, list[tuple[str, bytes]]]:
        out: dict[int, list[tuple[str, bytes]]] = {}
        for seq in sorted(self._steps):
            out[seq] = [(key, msgspec.json.encode(msgspec.convert({**payload, "seq": seq, "source": "scenario"},
                                                                  INPUT_TYPES[key])))
                        for key, payload in self._steps[seq]]
        return out

    def toml(self) -> str:
        """The script as the scenario service's TOML (``python -m services.scenario --script FILE``)."""
        steps = [{"at_seq": seq, "key": key, "payload": payload}
                 for seq in sorted(self._steps) for key, payload in self._steps[seq]]
        return tomli_w.dumps({"step": steps})
