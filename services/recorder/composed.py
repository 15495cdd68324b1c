"""A whole session recorded in one process: gateway, controller, an optional script and the recorder on the
in-process bus (``TappedLocalBus``), lockstep, synchronous. For tests and benchmarks that need a real
recording quickly; the files are the same as the recorder process writes.
"""

from __future__ import annotations

from pathlib import Path

from common.config import StackConfig
from services.controller.node import ControllerNode
from services.gateway.node import GatewayNode
from services.recorder.node import RecorderNode
from services.recorder.taps import TappedLocalBus
from services.scenario.node import ScenarioNode


def record_composed_session(config: StackConfig, steps: int, directory: str | Path, *,
                            script: dict[int, list[tuple[str, bytes]]] | None = None, session_id: str | None = None,
                            pin_model=None) -> list[Path]:
    """Run ``steps`` lockstep steps with everything recorded; returns the files written."""
    from common.keys import Keys

    bus = TappedLocalBus()
    recorder = RecorderNode(bus, config, directory=str(directory), session_id=session_id, threaded=False)
    ControllerNode(bus, config, pin_model=pin_model)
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
