"""Faults survived under ``impctl up``: the router and the recorder SIGKILLed and brought back by their restart
policies (bench/bench_faults.py runs the same scenarios and prints the figures).

Lockstep in the default layout: every service reconnects, the session resumes, the killed recording is
recoverable and the restarted recorder continues the session in its next part. Realtime, secured (every sample
through the router, at 250 Hz): the gateway holds while the router is gone, the recorder marks the gap with
``recording_gap`` and loses nothing after it, and control resumes without a torque step beyond the rate limit.
"""

from __future__ import annotations

import json
import os

import pytest

from bench.bench_faults import SERVICES, router_and_recorder_kill

RECONNECT_BOUND_S = 20.0
"""Every service's liveliness token is back this soon after the router listens again (figures: bench_faults)."""


def _check_common(r: dict) -> None:
    assert r["router_restart_s"] < 5.0  # unless-stopped, first back-off 0.5 s
    assert all(r["reconnect_s"][s] is not None and r["reconnect_s"][s] < RECONNECT_BOUND_S for s in SERVICES), r
    assert r["resumed"] and r["resumed_after_recorder"], r
    assert r["recorder_back_s"] is not None and r["recorder_back_s"] < 60.0
    assert r["up_exit_code"] == 0
    parts = r["recording"]["parts"]
    # The killed recorder's file is recoverable; the restarted one wrote the next part of the same session.
    assert [p["part"] for p in parts] == ["0", "1"], parts
    assert parts[0]["session_id"] == parts[1]["session_id"]
    assert parts[0]["recovered"] and parts[0]["states"] > 100 and not parts[1]["recovered"] and parts[1]["states"] > 50
    for p in parts:
        assert p["lost_after_last_gap"] == 0, p  # nothing lost after a gap
        assert (p["gap_events"] > 0) == (p["state_jumps"] > 0), p  # every gap is marked, and only gaps
    assert int(parts[1]["summary_gaps"]) >= parts[1]["state_jumps"]  # the summary counts them (every key)
    assert r["torque_steps_nm"]["max_overlay"] > 0.5  # the spring holds against the push: a torque step would show


@pytest.mark.slow
def test_router_and_recorder_killed_in_lockstep(tmp_path):
    r = router_and_recorder_kill(tmp_path, "lockstep")
    _check_common(r)
    # Peers keep their direct links while the router is gone: the recording has no gap at all, and the controller's
    # torque never moved more than its rate limit in a step.
    assert all(p["state_jumps"] == 0 for p in r["recording"]["parts"]), r["recording"]
    assert r["torque_steps_nm"]["controlled"] <= r["rate_limit_step_nm"] + 1e-9, r["torque_steps_nm"]


@pytest.mark.slow
def test_router_killed_in_realtime_with_every_sample_through_it(tmp_path):
    r = router_and_recorder_kill(tmp_path, "realtime")
    _check_common(r)
    parts = r["recording"]["parts"]
    assert parts[0]["state_jumps"] >= 1 and parts[0]["gap_events"] >= 1, parts[0]  # the outage, marked
    assert r["holding_seen_after_outage"]  # the gateway held the arm while no command could arrive
    # Control resumes from the torque the hold applied at the state it answers: within the rate limit, plus at most
    # the hold's own change over the one step the answer takes. (Where the gateway drops to a hold, and where a
    # missed cycle leaves a step without a fresh command, the gateway changes the torque at once: see bench_faults.)
    torque = r["torque_steps_nm"]
    assert torque["resumes"] >= 1 and torque["resume"] <= r["rate_limit_step_nm"] + torque["held"] + 1e-9, torque


def test_control_resumes_after_a_hold_within_the_rate_limit():
    """The controller's side of a resume: after the gateway held (its own torque, no commands arriving for 0.6 s),
    the command moves at most the rate limit per sample from the torque the gateway really applied."""
    import numpy as np

    from common.messages import Pose, PoseReference
    from tests.loop import Loop, make_config

    rate_hz = 250.0
    # A low rate limit (0.2 N m per sample), so the spring torque on resume is many steps of it.
    loop = Loop(make_config(gateway={"mode": "realtime", "control_rate_hz": rate_hz},
                            controller={"torque_rate_limit_nm_s": 50.0}))
    loop.run(50)
    # A reference 5 cm away: the spring pulls hard when the link breaks, and still when it comes back.
    position = (loop.tcp_position + [0.0, 0.05, 0.0]).tolist()
    loop.submit(PoseReference(pose_base=Pose(position, loop.tcp_quat.tolist())))
    applied, command = [], np.zeros(7)
    for k in range(400):
        holding = 100 <= k < 250  # the gateway applies no overlay; the controller sees no state (as over a lost link)
        state = loop.sim.state(mode="realtime", holding=holding)
        if not holding or k == 249:  # the last held state is the first the controller gets back: its command ends the hold
            command = np.asarray(loop.controller.step(state).command.tau_nm)
            loop.sim.step(command)
        else:
            loop.sim.step(np.zeros(7))
        applied.append(np.asarray(loop.sim.state().tau_commanded_nm))
    applied = np.array(applied)
    steps = np.abs(np.diff(applied, axis=0)).max(axis=1)
    rate_step = loop.config.controller.torque_rate_limit_nm_s / rate_hz
    assert np.abs(applied[99]).max() > 2 * rate_step  # a real overlay torque when the link broke
    assert steps[249:].max() <= rate_step + 1e-9, (steps[249:].max(), rate_step)
    assert np.abs(applied[-1]).max() > 2 * rate_step  # and control is back


# -- two hosts: network namespaces joined by a veth pair ----------------------------------------------


class TwoHosts:
    """Two network namespaces made here (robot host, operator host) joined by a veth pair on a private /30; every
    process started in them is stopped by PID and the namespaces are deleted (with their veth) at the end."""

    def __init__(self, tmp_path) -> None:
        import secrets as token
        import subprocess

        tag = token.token_hex(3)
        self.robot, self.operator = f"imp-robot-{tag}", f"imp-op-{tag}"
        self.veth_robot, self.veth_operator = f"vr{tag}", f"vo{tag}"
        self.robot_ip, self.operator_ip = "10.213.77.1", "10.213.77.2"
        self.tmp = tmp_path
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: list = []
        self._made: list[str] = []

    def ip(self, *args: str) -> None:
        import subprocess

        out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
        if out.returncode != 0:
            raise OSError(f"ip {' '.join(args)}: {out.stderr.strip()}")

    def setup(self) -> None:
        for ns in (self.robot, self.operator):
            self.ip("netns", "add", ns)
            self._made.append(ns)
            self.ip("-n", ns, "link", "set", "lo", "up")
        self.ip("link", "add", self.veth_robot, "netns", self.robot, "type", "veth", "peer", "name", self.veth_operator,
                "netns", self.operator)
        for ns, dev, addr in ((self.robot, self.veth_robot, self.robot_ip),
                              (self.operator, self.veth_operator, self.operator_ip)):
            self.ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            self.ip("-n", ns, "link", "set", dev, "up")

    def start(self, name: str, ns: str, *argv: str):
        import subprocess
        import sys

        from tests.procs import ROOT

        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop
        self._logs.append(log)
        env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1"}
        self.procs[name] = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", *argv], cwd=ROOT, env=env,
                                            stdout=log, stderr=subprocess.STDOUT)
        return self.procs[name]

    def run(self, ns: str, *argv: str, timeout: float = 60):
        import subprocess
        import sys

        from tests.procs import ROOT

        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        return subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-m", *argv], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=timeout)

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def stop(self) -> None:
        import signal
        import subprocess

        for proc in reversed(list(self.procs.values())):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        for log in self._logs:
            log.close()
        for ns in self._made:
            try:
                self.ip("netns", "del", ns)
            except OSError:
                pass


def _operator_status(hosts: TwoHosts, endpoint: str) -> dict | None:
    out = hosts.run(hosts.operator, "services.impctl", "--endpoint", endpoint, "--json", "status", timeout=60)
    return json.loads(out.stdout) if out.returncode == 0 else None


@pytest.mark.slow
def test_two_hosts_link_down_and_a_lossy_link(tmp_path):
    import time

    from mcap.reader import make_reader

    from bench.bench_faults import analyse_recordings
    from tests.procs import free_port

    hosts = TwoHosts(tmp_path)
    try:
        hosts.setup()
    except OSError as exc:
        hosts.stop()
        pytest.skip(f"network namespaces cannot be made here (needs root or CAP_NET_ADMIN and iproute2): {exc}")
    port = free_port()
    local = f"tcp/127.0.0.1:{port}"
    (tmp_path / "robot.toml").write_text(f'[bus]\nendpoint = "{local}"\n[gateway]\nlockstep_participants = []\n')
    (tmp_path / "operator.toml").write_text(f'[bus]\nendpoint = "{local}"\nmode = "client"\n')
    rec = tmp_path / "rec"
    events: dict[str, float] = {}
    try:
        hosts.start("router-robot", hosts.robot, "services.router", "--listen", local,
                    "--listen", f"tcp/{hosts.robot_ip}:{port}")
        hosts.start("router-operator", hosts.operator, "services.router", "--listen", local,
                    "--connect", f"tcp/{hosts.robot_ip}:{port}")
        time.sleep(1.0)
        hosts.start("gateway", hosts.robot, "services.gateway", "--config", str(tmp_path / "robot.toml"))
        hosts.start("controller", hosts.robot, "services.controller", "--config", str(tmp_path / "robot.toml"))
        hosts.start("recorder", hosts.operator, "services.recorder", "--config", str(tmp_path / "operator.toml"),
                    "--out", str(rec))
        deadline = time.monotonic() + 120
        status = None
        while time.monotonic() < deadline:
            status = _operator_status(hosts, local)
            if status and all(status["services"].get(s, {}).get("alive") for s in ("gateway", "controller", "recorder")):
                break
            time.sleep(1.0)
        else:
            raise AssertionError(f"the stack did not come up across the two hosts: {status}\n{hosts.log('gateway')}")
        time.sleep(3.0)
        events["down"] = time.time()
        hosts.ip("-n", hosts.robot, "link", "set", hosts.veth_robot, "down")
        time.sleep(2.0)
        hosts.ip("-n", hosts.robot, "link", "set", hosts.veth_robot, "up")
        events["up"] = time.time()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (_operator_status(hosts, local) or {}).get("services", {}).get(
                "gateway", {}).get("alive"):
            time.sleep(0.5)
        events["reconnected"] = time.time()
        time.sleep(2.0)
        events["netem"] = time.time()
        for ns, dev in ((hosts.robot, hosts.veth_robot), (hosts.operator, hosts.veth_operator)):
            hosts.ip("netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", "loss", "10%", "delay", "20ms")
        time.sleep(8.0)
        lossy = _operator_status(hosts, local)
        for ns, dev in ((hosts.robot, hosts.veth_robot), (hosts.operator, hosts.veth_operator)):
            hosts.ip("netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root")
        events["clean"] = time.time()
        time.sleep(2.0)
        assert all(p.poll() is None for p in hosts.procs.values()), {n: p.poll() for n, p in hosts.procs.items()}
    finally:
        hosts.stop()
    for name in hosts.procs:
        assert "Traceback" not in hosts.log(name), (name, hosts.log(name)[-2000:])
    recording = analyse_recordings(rec)
    path = recording["readable"][0]
    states: list[tuple[float, int]] = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic == "lab/iiwa/robot/state":
                states.append((message.log_time / 1e9, json.loads(message.data)["seq"]))

    def rate(t0: float, t1: float) -> float:
        inside = [s for s in states if t0 <= s[0] <= t1]
        return (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0])

    before = rate(events["down"] - 3.0, events["down"])
    last_before = max(s for s in states if s[0] <= events["down"])
    first_after = min(s for s in states if s[0] >= events["up"])
    across = (first_after[1] - last_before[1]) / (first_after[0] - last_before[0])
    # The robot host's loop went on while the link was down (lockstep steps only on the controller's commands).
    assert across > 0.5 * before, (across, before)
    # The operator side is back: the recording goes on after the link came up, and through the lossy link.
    assert [s for s in states if s[0] > events["reconnected"]], "nothing recorded after the link came back"
    assert lossy is not None and lossy["services"]["gateway"]["alive"], lossy
    netem_states = [s for s in states if events["netem"] + 1.0 <= s[0] <= events["clean"]]
    assert len(netem_states) > 50, len(netem_states)
    part = recording["parts"][0]
    assert part["lost_after_last_gap"] == 0 and (part["gap_events"] > 0) == (part["state_jumps"] > 0), part
    print(f"two hosts: lockstep {before:.0f} steps/s before the link went down, {across:.0f} across the 2 s outage; "
          f"{recording['parts'][0]['state_jumps']} gap(s) in the recording ({recording['parts'][0]['missing_in_jumps']} "
          f"steps), recording_gap events {recording['parts'][0]['gap_events']}; "
          f"{len(netem_states) / (events['clean'] - events['netem'] - 1.0):.0f} states/s recorded over 10 % loss, 20 ms")
