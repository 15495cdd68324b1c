"""What a session recorded through the real processes is given: its config, its script as the scenario service's
TOML, and whether the experiment can run that way at all. Pure: no processes, no files.

``--robot sim --mode realtime``: the experiment's config with the 1 kHz clock. ``--robot fri-mock``: the FRI
gateway against fri-mock (always realtime: FRI runs on the robot's clock), with the emulator's settings of
``deploy/robots/fri-mock.toml``: its send period, its tolerant quality rules, the robot's own external torque for
the FT estimator. fri-mock builds its plant from ``[gateway]`` and ``[tool]``, so the scene, start pose, joint
friction and tool the session asks for are the emulated robot's.

One FRI step is one send period, so a script timed in 1 ms steps is moved onto the robot's steps (``on_robot_steps``):
every input keeps its robot time to within one send period, and the session its length in seconds. Why not a 1 ms
send period: here the composed FRI gateway beside the recorder could not answer fri-mock within 1 ms (90-96 of
every 100 replies came after the next message, on a loaded 2-core machine), so the emulator never let it command for
long; at 2 ms 61 of 100 still missed. The 4 ms of fri-mock.toml is what the FRI path is tested at.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import msgspec
import tomli_w

from common.config import StackConfig, load_config
from services.experiments.spec import Experiment, ExperimentError, Session

MODES = ("lockstep", "realtime")
ROBOTS = ("sim", "fri-mock")
FRI_MOCK_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "robots" / "fri-mock.toml"
SCRIPT_PERIOD_MS = 1
"""The experiments' scripts and step counts are timed in 1 ms steps (the sim gateway's 1 kHz)."""


def resolve_mode(mode: str | None, robot: str) -> str:
    """The clock a run uses: lockstep by default in simulation; FRI has only the robot's clock."""
    if robot not in ROBOTS:
        raise ExperimentError(f"--robot {robot}: use one of {', '.join(ROBOTS)}")
    if mode is not None and mode not in MODES:
        raise ExperimentError(f"--mode {mode}: use one of {', '.join(MODES)}")
    if robot == "fri-mock":
        if mode == "lockstep":
            raise ExperimentError("--mode lockstep --robot fri-mock: FRI runs on the robot's clock, it has no lockstep "
                                  "(use --mode realtime, the default with fri-mock)")
        return "realtime"
    return mode or "lockstep"


def refusal(experiment: Experiment, mode: str, robot: str) -> str | None:
    """Why ``experiment`` cannot give a meaningful report on ``mode``/``robot`` (one line), or None."""
    if mode == "realtime" and experiment.needs_lockstep:
        return (f"{experiment.name} cannot run with --mode realtime{' --robot ' + robot if robot != 'sim' else ''}: "
                f"{experiment.needs_lockstep}")
    if robot != "sim" and experiment.needs_sim:
        return f"{experiment.name} cannot run with --robot {robot}: {experiment.needs_sim}"
    return None


def _fri_mock_base(path: Path = FRI_MOCK_CONFIG) -> StackConfig:
    return load_config(path)


def process_config(config: StackConfig, mode: str, robot: str, fri_mock: StackConfig | None = None) -> StackConfig:
    """The session's config for the processes: ``config`` on ``mode``, through ``robot``."""
    gateway = {"mode": mode}
    changes: dict[str, Any] = {}
    if robot == "fri-mock":
        base = fri_mock or _fri_mock_base()
        gateway["backend"] = "fri"
        changes["fri"] = base.fri
        changes["fri_mock"] = base.fri_mock
        changes["ft"] = msgspec.structs.replace(config.ft, torque_source=base.ft.torque_source)
    changes["gateway"] = msgspec.structs.replace(config.gateway, **gateway)
    return msgspec.structs.replace(config, **changes)


def on_robot_steps(session: Session, period_ms: int) -> Session:
    """``session`` with its script and length in steps of ``period_ms`` instead of ``SCRIPT_PERIOD_MS``: each input
    at the step nearest its robot time (inputs falling on one step keep their order)."""
    if period_ms == SCRIPT_PERIOD_MS:
        return session
    ratio = SCRIPT_PERIOD_MS / period_ms
    script: dict[int, list[tuple[str, bytes]]] = {}
    for seq in sorted(session.script):
        step = int(round(seq * ratio))
        for key, body in session.script[seq]:
            payload = msgspec.json.decode(body)
            payload["seq"] = step  # stamped for the step it is sent at, as the scenario service stamps it
            script.setdefault(step, []).append((key, msgspec.json.encode(payload)))
    return replace(session, script=script, steps=max(1, int(round(session.steps * ratio))))


def robot_period_ms(config: StackConfig, robot: str) -> float:
    """The robot step of ``config`` on ``robot`` [ms]."""
    return float(config.fri_mock.send_period_ms) if robot == "fri-mock" else 1000.0 / config.gateway.control_rate_hz


def _without_none(value: Any) -> Any:
    """TOML has no null: a field left at None is left out (the check after writing proves it was its default)."""
    if isinstance(value, dict):
        return {k: _without_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_without_none(v) for v in value]
    return value


def config_toml(config: StackConfig) -> str:
    """``config`` as a robot config file that loads back to exactly ``config``."""
    text = tomli_w.dumps(_without_none(msgspec.to_builtins(config)))
    if load_config(text=text) != config:
        raise ExperimentError("the session's config does not survive a TOML round trip (a field set to None where "
                              "its default is not None): it cannot be given to the processes")
    return text


def script_toml(session: Session) -> str:
    """The session's script as the scenario service's TOML; loads back to byte-identical inputs."""
    from services.scenario.core import load_script

    steps = []
    for seq in sorted(session.script):
        for key, body in session.script[seq]:
            payload = {k: v for k, v in msgspec.json.decode(body).items() if k not in ("seq", "source", "stamp_ns")}
            steps.append({"at_seq": seq, "key": key, "payload": _without_none(payload)})
    text = tomli_w.dumps({"step": steps})
    if load_script(text=text) != session.script:
        raise ExperimentError(f"session {session.label}: its script does not survive a TOML round trip (a field set "
                              "to None where its default is not None): the scenario process cannot run it")
    return text
