"""Faults survived under ``impctl up``: the router and the recorder SIGKILLed and brought back by their restart
policies (bench/bench_faults.py runs the same scenarios and prints the figures).

Lockstep in the default layout: every service reconnects, the session resumes, the killed recording is
recoverable and the restarted recorder continues the session in its next part. Realtime, secured (every sample
through the router, at 250 Hz): the gateway holds while the router is gone, the recorder marks the gap with
``recording_gap`` and loses nothing after it, and control resumes without a torque step beyond the rate limit.
Two hosts (network namespaces made and removed here, skipped where that is not permitted): the link down for
2 s leaves the robot host's loop running; over 10 % loss and 20 ms delay too (tc netem, or where the kernel has no
sch_netem, iptables' statistic match for the loss and a delaying relay, tests/netrelay.py, for the delay).
"""

from __future__ import annotations

import json
import os

import pytest

from bench.bench_faults import SERVICES, router_and_recorder_kill
from tests.procs import ROOT, Processes, free_port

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
    # The gateway held the arm while no command could arrive: it counted far more cycles without a fresh command
    # than its watchdog waits (0.05 s), and the recording has a hold ending in a resume (below).
    assert r["missed_across_outage"] is not None and r["missed_across_outage"] > 10 * 0.05 * r["rate_hz"], r
    # After the outage's hold, control resumes from the torque the hold applied at the state it answers: within the
    # rate limit, plus at most the hold's own change over the one step the answer takes. (Where the gateway drops to a
    # hold, and where a missed cycle leaves a step without a fresh command, the gateway changes the torque at once:
    # see bench_faults. On a loaded machine a few late cycles also make short holds, whose ending command may answer
    # a state from before the hold; those are not the outage's.)
    torque = r["torque_steps_nm"]
    assert torque["long_hold_resumes"] >= 1, torque
    assert torque["resume_after_long_hold"] <= r["rate_limit_step_nm"] + torque["held"] + 1e-9, torque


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


class TwoHosts(Processes):
    """Two network namespaces made here (robot host, operator host) joined by a veth pair on a private /30; every
    process started in them is stopped by PID and the namespaces are deleted (with their veth) at the end."""

    def __init__(self, tmp_path) -> None:
        import secrets as token

        super().__init__(tmp_path)
        tag = token.token_hex(3)
        self.robot, self.operator = f"imp-robot-{tag}", f"imp-op-{tag}"
        self.veth_robot, self.veth_operator = f"vr{tag}", f"vo{tag}"
        self.robot_ip, self.operator_ip = "10.213.77.1", "10.213.77.2"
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
        import sys

        return self.popen(name, ["ip", "netns", "exec", ns, sys.executable, "-m", *argv])

    def run(self, ns: str, *argv: str, timeout: float = 60):
        import subprocess
        import sys

        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        return subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-m", *argv], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=timeout)

    def stop(self, timeout_s: float = 15.0) -> None:
        super().stop(timeout_s)  # longer than a local stack's 5 s: these shut down across the veth link
        for ns in self._made:
            try:
                self.ip("netns", "del", ns)
            except OSError:
                pass


def _dropped_by_loss_rule(hosts: TwoHosts, links) -> int:
    """Packets the 10 % loss rules dropped on both ends of the link so far."""
    import subprocess

    total = 0
    for ns, _ in links:
        out = subprocess.run(["ip", "netns", "exec", ns, "iptables", "-L", "OUTPUT", "-v", "-x", "-n"],
                             capture_output=True, text=True, timeout=30).stdout
        total += sum(int(line.split()[0]) for line in out.splitlines() if "statistic" in line and "DROP" in line)
    return total


def _operator_status(hosts: TwoHosts, endpoint: str) -> dict | None:
    out = hosts.run(hosts.operator, "services.impctl", "--endpoint", endpoint, "--json", "status", timeout=60)
    return json.loads(out.stdout) if out.returncode == 0 else None


NETEM = ("netem", "loss", "10%", "delay", "20ms")
_DELAY_S = 0.02


def _loss_rule(action: str, dev: str) -> tuple[str, ...]:
    """iptables arguments that drop 10 % of what leaves ``dev`` at random (``-A`` adds the rule, ``-D`` removes it)."""
    return (action, "OUTPUT", "-o", dev, "-m", "statistic", "--mode", "random", "--probability", "0.1", "-j", "DROP")


def _two_hosts(tmp_path, lossy: bool) -> dict:
    """The stack across two namespaces; either the link goes down for 2 s, or it loses 10 % and delays 20 ms for
    8 s. Returns the recorded robot states (recorder's arrival time, seq), the times of what was done, the
    recording's analysis and the operator's status while the link was lossy."""
    import time

    from mcap.reader import make_reader

    from bench.bench_faults import analyse_recordings

    hosts = TwoHosts(tmp_path)
    try:
        hosts.setup()
    except OSError as exc:
        hosts.stop()
        pytest.skip(f"network namespaces cannot be made here (needs root or CAP_NET_ADMIN and iproute2): {exc}")
    links = ((hosts.robot, hosts.veth_robot), (hosts.operator, hosts.veth_operator))
    impairment = None
    if lossy:
        impairment = "netem"
        try:
            hosts.ip("netns", "exec", hosts.robot, "tc", "qdisc", "add", "dev", hosts.veth_robot, "root", *NETEM)
            hosts.ip("netns", "exec", hosts.robot, "tc", "qdisc", "del", "dev", hosts.veth_robot, "root")
        except OSError as netem_missing:
            # Without sch_netem: the loss from iptables' statistic match on each end of the link, the delay from a
            # relay the operator's router connects through (tests/netrelay.py).
            impairment = "iptables+relay"
            try:
                for ns, dev in links:
                    hosts.ip("netns", "exec", ns, "iptables", *_loss_rule("-A", dev))
                    hosts.ip("netns", "exec", ns, "iptables", *_loss_rule("-D", dev))
            except OSError as exc:
                hosts.stop()
                pytest.skip(f"neither tc netem ({netem_missing}) nor iptables' statistic match ({exc}) is available here")
    port = free_port()
    local = f"tcp/127.0.0.1:{port}"
    upstream = f"tcp/{hosts.robot_ip}:{port}"
    delay_file = tmp_path / "relay_delay_s"
    (tmp_path / "robot.toml").write_text(f'[bus]\nendpoint = "{local}"\n[gateway]\nlockstep_participants = []\n')
    (tmp_path / "operator.toml").write_text(f'[bus]\nendpoint = "{local}"\nmode = "client"\n')
    rec = tmp_path / "rec"
    events: dict[str, float] = {}
    status = lossy_status = dropped = None
    try:
        hosts.start("router-robot", hosts.robot, "services.router", "--listen", local,
                    "--listen", f"tcp/{hosts.robot_ip}:{port}")
        if impairment == "iptables+relay":
            relay_port = free_port()
            delay_file.write_text("0")
            hosts.start("relay", hosts.operator, "tests.netrelay", f"127.0.0.1:{relay_port}", f"{hosts.robot_ip}:{port}",
                        str(delay_file))
            upstream = f"tcp/127.0.0.1:{relay_port}"
            time.sleep(0.5)
        hosts.start("router-operator", hosts.operator, "services.router", "--listen", local, "--connect", upstream)
        time.sleep(1.0)
        hosts.start("gateway", hosts.robot, "services.gateway", "--config", str(tmp_path / "robot.toml"))
        hosts.start("controller", hosts.robot, "services.controller", "--config", str(tmp_path / "robot.toml"))
        hosts.start("recorder", hosts.operator, "services.recorder", "--config", str(tmp_path / "operator.toml"),
                    "--out", str(rec))
        # What the robot host itself sees: (wall time, newest robot step) ten times a second.
        hosts.start("watch", hosts.robot, "tests.test_faults", "--watch", local, str(tmp_path / "robot_steps.jsonl"))
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            status = _operator_status(hosts, local)
            if status and all(status["services"].get(s, {}).get("alive") for s in ("gateway", "controller", "recorder")):
                break
            time.sleep(1.0)
        else:
            raise AssertionError(f"the stack did not come up across the two hosts: {status}\n{hosts.log('gateway')}")
        time.sleep(3.0)
        events["start"] = time.time()
        if impairment == "netem":
            for ns, dev in links:
                hosts.ip("netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", *NETEM)
            time.sleep(8.0)
            lossy_status = _operator_status(hosts, local)
            for ns, dev in links:
                hosts.ip("netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root")
        elif impairment == "iptables+relay":
            for ns, dev in links:
                hosts.ip("netns", "exec", ns, "iptables", *_loss_rule("-A", dev))
            delay_file.write_text(str(_DELAY_S))
            time.sleep(8.0)
            lossy_status = _operator_status(hosts, local)
            dropped = _dropped_by_loss_rule(hosts, links)
            delay_file.write_text("0")
            for ns, dev in links:
                hosts.ip("netns", "exec", ns, "iptables", *_loss_rule("-D", dev))
        else:
            hosts.ip("-n", hosts.robot, "link", "set", hosts.veth_robot, "down")
            time.sleep(2.0)
            hosts.ip("-n", hosts.robot, "link", "set", hosts.veth_robot, "up")
        events["end"] = time.time()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (_operator_status(hosts, local) or {}).get("services", {}).get(
                "gateway", {}).get("alive"):
            time.sleep(0.5)
        events["reconnected"] = time.time()
        time.sleep(2.0)
        alive = {n: p.poll() for n, p in hosts.procs.items()}
    finally:
        hosts.stop()
    assert all(code is None for code in alive.values()), alive  # every process ran through it
    for name in hosts.procs:
        assert "Traceback" not in hosts.log(name), (name, hosts.log(name)[-2000:])
    recording = analyse_recordings(rec)
    states: list[tuple[float, int]] = []
    with open(recording["readable"][0], "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic == "lab/iiwa/robot/state":
                states.append((message.log_time / 1e9, json.loads(message.data)["seq"]))
    states.sort()
    robot = [tuple(json.loads(line)) for line in (tmp_path / "robot_steps.jsonl").read_text().splitlines() if line]
    return {"states": states, "robot_steps": robot, "events": events, "recording": recording, "lossy_status": lossy_status,
            "impairment": impairment, "dropped_packets": dropped}


def _watch(endpoint: str, out: str) -> None:
    """``python -m tests.test_faults --watch ENDPOINT FILE``: the robot host's own view of its loop, until SIGINT."""
    import signal
    import threading
    import time

    from common.bus import ZenohBus
    from common.config import BusConfig

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    bus = ZenohBus(BusConfig(endpoint=endpoint), mode="peer")  # straight from the gateway, as the controller is
    last = {"seq": -1}
    bus.subscribe("lab/iiwa/robot/state", lambda k, p: last.update(seq=json.loads(p)["seq"]))
    with open(out, "w") as f:
        while not stop.wait(0.1):
            f.write(json.dumps([time.time(), last["seq"]]) + "\n")
            f.flush()
    bus.close()


def _rate(samples: list[tuple[float, int]], t0: float, t1: float) -> float:
    """Steps per second between the samples (wall time, seq) nearest to ``t0`` and ``t1``."""
    inside = [s for s in samples if t0 <= s[0] <= t1 and s[1] >= 0]
    return (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0])


@pytest.mark.slow
def test_two_hosts_link_down_for_2_s(tmp_path):
    r = _two_hosts(tmp_path, lossy=False)
    states, robot, events, part = r["states"], r["robot_steps"], r["events"], r["recording"]["parts"][0]
    before = _rate(robot, events["start"] - 3.0, events["start"])
    across = _rate(robot, events["start"], events["end"])
    # The robot host's loop went on while the link was down (lockstep steps only on the controller's commands).
    assert across > 0.5 * before, (across, before)
    # The operator side is back, and the recording shows the gap: a wait of about the outage between arrivals
    # (zenoh's TCP link outlives 2 s, so what was sent meanwhile arrives late rather than never; steps that were
    # lost would be marked by recording_gap events), and nothing is lost after it.
    assert [s for s in states if s[0] > events["reconnected"]], "nothing recorded after the link came back"
    assert part["longest_state_wait_s"] >= 1.5, part
    assert part["lost_after_last_gap"] == 0 and (part["gap_events"] > 0) == (part["state_jumps"] > 0), part
    print(f"two hosts, link down 2 s: lockstep {before:.0f} steps/s before, {across:.0f} across the outage; "
          f"longest wait between recorded states {part['longest_state_wait_s']} s; {part['state_jumps']} gap(s) recorded "
          f"({part['missing_in_jumps']} steps), {part['gap_events']} recording_gap event(s)")


@pytest.mark.slow
def test_two_hosts_lossy_link(tmp_path):
    r = _two_hosts(tmp_path, lossy=True)
    states, robot, events = r["states"], r["robot_steps"], r["events"]
    before = _rate(robot, events["start"] - 3.0, events["start"])
    during = _rate(robot, events["start"] + 1.0, events["end"])
    recorded = _rate(states, events["start"] + 1.0, events["end"])
    # Control on the robot host is unaffected; telemetry reaches the operator, degraded, without errors.
    assert during > 0.5 * before, (during, before)
    assert recorded > 0.0
    assert r["lossy_status"] is not None and r["lossy_status"]["services"]["gateway"]["alive"], r["lossy_status"]
    if r["impairment"] == "iptables+relay":
        assert r["dropped_packets"] > 0, r["dropped_packets"]  # the link really lost packets
    print(f"two hosts, 10 % loss and 20 ms ({r['impairment']}, {r['dropped_packets']} packets dropped): lockstep "
          f"{before:.0f} steps/s before, {during:.0f} during; the operator "
          f"recorded {recorded:.0f} states/s; {r['recording']['parts'][0]['state_jumps']} gap(s) recorded")


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] == ["--watch"]:
        _watch(sys.argv[2], sys.argv[3])
