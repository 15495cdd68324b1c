"""Closed-loop helpers for tests: the controller core and the sim core stepped directly, no bus."""

from __future__ import annotations

from dataclasses import dataclass, field

import msgspec
import numpy as np

from common.config import StackConfig
from common.messages import ControllerConfig, Perturbation, PoseReference, RobotState, WrenchCommand
from common.robot_model import load_pinocchio
from services.controller.core import ImpedanceController, StepResult
from services.gateway.sim_core import SimRobot
from services.trajectory.core import TrajectoryGenerator

_PIN_CACHE: dict = {}


def make_config(**sections) -> StackConfig:
    """A StackConfig from plain dicts per section, validated like a TOML file."""
    return msgspec.convert(sections, StackConfig)


@dataclass
class Loop:
    """Gateway core and controller core in lockstep, with every state and result kept."""

    config: StackConfig = field(default_factory=StackConfig)

    def __post_init__(self) -> None:
        key = msgspec.json.encode(self.config.tool)
        if key not in _PIN_CACHE:
            _PIN_CACHE[key] = load_pinocchio(self.config.tool)
        self.sim = SimRobot(self.config.gateway, self.config.tool)
        self.controller = ImpedanceController(_PIN_CACHE[key], self.config.controller)
        self.trajectory = TrajectoryGenerator(_PIN_CACHE[key], self.config.trajectory)
        self.states: list[RobotState] = []
        self.results: list[StepResult] = []
        self.statuses: list = []
        self.references: list = []

    def submit(self, message: ControllerConfig | PoseReference | WrenchCommand | Perturbation) -> list[str]:
        message.seq = self.sim.seq
        if isinstance(message, Perturbation):
            return self.sim.submit_perturbation(message)
        return self.controller.submit(message)

    def submit_trajectory(self, message) -> tuple[str, list[str], float | None]:
        """Submit a goal, cancel or overlay to the trajectory core, from the controller's current reference."""
        message.seq = self.sim.seq
        if self.trajectory._q_measured is None:
            self.trajectory.step(self.sim.state())
        reference = self.controller.current("reference")
        if reference is not None:
            self.trajectory.set_reference(reference)
        return self.trajectory.submit(message)

    def run(self, steps: int, keep: bool = True) -> None:
        for _ in range(steps):
            state = self.sim.state()
            out = self.trajectory.step(state)
            if out.reference is not None:
                self.controller.submit(out.reference)
            result = self.controller.step(state)
            if keep:
                self.states.append(state)
                self.results.append(result)
                if out.status is not None:
                    self.statuses.append(out.status)
                if out.reference is not None:
                    self.references.append(out.reference)
            self.sim.step(np.asarray(result.command.tau_nm))

    @property
    def tcp_position(self) -> np.ndarray:
        return np.asarray(self.sim.state().pose_tool_base.position_m)

    @property
    def tcp_quat(self) -> np.ndarray:
        return np.asarray(self.sim.state().pose_tool_base.quat_wxyz)

    def positions(self) -> np.ndarray:
        return np.array([s.pose_tool_base.position_m for s in self.states])
