"""A scripted session: inputs to send at given steps, read from TOML.

    [[step]]
    at_seq = 200
    key = "controller/config"          # relative to <ns>/<robot>/
    payload = { stiffness_translational_n_m = [1000.0, 1000.0, 1000.0] }

Each payload is stamped with ``seq = at_seq`` so it takes effect from step ``at_seq + 1``.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import msgspec

from common.config import ConfigError
from common.messages import (
    ControllerConfig,
    Perturbation,
    PoseReference,
    TrajectoryCancel,
    TrajectoryGoal,
    TrajectoryOverlay,
    WrenchCommand,
)

INPUT_TYPES: dict[str, type] = {
    "controller/config": ControllerConfig,
    "controller/reference": PoseReference,
    "controller/wrench": WrenchCommand,
    "sim/perturb": Perturbation,
    "trajectory/goal": TrajectoryGoal,
    "trajectory/cancel": TrajectoryCancel,
    "trajectory/overlay": TrajectoryOverlay,
}
CONFIRMED = {"controller/config", "controller/reference", "controller/wrench", "trajectory/goal", "trajectory/cancel",
             "trajectory/overlay"}


class ScriptStep(msgspec.Struct, forbid_unknown_fields=True):
    at_seq: int
    key: str
    payload: dict[str, Any]


class Script(msgspec.Struct, forbid_unknown_fields=True):
    step: list[ScriptStep] = msgspec.field(default_factory=list)


def load_script(path: str | Path | None = None, text: str | None = None) -> dict[int, list[tuple[str, bytes]]]:
    """Parse a script into ``{seq: [(relative key, JSON payload), ...]}``, validating every payload."""
    where = str(path) if path is not None else "<string>"
    try:
        raw = Path(path).read_bytes() if text is None else text.encode()
        script = msgspec.toml.decode(raw, type=Script)
    except OSError as exc:
        raise ConfigError(f"{where}: cannot read script: {exc}") from None
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    out: dict[int, list[tuple[str, bytes]]] = defaultdict(list)
    for i, step in enumerate(script.step):
        if step.key not in INPUT_TYPES:
            raise ConfigError(f"{where}: step[{i}].key {step.key!r} is not one of {', '.join(INPUT_TYPES)}")
        payload = {**step.payload, "seq": step.at_seq, "source": "scenario"}
        try:
            message = msgspec.convert(payload, INPUT_TYPES[step.key])
        except msgspec.ValidationError as exc:
            raise ConfigError(f"{where}: step[{i}].payload: {exc}") from None
        out[step.at_seq].append((step.key, msgspec.json.encode(message)))
    return dict(out)
