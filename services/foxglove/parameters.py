"""The controller's config as Foxglove parameters: one parameter per field, ``controller/<field>``.

Reading maps the effective config (the controller's answer to a get on ``controller/effective_config``) to
parameter values; setting turns the changed parameters into one partial ``ControllerConfig`` update,
decoded from JSON exactly as the controller decodes a put (types, lengths, finiteness, unknown fields),
which the node then submits with the same confirming get that ``impctl`` uses. The controller validates
and saturates it against the shared bounds, so every path into the config obeys the same rules.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import msgspec

from common.codec import InvalidMessage, decode
from common.messages import ControllerConfig, Message

PARAMETER_PREFIX = "controller/"
_HEADER = set(Message.__struct_fields__)
CONFIG_FIELDS: tuple[str, ...] = tuple(f for f in ControllerConfig.__struct_fields__ if f not in _HEADER)
PARAMETER_NAMES: tuple[str, ...] = tuple(PARAMETER_PREFIX + f for f in CONFIG_FIELDS)


class InvalidParameter(ValueError):
    """A parameter that names no config field, has no value, or does not decode as that field."""


def config_parameters(config: ControllerConfig) -> dict[str, Any]:
    """``{parameter name: value}`` of every field the config holds (floats, lists of floats, strings, booleans)."""
    return {PARAMETER_PREFIX + f: getattr(config, f) for f in CONFIG_FIELDS if getattr(config, f) is not None}


def partial_update(values: Mapping[str, Any]) -> ControllerConfig:
    """One partial config update from ``{parameter name: value}``; raises ``InvalidParameter`` naming what was wrong."""
    if not values:
        raise InvalidParameter("no parameter to set")
    fields: dict[str, Any] = {}
    for name, value in values.items():
        field = name.removeprefix(PARAMETER_PREFIX) if name.startswith(PARAMETER_PREFIX) else None
        if field not in CONFIG_FIELDS:
            raise InvalidParameter(f"unknown parameter {name!r}; the controller's are {', '.join(PARAMETER_NAMES)}")
        if value is None:
            raise InvalidParameter(f"parameter {name!r} has no value")
        fields[field] = value
    try:
        update = decode(msgspec.json.encode(fields), ControllerConfig)
    except (InvalidMessage, TypeError) as exc:
        raise InvalidParameter(f"{', '.join(values)}: {exc}") from None
    for field in fields:
        if getattr(update, field) is None:  # JSON has no NaN or infinity: they encode as null
            raise InvalidParameter(f"parameter {PARAMETER_PREFIX + field!r} is not a finite value: {fields[field]!r}")
    return update
