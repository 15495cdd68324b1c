"""The router's zenoh config: plain (loopback by default) or secured (deploy/zenoh-router-secure.json5 with a
secrets folder), and the check that keeps a real robot's router from listening beyond loopback unauthenticated."""

from __future__ import annotations

import ipaddress
import json
import re
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[2]
SECURE_CONFIG = ROOT / "deploy" / "zenoh-router-secure.json5"
SECRETS_PLACEHOLDER = "/run/secrets/impedance"
SIM_ONLY_RULES = ("operator-sim-inputs",)
"""ACL rules a router serving a real robot (``--robot fri``) leaves out."""
_HOST = re.compile(r"^[a-z0-9]+/(?P<host>\[[^\]]+\]|[^:/]+):\d+")


class RouterConfigError(ValueError):
    """A router config that cannot be used; the message says what to do."""


def _get(config: zenoh.Config, key: str):
    try:
        return json.loads(config.get_json(key))
    except Exception:  # an absent key
        return None


def _set(config: zenoh.Config, key: str, value) -> None:
    config.insert_json5(key, json.dumps(value))


def build(config_file: str | None, listen: list[str] | None, secrets: str | None, *, mtls: bool = False,
          robot: str = "sim") -> zenoh.Config:
    """The router's config: ``config_file`` (or, with ``secrets``, the secured one from deploy/), the ``listen``
    endpoints when given, the secrets folder's files in place of the placeholders."""
    path = config_file or (str(SECURE_CONFIG) if secrets else None)
    try:
        config = zenoh.Config.from_file(path) if path else zenoh.Config()
    except Exception as exc:
        raise RouterConfigError(f"{path}: not a zenoh config: {' '.join(str(exc).split())}") from None
    _set(config, "mode", "router")
    _set(config, "scouting/multicast/enabled", False)
    if listen or not path:
        _set(config, "listen/endpoints", listen or ["tcp/127.0.0.1:7447"])
    if secrets:
        folder = Path(secrets).resolve()
        for name in ("users.txt", "router.pem", "router.key", "ca.pem"):
            if not (folder / name).is_file():
                raise RouterConfigError(f"--secrets {folder}: no {name} there (`impctl up --secure` makes the folder)")
        for key in ("transport/auth/usrpwd/dictionary_file", "transport/link/tls/listen_certificate",
                    "transport/link/tls/listen_private_key", "transport/link/tls/root_ca_certificate"):
            value = _get(config, key)
            if isinstance(value, str) and value.startswith(SECRETS_PLACEHOLDER):
                _set(config, key, str(folder) + value[len(SECRETS_PLACEHOLDER):])
        if mtls:
            _set(config, "transport/link/tls/enable_mtls", True)
    if robot == "fri":
        rules = _get(config, "access_control/rules")
        if rules:
            _set(config, "access_control/rules", [r for r in rules if r.get("id") not in SIM_ONLY_RULES])
            policies = _get(config, "access_control/policies") or []
            for policy in policies:
                policy["rules"] = [r for r in policy.get("rules", []) if r not in SIM_ONLY_RULES]
            _set(config, "access_control/policies", [p for p in policies if p["rules"]])
    return config


def beyond_loopback(endpoints: list[str]) -> list[str]:
    """The endpoints that accept connections from other machines (any address but a loopback one)."""
    out = []
    for endpoint in endpoints:
        match = _HOST.match(endpoint)
        if endpoint.startswith("unixsock"):
            continue
        host = match["host"].strip("[]") if match else ""
        try:
            if ipaddress.ip_address(host).is_loopback:
                continue
        except ValueError:
            if host == "localhost":
                continue
        out.append(endpoint)
    return out


def authenticated(config: zenoh.Config) -> bool:
    """True when a connecting process must prove who it is: a user/password dictionary, or mutual TLS."""
    return bool(_get(config, "transport/auth/usrpwd/dictionary_file")) or bool(_get(config, "transport/link/tls/enable_mtls"))


def check_exposure(endpoints: list[str], is_authenticated: bool, robot: str, insecure: bool) -> None:
    """Refuse a real robot's router that anyone on the network could command, unless told ``insecure``."""
    exposed = beyond_loopback(endpoints)
    if robot == "fri" and exposed and not is_authenticated and not insecure:
        raise RouterConfigError(
            f"refusing to serve a real robot on {', '.join(exposed)} without authentication: anyone on that network "
            f"could command the arm; use the secured router (--secrets DIR, `impctl up --secure`), listen on "
            f"loopback only, or accept the risk with --insecure")


def listen_endpoints(config: zenoh.Config) -> list[str]:
    value = _get(config, "listen/endpoints")
    if isinstance(value, dict):  # per mode
        value = value.get("router", [])
    return list(value or [])
