"""Who a process is on a secured router: a user and password, and the TLS files, read from a file or the environment.

Never from the command line (a password there is visible to every user of the machine in the process list).

- ``IMP_CREDENTIALS=FILE``: a TOML file, readable by its owner only (mode 0600), with ``user``, ``password`` and
  optionally ``ca`` (the certificate authority the router's certificate must be signed by), ``cert`` and ``key``
  (this process's own certificate, for mutual TLS); relative paths are relative to the file's folder.
  ``impctl up --secure`` writes one per service and per role under ``.impctl/secrets/credentials/``.
- Or ``IMP_USER`` and ``IMP_PASSWORD``, with ``IMP_TLS_CA``, ``IMP_TLS_CERT``, ``IMP_TLS_KEY`` for TLS.
"""

from __future__ import annotations

import os
import stat
import tomllib
from dataclasses import dataclass
from pathlib import Path

from common.bus.base import BusError

ENV_FILE = "IMP_CREDENTIALS"
ENV_USER, ENV_PASSWORD = "IMP_USER", "IMP_PASSWORD"
ENV_CA, ENV_CERT, ENV_KEY = "IMP_TLS_CA", "IMP_TLS_CERT", "IMP_TLS_KEY"
_FIELDS = {"user", "password", "ca", "cert", "key"}


@dataclass(frozen=True)
class Credentials:
    user: str | None = None
    password: str | None = None
    ca: str | None = None
    """PEM file of the certificate authority that signed the router's certificate (TLS endpoints)."""
    cert: str | None = None
    key: str | None = None
    """This process's certificate and private key (PEM), for a router that asks for them (mutual TLS)."""
    origin: str = "no credentials"
    """Where they came from, for error messages (never the password)."""

    @property
    def empty(self) -> bool:
        return self.user is None and self.ca is None and self.cert is None

    def who(self) -> str:
        return f"user {self.user!r} ({self.origin})" if self.user else self.origin


def load_file(path: str | Path) -> Credentials:
    """A credentials file; raise ``BusError`` naming the file and what is wrong with it."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise BusError(f"{ENV_FILE}={path}: cannot read the credentials file: {exc.strerror or exc}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise BusError(f"{ENV_FILE}={path}: the credentials file is readable by others (mode {stat.S_IMODE(mode):04o}); "
                       f"make it private with chmod 600")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise BusError(f"{ENV_FILE}={path}: not valid TOML: {exc}") from None
    unknown = sorted(set(data) - _FIELDS)
    if unknown:
        raise BusError(f"{ENV_FILE}={path}: unknown field(s) {', '.join(unknown)} (expected {', '.join(sorted(_FIELDS))})")
    bad = sorted(k for k, v in data.items() if not isinstance(v, str) or not v)
    if bad:
        raise BusError(f"{ENV_FILE}={path}: {', '.join(bad)} must be non-empty strings")
    if ("user" in data) != ("password" in data):
        raise BusError(f"{ENV_FILE}={path}: give both user and password, or neither")
    if ("cert" in data) != ("key" in data):
        raise BusError(f"{ENV_FILE}={path}: give both cert and key (mutual TLS), or neither")

    def resolve(name: str) -> str | None:
        value = data.get(name)
        return str((path.parent / value).resolve()) if value is not None else None

    return Credentials(data.get("user"), data.get("password"), resolve("ca"), resolve("cert"), resolve("key"),
                       origin=f"{ENV_FILE}={path}")


def from_environment(env: dict[str, str] | None = None) -> Credentials:
    """The credentials this process was given: ``IMP_CREDENTIALS``, else ``IMP_USER``/``IMP_PASSWORD`` and TLS files."""
    env = os.environ if env is None else env
    if env.get(ENV_FILE):
        return load_file(env[ENV_FILE])
    user, password = env.get(ENV_USER) or None, env.get(ENV_PASSWORD) or None
    if (user is None) != (password is None):
        raise BusError(f"set both {ENV_USER} and {ENV_PASSWORD}, or neither")
    cert, key = env.get(ENV_CERT) or None, env.get(ENV_KEY) or None
    if (cert is None) != (key is None):
        raise BusError(f"set both {ENV_CERT} and {ENV_KEY} (mutual TLS), or neither")
    origin = f"${ENV_USER}" if user else "no credentials"
    return Credentials(user, password, env.get(ENV_CA) or None, cert, key, origin=origin)
