"""impctl: argument parsing and message building (no processes), then the launcher and the commands end to end.

The slow tests start processes; each picks its own free port and stops everything it started, by PID.
"""

from __future__ import annotations

import json
import math
import os
import queue
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest

from common.codec import encode
from common.config import WORKING_POSE_RAD
from common.messages import ControllerConfig, Pose, RobotState
from services.impctl import build, cli, render
from services.impctl.client import SubmitResult, summarize_state
from services.impctl.launcher import port_in_use
from tests.procs import alive, router_and_one

ROOT = Path(__file__).resolve().parents[1]
TOOL_DOWN = [0.0, 0.0, 1.0, 0.0]  # tool z axis pointing down: 180 deg about the base y axis


def free_port() -> int:
    """A random free port below Linux's ephemeral range (where zenoh peers pick theirs)."""
    for _ in range(200):
        port = random.randint(20000, 32000)
        if not port_in_use(port):
            return port
    raise RuntimeError("no free port found")


def parse(*argv: str):
    return cli.build_parser().parse_args(list(argv))


# -- parsing and building ---------------------------------------------------------------------------


def test_single_value_means_all_three_axes():
    assert build.axes3([800.0], "--translational") == [800.0, 800.0, 800.0]
    assert build.axes3([1.0, 2.0, 3.0], "--translational") == [1.0, 2.0, 3.0]
    assert build.axes3(None, "--translational") is None
    with pytest.raises(ValueError, match="--rotational takes 1 value .* or 3 .*got 2"):
        build.axes3([1.0, 2.0], "--rotational")


def test_stiffness_command_builds_a_partial_config():
    args = parse("stiffness", "--translational", "800", "--rotational", "10", "20", "30")
    update = build.stiffness_update(args.translational, args.rotational, args.nullspace)
    assert update.stiffness_translational_n_m == [800.0] * 3
    assert update.stiffness_rotational_nm_rad == [10.0, 20.0, 30.0]
    assert update.stiffness_nullspace_nm_rad is None
    wire = json.loads(encode(update))
    assert wire["source"] == "impctl" and wire["damping_factor_translational"] is None
    assert build.given_fields(update) == {"stiffness_translational_n_m": [800.0] * 3,
                                          "stiffness_rotational_nm_rad": [10.0, 20.0, 30.0]}
    # What goes on the wire decodes as the controller will decode it.
    assert msgspec.json.decode(encode(update), type=ControllerConfig) == update


def test_negative_values_parse_as_values_for_the_controller_to_judge():
    assert parse("stiffness", "--translational", "-5").translational == [-5.0]
    assert parse("goto", "0", "-0.05", "0", "--relative").y == -0.05


def test_non_finite_values_never_leave_the_command_line(capsys):
    with pytest.raises(SystemExit) as exc:
        parse("stiffness", "--translational", "nan")
    assert exc.value.code == 2
    assert "not a finite number" in capsys.readouterr().err


def test_nothing_to_change_is_an_error_in_one_line(capsys):
    assert cli.main(["stiffness"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nothing to change" in err


def test_wrong_number_of_axes_is_an_error_in_one_line(capsys):
    assert cli.main(["damping", "--translational", "1", "2"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "impctl damping: --translational takes 1 value (all three axes) or 3 (x y z), got 2"


def test_damping_and_nullspace_updates():
    update = build.damping_update([0.7], None, 0.5, "unit_mass")
    assert build.given_fields(update) == {"damping_factor_translational": [0.7] * 3, "damping_factor_nullspace": 0.5,
                                          "damping_design": "unit_mass"}
    args = parse("nullspace", "--stiffness", "5", "--target", *map(str, WORKING_POSE_RAD))
    update = build.nullspace_update(args.stiffness, args.target)
    assert update.nullspace_target_rad == WORKING_POSE_RAD and update.stiffness_nullspace_nm_rad == 5.0
    with pytest.raises(SystemExit):
        parse("nullspace", "--target", "1", "2", "--current")


def test_global_options_before_and_after_the_command(monkeypatch):
    monkeypatch.setenv("IMP_ENDPOINT", "tcp/127.0.0.1:12345")
    args = parse("status")
    assert (args.endpoint, args.json, args.timeout, args.ns) == ("tcp/127.0.0.1:12345", False, 2.0, None)
    args = parse("--json", "--ns", "a", "status", "--robot", "r2", "--timeout", "0.5")
    assert (args.json, args.ns, args.robot, args.timeout) == (True, "a", "r2", 0.5)
    monkeypatch.delenv("IMP_ENDPOINT")
    assert parse("status").endpoint == "tcp/127.0.0.1:7447"


def test_rpy_to_quaternion():
    q = build.rotation_quat(rpy=[0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(q, [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)], atol=1e-12)
    q = build.rotation_quat(rpy=[math.pi, 0.0, 0.0])
    np.testing.assert_allclose(np.abs(q), [0.0, 1.0, 0.0, 0.0], atol=1e-12)
    # --quat is normalised and given w >= 0 (the same rotation).
    np.testing.assert_allclose(build.rotation_quat(quat=[-2.0, 0.0, 0.0, 0.0]), [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="zero"):
        build.rotation_quat(quat=[0.0, 0.0, 0.0, 0.0])


def test_goto_absolute_keeps_the_current_orientation_unless_given():
    current = Pose([0.55, 0.0, 0.40], TOOL_DOWN)
    pose = build.target_pose([0.5, 0.1, 0.3], current=current)
    assert pose.position_m == [0.5, 0.1, 0.3] and pose.quat_wxyz == TOOL_DOWN
    pose = build.target_pose([0.5, 0.1, 0.3], rpy=[0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(pose.quat_wxyz, [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], atol=1e-12)
    with pytest.raises(ValueError, match="current TCP pose is needed"):
        build.target_pose([0.5, 0.1, 0.3])


def test_goto_relative_in_base_and_tool_frames():
    current = Pose([0.55, 0.0, 0.40], TOOL_DOWN)
    pose = build.target_pose([0.0, 0.05, 0.0], relative=True, current=current)
    np.testing.assert_allclose(pose.position_m, [0.55, 0.05, 0.40], atol=1e-12)
    np.testing.assert_allclose(pose.quat_wxyz, TOOL_DOWN, atol=1e-12)
    # Tool z points down and tool x points along -x of the base: +2 cm along tool z lowers the TCP.
    pose = build.target_pose([0.01, 0.0, 0.02], frame="tool", current=current)
    np.testing.assert_allclose(pose.position_m, [0.54, 0.0, 0.38], atol=1e-12)
    # A yaw about the base z turns the tool about the vertical: the tool stays pointing down.
    pose = build.target_pose([0.0, 0.0, 0.0], rpy=[0.0, 0.0, 0.3], relative=True, current=current)
    from common.geometry import matrix_from_quat

    np.testing.assert_allclose(matrix_from_quat(pose.quat_wxyz)[:, 2], [0.0, 0.0, -1.0], atol=1e-12)


def test_wrench_and_perturbation_building():
    assert build.wrench_command([5.0, 0.0, -2.0]).wrench == [5.0, 0.0, -2.0, 0.0, 0.0, 0.0]
    assert build.wrench_command(None, "tool", clear=True).wrench == [0.0] * 6
    with pytest.raises(ValueError, match="3 values .* or 6"):
        build.wrench_command([1.0, 2.0, 3.0, 4.0])
    args = parse("perturb", "10", "0", "0", "1", "2", "3", "--body", "link4", "--point", "0", "0", "0.1",
                 "--frame", "body", "--duration", "0.5")
    p = build.perturbation(args.values, body=args.body, point=args.point, frame=args.frame, duration=args.duration)
    assert (p.wrench, p.body, p.point_m, p.frame, p.duration_s) == ([10.0, 0.0, 0.0, 1.0, 2.0, 3.0], "link4",
                                                                      [0.0, 0.0, 0.1], "body", 0.5)
    assert build.perturbation(None, clear=True).duration_s == 0.0
    with pytest.raises(ValueError, match="--duration S is required"):
        build.perturbation([1.0, 0.0, 0.0])
    with pytest.raises(SystemExit):
        parse("perturb", "1", "0", "0", "--body", "link9", "--duration", "1")


def test_config_assignments():
    assert build.parse_assignment("reference_filter_s=0.2") == ("reference_filter_s", 0.2)
    assert build.parse_assignment("stiffness_translational_n_m=[800, 800, 400]")[1] == [800, 800, 400]
    assert build.parse_assignment("stiffness_translational_n_m=800,800,400")[1] == [800.0, 800.0, 400.0]
    assert build.parse_assignment("damping_design=unit_mass") == ("damping_design", "unit_mass")
    with pytest.raises(ValueError, match="unknown controller config field 'stifness'"):
        build.parse_assignment("stifness=3")
    with pytest.raises(ValueError, match="damping_design"):
        build.config_update(damping_design="bogus")


def test_submit_json_output_shape(capsys):
    args = parse("--json", "stiffness", "--translational", "800")
    assert cli._report(args, SubmitResult("lab/iiwa/controller/config", True, ["w1"]), {"a": 1}, "x") == 0
    assert json.loads(capsys.readouterr().out) == {"command": "stiffness", "key": "lab/iiwa/controller/config",
                                                   "accepted": True, "warnings": ["w1"], "sent": {"a": 1}}
    with pytest.raises(cli.CliError, match="rejected by the controller: too low"):
        cli._report(args, SubmitResult("k", False, reason="too low"), {}, "x")
    data = json.loads(capsys.readouterr().out)
    assert data["accepted"] is False and data["reason"] == "too low"


def _state(seq: int, y: float = 0.0) -> bytes:
    pose = Pose([0.55, y, 0.40], TOOL_DOWN)
    zeros = [0.0] * 7
    return encode(RobotState(seq=seq, stamp_ns=seq * 1_000_000, source="gateway", q_rad=WORKING_POSE_RAD,
                             dq_rad_s=zeros, tau_measured_nm=zeros, tau_commanded_nm=zeros, tau_external_nm=zeros,
                             pose_flange_base=pose, pose_tool_base=pose, cycles_fresh=seq))


def test_status_json_shape_and_table():
    state = summarize_state(501, (10.0, _state(1000)), (10.5, _state(1500, 0.01)))
    assert state["seq"] == 1500 and state["mode"] == "lockstep" and state["holding"] is False
    assert state["rate_hz"] == pytest.approx(1000.0) and state["realtime_factor"] == pytest.approx(1.0)
    assert state["tcp"]["position_m"] == [0.55, 0.01, 0.40]
    assert state["cycles"] == {"fresh": 1500, "late": 0, "missed": 0}
    assert summarize_state(0, None, None) is None
    data = {"endpoint": "tcp/127.0.0.1:7447", "prefix": "lab/iiwa", "alive": ["gateway"], "missing": ["controller"],
            "state": state, "controller": None, "config": {"stiffness_translational_n_m": [800.0] * 3}}
    json.dumps(data)  # plain JSON types throughout
    table = render.status_table(data)
    assert "seq 1500" in table and "not alive: controller" in table and "[800 800 800]" in table
    assert "1000 Hz" in render.sim_line(state) and "-0.000" not in render.sim_line(state)


def test_unreachable_router_is_one_line_and_exit_1(capsys):
    port = free_port()
    assert cli.main(["--endpoint", f"tcp/127.0.0.1:{port}", "status"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot reach the zenoh router" in err and "impctl up" in err


def test_sim_reports_a_port_in_use(tmp_path, capsys):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        assert port_in_use(port)
        assert cli.main(["sim", "--port", str(port), "--json", "--state-dir", str(tmp_path)]) == 1
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and f"port {port} on 127.0.0.1 is already in use" in captured.err
    assert "--port" in captured.err and captured.out == ""


def test_sim_reports_a_bad_config(tmp_path, capsys):
    (tmp_path / "sim.toml").write_text('[gateway]\nmode = "fast"\n')
    assert cli.main(["sim", "--config-dir", str(tmp_path), "--port", str(free_port()), "--state-dir",
                     str(tmp_path / "state")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "sim.toml" in err and "gateway.mode" in err


def test_sim_is_up_without_the_recorder(tmp_path):
    from services.impctl.cmd_up import without
    from services.impctl.compose import ComposeError, load_compose

    deployment = without(load_compose(ROOT / "deploy" / "compose.yaml", {}, {"split"}), ["recorder"])
    assert "recorder" not in deployment.order and "recorder" not in deployment.services["gateway"].depends_on
    assert deployment.order[:2] == ["router", "gateway"]
    with pytest.raises(ComposeError, match="--without nobody: no such service"):
        without(load_compose(ROOT / "deploy" / "compose.yaml", {}), ["nobody"])


# -- processes --------------------------------------------------------------------------------------


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    env.pop("ZENOH_CONFIG", None)
    env.update(extra)
    return env


def impctl(*argv: str, env: dict[str, str] | None = None, timeout: float = 20.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.impctl", *argv], capture_output=True, text=True,
                          cwd=ROOT, env=env or _env(), timeout=timeout)


def _kill_leftovers(pids) -> None:
    for pid in pids:
        if alive(pid) and b"python" in Path(f"/proc/{pid}/cmdline").read_bytes():
            os.kill(pid, signal.SIGKILL)


class Lines:
    """Reads a process's stdout and stderr on threads; ``wait_for`` a line matching a pattern."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.out: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        self.err: list[str] = []
        self.proc = proc
        self.threads = [threading.Thread(target=self._pump, args=(proc.stdout, self.out.put), daemon=True),
                        threading.Thread(target=self._pump, args=(proc.stderr, self.err.append), daemon=True)]
        for thread in self.threads:
            thread.start()

    def close(self) -> None:
        """After the process ended: let the readers reach the end of the pipes, then close them."""
        for thread in self.threads:
            thread.join(timeout=5)
        self.proc.stdout.close()
        self.proc.stderr.close()

    @staticmethod
    def _pump(stream, sink) -> None:
        for line in stream:
            sink(line.rstrip("\n"))

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.out.get(timeout=0.1)
            except queue.Empty:
                continue
            self.seen.append(line)
            if match := re.search(pattern, line):
                return match
        raise AssertionError(f"no line matching {pattern!r} within {timeout} s; stdout {self.seen[-5:]}, "
                             f"stderr {self.err[-10:]}")


@pytest.mark.slow
def test_sim_end_to_end(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = _env(IMP_ENDPOINT=endpoint)
    launcher = subprocess.Popen([sys.executable, "-m", "services.impctl", "sim", "--port", str(port), "--duration", "120",
                                 "--mode", "lockstep", "--state-dir", str(tmp_path / "state")], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    pids: list[int] = []
    lines = Lines(launcher)
    try:
        up = lines.wait_for(r"pids: router (\d+), gateway (\d+); Ctrl-C", timeout=60)
        pids = [int(p) for p in up.groups()]
        assert all(alive(pid) for pid in pids)

        first = impctl("--endpoint", endpoint, "--json", "status")
        assert first.returncode == 0, first.stderr
        status = json.loads(first.stdout)
        assert {"gateway", "controller", "trajectory"} <= set(status["alive"]) and status["missing"] == []
        assert status["state"]["mode"] == "lockstep" and status["state"]["rate_hz"] > 0
        assert status["controller"]["tick_compute_us"] > 0
        assert status["config"]["stiffness_translational_n_m"] == [500.0] * 3

        done = impctl("--json", "stiffness", "--translational", "800", env=env)
        assert done.returncode == 0, done.stderr
        assert json.loads(done.stdout)["accepted"] is True
        for _ in range(5):  # applied at the next step
            second = json.loads(impctl("--json", "status", env=env).stdout)
            if second["config"]["stiffness_translational_n_m"] == [800.0] * 3:
                break
        assert second["config"]["stiffness_translational_n_m"] == [800.0] * 3
        assert second["state"]["seq"] > status["state"]["seq"]

        # --wait: back once the filtered stiffness is within 1 % of the update.
        waited = impctl("stiffness", "--translational", "650", "--wait", "--timeout", "10", env=env)
        assert waited.returncode == 0, waited.stderr
        settled = waited.stdout.splitlines()[-1].split()
        assert settled[0] == "settled:" and all(abs(float(k) - 650.0) <= 6.5 for k in settled[2:5]), waited.stdout

        rejected = impctl("stiffness", "--translational", "-5", env=env)
        assert rejected.returncode == 1
        assert "minimum" in rejected.stderr and rejected.stderr.count("\n") == 1 and "Traceback" not in rejected.stderr

        # Through the trajectory service, waiting for the end: the final status says done, within tolerance.
        goto = impctl("--endpoint", endpoint, "--json", "goto", "0", "0.05", "0", "--relative", "--wait", "--id", "y5")
        assert goto.returncode == 0, goto.stderr
        final = json.loads(goto.stdout)
        assert final["goal_id"] == "y5" and final["state"] == "done" and final["error_position_m"] < 0.01
        assert final["reference_base"]["position_m"][1] == pytest.approx(status["state"]["tcp"]["position_m"][1] + 0.05,
                                                                         abs=2e-3)
        # An overlay waited for: cancelled from another command, reported as the overlay it is.
        waiting = subprocess.Popen([sys.executable, "-m", "services.impctl", "spiral", "--radius", "0.005", "--spacing",
                                    "0.002", "--id", "s1", "--fade", "0.3", "--wait"], stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        spiral = Lines(waiting)
        try:
            spiral.wait_for(r"^accepted: spiral s1$", timeout=20)
            time.sleep(0.5)
            cancel = impctl("--json", "cancel", "--overlays-only", env=env)
            assert cancel.returncode == 0 and json.loads(cancel.stdout)["accepted"] is True, cancel.stderr
            end = spiral.wait_for(r"^cancelled \(faded out\): overlay s1 after (\d+\.\d\d) s$", timeout=30)
            assert float(end.group(1)) >= 0.3  # at least its fade-out
            assert waiting.wait(timeout=10) == 0
        finally:
            if waiting.poll() is None:
                waiting.kill()
                waiting.wait(timeout=10)
            spiral.close()
        bad = impctl("spiral", "--radius", "0.5", "--spacing", "0.002", env=env)
        assert bad.returncode == 1 and "radius_m = 0.5 m exceeds its maximum 0.2 m" in bad.stderr, bad.stderr
        unreachable = impctl("goto", "2.0", "0", "0.4", env=env)
        assert unreachable.returncode == 1 and "workspace sphere" in unreachable.stderr
        assert unreachable.stderr.count("\n") == 1

        goto = impctl("--endpoint", endpoint, "--json", "goto", "0", "-0.05", "0", "--relative", "--direct")
        assert goto.returncode == 0, goto.stderr
        reply = json.loads(goto.stdout)
        assert reply["accepted"] is True
        target = reply["sent"]["pose_base"]["position_m"]
        assert target[1] == pytest.approx(status["state"]["tcp"]["position_m"][1], abs=5e-3)

        pushed = impctl("--json", "perturb", "500", "0", "0", "--duration", "0.05", env=env)
        assert pushed.returncode == 0, pushed.stderr
        assert any("saturated to 200 N" in w for w in json.loads(pushed.stdout)["warnings"])

        launcher.send_signal(signal.SIGINT)
        assert launcher.wait(timeout=30) == 0
        lines.wait_for(r"impctl up: stopped", timeout=5)
        assert not [pid for pid in pids if alive(pid)]
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(timeout=10)
        _kill_leftovers(pids)
        lines.close()


@pytest.mark.slow
def test_commands_without_services_and_a_service_that_does_not_come_up(tmp_path):
    # A router alone: every command says what is missing, in one line, with exit 1.
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "services.router", "--listen", endpoint], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, cwd=ROOT, env=_env())
    router_lines = Lines(router)
    try:
        router_lines.wait_for("router: listening", timeout=15)
        env = _env(IMP_ENDPOINT=endpoint)
        for argv, expected in ((["status"], "nothing answers"), (["stiffness", "-t", "800"], "no controller answered"),
                               (["perturb", "1", "0", "0", "--duration", "1"], "no gateway is alive")):
            result = impctl("--timeout", "1", *argv, env=env)
            assert result.returncode == 1 and expected in result.stderr, result.stderr
            assert result.stderr.count("\n") == 1
    finally:
        router.send_signal(signal.SIGINT)
        try:
            router.wait(timeout=10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait()
        router_lines.close()

    # A controller that never declares its token: the launcher names it, shows its stderr, stops the rest.
    compose = tmp_path / "compose.yaml"
    compose.write_text(router_and_one(
        "controller", "import sys, time; print('cannot load the model (simulated)', file=sys.stderr); time.sleep(60)"))
    result = impctl("up", "-f", str(compose), "--port", str(free_port()), "--start-timeout", "4", "--json",
                    "--state-dir", str(tmp_path / "state"), timeout=60)
    assert result.returncode == 1
    assert "impctl up: controller did not come up within 4 s" in result.stderr
    assert "    cannot load the model (simulated)" in result.stderr
    # The launcher's own lines are one-line messages; the rest is the children's output, echoed with a prefix.
    own = [line for line in result.stderr.splitlines() if not line.startswith(("[", "    "))]
    assert own and all(line.startswith("impctl up: ") for line in own), own
    stopped = json.loads(result.stdout.strip().splitlines()[-1])
    assert stopped["event"] == "stopped" and stopped["exit_code"] == 1
    pids = [child["pid"] for child in stopped["services"].values()]
    try:
        assert sorted(stopped["services"]) == ["controller", "router"]
        assert not [pid for pid in pids if alive(pid)]
    finally:
        _kill_leftovers(pids)


def test_events_with_nothing_to_show_say_so(monkeypatch, capsys):
    class Quiet:
        def __enter__(self):
            from common.keys import Keys

            self.keys = Keys()
            return self

        def __exit__(self, *exc):
            return None

        def event_queue(self):
            return queue.Queue()

    monkeypatch.setattr(cli, "_client", lambda args: Quiet())
    assert cli.main(["events", "--timeout", "0.3"]) == 0
    out = capsys.readouterr()
    assert re.fullmatch(r"no events on lab/iiwa/events in 0\.[3-9] s\n", out.out), out
    assert cli.main(["--json", "events", "--timeout", "0.2"]) == 0
    out = capsys.readouterr()
    assert out.out == "" and out.err.startswith("no events on lab/iiwa/events in ")


def test_progress_line_and_summary():
    from common.messages import TrajectoryStatus

    status = TrajectoryStatus(goal_id="g1", state="moving", time_elapsed_s=0.5, time_total_s=2.0, progress_time=0.25,
                              progress_path=0.1, error_position_m=0.0123, error_rotation_rad=0.01)
    line = render.progress_line(status)
    assert line.startswith("g1 [" + "#" * 8 + "-" * 22 + "]") and " 25.0% time" in line and "12.30 mm" in line
    done = TrajectoryStatus(goal_id="g1", state="timeout", time_elapsed_s=7.0, time_total_s=2.0, reason="3 mm off")
    assert render.progress_summary(done) == "goal g1 after 7.00 s (planned 2.00 s), error 0.00 mm, 0.0000 rad: 3 mm off"


@pytest.mark.parametrize("cores, rate, argv, refused", [
    (2, 1000.0, [], True),
    (2, 500.0, [], False),  # a rate the split layout keeps on 2 cores
    (2, 1000.0, ["--force"], False),
    (8, 1000.0, [], False),
])
def test_split_realtime_at_1_khz_is_refused_on_a_small_machine(tmp_path, capsys, monkeypatch, cores, rate, argv, refused):
    """On fewer than 4 cores the split layout's seven processes cannot keep a 1 kHz simulated clock: `impctl up`
    refuses with one line saying why and what to do instead, before anything starts (--force starts it anyway)."""
    from services.impctl import cmd_up

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cores)))
    configs = tmp_path / "robots"
    shutil.copytree(cmd_up.ROOT / "deploy" / "robots", configs)
    text = (configs / "sim.toml").read_text()
    (configs / "sim.toml").write_text(text.replace("[gateway]", f"[gateway]\ncontrol_rate_hz = {rate}", 1))
    started = []
    import services.impctl.supervisor as supervisor

    monkeypatch.setattr(supervisor.Supervisor, "run", lambda self: started.append(self) or 0)
    code = cli.main(["up", "--layout", "split", "--mode", "realtime", "--config-dir", str(configs), "--port",
                     str(free_port()), "--foxglove-port", str(free_port()), "--state-dir", str(tmp_path / "state"),
                     "--no-echo", *argv])
    err = capsys.readouterr().err
    if refused:
        assert code == 1 and not started
        assert err.count("\n") == 1 and "needs at least 4 cores and this machine gives 2" in err
        assert "composed layout" in err and "--force" in err
    else:
        assert code == 0 and len(started) == 1, err
