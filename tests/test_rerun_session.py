"""An ``impctl up`` session driven by people's commands (unstamped goto, stiffness, wrench, bias reset, at
arbitrary moments) re-runs bit for bit through each of the controller, the trajectory generator and the
force/torque estimator: ``impctl rerun FILE --service X`` then ``impctl diff`` exits 0."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from services.impctl import cli
from services.playback.source import open_recording
from tests.procs import alive, free_port, impctl_env

ROOT = Path(__file__).resolve().parents[1]


def _impctl(endpoint: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.impctl", "--endpoint", endpoint, *args], capture_output=True,
                          text=True, cwd=ROOT, env=impctl_env(), timeout=90)


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("session")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    up = subprocess.Popen([sys.executable, "-m", "services.impctl", "up", "--port", str(port), "--recordings",
                           str(tmp / "rec"), "--state-dir", str(tmp / "state"), "--json", "--no-echo",
                           "--no-foxglove"],
                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT, env=impctl_env())
    pids: list[int] = []
    try:
        ready = json.loads(up.stdout.readline())
        while ready["event"] != "ready":
            ready = json.loads(up.stdout.readline())
        pids = list(ready["pids"].values())
        drain = threading.Thread(target=up.stdout.read, daemon=True)  # the status lines, read as a terminal would
        drain.start()
        pause = random.Random(12).uniform  # arbitrary moments, between the steps as they fall
        commands = [
            ("stiffness", "--translational", "700"),
            ("wrench", "0", "0", "-4"),
            ("goto", "0", "0.02", "0", "--relative"),  # through the trajectory generator, not waited for
            ("stiffness", "--translational", "900", "--rotational", "60"),  # while the goal runs
            ("ft", "--zero", "--window", "0.05"),
            ("wrench", "--clear"),
        ]
        for command in commands:
            time.sleep(pause(0.05, 0.4))
            result = _impctl(endpoint, *command)
            assert result.returncode == 0, (command, result.stderr)
        time.sleep(0.5)
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=90) == 0
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(timeout=10)
        up.stdout.close()
        for pid in pids:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
    files = sorted((tmp / "rec").glob("*.mcap"))
    assert len(files) == 1
    return files[0]


@pytest.mark.slow
def test_the_session_records_where_each_input_took_effect(session):
    counts: dict[str, int] = {}
    with open_recording(session) as rec:
        for channel, message in rec.messages():
            key = channel.canonical_key
            if key in ("controller/status", "trajectory/status", "ft/wrench"):
                n = json.loads(message.data).get("inputs_received")
                assert n is not None, key
                counts[key] = max(counts.get(key, 0), n)
    # The goal's references plus the four config and wrench commands reached the controller.
    assert counts["controller/status"] > 100 and counts["trajectory/status"] == 1 and counts["ft/wrench"] == 1


@pytest.mark.slow
@pytest.mark.parametrize("service", ["controller", "trajectory", "ft_estimator"])
def test_each_service_reruns_the_session_bit_for_bit(session, tmp_path, capsys, service):
    out = tmp_path / f"{service}.mcap"
    assert cli.main(["--json", "rerun", str(session), "--service", service, "-o", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["outputs_new"] >= result["outputs_recorded"] > 500, result  # re-sent commands are repeats
    report = tmp_path / "report.json"
    code = cli.main(["diff", str(session), str(out), "--report", str(report)])
    data = json.loads(report.read_text())
    assert code == 0, (data.get("first_divergence"), data.get("worst"))
    assert data["equal"] and data["totals"]["fields_diverged"] == 0
