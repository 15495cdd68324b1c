"""Read ``deploy/compose.yaml`` the way ``docker compose`` does, for ``impctl up`` to run as local processes.

What is read: variable interpolation (``$VAR``, ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``,
``${VAR:?message}``, ``${VAR?message}``, ``$$``), YAML anchors and merge keys, ``profiles``,
``command`` (a list, or a string split like a shell would), ``environment``, ``depends_on`` (list or
map with ``condition``), ``restart`` (``no``, ``always``, ``unless-stopped``, ``on-failure[:N]``) and a
``healthcheck`` whose test is ``python -m services.health ...``. Container-only settings (image, build,
ports, volumes, init) have no local meaning and are ignored. Every error names the file and the field.
"""

from __future__ import annotations

import re
import shlex
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from services.health import HealthCheck, HealthError
from services.health import parse as parse_health

CONDITIONS = ("service_started", "service_healthy", "service_completed_successfully")
_BRACED = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:-|-|:\?|\?)(?P<arg>.*))?$", re.S)


class ComposeError(ValueError):
    """A compose file that cannot be run; the message names the file and the field."""


@dataclass
class ServiceSpec:
    name: str
    command: list[str]
    environment: dict[str, str] = field(default_factory=dict)
    depends_on: dict[str, str] = field(default_factory=dict)
    """Dependency name -> condition (``service_started``, ``service_healthy``, ...)."""
    restart: str = "no"
    max_restarts: int | None = None
    health: HealthCheck | None = None
    profiles: list[str] = field(default_factory=list)


@dataclass
class Deployment:
    path: Path
    project: str
    services: dict[str, ServiceSpec]
    order: list[str]
    """Start order: every service after the services it depends on."""


def interpolate(text: str, env: Mapping[str, str], where: str) -> str:
    """Substitute variables in ``text`` as compose does (defaults may nest: ``${A:-${B}}``); raise
    ``ComposeError`` for ``${VAR:?message}`` and bad syntax."""
    out: list[str] = []
    i = 0
    while i < len(text):
        c = text[i]
        if c != "$":
            out.append(c)
            i += 1
            continue
        if text.startswith("$$", i):
            out.append("$")
            i += 2
            continue
        plain = re.match(r"\$([A-Za-z_][A-Za-z0-9_]*)", text[i:])
        if plain:
            out.append(env.get(plain[1], ""))
            i += plain.end()
            continue
        if not text.startswith("${", i):
            out.append(c)
            i += 1
            continue
        depth, j = 1, i + 2
        while j < len(text) and depth:
            if text.startswith("${", j):
                depth, j = depth + 1, j + 2
                continue
            depth -= text[j] == "}"
            j += 1
        if depth:
            raise ComposeError(f"{where}: unterminated interpolation {text[i:]!r}")
        out.append(_braced(text[i + 2:j - 1], env, where))
        i = j
    return "".join(out)


def _braced(body: str, env: Mapping[str, str], where: str) -> str:
    braced = _BRACED.match(body)
    if braced is None:
        raise ComposeError(f"{where}: invalid interpolation ${{{body}}}")
    name, op, arg = braced["name"], braced["op"], braced["arg"] or ""
    value = env.get(name)
    if op == ":-":
        return value if value else interpolate(arg, env, where)
    if op == "-":
        return value if value is not None else interpolate(arg, env, where)
    if op in (":?", "?") and (value is None or (op == ":?" and not value)):
        raise ComposeError(f"{where}: variable {name} is required: {arg or 'not set'}")
    return value or ""


def _walk(node, env: Mapping[str, str], where: str):
    if isinstance(node, str):
        return interpolate(node, env, where)
    if isinstance(node, list):
        return [_walk(v, env, f"{where}[{i}]") for i, v in enumerate(node)]
    if isinstance(node, dict):
        return {k: _walk(v, env, f"{where}.{k}") for k, v in node.items()}
    return node


def _strings(value, where: str) -> list[str]:
    if isinstance(value, str):
        try:
            return shlex.split(value)
        except ValueError as exc:
            raise ComposeError(f"{where}: {exc}") from None
    if isinstance(value, list) and all(isinstance(v, str | int | float) for v in value):
        return [str(v) for v in value]
    raise ComposeError(f"{where}: expected a string or a list of strings")


def _restart(value, where: str) -> tuple[str, int | None]:
    text = "no" if value in (None, False) else str(value)
    match = re.fullmatch(r"(no|always|unless-stopped|on-failure)(?::(\d+))?", text)
    if match is None or (match[2] is not None and match[1] != "on-failure"):
        raise ComposeError(f"{where}: {text!r} is not a restart policy (no, always, unless-stopped, on-failure[:N])")
    return match[1], int(match[2]) if match[2] else None


def _health(value, where: str) -> HealthCheck | None:
    if value is None or value.get("disable"):
        return None
    test = _strings(value.get("test"), f"{where}.test")
    if test[:1] in (["CMD"], ["CMD-SHELL"]):
        test = test[1:] if test[0] == "CMD" else shlex.split(" ".join(test[1:]))
    if test[:3] != ["python", "-m", "services.health"]:
        raise ComposeError(f"{where}.test: impctl up runs health checks of the form python -m services.health ...; "
                           f"got {' '.join(test)!r}")
    try:
        return parse_health(test[3:])
    except HealthError as exc:
        raise ComposeError(f"{where}.test: {exc}") from None


def _depends(value, names: set[str], where: str) -> dict[str, str]:
    if value is None:
        return {}
    if isinstance(value, list):
        value = {name: {"condition": "service_started"} for name in value}
    if not isinstance(value, dict):
        raise ComposeError(f"{where}: expected a list of services or a map")
    out = {}
    for name, spec in value.items():
        if name not in names:
            raise ComposeError(f"{where}: unknown service {name!r}")
        condition = (spec or {}).get("condition", "service_started")
        if condition not in CONDITIONS:
            raise ComposeError(f"{where}.{name}.condition: {condition!r} is not one of {', '.join(CONDITIONS)}")
        out[name] = condition
    return out


def _order(services: dict[str, ServiceSpec], path: Path) -> list[str]:
    """Topological order keeping the file's order among independent services; a cycle is an error."""
    order: list[str] = []
    state: dict[str, str] = {}

    def visit(name: str, chain: list[str]) -> None:
        if state.get(name) == "done":
            return
        if state.get(name) == "visiting":
            raise ComposeError(f"{path}: services depend on each other in a cycle: {' -> '.join([*chain, name])}")
        state[name] = "visiting"
        for dep in services[name].depends_on:
            visit(dep, [*chain, name])
        state[name] = "done"
        order.append(name)

    for name in services:
        visit(name, [])
    return order


def load_compose(path: str | Path, env: Mapping[str, str], profiles: set[str] | None = None) -> Deployment:
    """Parse, interpolate and check a compose file; keep the services enabled by ``profiles``."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ComposeError(f"{path}: cannot read the compose file: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ComposeError(f"{path}: not valid YAML{at}: {getattr(exc, 'problem', None) or exc}") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("services"), dict) or not raw["services"]:
        raise ComposeError(f"{path}: a compose file needs a 'services' map with at least one service")
    data = _walk(raw, env, str(path))
    profiles = profiles or set()
    enabled = {name: spec for name, spec in data["services"].items()
               if not (spec or {}).get("profiles") or set(spec["profiles"]) & profiles}
    services: dict[str, ServiceSpec] = {}
    for name, spec in enabled.items():
        where = f"{path}: services.{name}"
        if not isinstance(spec, dict):
            raise ComposeError(f"{where}: expected a map")
        if "command" not in spec:
            raise ComposeError(f"{where}: no command (impctl up runs each service's command as a local process)")
        command = _strings(spec["command"], f"{where}.command")
        if not command:
            raise ComposeError(f"{where}.command: empty")
        environment = spec.get("environment") or {}
        if isinstance(environment, list):
            environment = dict(item.split("=", 1) if "=" in item else (item, env.get(item, "")) for item in environment)
        restart, max_restarts = _restart(spec.get("restart"), f"{where}.restart")
        services[name] = ServiceSpec(
            name=name, command=command, environment={k: "" if v is None else str(v) for k, v in environment.items()},
            depends_on=_depends(spec.get("depends_on"), set(enabled), f"{where}.depends_on"),
            restart=restart, max_restarts=max_restarts, health=_health(spec.get("healthcheck"), f"{where}.healthcheck"),
            profiles=list(spec.get("profiles") or []),
        )
        for dep, condition in services[name].depends_on.items():
            if condition == "service_healthy" and enabled[dep].get("healthcheck") is None:
                raise ComposeError(f"{where}.depends_on.{dep}: waits for service_healthy but {dep} has no healthcheck")
    return Deployment(path, str(data.get("name") or path.parent.name), services, _order(services, path))
