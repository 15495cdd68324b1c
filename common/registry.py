"""Which message type each key carries: the one table the recorder, replay, diff and the docs read.

Keys are relative to ``<ns>/<robot>/``; ``events`` has no service part.
"""

from __future__ import annotations

from common.messages import (
    ControllerConfig,
    ControllerStatus,
    Event,
    FriMockControl,
    FriMockStatus,
    FriResume,
    FtWrench,
    FtZero,
    JointTorqueCommand,
    Message,
    Perturbation,
    PoseReference,
    RobotState,
    SimTruth,
    TickAck,
    TrajectoryCancel,
    TrajectoryGoal,
    TrajectoryOverlay,
    TrajectoryStatus,
    WrenchCommand,
)

KEY_TYPES: dict[str, type[Message]] = {
    "robot/state": RobotState,
    "robot/command": JointTorqueCommand,
    "controller/reference": PoseReference,
    "controller/config": ControllerConfig,
    "controller/status": ControllerStatus,
    "controller/wrench": WrenchCommand,
    "sim/perturb": Perturbation,
    "sim/truth": SimTruth,
    "clock/ack": TickAck,
    "trajectory/goal": TrajectoryGoal,
    "trajectory/cancel": TrajectoryCancel,
    "trajectory/overlay": TrajectoryOverlay,
    "trajectory/status": TrajectoryStatus,
    "ft/wrench": FtWrench,
    "ft/zero": FtZero,
    "gateway/resume": FriResume,
    "fri_mock/control": FriMockControl,
    "fri_mock/status": FriMockStatus,
    "events": Event,
}


class UnknownKey(KeyError):
    """A key whose message type the stack does not know."""


def type_of(relative_key: str) -> type[Message]:
    """The message type of ``relative_key`` (``"robot/state"``); raises ``UnknownKey`` naming it."""
    try:
        return KEY_TYPES[relative_key]
    except KeyError:
        raise UnknownKey(f"no message type is known for key {relative_key!r}; known: {', '.join(KEY_TYPES)}") from None
