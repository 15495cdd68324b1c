"""A whole session recorded in one process: gateway, controller, optional trajectory generator and FT
estimator, an optional script, and the recorder, on the in-process bus (``TappedLocalBus``), lockstep,
synchronous. For tests and benchmarks that need a real recording quickly; the files are the same as the
recorder process writes.
"""

from __future__ import annotations

from pathlib import Path

from common.config import StackConfig
from common.keys import Keys
from services.controller.node import ControllerNode
from services.gateway.node import GatewayNode
from services.recorder.node import RecorderNode
from services.recorder.taps import TappedLocalBus
from services.scenario.node import ScenarioNode


def record_composed_session(config: StackConfig, steps: int, directory: str | Path, *,
                            script: dict[int, list[tuple[str, bytes]]] | None = None, session_id: str | None = None,
                            services: tuple[str, ...] = (), pin_model=None) -> list[Path]:
    """Run ``steps`` lockstep steps with everything recorded; returns the files written.

    ``services`` may name ``trajectory`` and ``ft_estimator``; list them (and ``scenario`` with a script)
    in ``[gateway] lockstep_participants`` for their outputs to be part of every step."""
    bus = TappedLocalBus()
    recorder = RecorderNode(bus, config, directory=str(directory), session_id=session_id, threaded=False)
    ControllerNode(bus, config, pin_model=pin_model)
    if "trajectory" in services:
        from services.trajectory.node import TrajectoryNode

        TrajectoryNode(bus, config, pin_model=pin_model)
    if "ft_estimator" in services:
        from services.ft_estimator.node import FtEstimatorNode

        FtEstimatorNode(bus, config, pin_model=pin_model)
    scenario = ScenarioNode(bus, Keys(config.ns, config.robot), script, ack=True) if script is not None else None
    gateway = GatewayNode(bus, config)
    recorder.start()
    try:
        gateway.stop_at_seq = steps
        with gateway._lock:
            gateway._publish_locked()
        if scenario is not None and scenario.failures:
            raise RuntimeError(f"the script failed: {scenario.failures}")
    finally:
        gateway.stop()
        paths = recorder.stop("stop")
        bus.close()
    return [Path(p) for p in paths]
