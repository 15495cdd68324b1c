"""What an experiment is: sessions to record, metrics computed from the recordings alone, plots, acceptance.

An experiment is a list of sessions (one MCAP file each: a config, a scripted scenario and a length), and
three functions of the recordings only: ``analyse`` (one session's metrics), ``summarise`` (the metrics of all
sessions and the acceptance checks beside the thesis' figures) and ``plot`` (PNGs laid out like the thesis'
figure). Because nothing but the files is used, ``impctl experiment report FILE...`` regenerates a report from
any recording of the scenario, including one made on the robot.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.config import StackConfig
from services.experiments.recording import SessionData


class ExperimentError(ValueError):
    """An experiment that cannot run or be reported as asked; the message names what was wrong."""


@dataclass(frozen=True)
class Options:
    """How to run an experiment. ``short``: the reduced version used in CI (shorter holds, fewer gains)."""

    short: bool = False
    seed: int = 0
    friction: bool = False
    """Joint friction on in the simulated robot (``[gateway] joint_friction``)."""
    robot: str = "sim"
    """Which robot the sessions run on (``sim`` or ``fri-mock``), for scenarios whose timing depends on it."""


@dataclass
class Session:
    """One recording of an experiment: ``label`` names it inside the experiment (gains, seed, variant)."""

    label: str
    config: StackConfig
    steps: int
    script: dict[int, list[tuple[str, bytes]]]
    services: tuple[str, ...] = ("trajectory", "ft_estimator")


@dataclass(frozen=True)
class Check:
    """One line of the summary table: our figure beside the thesis' and whether the acceptance holds."""

    metric: str
    ours: str
    thesis: str
    criterion: str
    passed: bool | None
    """None: reported beside the thesis for comparison, no acceptance attached."""


@dataclass
class Summary:
    metrics: dict[str, Any]
    checks: list[Check]
    notes: list[str] = field(default_factory=list)
    """Paragraphs for the report: what explains a difference from the thesis."""


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    figure: str
    """The thesis' figure(s) or section this reproduces."""
    description: str
    sessions: Callable[[Options], list[Session]]
    analyse: Callable[[SessionData], dict[str, Any]]
    summarise: Callable[[list[SessionData], list[dict[str, Any]]], Summary]
    plot: Callable[[list[SessionData], list[dict[str, Any]], Path], list[Path]]
    needs_lockstep: str = ""
    """Why the experiment means nothing on a running clock (realtime, or the robot through FRI); empty: it can run there."""
    needs_sim: str = ""
    """Why it cannot run through fri-mock (and so on the robot); empty: it can."""
    speed_unjudged: str = ""
    """Why the joints may exceed the FRI gateway's speed guard here (sessions meant to go unstable); empty: every
    session must stay under it, as it must on the robot."""
