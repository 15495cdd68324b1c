"""Start the stack's real processes on a private loopback port, and stop them by PID."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def readme_zenoh_session(port: int) -> list[str]:
    """The README's zenoh command-line session, line by line (comments dropped), against ``port``."""
    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- zenoh-cli session", 1)[1].split("```sh\n", 1)[1].split("```", 1)[0]
    return [line.replace("127.0.0.1:7447", f"127.0.0.1:{port}") for line in block.splitlines()
            if line.strip() and not line.startswith("#")]


def impctl_env() -> dict[str, str]:
    """The environment for ``python -m services.impctl``: this checkout importable, and this interpreter's
    directory first on PATH, so that the ``python`` of a compose file's commands is the one running the tests."""
    bindir = str(Path(sys.executable).parent)
    return {**os.environ, "PYTHONPATH": str(ROOT), "PATH": bindir + os.pathsep + os.environ.get("PATH", "")}


LATCHED_HOLDS = ("reentry", "velocity_limit")
"""The FRI gateway's holds that only a resume ends."""


def resume_latched_holds(latest: Callable[[], Any], resume: Callable[[], object], timeout_s: float = 20.0) -> None:
    """Resume latched holds as a person would (a stall of this shared machine can end the session or trip the velocity
    guard), until the controller is applied at full ramp or ``timeout_s`` passed; ``latest`` gives the newest
    RobotState, ``resume`` sends one ``impctl resume``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = latest()
        if not state.holding and state.fri.torque_ramp == 1.0:
            return
        if state.fri.hold_reason in LATCHED_HOLDS:
            resume()
        time.sleep(0.5)


def alive(pid: int) -> bool:
    """Running and not a zombie (PIDs are not reused within the seconds a test lasts)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def router_and_one(service: str, code: str, restart: str | None = None) -> str:
    """A compose file of a router and one service, ``python -c code``, that starts once the router is healthy and is
    healthy itself only when its liveliness token is declared (so a stand-in that never declares one fails start-up)."""
    policy = f"\n    restart: {restart}" if restart else ""
    return f"""
services:
  router:
    command: ["python", "-m", "services.router", "--listen", "${{IMP_LISTEN}}"]
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "--listen", "${{IMP_LISTEN}}"]
  {service}:
    command: {json.dumps(["python", "-c", code])}{policy}
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "--endpoint", "${{IMP_ENDPOINT}}", "--alive", "lab/iiwa/@alive/{service}"]
"""


class Processes:
    """Processes started here, each with its output in ``<tmp>/<name>.log``; ``stop`` ends exactly those, by PID."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp = tmp_path
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: list = []
        self.env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1"}

    def popen(self, name: str, cmd: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
        """Start ``cmd`` from the repository root as ``name``; ``env``: more environment variables for it."""
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        self._logs.append(log)
        proc = subprocess.Popen(cmd, cwd=ROOT, env={**self.env, **(env or {})}, stdout=log, stderr=subprocess.STDOUT)
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        self.procs[name].send_signal(sig)
        self.procs[name].wait(timeout=10)

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGINT to all, newest first; whatever has not exited within ``timeout_s`` is killed."""
        for proc in reversed(list(self.procs.values())):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        for log in self._logs:
            log.close()


class Stack(Processes):
    """A router and services as separate processes; ``stop`` ends exactly those it started."""

    def __init__(self, tmp_path: Path, config: dict | None = None) -> None:
        super().__init__(tmp_path)
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        config = dict(config or {})
        config["bus"] = {"endpoint": self.endpoint}
        self.config_path = tmp_path / "session.toml"
        self.config_path.write_bytes(msgspec.toml.encode(config))

    def start(self, service: str, *args: str, name: str | None = None, env: dict[str, str] | None = None) -> subprocess.Popen:
        """Start ``python -m services.<service>``; ``name`` tells two instances of one service apart; ``env``: more
        environment variables for this process (its credentials, for one)."""
        if service == "router":
            cmd = [sys.executable, "-m", "services.router", "--listen", self.endpoint, *args]
        else:
            cmd = [sys.executable, "-m", f"services.{service}", "--config", str(self.config_path), *args]
        proc = self.popen(name or service, cmd, env)
        if service == "router":
            self._wait_port()
        return proc

    def _wait_port(self, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            time.sleep(0.05)
        raise RuntimeError(f"router did not listen on {self.endpoint}")
