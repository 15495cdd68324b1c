"""Field patterns and tolerances of ``impctl diff``.

A field is named ``<relative key>.<path>``: ``robot/command.tau_nm[3]``,
``controller/status.reference_base.position_m[0]``. Patterns are globs over that name: ``*`` is any run of
characters (``/``, ``.`` and brackets included), ``?`` one character, everything else literal, so
``*.tau_nm[*]`` is every element of ``tau_nm`` on every key and ``robot/state.q_rad[6]`` one element.

A numeric field is within tolerance when ``|a - b| <= abs`` or ``|a - b| <= rel * max(|a|, |b|)``.
Rules are applied in order and the last one that matches a field wins, so a general rule comes first
and an exception after it. Without a rule every field must be equal (abs = rel = 0). Non-numeric fields
(strings, booleans, null) must be equal; ignored fields are not compared at all.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

from services.playback.source import RecordingError

DEFAULT_IGNORES = ("*.tick_compute_us",)
"""Wall-clock measurements inside messages: never equal between runs, so not compared unless asked."""


@lru_cache(maxsize=4096)
def glob_regex(pattern: str) -> re.Pattern[str]:
    out = []
    for ch in pattern:
        if ch == "*":
            out.append(".*")
        elif ch == "?":
            out.append(".")
        else:
            out.append(re.escape(ch))
    return re.compile("".join(out) + r"\Z", re.DOTALL)


def glob_match(pattern: str, name: str) -> bool:
    return glob_regex(pattern).match(name) is not None


@dataclass(frozen=True)
class Rule:
    pattern: str
    abs: float = 0.0
    rel: float = 0.0


@dataclass
class Tolerances:
    rules: list[Rule] = field(default_factory=list)
    ignores: list[str] = field(default_factory=lambda: list(DEFAULT_IGNORES))

    def ignored(self, name: str) -> bool:
        return any(glob_match(p, name) for p in self.ignores)

    def lookup(self, name: str) -> Rule | None:
        """The rule in force for a field (None: exact)."""
        for rule in reversed(self.rules):
            if glob_match(rule.pattern, name):
                return rule
        return None

    def as_dict(self) -> dict:
        return {"rules": [vars(r) for r in self.rules], "ignores": list(self.ignores)}


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise RecordingError(f"{what}: {text!r} is not a number") from None
    if not value >= 0.0 or value == float("inf"):
        raise RecordingError(f"{what}: {text!r} must be a finite number >= 0")
    return value


def parse_rule(text: str) -> Rule:
    """``PATTERN=ABS``, ``PATTERN=ABS,REL`` or ``PATTERN=abs:X,rel:Y`` (either part may be left out)."""
    pattern, sep, spec = text.rpartition("=")
    if not sep or not pattern or not spec:
        raise RecordingError(f"--tol {text!r}: expected PATTERN=ABS[,REL] (e.g. '*.tau_nm[*]=1e-9' or "
                             f"'robot/state.*=abs:1e-6,rel:1e-3')")
    values = {"abs": 0.0, "rel": 0.0}
    for i, part in enumerate(p.strip() for p in spec.split(",")):
        name, colon, number = part.partition(":")
        if colon:
            if name not in values:
                raise RecordingError(f"--tol {text!r}: {name!r} is neither abs nor rel")
            values[name] = _number(number, f"--tol {text!r}")
        elif i < 2:
            values[("abs", "rel")[i]] = _number(part, f"--tol {text!r}")
        else:
            raise RecordingError(f"--tol {text!r}: at most an absolute and a relative tolerance")
    return Rule(pattern, values["abs"], values["rel"])


def load_file(path: str | Path) -> Tolerances:
    """A TOML file: ``ignore = [PATTERN, ...]`` and ``[[tolerance]] field = PATTERN, abs = X, rel = Y``."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read the tolerance file: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise RecordingError(f"{path}: not valid TOML: {exc}") from None
    unknown = set(data) - {"ignore", "tolerance", "default_ignores"}
    if unknown:
        raise RecordingError(f"{path}: unknown entries {', '.join(sorted(unknown))} "
                             "(expected ignore, tolerance, default_ignores)")
    tolerances = Tolerances(ignores=list(DEFAULT_IGNORES) if data.get("default_ignores", True) else [])
    ignores = data.get("ignore", [])
    if not isinstance(ignores, list) or not all(isinstance(p, str) for p in ignores):
        raise RecordingError(f"{path}: ignore must be a list of patterns")
    tolerances.ignores += ignores
    for i, entry in enumerate(data.get("tolerance", [])):
        if not isinstance(entry, dict) or not isinstance(entry.get("field"), str):
            raise RecordingError(f"{path}: tolerance[{i}] needs field = PATTERN")
        extra = set(entry) - {"field", "abs", "rel"}
        if extra:
            raise RecordingError(f"{path}: tolerance[{i}] has unknown entries {', '.join(sorted(extra))}")
        tolerances.rules.append(Rule(entry["field"], _number(str(entry.get("abs", 0.0)), f"{path}: tolerance[{i}].abs"),
                                     _number(str(entry.get("rel", 0.0)), f"{path}: tolerance[{i}].rel")))
    return tolerances
