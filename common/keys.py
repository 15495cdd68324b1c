"""Key expressions: ``<ns>/<robot>/<service>/<topic>``, one place that spells them."""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cached_property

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
    """All keys of one robot. ``Keys("lab", "iiwa").state == "lab/iiwa/robot/state"``.

    Each named key is spelt (and its parts checked) once per ``Keys``, then kept: the reply path asks for some on
    every message, and spelling one costs about a microsecond."""

    ns: str = "lab"
    robot: str = "iiwa"

    def __post_init__(self) -> None:
        check_name("namespace", self.ns)
        check_name("robot", self.robot)

    @cached_property
    def prefix(self) -> str:
        return f"{self.ns}/{self.robot}"

    def key(self, service: str, topic: str) -> str:
        return f"{self.prefix}/{check_name('service', service)}/{check_name('topic', topic)}"

    @cached_property
    def state(self) -> str:
        return self.key("robot", "state")

    @cached_property
    def command(self) -> str:
        return self.key("robot", "command")

    @cached_property
    def reference(self) -> str:
        return self.key("controller", "reference")

    @cached_property
    def controller_config(self) -> str:
        return self.key("controller", "config")

    @cached_property
    def controller_effective_config(self) -> str:
        """Read-only: a get answers the effective config and ignores any payload (``controller/config`` takes a get
        with a payload as an update, so access control could not let a viewer read it without letting them set it)."""
        return self.key("controller", "effective_config")

    @cached_property
    def controller_status(self) -> str:
        return self.key("controller", "status")

    @cached_property
    def wrench(self) -> str:
        return self.key("controller", "wrench")

    @cached_property
    def perturb(self) -> str:
        return self.key("sim", "perturb")

    @cached_property
    def sim_truth(self) -> str:
        return self.key("sim", "truth")

    @cached_property
    def clock_ack(self) -> str:
        return self.key("clock", "ack")

    @cached_property
    def trajectory_goal(self) -> str:
        return self.key("trajectory", "goal")

    @cached_property
    def trajectory_cancel(self) -> str:
        return self.key("trajectory", "cancel")

    @cached_property
    def trajectory_overlay(self) -> str:
        return self.key("trajectory", "overlay")

    @cached_property
    def trajectory_status(self) -> str:
        return self.key("trajectory", "status")

    @cached_property
    def ft_wrench(self) -> str:
        return self.key("ft", "wrench")

    @cached_property
    def ft_zero(self) -> str:
        return self.key("ft", "zero")

    @cached_property
    def gateway_resume(self) -> str:
        return self.key("gateway", "resume")

    @cached_property
    def fri_mock_control(self) -> str:
        return self.key("fri_mock", "control")

    @cached_property
    def fri_mock_status(self) -> str:
        return self.key("fri_mock", "status")

    @cached_property
    def events(self) -> str:
        return f"{self.prefix}/events"

    @cached_property
    def all(self) -> str:
        return f"{self.prefix}/**"

    def alive(self, service: str) -> str:
        return f"{self.prefix}/@alive/{check_name('service', service)}"

    @cached_property
    def alive_all(self) -> str:
        return f"{self.prefix}/@alive/*"
