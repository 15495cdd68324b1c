"""Recording one session of an experiment through the real services.

Lockstep in simulation is the composed in-process session: gateway, controller, trajectory generator, FT
estimator, scenario and recorder on the in-process bus, writing the same MCAP files the recorder process writes
(deterministic, and faster than real time). Realtime, and the robot through FRI (fri-mock), run the real
processes: ``impctl up`` and the scenario service (``processes.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from services.experiments.spec import ExperimentError, Session


def record(session: Session, directory: Path, session_id: str, *, mode: str = "lockstep", robot: str = "sim",
           on_retry: Callable[[str], None] | None = None) -> Path:
    """Run ``session`` on ``mode`` through ``robot`` and return its recording (``on_retry``: why a session the
    running clock spoiled is recorded again)."""
    if mode != "lockstep" or robot != "sim":
        from services.experiments.processes import record_processes

        return record_processes(session, directory, session_id, mode=mode, robot=robot, on_retry=on_retry)
    from services.composed import record_composed_session  # the one place that names the composition

    try:
        (path,) = record_composed_session(session.config, session.steps, directory, script=session.script,
                                          session_id=session_id, services=session.services)
    except RuntimeError as exc:  # a scripted input was refused: the scenario is wrong, say which
        raise ExperimentError(f"session {session_id}: {exc}") from None
    return path
