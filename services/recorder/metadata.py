"""What a recording says about its session: config, mode, model, package versions and the project's revision.

MCAP metadata maps strings to strings, so structured values (the config, the versions) are JSON text.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import os
import platform
import socket
import subprocess
from functools import cache
from pathlib import Path

import msgspec

from common.config import StackConfig

ROOT = Path(__file__).resolve().parents[2]
SESSION_METADATA = "session"
SUMMARY_METADATA = "recorder_summary"
PACKAGES = ("impedance-stack", "eclipse-zenoh", "msgspec", "mcap", "zstandard", "mujoco", "pin", "numpy")


@cache
def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=5.0, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


@cache
def project_revision() -> str:
    """``git`` commit of the working tree (``-dirty`` when it has changes), ``$IMP_REVISION``, or ``unknown``."""
    if os.environ.get("IMP_REVISION"):
        return os.environ["IMP_REVISION"]
    head = _git("rev-parse", "HEAD")
    if not head:
        return "unknown"
    status = _git("status", "--porcelain", "--untracked-files=no")
    return head + ("-dirty" if status else "")


def model_digest(config: StackConfig) -> dict[str, str]:
    """The model the session ran: file, tool and the SHA-256 of the MJCF both MuJoCo and Pinocchio load."""
    from common.robot_model import ROBOT_XML, robot_xml

    try:
        xml = robot_xml(config.tool)
        digest = hashlib.sha256(xml.encode()).hexdigest()
    except Exception as exc:  # the recorder records even when the model cannot be built; say why
        digest = f"unavailable: {exc}"
    return {"model_file": str(ROBOT_XML.relative_to(ROOT)) if ROBOT_XML.is_relative_to(ROOT) else str(ROBOT_XML),
            "model_sha256": digest, "scene": config.gateway.scene}


def session_metadata(config: StackConfig, *, session_id: str, part: int, prefix: str, key_exprs: list[str],
                     started_ns: int, config_file: str | None) -> dict[str, str]:
    """The ``session`` metadata record written at the start of every file."""
    return {
        "session_id": session_id,
        "part": str(part),
        "prefix": prefix,
        "ns": config.ns,
        "robot": config.robot,
        "mode": config.gateway.mode,
        "control_rate_hz": repr(config.gateway.control_rate_hz),
        "key_exprs": msgspec.json.encode(key_exprs).decode(),
        "started_unix_ns": str(started_ns),
        "config": msgspec.json.encode(config).decode(),
        "config_file": config_file or "",
        **model_digest(config),
        "versions": msgspec.json.encode(package_versions()).decode(),
        "revision": project_revision(),
        "host": socket.gethostname(),
    }
