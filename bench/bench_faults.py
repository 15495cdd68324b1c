#!/usr/bin/env python
"""Faults the stack survives, with figures: the router and the recorder SIGKILLed under ``impctl up``.

    python bench/bench_faults.py [--mode lockstep|realtime|both] [--json OUT]

Each scenario runs the whole stack with ``impctl up`` (its restart policies: the router ``unless-stopped``,
the recorder ``on-failure``), SIGKILLs the router, then the recorder, and reports:

- the router's restart (the policy's back-off) and, as the in-run reference, how long a fresh client session
  takes to open on the restarted router;
- per service, how long after the router accepted again its liveliness token was back (it reconnected);
- the control loop: the steps during the outage, whether the gateway held, the largest change of commanded torque
  between consecutive steps beside the controller's rate limit;
- the recording: the recorder's ``recording_gap`` events against its summary, steps lost after the last gap
  (must be none), the killed file recovered and the next part of the same session written by the restarted recorder.

``realtime`` runs at 250 Hz with ``--secure``: every sample goes through the router (secured sessions are its
clients), so the outage really cuts the control path and the gateway must hold. The test suite runs the same
scenarios (tests/test_faults.py) and asserts on these figures. Child processes are stopped by PID.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for _path in (str(REPO), str(REPO / "bench")):
    if _path not in sys.path:
        sys.path.insert(0, _path)

SERVICES = ("recorder", "gateway", "controller", "trajectory", "ft_estimator")
RATE_LIMIT_NM_S = 1000.0
"""The controller's default torque-rate limit ([controller] torque_rate_limit_nm_s)."""
REALTIME_RATE_HZ = 250.0
PUSH_BASE = (0.0, 20.0, 0.0, 0.0, 0.0, 0.0)
"""[N, N m] a push the simulation holds at the TCP while the router is killed: the controller's spring holds
against it, so the overlay torque is far from zero when the control path breaks."""


class Launch:
    """``impctl up`` in the foreground with JSON lines; its events read by a thread."""

    def __init__(self, workdir: Path, port: int, *args: str) -> None:
        from bench_stack import child_env

        self.events: list[dict] = []
        self._cond = threading.Condition()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.impctl", "up", "--port", str(port), "--state-dir", str(workdir / "state"),
             "--recordings", str(workdir / "rec"), "--json", "--no-echo", "--no-foxglove", *args],
            cwd=REPO, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                item = json.loads(line)
            except ValueError:
                continue
            item["_t"] = time.monotonic()
            with self._cond:
                self.events.append(item)
                self._cond.notify_all()

    def wait_for(self, event: str, timeout_s: float, after: int = 0, **match) -> dict:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for item in self.events[after:]:
                    if item.get("event") == event and all(item.get(k) == v for k, v in match.items()):
                        return item
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise RuntimeError(f"impctl up: no {event} {match} within {timeout_s:g} s "
                                       f"(last: {self.events[-2:]}; stderr: {self._stderr_tail()})")
                self._cond.wait(min(left, 0.2))

    def _stderr_tail(self) -> str:
        return "" if self.proc.poll() is None else self.proc.stderr.read()[-800:]

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._reader.join(timeout=5)
        for stream in (self.proc.stdout, self.proc.stderr):
            stream.close()
        return self.proc.returncode


class States:
    """Every robot state an observer session sees: arrival time, seq, holding, the gateway's missed-cycle count."""

    def __init__(self, bus, key: str) -> None:
        self.items: list[tuple[float, int, bool, int]] = []
        bus.subscribe(key, self._on)

    def _on(self, key: str, payload: bytes) -> None:
        state = json.loads(payload)
        self.items.append((time.monotonic(), state["seq"], bool(state.get("holding")), state.get("cycles_missed", 0)))

    def last_seq(self) -> int:
        return self.items[-1][1] if self.items else -1


def _open_bus(endpoint: str, timeout_s: float):
    """A client session, retried until the router takes it; returns (bus, seconds it took)."""
    from common.bus import BusError, ZenohBus
    from common.config import BusConfig

    t0 = time.monotonic()
    while True:
        try:
            return ZenohBus(BusConfig(endpoint=endpoint), mode="client"), time.monotonic() - t0
        except BusError:
            if time.monotonic() - t0 > timeout_s:
                raise
            time.sleep(0.05)


def _wait_listening(port: int, timeout_s: float) -> float:
    """Block until the router's port accepts; returns when (monotonic)."""
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return time.monotonic()
        except OSError:
            time.sleep(0.02)
    raise RuntimeError(f"the router did not listen on port {port} within {timeout_s:g} s")


def _wait_tokens(endpoint: str, since: float, timeout_s: float) -> tuple[dict[str, float], float]:
    """Seconds after ``since`` at which each service's liveliness token was seen through the router again, and the
    time a fresh client session took to open (the reference)."""
    bus, open_s = _open_bus(endpoint, timeout_s)
    seen: dict[str, float] = {}
    try:
        deadline = time.monotonic() + timeout_s
        while not set(SERVICES) <= set(seen) and time.monotonic() < deadline:
            for key in bus.alive("lab/iiwa/@alive/*", timeout_s=0.5):
                seen.setdefault(key.rsplit("/", 1)[-1], time.monotonic() - since)
            time.sleep(0.05)
    finally:
        bus.close()
    return seen, open_s


def _realtime_config(workdir: Path) -> Path:
    """The robot configs with the sim's clock at a rate a cross-process loop keeps on a busy 2-core machine."""
    import shutil

    out = workdir / "robots"
    shutil.copytree(REPO / "deploy" / "robots", out)
    text = (out / "sim.toml").read_text().replace('mode = "lockstep"', f'mode = "realtime"\ncontrol_rate_hz = {REALTIME_RATE_HZ}')
    (out / "sim.toml").write_text(text)
    return out


def analyse_recordings(directory: Path) -> dict:
    """The files of the session: parts, the killed one recovered, gaps and the steps lost after the last gap."""
    from mcap.reader import make_reader

    from services.playback.recover import recover

    files = sorted(directory.glob("*.mcap"))
    out: dict = {"files": [f.name for f in files], "parts": [], "readable": []}
    recovered_dir = directory.parent / (directory.name + "-recovered")
    recovered_dir.mkdir(exist_ok=True)
    for path in files:
        part = {"name": path.name}
        with open(path, "rb") as f:
            try:
                summary = make_reader(f).get_summary()
            except Exception:  # no footer: the writer was killed
                summary = None
        if summary is None:
            result = recover(path, recovered_dir / path.name)
            part.update(recovered=True, recovered_messages=result.messages)
            path = Path(result.output)
        else:
            part["recovered"] = False
        out["readable"].append(str(path))
        seqs: list[int] = []
        times: list[int] = []
        gap_events = 0
        meta = {}
        with open(path, "rb") as f:
            reader = make_reader(f)
            for record in reader.iter_metadata():
                meta[record.name] = dict(record.metadata)
            for _, channel, message in reader.iter_messages(log_time_order=False):
                if channel.topic == "lab/iiwa/robot/state":
                    seqs.append(json.loads(message.data)["seq"])
                    times.append(message.log_time)
                elif channel.topic == "lab/iiwa/events":
                    event = json.loads(message.data)
                    # The robot state's gaps only: the FT estimator outside the clock skips states when behind
                    # (ft_behind), and its ft/wrench gaps are marked as well.
                    if event.get("code") == "recording_gap" and event.get("key") == "lab/iiwa/robot/state":
                        gap_events += 1
        jumps = [(a, b) for a, b in zip(seqs, seqs[1:], strict=False) if b > a + 1]
        last_jump_at = max((i for i, (a, b) in enumerate(zip(seqs, seqs[1:], strict=False)) if b > a + 1), default=-1)
        after = seqs[last_jump_at + 1:]
        part.update(session_id=meta.get("session", {}).get("session_id"), part=meta.get("session", {}).get("part"),
                    states=len(seqs), state_jumps=len(jumps), missing_in_jumps=sum(b - a - 1 for a, b in jumps),
                    gap_events=gap_events, summary_gaps=meta.get("recorder_summary", {}).get("session_gaps"),
                    # After the last gap every step is there: contiguous to the end (repeats are re-sent states).
                    lost_after_last_gap=sum(1 for a, b in zip(after, after[1:], strict=False) if b > a + 1))
        part["longest_state_wait_s"] = round(max((b - a for a, b in zip(times, times[1:], strict=False)), default=0) / 1e9, 3)
        out["parts"].append(part)
    out["longest_state_wait_s"] = max((p["longest_state_wait_s"] for p in out["parts"]), default=None)
    return out


LONG_HOLD_STATES = 25
"""A hold this many states long (0.1 s at 250 Hz, twice the watchdog's wait) is an outage's, not a late cycle's."""


def torque_steps(paths: list[str]) -> dict:
    """The largest change of commanded torque between consecutive robot states [N m] over all recorded parts: while
    the controller commands, where the gateway starts holding, and where control resumes after a hold."""
    import numpy as np
    from mcap.reader import make_reader

    worst = {"controlled": 0.0, "hold_start": 0.0, "held": 0.0, "resume": 0.0, "max_overlay": 0.0, "resumes": 0,
             "resume_after_long_hold": 0.0, "long_hold_resumes": 0}
    for path in paths:
        by_seq = {}
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
                if channel.topic == "lab/iiwa/robot/state":
                    state = json.loads(message.data)
                    by_seq[state["seq"]] = (np.array(state["tau_commanded_nm"]), bool(state.get("holding")))
        seqs = sorted(by_seq)
        held_for = 0  # consecutive holding states up to a
        for a, b in zip(seqs, seqs[1:], strict=False):
            held_for = held_for + 1 if by_seq[a][1] else 0
            if b != a + 1:
                held_for = 0
                continue
            (tau_a, hold_a), (tau_b, hold_b) = by_seq[a], by_seq[b]
            step = float(np.abs(tau_b - tau_a).max())
            kind = "resume" if hold_a and not hold_b else "hold_start" if hold_b and not hold_a else \
                "controlled" if not hold_b else "held"
            worst[kind] = max(worst[kind], step)
            worst["resumes"] += kind == "resume"
            if kind == "resume" and held_for >= LONG_HOLD_STATES:
                # The end of a real outage's hold (not a few late cycles on a loaded machine, where the command that
                # ends the hold may answer a state from before it began).
                worst["resume_after_long_hold"] = max(worst["resume_after_long_hold"], step)
                worst["long_hold_resumes"] += 1
            worst["max_overlay"] = max(worst["max_overlay"], float(np.abs(tau_b).max()))
    return worst


def router_and_recorder_kill(workdir: Path, mode: str = "lockstep") -> dict:
    """The scenario: up, SIGKILL the router, wait for every service to be back, SIGKILL the recorder, stop."""
    from bench_stack import free_port

    port = free_port()
    secure = mode == "realtime"
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"
    # Realtime runs split and secured: every sample crosses the router, so the gateway must hold through its outage
    # (in the composed layout the control loop never leaves the robot process and an outage does not reach it).
    args = ["--mode", mode] + (["--secure", "--layout", "split", "--config-dir", str(_realtime_config(workdir))]
                               if secure else [])
    launch = Launch(workdir, port, *args)
    bus = None
    r: dict = {"mode": mode, "secure": secure, "rate_hz": REALTIME_RATE_HZ if secure else None}
    try:
        ready = launch.wait_for("ready", timeout_s=180)
        if secure:  # the operator, who may push on the arm
            os.environ["IMP_CREDENTIALS"] = str(workdir / "state" / "secrets" / "credentials" / "operator.toml")
        bus, _ = _open_bus(endpoint, 10)
        states = States(bus, "lab/iiwa/robot/state")
        bus.session.put("lab/iiwa/sim/perturb", json.dumps({"wrench": list(PUSH_BASE), "body": "tcp"}).encode())
        time.sleep(3.0)
        seq_at_kill = states.last_seq()
        n_events = len(launch.events)
        t_kill = time.monotonic()
        os.kill(ready["pids"]["router"], signal.SIGKILL)
        restarted = launch.wait_for("service_restart", 30, after=n_events, service="router")
        r["router_restart_s"] = restarted["_t"] - t_kill
        t_listen = _wait_listening(port, 60)
        r["router_listening_s"] = t_listen - t_kill
        tokens, r["reference_client_open_s"] = _wait_tokens(endpoint, t_listen, timeout_s=60)
        r["reconnect_s"] = {name: round(tokens[name], 3) if name in tokens else None for name in SERVICES}
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not [s for s in states.items if s[0] > t_kill and s[1] > seq_at_kill + 10]:
            time.sleep(0.1)
        before = [s for s in states.items if s[0] <= t_kill]
        after = [s for s in states.items if s[0] > t_kill]
        r["resumed"] = bool(after) and after[-1][1] > seq_at_kill + 10
        # Whether this observer still sees the hold depends on who reconnects first (it, or the controller); the
        # gateway's own count of cycles without a fresh command says it either way.
        r["holding_seen_after_outage"] = any(s[2] for s in after[:50])
        # Across the jump in seq that the outage left in what this observer saw (states in flight at the kill still
        # arrive after it).
        seen = before + after
        jump = next((i for i in range(len(before), len(seen)) if seen[i][1] > seen[i - 1][1] + 1), None) \
            if before else None
        r["missed_across_outage"] = seen[jump][3] - seen[jump - 1][3] if jump is not None else None
        time.sleep(2.0)
        # The recorder next: on-failure brings it back, and it continues the session in the next part.
        n_events = len(launch.events)
        t_kill = time.monotonic()
        os.kill(ready["pids"]["recorder"], signal.SIGKILL)
        restarted = launch.wait_for("service_restart", 30, after=n_events, service="recorder")
        r["recorder_restart_s"] = restarted["_t"] - t_kill
        tokens, _ = _wait_tokens(endpoint, t_kill, timeout_s=60)
        r["recorder_back_s"] = tokens.get("recorder")
        time.sleep(3.0)
        r["resumed_after_recorder"] = states.last_seq() > seq_at_kill + 20
        r["final_seq"] = states.last_seq()
    finally:
        if bus is not None:
            bus.close()
        os.environ.pop("IMP_CREDENTIALS", None)
        r["up_exit_code"] = launch.stop()
    r["recording"] = analyse_recordings(workdir / "rec")
    r["torque_steps_nm"] = torque_steps(r["recording"]["readable"])
    rate = REALTIME_RATE_HZ if secure else 1000.0  # lockstep: the controller's dt is the sim's 1 ms step
    r["rate_limit_step_nm"] = RATE_LIMIT_NM_S / rate
    return r


def print_report(r: dict) -> None:
    print(f"\n== {r['mode']}{' (secured: every sample through the router)' if r['secure'] else ' (default layout)'}")
    print(f"router SIGKILL -> restarted by its policy after {r['router_restart_s']:.2f} s, listening after "
          f"{r['router_listening_s']:.2f} s; a fresh client session then opened in {r['reference_client_open_s']:.3f} s "
          f"(reference)")
    print("reconnected (liveliness token back, s after the router listened again): "
          + ", ".join(f"{k} {v if v is not None else 'NOT BACK'}" for k, v in r["reconnect_s"].items()))
    print(f"control: resumed {r['resumed']}; gateway holding in the first states after the outage: "
          f"{r['holding_seen_after_outage']}, cycles missed across the outage {r['missed_across_outage']}; "
          f"longest wait between recorded states {r['recording']['longest_state_wait_s']} s")
    t = r["torque_steps_nm"]
    print(f"commanded torque (largest overlay {t['max_overlay']:.2f} N m): largest change between consecutive steps "
          f"{t['controlled']:.4f} N m under control, {t['hold_start']:.4f} N m where a hold began, {t['held']:.4f} N m "
          f"while held, {t['resume']:.4f} N m where control resumed ({t['resumes']} resumes); the controller's rate "
          f"limit is {r['rate_limit_step_nm']:.4f} N m per step")
    print(f"recorder SIGKILL -> restarted after {r['recorder_restart_s']:.2f} s, token back after "
          f"{r['recorder_back_s']} s; control went on: {r['resumed_after_recorder']}")
    for p in r["recording"]["parts"]:
        print(f"  {p['name']}: session {p['session_id']} part {p['part']}, recovered {p['recovered']}, {p['states']} states, "
              f"{p['state_jumps']} gap(s) in robot/state ({p['missing_in_jumps']} steps), recording_gap events "
              f"{p['gap_events']}, summary gaps {p['summary_gaps']}, lost after the last gap {p['lost_after_last_gap']}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mode", choices=["lockstep", "realtime", "both"], default="both")
    parser.add_argument("--json", metavar="OUT", help="also write the figures as JSON")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # the finally blocks stop the children it started
    print(f"bench_faults: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    results = []
    for mode in (("lockstep", "realtime") if args.mode == "both" else (args.mode,)):
        with tempfile.TemporaryDirectory(prefix=f"faults-{mode}-") as tmp:
            r = router_and_recorder_kill(Path(tmp), mode)
        print_report(r)
        results.append(r)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
