#!/usr/bin/env python
"""Benchmark of recording, replay and diff, each figure beside the plain mcap reader on the same files.

    python bench/bench_recorder.py [--quick] [--json OUT]

Sections (see bench/README.md): 1. recorder throughput (the core alone; behind an as-fast-as-possible
replay over zenoh, with zero loss; a live lockstep session at full speed), 2. replay at rate 1 (timing
error at a subscriber), 3. replay at rate 0 (multiples of real time), 4. diff of two sessions of 60 s.
Child processes (zenoh router, gateway, controller, recorder, impctl replay) are started here and stopped by
PID in ``finally`` blocks.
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

import bench_env  # first: sets sys.path and the BLAS threads before numpy loads
import msgspec
import numpy as np
from bench_stack import OtherLoad, Table, child_env, cpu_model, free_port, note, other_load_note, stop_pid, versions

REPO = bench_env.REPO

LOOPS = 3
"""Passes of the recording in the throughput burst (the copies are byte-identical repeats to the diff)."""
SCRIPT = """
[[step]]
at_seq = 500
key = "controller/config"
payload = { stiffness_translational_n_m = [800.0, 300.0, 800.0] }
[[step]]
at_seq = 2000
key = "sim/perturb"
payload = { wrench = [0.0, 8.0, -3.0, 0.0, 0.0, 0.5], duration_s = 0.4 }
[[step]]
at_seq = 5000
key = "controller/reference"
payload = { pose_base = { position_m = [0.55, 0.03, 0.42], quat_wxyz = [0.0, 0.0, 1.0, 0.0] } }
"""


# -- helpers ----------------------------------------------------------------------------------------


def plain_read(paths: list[Path], decode: bool = False) -> dict:
    """The reference: the mcap package's reader over the files (every message; JSON-decoded if asked)."""
    from mcap.reader import make_reader

    t0 = time.perf_counter()
    n = 0
    for path in paths:
        with path.open("rb") as f:
            for _, _, message in make_reader(f).iter_messages(log_time_order=False):
                if decode:
                    msgspec.json.decode(message.data)
                n += 1
    wall = time.perf_counter() - t0
    return {"messages": n, "wall_s": wall, "messages_per_s": n / wall}


def cpu_seconds(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


class Processes:
    """Children of this benchmark: a router on a free port, services with one config file; stopped by PID."""

    def __init__(self, workdir: Path, config: dict | None = None) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.workdir = workdir
        self.config_path = workdir / f"session_{self.port}.toml"
        self.config_path.write_bytes(msgspec.toml.encode({**(config or {}), "bus": {"endpoint": self.endpoint}}))
        self.procs: list[subprocess.Popen] = []

    def start(self, module: str, *args: str) -> subprocess.Popen:
        if module == "router":
            argv = [sys.executable, "-m", "services.router", "--listen", self.endpoint]
        else:
            argv = [sys.executable, "-m", module, "--config", str(self.config_path), *args]
        log = (self.workdir / f"{module.rsplit('.', 1)[-1]}_{len(self.procs)}.log").open("wb")
        proc = subprocess.Popen(argv, cwd=REPO, env=child_env(), stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT)
        log.close()
        self.procs.append(proc)
        return proc

    def stop(self) -> None:
        for proc in reversed(self.procs):
            stop_pid(proc)


def wait_alive(bus, names: set[str], timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if names <= {k.rsplit("/", 1)[-1] for k in bus.alive("lab/iiwa/@alive/*")}:
            return
        time.sleep(0.1)
    raise RuntimeError(f"services did not come up: {sorted(names)}")


def wait_router(port: int, timeout_s: float = 10.0) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError("the router did not listen")


def recorded_streams(path: Path) -> dict:
    """Per stream key: messages, and the steps missing between its first and last seq."""
    from services.playback.info import recording_info

    info = recording_info(path, scan=True)
    return {k["key"]: {"messages": k["messages"], "missing": k["missing"]} for k in info["keys"] if k["stream"]}


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


# -- 1. recorder throughput ---------------------------------------------------------------------------


def core_throughput(source: Path, workdir: Path) -> dict:
    """``SessionRecorder.handle`` alone (header, gaps, MCAP writer, zstd, Foxglove transforms), in this process."""
    from common.config import StackConfig
    from services.playback.source import open_recording
    from services.recorder.writer import SessionRecorder

    with open_recording(source) as rec:
        items = [(m.log_time, c.topic, m.data, c.via) for c, m in rec.messages() if not c.derived]
    core = SessionRecorder(StackConfig(), directory=workdir / "core", session_id="core")
    core.open(time.time_ns())
    t0 = time.perf_counter()
    for item in items:
        core.handle(*item)
    core.close(time.time_ns(), "stop")
    wall = time.perf_counter() - t0
    return {"messages": len(items), "wall_s": wall, "messages_per_s": len(items) / wall,
            "plain_read": plain_read(core.paths)}


def lockstep_session(workdir: Path, window_s: float, record: bool = True) -> dict:
    """Router, gateway, controller, a scripted participant (and the recorder) as processes, lockstep at full speed.

    A client here keeps the newest state's seq, so the rate is also known without the recorder."""
    from common.bus import ZenohBus
    from common.config import BusConfig

    (workdir / "script.toml").write_text(SCRIPT)
    procs = Processes(workdir, {"gateway": {"lockstep_participants": ["scenario"]}})
    bus = None
    last = [0, 0]  # seq, perf_counter_ns

    def on_state(key: str, payload: bytes) -> None:
        last[0], last[1] = int(payload[7:payload.index(b",", 7)]), time.perf_counter_ns()

    try:
        procs.start("router")
        wait_router(procs.port)
        bus = ZenohBus(BusConfig(endpoint=procs.endpoint), mode="client")
        bus.subscribe("lab/iiwa/robot/state", on_state)
        procs.start("services.controller")
        procs.start("services.scenario", "--script", str(workdir / "script.toml"))
        recorder = procs.start("services.recorder", "--out", str(workdir / "live"), "--session-id", "live") if record else None
        wait_alive(bus, {"controller", "scenario"} | ({"recorder"} if record else set()))
        time.sleep(1.0)
        cpu0 = cpu_seconds(recorder.pid) if recorder else 0.0
        load = OtherLoad()
        t0 = time.monotonic()
        gateway = procs.start("services.gateway")
        time.sleep(1.0)
        seq0, ns0 = last
        time.sleep(max(window_s - 1.0, 0.5))
        seq1, ns1 = last
        stop_pid(gateway)
        wall = time.monotonic() - t0
        other = load.cores()
        time.sleep(0.5)
        cpu1 = cpu_seconds(recorder.pid) if recorder else 0.0
        if recorder:
            stop_pid(recorder)
    finally:
        if bus is not None:
            bus.close()
        procs.stop()
    watched = (seq1 - seq0) / ((ns1 - ns0) * 1e-9) if ns1 > ns0 else float("nan")
    if not record:
        return {"steps_per_s_watched": watched, "other_load_cores": other}
    (path,) = sorted((workdir / "live").glob("*.mcap"))
    from services.playback.source import open_recording

    with open_recording(path) as rec:
        messages = rec.message_count
        derived = sum(rec.channel_counts.get(c.id, 0) for c in rec.channels.values() if c.derived)
        states = [c.id for c in rec.channels.values() if c.relative_key == "robot/state"]
        state_times = [t for _, t, _, _ in rec.raw_messages(states)]
    span = (state_times[-1] - state_times[0]) * 1e-9  # while the clock ran (the file opens before)
    streams = recorded_streams(path)
    steps = streams["robot/state"]["messages"]
    return {"file": str(path), "messages": messages - derived, "span_s": span, "messages_per_s": (messages - derived) / span,
            "steps_per_s": (steps - 1) / span, "steps_per_s_watched": watched,
            "missing": sum(s["missing"] or 0 for s in streams.values()),
            "recorder_cpu_share": (cpu1 - cpu0) / wall, "other_load_cores": other, "plain_read": plain_read([path])}


def replay_process(procs: Processes, path: Path, *args: str) -> dict:
    argv = [sys.executable, "-m", "services.impctl", "--endpoint", procs.endpoint, "--json", "replay", str(path),
            "--no-progress", *args]
    out = subprocess.run(argv, cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=900)
    if out.returncode != 0:
        raise RuntimeError(f"impctl replay failed: {out.stderr.strip()[-300:]}")
    return json.loads(out.stdout)


def zenoh_throughput(source: Path, workdir: Path) -> dict:
    """A recording replayed at rate 0 (reliable, blocking publishers) into (a) a counting subscriber, (b) the recorder."""
    from common.bus import ZenohBus
    from common.config import BusConfig
    from services.playback.diff import DiffOptions, diff

    procs = Processes(workdir)
    bus = None
    out: dict = {}
    try:
        procs.start("router")
        wait_router(procs.port)
        bus = ZenohBus(BusConfig(endpoint=procs.endpoint), mode="client")
        counted = [0]
        bus.subscribe("bench/**", lambda k, p: counted.__setitem__(0, counted[0] + 1))
        time.sleep(0.5)
        plain = replay_process(procs, source, "--rate", "0", "--prefix", "bench")
        time.sleep(0.5)
        out["to_subscriber"] = {"sent": plain["sent"], "received": counted[0], "wall_s": plain["wall_s"],
                                "messages_per_s": plain["sent"] / plain["wall_s"], "speed_x": plain["speed_x_realtime"]}
        bus.close()
        bus = None
        recorder = procs.start("services.recorder", "--out", str(workdir / "zt"), "--session-id", "zt", "--key",
                               "bench/lab/iiwa/**", "--prefix", "bench/lab/iiwa")
        bus = ZenohBus(BusConfig(endpoint=procs.endpoint), mode="client")
        wait_alive(bus, {"recorder"})
        time.sleep(1.0)
        cpu0 = cpu_seconds(recorder.pid)
        expected = LOOPS * plain["sent"]
        done: list[int] = []

        def poll() -> None:  # until the recorder says it has written every message
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline:
                for _, payload, ok in bus.get("lab/iiwa/recorder/control", payload=b'{"action": "status"}', timeout_s=2.0):
                    if ok and json.loads(payload)["session_messages"] >= expected:
                        done.append(time.time_ns())
                        return
                time.sleep(0.01)

        poller = threading.Thread(target=poll, daemon=True)
        poller.start()
        replayed = replay_process(procs, source, "--rate", "0", "--prefix", "bench", "--loop", str(LOOPS))
        poller.join(300)
        cpu1 = cpu_seconds(recorder.pid)
        stop_pid(recorder)
    finally:
        if bus is not None:
            bus.close()
        procs.stop()
    (path,) = sorted((workdir / "zt").glob("*.mcap"))
    from services.playback.source import open_recording

    with open_recording(path) as rec:
        first = rec.start_ns
        recorded = rec.message_count - sum(rec.channel_counts.get(c.id, 0) for c in rec.channels.values() if c.derived)
    report = diff(source, path, DiffOptions())
    written_s = (done[0] - first) * 1e-9 if done else float("nan")
    out["to_recorder"] = {"sent": replayed["sent"], "recorded": recorded, "written_s": written_s,
                          "messages_per_s": recorded / written_s, "lost": replayed["sent"] - recorded,
                          "unmatched": report["totals"]["unmatched_a"] + report["totals"]["unmatched_b"],
                          "diff_equal": report["equal"], "recorder_cpu_s": cpu1 - cpu0,
                          "replay_messages_per_s": replayed["sent"] / replayed["wall_s"]}
    out["plain_read"] = plain_read([source])
    return out


# -- 2./3. replay timing -----------------------------------------------------------------------------


def replay_timing(source: Path, workdir: Path, window_s: float) -> dict:
    """Replay at rate 1 (original timing) and at rate 0 into a subscriber here; timing from arrival times."""
    from common.bus import LocalBus, ZenohBus
    from common.config import BusConfig
    from services.playback.replay import Replayer, ReplayOptions
    from services.playback.source import open_recording

    with open_recording(source) as rec:
        t_first = rec.start_ns
        log_times = np.asarray([m.log_time for c, m in rec.messages() if not c.derived
                                and m.log_time < t_first + window_s * 1e9], dtype=np.int64)
        stamps = [m.publish_time for c, m in rec.messages() if c.relative_key == "robot/state"]
        robot_span = (stamps[-1] - stamps[0]) * 1e-9
        # In-run reference: the same replay onto the in-process bus (no transport, no other process).
        arrivals_local: list[int] = []
        local = LocalBus()
        local.subscribe("**", lambda k, p: arrivals_local.append(time.perf_counter_ns()))
        Replayer(rec, local, ReplayOptions(rate=1.0, end_s=window_s)).run()
    a_local = np.asarray(arrivals_local, dtype=np.int64)
    local_inter = np.abs(np.diff(a_local) - np.diff(log_times[: len(a_local)])) * 1e-3
    procs = Processes(workdir)
    bus = None
    out: dict = {}
    try:
        procs.start("router")
        wait_router(procs.port)
        bus = ZenohBus(BusConfig(endpoint=procs.endpoint), mode="peer")  # replay (a peer) sends straight to it
        arrivals: list[int] = []
        lock = threading.Lock()

        def on(key: str, payload: bytes) -> None:
            with lock:
                arrivals.append(time.perf_counter_ns())

        bus.subscribe("bench/**", on)
        time.sleep(0.5)
        load = OtherLoad()
        r1 = replay_process(procs, source, "--rate", "1", "--end", f"{window_s:g}", "--prefix", "bench")
        time.sleep(0.5)
        other = load.cores()
        a = np.asarray(arrivals[: len(log_times)], dtype=np.int64)
        n = min(len(a), len(log_times))
        inter = (np.diff(a[:n]) - np.diff(log_times[:n])) * 1e-3
        drift = ((a[:n] - a[0]) - (log_times[:n] - log_times[0])) * 1e-3
        out["rate1"] = {"messages": int(n), "received": len(arrivals), "sent": r1["sent"],
                        "inter_error_median_us": float(np.median(np.abs(inter))),
                        "inter_error_p99_us": float(np.percentile(np.abs(inter), 99)),
                        "schedule_error_median_us": float(np.median(np.abs(drift - np.median(drift)))),
                        "schedule_error_p99_us": float(np.percentile(np.abs(drift - np.median(drift)), 99)),
                        "late_over_1ms_share": float(np.mean(np.abs(inter) > 1000.0)),
                        "send_error": r1["timing_error_us"], "other_load_cores": other,
                        "inprocess_inter_error_median_us": float(np.median(local_inter)),
                        "inprocess_inter_error_p99_us": float(np.percentile(local_inter, 99))}
        arrivals.clear()
        spun = replay_process(procs, source, "--rate", "1", "--end", f"{window_s:g}", "--prefix", "bench", "--spin-ms", "1e6")
        time.sleep(0.5)
        a = np.asarray(arrivals[: len(log_times)], dtype=np.int64)
        n = min(len(a), len(log_times))
        inter = (np.diff(a[:n]) - np.diff(log_times[:n])) * 1e-3
        out["rate1_spin"] = {"messages": int(n), "inter_error_median_us": float(np.median(np.abs(inter))),
                             "inter_error_p99_us": float(np.percentile(np.abs(inter), 99)),
                             "late_over_1ms_share": float(np.mean(np.abs(inter) > 1000.0)),
                             "send_error": spun["timing_error_us"]}
        arrivals.clear()
        r0 = replay_process(procs, source, "--rate", "0", "--prefix", "bench")
        time.sleep(0.5)
        out["rate0"] = {"sent": r0["sent"], "received": len(arrivals), "wall_s": r0["wall_s"],
                        "speed_x_recorded": r0["speed_x_realtime"], "speed_x_robot": robot_span / r0["wall_s"],
                        "messages_per_s": r0["sent"] / r0["wall_s"]}
    finally:
        if bus is not None:
            bus.close()
        procs.stop()
    out["plain_read"] = plain_read([source])
    return out


# -- 4. diff ---------------------------------------------------------------------------------------


def diff_sessions(workdir: Path, steps: int) -> dict:
    from common.config import StackConfig
    from services.composed import record_composed_session
    from services.playback.diff import DiffOptions, diff_files
    from services.playback.plot import write_plot
    from services.playback.rerun import rerun
    from services.scenario.core import load_script

    config = msgspec.convert({"gateway": {"lockstep_participants": ["scenario"]}}, StackConfig)
    t0 = time.perf_counter()
    (a,) = record_composed_session(config, steps, workdir / "diff", script=load_script(text=SCRIPT), session_id="a")
    record_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    same = rerun(a, "controller", workdir / "diff" / "same.mcap")
    rerun_s = time.perf_counter() - t0
    changed = rerun(a, "controller", workdir / "diff" / "changed.mcap",
                    overrides=["controller.stiffness_translational_n_m=[900.0, 900.0, 900.0]"])
    out = {"steps": steps, "record_composed_s": record_s, "rerun_s": rerun_s}
    for name, b in (("identical", Path(same.output)), ("changed_gain", Path(changed.output))):
        t0 = time.perf_counter()
        report, sides = diff_files(a, b, DiffOptions())
        wall = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_plot(report, workdir / f"{name}.png", DiffOptions(), sides=sides)
        plot = time.perf_counter() - t0
        out[name] = {"wall_s": wall, "plot_s": plot, "equal": report["equal"],
                     "messages": report["a"]["messages"] + report["b"]["messages"],
                     "first_divergence": report["first_divergence"], "duration_s": report["a"]["duration_s"]}
        out[name]["plain_read"] = plain_read([a, b])
        out[name]["plain_read_decode"] = plain_read([a, b], decode=True)
    return out


# -- output -----------------------------------------------------------------------------------------


def print_results(r: dict) -> None:
    t = Table("1. Recorder throughput", "value", "reference", "ratio")
    core = r.get("core")
    if core:
        t.row("core alone (SessionRecorder.handle)", f"{core['messages_per_s']:,.0f} msg/s", "plain mcap read of its file",
              f"{core['plain_read']['messages_per_s']:,.0f} msg/s",
              f"{core['messages_per_s'] / core['plain_read']['messages_per_s']:.2f}")
    zt = r.get("zenoh")
    live = r.get("lockstep")
    if zt and live:
        rec = zt["to_recorder"]
        t.row("behind a rate-0 replay, until written", f"{rec['messages_per_s']:,.0f} msg/s", "session at full lockstep speed",
              f"{live['messages_per_s']:,.0f} msg/s", f"{rec['messages_per_s'] / live['messages_per_s']:.1f}x")
        t.row("  lost (sent - recorded)", f"{rec['lost']} of {rec['sent']}", "unmatched in the diff", f"{rec['unmatched']}")
        t.row("  recorder CPU per message", f"{rec['recorder_cpu_s'] / rec['recorded'] * 1e6:.1f} us",
              "publisher rate (replay, rate 0)", f"{rec['replay_messages_per_s']:,.0f} msg/s")
        t.row("  same replay into a counting subscriber", f"{zt['to_subscriber']['messages_per_s']:,.0f} msg/s",
              "received / sent", f"{zt['to_subscriber']['received']}/{zt['to_subscriber']['sent']}")
    if live:
        t.row("live lockstep session with the recorder", f"{live['steps_per_s']:,.0f} steps/s",
              "messages / s in the file", f"{live['messages_per_s']:,.0f} msg/s")
        t.row("  steps missing in the file", f"{live['missing']}", "recorder CPU share", f"{live['recorder_cpu_share']:.2f} core")
        bare = r.get("lockstep_bare")
        if bare:
            t.row("  lockstep rate seen by a client", f"{live['steps_per_s_watched']:,.0f} steps/s",
                  "same session without the recorder", f"{bare['steps_per_s_watched']:,.0f} steps/s",
                  f"{live['steps_per_s_watched'] / bare['steps_per_s_watched']:.2f}")
        other_load_note(live)
    timing = r.get("replay")
    if timing:
        t = Table("2./3. Replay", "value", "reference", "ratio")
        r1 = timing["rate1"]
        t.row("rate 1: inter-message error median", f"{r1['inter_error_median_us']:.0f} us",
              "same replay, in-process bus", f"{r1['inprocess_inter_error_median_us']:.0f} us")
        t.row("rate 1: inter-message error p99", f"{r1['inter_error_p99_us']:.0f} us", "same replay, in-process bus",
              f"{r1['inprocess_inter_error_p99_us']:.0f} us",
              f"{r1['inter_error_p99_us'] / max(r1['inprocess_inter_error_p99_us'], 1e-9):.2f}")
        t.row("rate 1: intervals off by more than 1 ms", f"{r1['late_over_1ms_share'] * 100:.2f} %",
              "send time error p99 (replayer)", f"{(r1['send_error'] or {}).get('p99_us', float('nan')):.0f} us")
        spin = timing.get("rate1_spin")
        if spin:
            t.row("rate 1, never sleeping: inter error p99", f"{spin['inter_error_p99_us']:.0f} us",
                  "intervals off by more than 1 ms", f"{spin['late_over_1ms_share'] * 100:.2f} %")
        t.row("rate 1: schedule error p99 (drift-free)", f"{r1['schedule_error_p99_us']:.0f} us", "messages received/sent",
              f"{r1['received']}/{r1['sent']}")
        r0 = timing["rate0"]
        t.row("rate 0: speed", f"{r0['speed_x_recorded']:.1f}x real time", "plain mcap read of the file",
              f"{timing['plain_read']['messages_per_s']:,.0f} msg/s")
        t.row("rate 0: messages per second", f"{r0['messages_per_s']:,.0f} msg/s", "received/sent",
              f"{r0['received']}/{r0['sent']}", f"{r0['messages_per_s'] / timing['plain_read']['messages_per_s']:.2f}")
        note(f"rate 0 is {r0['speed_x_robot']:.1f}x the recording's robot time")
        other_load_note(r1)
    d = r.get("diff")
    if d:
        t = Table(f"4. Diff of two {d['steps'] / 1000:.0f} s sessions ({d['steps']} steps at 1 kHz, recorded in "
                  f"{d['identical']['duration_s']:.0f} s)", "wall", "reference", "ratio")
        for name in ("identical", "changed_gain"):
            x = d[name]
            t.row(f"diff ({name.replace('_', ' ')}, {x['messages']:,} msgs)", f"{x['wall_s']:.2f} s",
                  "plain mcap read of both", f"{x['plain_read']['wall_s']:.2f} s",
                  f"{x['wall_s'] / x['plain_read']['wall_s']:.2f}")
            t.row("", "", "  read + JSON decode of both", f"{x['plain_read_decode']['wall_s']:.2f} s",
                  f"{x['wall_s'] / x['plain_read_decode']['wall_s']:.2f}")
            t.row(f"  plot of the worst fields ({name.replace('_', ' ')})", f"{x['plot_s']:.2f} s")
        note(f"recording the session composed: {d['record_composed_s']:.1f} s; controller re-run: {d['rerun_s']:.1f} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python bench/bench_recorder.py", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short sessions (a smoke run)")
    parser.add_argument("--json", metavar="OUT", help="also write every figure as JSON to OUT")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    q = args.quick
    window = 4.0 if q else 10.0
    diff_steps = 10_000 if q else 60_000
    meta = {"quick": q, "cores": os.cpu_count(), "cpu": cpu_model(), "versions": versions(),
            "loadavg_start": list(os.getloadavg())}
    print(f"bench_recorder  {time.strftime('%Y-%m-%d %H:%M:%S')}  {'--quick' if q else 'full run'}")
    print(f"machine: {meta['cpu']}; cores: {meta['cores']}; load avg {', '.join(f'{x:.2f}' for x in meta['loadavg_start'])}")
    results: dict = {"meta": meta, "errors": []}

    def attempt(section: str, fn):
        try:
            return fn()
        except Exception as exc:  # one broken figure must not hide the others
            results["errors"].append(f"{section}: {type(exc).__name__}: {exc}")
            print(f"  ! {section} failed: {type(exc).__name__}: {exc}", flush=True)
            return None

    with tempfile.TemporaryDirectory(prefix="bench_recorder_") as tmp:
        workdir = Path(tmp)
        live = results["lockstep"] = attempt("lockstep session", lambda: lockstep_session(workdir, window))
        results["lockstep_bare"] = attempt("lockstep session without the recorder",
                                           lambda: lockstep_session(_mkdir(workdir / "bare"), window, record=False))
        source = Path(live["file"]) if live else None
        if source:
            results["core"] = attempt("core", lambda: core_throughput(source, workdir))
            results["zenoh"] = attempt("zenoh throughput", lambda: zenoh_throughput(source, workdir))
            results["replay"] = attempt("replay timing", lambda: replay_timing(source, workdir, min(window, 8.0)))
        results["diff"] = attempt("diff", lambda: diff_sessions(workdir, diff_steps))
        print_results(results)
    meta["loadavg_end"] = list(os.getloadavg())
    print(f"\nload avg at the end: {', '.join(f'{x:.2f}' for x in meta['loadavg_end'])}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=str))
    return 1 if results["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
