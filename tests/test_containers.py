"""``deploy/compose.yaml`` in a real container engine: Debian's podman (as root, with runc) and podman-compose.

There is no container registry here, so the base image is built locally (``mmdebstrap`` of Debian bookworm
with python3, imported into podman) and passed to ``deploy/Dockerfile`` as ``BASE_IMAGE``. The test builds
the image, starts the compose file, waits for every health check, runs the README's zenoh command-line session
against the published router port, stops the stack and reads the recording from the bind-mounted
``recordings/``. Skipped, with the reason, where podman cannot be used. The base image stays in podman's
storage as a cache (``localhost/impedance-stack-base:bookworm``), so only the first run builds it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

import impedance_stack as imp
from services.playback.series import load_series
from services.playback.source import open_recording
from tests.procs import ROOT, free_port, readme_zenoh_session

BASE = "localhost/impedance-stack-base:bookworm"
TAG = "citest"
IMAGE = f"localhost/impedance-stack:{TAG}"
SERVICES = ("router", "recorder", "gateway")
"""The default (composed) layout: the gateway's container runs the controller, trajectory and FT estimator too."""
CONTAINERS_CONF = """[containers]
default_ulimits = ["nofile=20000:20000", "nproc=4096:4096"]

[engine]
runtime = "runc"
"""
CA_BUNDLE = os.environ.get("PIP_CERT") or "/etc/ssl/certs/ca-certificates.crt"


def _podman_compose() -> str | None:
    found = Path(sys.executable).parent / "podman-compose"
    return str(found) if found.exists() else shutil.which("podman-compose")


def _why_not(env: dict[str, str]) -> str | None:
    """Why podman cannot run the compose file here, or None."""
    if sys.platform != "linux" or os.geteuid() != 0:
        return "needs Linux and root (rootful podman with runc)"
    for tool, package in (("podman", "podman"), ("runc", "runc")):
        if shutil.which(tool) is None:
            return f"{tool} is not installed (Debian: apt-get install {package})"
    if _podman_compose() is None:
        return "podman-compose is not installed (pip install podman-compose)"
    images = subprocess.run(["podman", "image", "exists", BASE], env=env, capture_output=True, timeout=60)
    if images.returncode != 0 and shutil.which("mmdebstrap") is None:
        return f"no base image {BASE} and no mmdebstrap to build it (Debian: apt-get install mmdebstrap)"
    probe = subprocess.run(["podman", "info", "--format", "{{.Host.OCIRuntime.Name}}"], env=env, capture_output=True,
                           text=True, timeout=60)
    if probe.returncode != 0:
        return "podman cannot run here: " + " ".join(probe.stderr.split())[:300]
    return None


def _run(argv: list[str], env: dict[str, str], timeout: float, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    result = subprocess.run(argv, env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, f"{' '.join(argv[:4])}... exited {result.returncode}: {result.stderr[-2000:]}"
    return result


def _base_image(env: dict[str, str], tmp_path: Path) -> None:
    """Debian bookworm with python3, its venv module and pip, from Debian's archive: no registry needed."""
    if subprocess.run(["podman", "image", "exists", BASE], env=env, timeout=60).returncode == 0:
        return
    tar = tmp_path / "bookworm.tar"
    _run(["mmdebstrap", "--variant=minbase", "--include=python3,python3-venv,python3-pip", "bookworm",
          str(tar)], env, 900)
    _run(["podman", "import", "--change", 'CMD ["/bin/bash"]', str(tar), BASE], env, 300)


def _wait_healthy(env: dict[str, str], project: str, timeout_s: float) -> dict[str, str]:
    """Run every container's health check until all pass (podman runs them on systemd timers, absent here)."""
    deadline = time.monotonic() + timeout_s
    state: dict[str, str] = {}
    while time.monotonic() < deadline:
        for service in SERVICES:
            if state.get(service) == "healthy":
                continue
            name = f"{project}_{service}_1"
            check = subprocess.run(["podman", "healthcheck", "run", name], env=env, capture_output=True, text=True,
                                   timeout=60)
            state[service] = "healthy" if check.returncode == 0 else (check.stdout + check.stderr).strip()[-200:]
        if all(state.get(s) == "healthy" for s in SERVICES):
            return state
        time.sleep(1.0)
    logs = {s: subprocess.run(["podman", "logs", "--tail", "4", f"{project}_{s}_1"], env=env, capture_output=True,
                              text=True, timeout=60).stderr[-600:] for s in SERVICES if state.get(s) != "healthy"}
    raise AssertionError(f"not healthy within {timeout_s} s: {state}; last output: {logs}")


def _remove_project(env: dict[str, str], project: str) -> None:
    """Whatever ``down`` left of the test's project: its containers (dependents first) and its network."""
    for service in ("fri_mock", "foxglove", "ft_estimator", "trajectory", "controller", *reversed(SERVICES)):
        subprocess.run(["podman", "rm", "-f", "-t", "5", f"{project}_{service}_1"], env=env, capture_output=True, timeout=120)
    subprocess.run(["podman", "network", "rm", "-f", f"{project}_default"], env=env, capture_output=True, timeout=120)


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_compose_file_runs_in_podman_with_the_readme_session_and_a_recording(tmp_path):
    conf = tmp_path / "containers.conf"
    conf.write_text(CONTAINERS_CONF)
    env = {**os.environ, "CONTAINERS_CONF": str(conf)}
    reason = _why_not(env)
    if reason is not None:
        pytest.skip(reason)
    timings: dict[str, float] = {}
    t = time.monotonic()
    _base_image(env, tmp_path)
    timings["base image"] = time.monotonic() - t
    t = time.monotonic()
    build = ["podman", "build", "-f", "deploy/Dockerfile", "--build-arg", f"BASE_IMAGE={BASE}", "-t", IMAGE]
    if Path(CA_BUNDLE).is_file():  # the package index may be behind a proxy with its own CA
        build += ["--secret", f"id=pip_cert,src={CA_BUNDLE}"]
    _run([*build, "."], env, 1500)
    timings["image build"] = time.monotonic() - t
    print(f"container timings [s] (busy shared machine): {timings}", flush=True)

    port = free_port()
    project = f"imptest{uuid.uuid4().hex[:8]}"
    recordings = ROOT / "recordings"
    recordings.mkdir(exist_ok=True)
    before = set(recordings.glob("*.mcap"))
    mode = recordings.stat().st_mode
    compose_env = {**env, "IMP_TAG": TAG, "IMP_PORT": str(port), "IMP_MODE": "lockstep"}
    compose = [_podman_compose(), "-p", project, "-f", "deploy/compose.yaml"]
    down = False
    try:
        recordings.chmod(0o1777)  # the services run as uid 1000 in the image; the bind mount is the host's folder
        t = time.monotonic()
        _run([*compose, "up", "-d"], compose_env, 600)
        health = _wait_healthy(compose_env, project, 180)
        timings["up and healthy"] = time.monotonic() - t
        assert set(health) == set(SERVICES)

        outputs = {}
        lines = readme_zenoh_session(port)
        bindir = str(Path(sys.executable).parent)
        shell_env = {**env, "PATH": bindir + os.pathsep + env.get("PATH", "")}
        for line in lines[1:]:
            result = subprocess.run(["bash", "-c", f"{lines[0]}; {line}"], capture_output=True, text=True, timeout=60,
                                    env=shell_env)
            assert result.returncode in (0, 124), (line, result.stderr[-500:])
            outputs[line] = result.stdout
        get_line = next(k for k in outputs if "get -s lab/iiwa/controller/config" in k)
        config = outputs[get_line]
        for _ in range(10):
            # Seen once in CI, right after the image build loaded the machine: the get answered before the put had
            # crossed the containers' network. The put must still take effect, within 5 s.
            if json.loads(config.strip().splitlines()[-1])["stiffness_translational_n_m"] == [800.0] * 3:
                break
            time.sleep(0.5)
            config = subprocess.run(["bash", "-c", f"{lines[0]}; {get_line}"], capture_output=True, text=True,
                                    timeout=60, env=shell_env).stdout
        assert json.loads(config.strip().splitlines()[-1])["stiffness_translational_n_m"] == [800.0] * 3
        with imp.connect(f"tcp/127.0.0.1:{port}", timeout_s=30.0) as robot:  # the published port, from the host
            assert len(robot.state().q_rad) == 7
        status = next(v for k, v in outputs.items() if "get -s lab/iiwa/trajectory/status" in k)
        assert json.loads(status.strip().splitlines()[-1])["last_goal_id"] == "cli"

        t = time.monotonic()
        _run([*compose, "down"], compose_env, 300)
        down = True
        timings["down"] = time.monotonic() - t
        new = sorted(set(recordings.glob("*.mcap")) - before)
        assert new, f"no new recording in {recordings}"
        with open_recording(new[-1]) as recording:  # finalised: the recorder stopped on SIGINT
            series = load_series(recording, ["robot/state", "controller/config"])
        assert len(series["robot/state"]) > 100
        sent = [json.loads(p) for p in series["controller/config"].payloads]
        assert any(m.get("stiffness_translational_n_m") == [800, 800, 800] for m in sent)
        print("container timings [s] (busy shared machine):", {k: round(v, 1) for k, v in timings.items()})
    finally:
        if not down:
            subprocess.run([*compose, "down"], env=compose_env, cwd=ROOT, capture_output=True, timeout=300)
        _remove_project(compose_env, project)
        recordings.chmod(mode & 0o7777)
        for path in set(recordings.glob("*.mcap")) - before:
            path.unlink()
