"""Key expressions: ``<ns>/<robot>/<service>/<topic>``, one place that spells them."""

from __future__ import annotations

import re
from dataclasses import dataclass

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
REPLAY_NS = "replay"
"""The namespace replays go to (``impctl replay --remap lab=replay``): no robot runs there, so nothing replayed into it
can drive an arm; the secured router lets the ``replay`` user publish nowhere else."""


class InvalidKeyName(ValueError):
    """A namespace, robot or service name that would break the key layout."""


def check_name(kind: str, value: str) -> str:
    """Return ``value`` if it is a valid single key chunk, else raise ``InvalidKeyName``."""
    if not isinstance(value, str) or not _NAME.match(value):
        raise InvalidKeyName(
            f"{kind} name {value!r} is not valid: use letters, digits, '_' or '-' (no '/', '*', '$' or spaces)"
        )
    return value


@dataclass(frozen=True)
class Keys:
    """All keys of one robot. ``Keys("lab", "iiwa").state == "lab/iiwa/robot/state"``."""

    ns: str = "lab"
    robot: str = "iiwa"

    def __post_init__(self) -> None:
        check_name("namespace", self.ns)
        check_name("robot", self.robot)

    @property
    def prefix(self) -> str:
        return f"{self.ns}/{self.robot}"

    def key(self, service: str, topic: str) -> str:
        return f"{self.prefix}/{check_name('service', service)}/{check_name('topic', topic)}"

    @property
    def state(self) -> str:
        return self.key("robot", "state")

    @property
    def command(self) -> str:
        return self.key("robot", "command")

    @property
    def reference(self) -> str:
        return self.key("controller", "reference")

    @property
    def controller_config(self) -> str:
        return self.key("controller", "config")

    @property
    def controller_effective_config(self) -> str:
        """Read-only: a get answers the effective config and ignores any payload (``controller/config`` takes a get
        with a payload as an update, so access control could not let a viewer read it without letting them set it)."""
        return self.key("controller", "effective_config")

    @property
    def controller_status(self) -> str:
        return self.key("controller", "status")

    @property
    def wrench(self) -> str:
        return self.key("controller", "wrench")

    @property
    def perturb(self) -> str:
        return self.key("sim", "perturb")

    @property
    def sim_truth(self) -> str:
        return self.key("sim", "truth")

    @property
    def clock_ack(self) -> str:
        return self.key("clock", "ack")

    @property
    def trajectory_goal(self) -> str:
        return self.key("trajectory", "goal")

    @property
    def trajectory_cancel(self) -> str:
        return self.key("trajectory", "cancel")

    @property
    def trajectory_overlay(self) -> str:
        return self.key("trajectory", "overlay")

    @property
    def trajectory_status(self) -> str:
        return self.key("trajectory", "status")

    @property
    def ft_wrench(self) -> str:
        return self.key("ft", "wrench")

    @property
    def ft_zero(self) -> str:
        return self.key("ft", "zero")

    @property
    def gateway_resume(self) -> str:
        return self.key("gateway", "resume")

    @property
    def fri_mock_control(self) -> str:
        return self.key("fri_mock", "control")

    @property
    def fri_mock_status(self) -> str:
        return self.key("fri_mock", "status")

    @property
    def events(self) -> str:
        return f"{self.prefix}/events"

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"

    def alive(self, service: str) -> str:
        return f"{self.prefix}/@alive/{check_name('service', service)}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/@alive/*"
