"""Every experiment by name, in the order ``run all`` runs them."""

from __future__ import annotations

from services.experiments.compliance import ROTATIONAL, TRANSLATIONAL
from services.experiments.compute import COMPUTE
from services.experiments.delay import DELAY
from services.experiments.nullspace import NULLSPACE
from services.experiments.peg import PEG, PEG_FRICTION
from services.experiments.reach import REACH
from services.experiments.singularity import SINGULARITY
from services.experiments.sliding import SLIDING
from services.experiments.spec import Experiment, ExperimentError
from services.experiments.tracking import TRACKING, TRACKING_FRICTION

EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    TRACKING, TRACKING_FRICTION, SLIDING, TRANSLATIONAL, ROTATIONAL, NULLSPACE, SINGULARITY, REACH, PEG, PEG_FRICTION,
    DELAY, COMPUTE,
)}


def get(name: str) -> Experiment:
    try:
        return EXPERIMENTS[name]
    except KeyError:
        raise ExperimentError(f"no experiment {name!r}: use one of {', '.join(EXPERIMENTS)}") from None


def experiment_for_session(session_id: str) -> Experiment:
    """The experiment a recording belongs to, from its session id ``<name>--<label>``."""
    name = session_id.split("--")[0]
    if name not in EXPERIMENTS:
        raise ExperimentError(f"session {session_id!r} is not an experiment's recording (its id does not start with "
                              f"one of {', '.join(EXPERIMENTS)} followed by '--'): name one with --experiment")
    return EXPERIMENTS[name]
