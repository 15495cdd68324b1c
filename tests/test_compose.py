"""deploy/compose.yaml and the reader impctl up uses: valid for compose, complete, and strict about errors."""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from services.impctl.compose import ComposeError, interpolate, load_compose

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "deploy" / "compose.yaml"
SERVICES = {"router", "gateway", "controller", "trajectory", "ft_estimator", "recorder", "foxglove"}
SPLIT = {"controller", "trajectory", "ft_estimator"}
"""Run by the gateway service (the robot process) in the composed layout; their own services with profile split."""


def test_compose_file_passes_the_compose_spec_validator():
    exe = shutil.which("check-jsonschema") or str(Path(sys.executable).parent / "check-jsonschema")
    result = subprocess.run([exe, "--builtin-schema", "vendor.compose-spec", str(COMPOSE)], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_a_broken_compose_file_fails_the_validator(tmp_path):
    bad = tmp_path / "compose.yaml"
    bad.write_text(COMPOSE.read_text().replace("restart: on-failure", "restart: sometimes", 1)
                   .replace("    depends_on:\n      router:", "    depends_on:\n      - 3\n    x:\n      router:", 1))
    exe = shutil.which("check-jsonschema") or str(Path(sys.executable).parent / "check-jsonschema")
    result = subprocess.run([exe, "--builtin-schema", "vendor.compose-spec", str(bad)], capture_output=True, text=True)
    assert result.returncode == 1


def test_every_service_of_the_stack_is_in_the_file_and_impctl_up_starts_it():
    assert set(load_compose(COMPOSE, {}).order) == SERVICES - SPLIT  # the composed layout
    deployment = load_compose(COMPOSE, {"IMP_LAYOUT": "split"}, {"split"})
    assert set(deployment.order) == SERVICES
    with_mock = load_compose(COMPOSE, {}, {"fri-mock", "split"})
    assert set(with_mock.order) == SERVICES | {"fri_mock"}
    for name, spec in with_mock.services.items():
        assert spec.command[:2] == ["python", "-m"], name
        module = spec.command[2]
        assert module.startswith("services.") and importlib.util.find_spec(module) is not None or module == "services.fri_mock"
        assert spec.health is not None, f"{name} has no health check"
    # Start order: the router first, the recorder before the gateway (it sees the session from step 0),
    # the controller after the gateway, the trajectory after the controller.
    order = deployment.order
    assert order[0] == "router"
    assert order.index("recorder") < order.index("gateway") < order.index("controller") < order.index("trajectory")
    assert deployment.services["controller"].restart == "on-failure"
    assert deployment.services["router"].restart == "unless-stopped"


def test_defaults_are_the_container_deployment_and_variables_override_them():
    inside = load_compose(COMPOSE, {})
    gateway = inside.services["gateway"].command
    assert gateway[gateway.index("--endpoint") + 1] == "tcp/router:7447"
    assert gateway[gateway.index("--config") + 1] == "/app/deploy/robots/sim.toml"
    assert inside.services["gateway"].health.alive == "lab/iiwa/@alive/gateway"
    assert gateway[gateway.index("--layout") + 1] == "composed"
    local = load_compose(COMPOSE, {"IMP_ENDPOINT": "tcp/127.0.0.1:9000", "IMP_ROBOT": "fri-mock", "IMP_NAME": "left",
                                   "IMP_CONFIG_DIR": "/cfg", "IMP_MODE": "realtime", "IMP_LAYOUT": "split"}, {"split"})
    gateway = local.services["gateway"].command
    assert gateway[gateway.index("--endpoint") + 1] == "tcp/127.0.0.1:9000"
    assert gateway[gateway.index("--config") + 1] == "/cfg/fri-mock.toml"
    assert gateway[gateway.index("--robot") + 1] == "left" and gateway[gateway.index("--mode") + 1] == "realtime"
    assert gateway[gateway.index("--layout") + 1] == "split"
    assert local.services["controller"].health.alive == "lab/left/@alive/controller"


def test_dockerfile_is_pinned_and_copies_what_exists():
    text = (ROOT / "deploy" / "Dockerfile").read_text()
    base = re.search(r"^FROM\s+(\S+)", text, re.M)[1]
    if base == "${BASE_IMAGE}":  # a build argument whose default is the pinned image
        base = re.search(r"^ARG\s+BASE_IMAGE=(\S+)", text, re.M)[1]
    assert re.fullmatch(r"python:\d+\.\d+\.\d+-slim-\w+(@sha256:[0-9a-f]{64})?", base), base
    for source in re.findall(r"^COPY\s+(.+?)\s+\S+$", text, re.M):
        for item in source.split():
            assert (ROOT / item).exists(), item
    for name in SERVICES:
        assert f"services.{name}" in COMPOSE.read_text()


@pytest.mark.parametrize(("text", "env", "expected"), [
    ("${A}", {"A": "x"}, "x"),
    ("$A/b", {"A": "x"}, "x/b"),
    ("${A:-d}", {"A": ""}, "d"),
    ("${A-d}", {"A": ""}, ""),
    ("${A-d}", {}, "d"),
    ("${A:-${B:-z}}", {}, "z"),
    ("$$A", {"A": "x"}, "$A"),
    ("tcp/${H:-router}:${P:-7447}", {"P": "1"}, "tcp/router:1"),
])
def test_interpolation(text, env, expected):
    assert interpolate(text, env, "f") == expected


def test_required_variables():
    with pytest.raises(ComposeError, match="variable ADDR is required: set the robot's address"):
        interpolate("${ADDR:?set the robot's address}", {}, "f")
    assert interpolate("${ADDR?x}", {"ADDR": ""}, "f") == ""


BAD = {
    "not yaml": ("services: [a\n", "not valid YAML at line"),
    "no services": ("name: x\n", "needs a 'services' map"),
    "no command": ("services:\n  a:\n    image: x\n", "services.a: no command"),
    "unknown dependency": ("services:\n  a:\n    command: [python]\n    depends_on: [b]\n", "unknown service 'b'"),
    "cycle": ("services:\n  a:\n    command: [python]\n    depends_on: [b]\n  b:\n    command: [python]\n    depends_on: [a]\n",
              "cycle: a -> b -> a"),
    "restart": ("services:\n  a:\n    command: [python]\n    restart: sometimes\n", "not a restart policy"),
    "condition": ("services:\n  a:\n    command: [python]\n  b:\n    command: [python]\n    depends_on:\n      a:\n"
                  "        condition: whenever\n", "condition: 'whenever'"),
    "healthy without check": ("services:\n  a:\n    command: [python]\n  b:\n    command: [python]\n    depends_on:\n"
                              "      a:\n        condition: service_healthy\n", "a has no healthcheck"),
    "foreign health check": ("services:\n  a:\n    command: [python]\n    healthcheck:\n      test: [CMD, curl, x]\n",
                             "python -m services.health"),
    "bad health args": ("services:\n  a:\n    command: [python]\n    healthcheck:\n      test: [CMD, python, -m, "
                        "services.health, --alive, k]\n", "--alive needs --endpoint"),
    "bad interpolation": ("services:\n  a:\n    command: ['${A:}']\n", "invalid interpolation"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_compose_files_are_one_clear_error(tmp_path, name):
    text, needle = BAD[name]
    path = tmp_path / "compose.yaml"
    path.write_text(text)
    with pytest.raises(ComposeError) as err:
        load_compose(path, {})
    message = str(err.value)
    assert str(path) in message and needle in message and "\n" not in message.strip()


def test_impctl_up_reports_a_bad_compose_file_in_one_line(tmp_path):
    path = tmp_path / "compose.yaml"
    path.write_text(BAD["cycle"][0])
    result = subprocess.run([sys.executable, "-m", "services.impctl", "up", "-f", str(path), "--state-dir",
                             str(tmp_path / "state")], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 1 and result.stderr.count("\n") == 1 and "cycle" in result.stderr
    assert "Traceback" not in result.stderr
