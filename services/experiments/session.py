"""Recording one session of an experiment through the real services.

The default is the composed in-process lockstep session: gateway, controller, trajectory generator, FT estimator,
scenario and recorder on the in-process bus, writing the same MCAP files the recorder process writes.
"""

from __future__ import annotations

from pathlib import Path

from services.experiments.spec import ExperimentError, Session


def record(session: Session, directory: Path, session_id: str) -> Path:
    """Run ``session`` lockstep in one process and return its recording."""
    from services.composed import record_composed_session  # the one place that names the composition

    try:
        (path,) = record_composed_session(session.config, session.steps, directory, script=session.script,
                                          session_id=session_id, services=session.services)
    except RuntimeError as exc:  # a scripted input was refused: the scenario is wrong, say which
        raise ExperimentError(f"session {session_id}: {exc}") from None
    return path
