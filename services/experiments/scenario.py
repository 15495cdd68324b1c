"""Building an experiment's session: the config and the scripted inputs, timed in robot seconds.

The inputs are the scenario service's (``services/scenario``): the same keys, message types and validation as a
``--script`` TOML file, so any experiment's script can be written out and run against processes or the robot.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import msgspec
import numpy as np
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


_PIN: dict = {}


def _pin_model(tool=None):
    import msgspec as _msgspec

    from common.config import ToolConfig

    tool = tool or ToolConfig()
    key = _msgspec.json.encode(tool)
    if key not in _PIN:
        from common.robot_model import load_pinocchio

        _PIN[key] = load_pinocchio(tool)
    return _PIN[key]


def tcp_pose(q_rad: list[float], tool=None) -> tuple[list[float], list[float]]:
    """TCP position [m] and quaternion (w, x, y, z) in the base frame at joint angles ``q_rad`` (``tool``: a
    ``ToolConfig``, default the standard tool)."""
    import pinocchio as pin

    from common.geometry import quat_from_matrix
    from common.robot_model import TCP_SITE

    model = _pin_model(tool)
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.asarray(q_rad, dtype=float))
    X = data.oMf[model.getFrameId(TCP_SITE)]
    return X.translation.tolist(), quat_from_matrix(X.rotation).tolist()


def start_q(position_m: list[float], quat_wxyz: list[float] | None = None, tool=None) -> list[float]:
    """Joint angles [rad] with the TCP at ``position_m`` (tool pointing down as at the working pose, unless
    ``quat_wxyz``), from the working pose as seed; used as ``[gateway] initial_q_rad``."""
    from common.config import WORKING_POSE_RAD
    from services.trajectory.reach import ReachChecker

    quat = quat_wxyz or tcp_pose(WORKING_POSE_RAD)[1]
    q, _ = ReachChecker(_pin_model(tool)).solve(np.asarray(position_m), np.asarray(quat), np.asarray(WORKING_POSE_RAD))
    if q is None:
        raise ValueError(f"no joint angles put the TCP at {position_m}")
    return q.tolist()
