#!/usr/bin/env python
"""Benchmark of the two layouts (split: one process per service; composed: one robot process) end to end,
and the compute per step of every service, each figure beside an in-run reference.

    python bench/bench_layouts.py [--quick] [--out DIR] [--json OUT] [--realtime-s S]

1. Lockstep composed with all four services (gateway, controller, trajectory generator running a spiral, FT
   estimator) on the in-process bus, beside gateway + controller alternating in one thread with no bus, and
   the zenoh processes (router + gateway + controller) beside the raw datagram pair with the same compute.
2. ``impctl up`` as the README runs it (lockstep, recorder on) while a spiral runs: simulated seconds per wall
   second, composed and split. Then ``impctl up --mode realtime`` with a goal and a spiral: the share of
   fresh cycles and the watchdog holds, both layouts; and the realtime figures of gateway + controller
   (composed in one process; the controller in its own process).
3. Compute per step of each service (gateway plant, controller, trajectory while moving, FT estimator, and the
   recorder per message), median and p99 over a composed lockstep session, beside the 0.9-1.0 ms per loop
   of the thesis (Appendix C, Figure C.1); written as Markdown and a PNG plot over time to ``--out``.

Reuses bench_stack.py's helpers (child processes, tables, the lockstep and realtime figures of gateway and
controller). Children are stopped by PID in ``finally`` blocks.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import bench_env  # first: sets sys.path and the BLAS threads before numpy loads
import msgspec
import numpy as np
from bench_stack import (
    NS,
    PERIOD_S,
    StateWatch,
    Table,
    child_env,
    free_port,
    lockstep_dgram,
    lockstep_inprocess,
    lockstep_zenoh,
    note,
    quiet_gc,
    realtime_composed,
    realtime_zenoh,
    stats_us,
    stop_pid,
)

REPO = bench_env.REPO

THESIS_LOOP_US = (900.0, 1000.0)
"""The thesis' controller loop per cycle (Appendix C, Figure C.1): why it ran FRI at 500 Hz."""
SPIRAL = {"overlay_id": "bench", "kind": "spiral", "radius_m": 0.01, "speed_m_s": 0.02, "ring_spacing_m": 0.002}


def _config(**sections) -> object:
    from common.config import StackConfig

    return msgspec.convert(sections, StackConfig)


# -- 1. lockstep composed, all four services -------------------------------------------------------------


def _composition(config, bus=None):
    from common.bus import LocalBus
    from services.composed import Composition

    return Composition(bus or LocalBus(), config)


def _start_spiral(composition) -> None:
    from common.codec import encode
    from common.messages import TrajectoryOverlay

    reply = composition.bus.get(composition.keys.trajectory_overlay, encode(msgspec.convert(SPIRAL, TrajectoryOverlay)))
    if not reply or not reply[0][2]:
        raise RuntimeError(f"the spiral was refused: {reply}")


def lockstep_all_four(steps: int, warm_steps: int) -> dict:
    from services.composed import run_lockstep

    composition = _composition(_config(gateway={"lockstep_participants": ["trajectory", "ft_estimator"]}))
    try:
        run_lockstep(composition.gateway, 200)
        _start_spiral(composition)
        run_lockstep(composition.gateway, 200 + warm_steps)
        seq0 = composition.gateway.sim.seq
        with quiet_gc():
            t0 = time.perf_counter_ns()
            run_lockstep(composition.gateway, 200 + warm_steps + steps)
            t1 = time.perf_counter_ns()
        done = composition.gateway.sim.seq - seq0
        moving = composition.trajectory.core.busy
    finally:
        composition.stop()
    rate = done / ((t1 - t0) * NS)
    return {"steps_per_s": rate, "sim_s_per_wall_s": rate * PERIOD_S, "steps": done, "spiral_running": moving}


# -- 2. impctl up, both layouts ----------------------------------------------------------------------------


class Up:
    """``impctl up`` in the foreground on free ports, its state and recordings in a temporary directory."""

    def __init__(self, workdir: Path, layout: str, mode: str) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.dir = workdir / f"up-{layout}-{mode}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.log = open(self.dir / "up.log", "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.impctl", "up", "--layout", layout, "--mode", mode, "--port", str(self.port),
             "--state-dir", str(self.dir / "state"), "--recordings", str(self.dir / "rec"), "--no-echo",
             # The split layout's realtime figure is asked for even where impctl up refuses it (fewer than 4 cores).
             *(["--force"] if layout == "split" and mode == "realtime" else [])],
            env=child_env(), cwd=REPO, stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.STDOUT)

    def wait_ready(self, timeout_s: float = 150.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if b"impctl up: ready" in (self.dir / "up.log").read_bytes():
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        raise RuntimeError(f"impctl up did not get ready: {(self.dir / 'up.log').read_text(errors='replace')[-800:]}")

    def impctl(self, *argv: str, outcome: bool = False) -> dict:
        """``impctl --json ARGV``'s last JSON line; ``outcome``: also when it exits non-zero with one (a goal that
        ended otherwise than done is a result, not a failure of the benchmark)."""
        result = subprocess.run([sys.executable, "-m", "services.impctl", "--endpoint", self.endpoint, "--json", *argv],
                                capture_output=True, text=True, env=child_env(), cwd=REPO, timeout=120)
        lines = result.stdout.strip().splitlines()
        if result.returncode != 0 and not (outcome and lines):
            raise RuntimeError(f"impctl {' '.join(argv)}: {(result.stderr.strip() or result.stdout.strip())[-400:]}")
        return json.loads(lines[-1])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                stop_pid(self.proc)
        self.log.close()


def up_lockstep(workdir: Path, layout: str, window_s: float) -> dict:
    """Simulated seconds per wall second of the README's ``impctl up`` while a spiral runs."""
    up = Up(workdir, layout, "lockstep")
    watch = None
    try:
        up.wait_ready()
        up.impctl("spiral", "--radius", "0.01", "--spacing", "0.002", "--id", "bench")
        watch = StateWatch(up.endpoint, "lab/iiwa/robot/state")
        watch.wait(lambda s: True, 30, [])
        time.sleep(1.0)
        t0, s0, _ = watch.snapshot()
        time.sleep(window_s)
        t1, s1, _ = watch.snapshot()
    finally:
        if watch is not None:
            watch.close()
        up.stop()
    rate = (s1.seq - s0.seq) / ((t1 - t0) * NS)
    return {"steps_per_s": rate, "sim_s_per_wall_s": rate * PERIOD_S, "window_s": (t1 - t0) * NS}


def up_realtime(workdir: Path, layout: str, window_s: float) -> dict:
    """``impctl up --mode realtime`` with every service and the recorder, a goal and a spiral: fresh cycles,
    watchdog holds, and whether the goal finished in its planned time."""
    from common.codec import decode
    from common.messages import Event

    up = Up(workdir, layout, "realtime")
    watch = None
    holds: list[Event] = []
    try:
        up.wait_ready()
        watch = StateWatch(up.endpoint, "lab/iiwa/robot/state")
        watch.bus.subscribe("lab/iiwa/events", lambda k, p: holds.append(decode(p, Event)))
        watch.wait(lambda s: True, 30, [])
        # At most 30 s for the commands to be applied: a layout that never gets them in time is a result.
        watch.wait(lambda s: s.cycles_fresh > 100, 30, [], required=False)
        time.sleep(0.5)
        t0, s0, _ = watch.snapshot()
        goal = up.impctl("goto", "0", "0.05", "0", "--relative", "--wait", "--id", "bench", outcome=True)
        up.impctl("spiral", "--radius", "0.01", "--spacing", "0.002", "--id", "bench")
        time.sleep(max(0.0, window_s - ((time.perf_counter_ns() - t0) * NS)))
        t1, s1, _ = watch.snapshot()
    finally:
        if watch is not None:
            watch.close()
        up.stop()
    fresh = s1.cycles_fresh - s0.cycles_fresh
    late = s1.cycles_late - s0.cycles_late
    missed = s1.cycles_missed - s0.cycles_missed
    total = max(1, fresh + late + missed)
    return {"fresh_share": fresh / total, "late": late, "missed": missed, "cycles": total,
            "steps_per_s": (s1.seq - s0.seq) / ((t1 - t0) * NS),
            "watchdog_holds": sum(1 for e in holds if e.code == "watchdog_hold"),
            "goal_s": goal.get("time_elapsed_s"), "goal_planned_s": goal.get("time_total_s"), "goal_state": goal.get("state")}


def _seconds(value: float | None) -> str:
    return "?" if value is None else f"{value:.3f} s"


# -- 3. compute per step of each service --------------------------------------------------------------------


def _timed(obj, name: str, samples: list) -> None:
    """Replace ``obj.name`` by a wrapper that appends (start ns, duration ns) of every call to ``samples``."""
    inner = getattr(obj, name)
    clock = time.perf_counter_ns

    def timed(*args, **kwargs):
        t = clock()
        out = inner(*args, **kwargs)
        samples.append((t, clock() - t))
        return out

    setattr(obj, name, timed)


def compute_per_step(steps: int, out: Path | None) -> dict:
    """A composed lockstep session with the recorder, a goal and a spiral; every core's step timed."""
    from common.codec import encode
    from common.messages import TrajectoryGoal
    from services.composed import Composition, run_lockstep
    from services.recorder.node import RecorderNode
    from services.recorder.taps import TappedLocalBus

    config = _config(gateway={"lockstep_participants": ["trajectory", "ft_estimator"]})
    tmp = Path(tempfile.mkdtemp(prefix="bench_layouts_"))
    bus = TappedLocalBus()
    recorder = RecorderNode(bus, config, directory=str(tmp), threaded=False)
    composition = Composition(bus, config)
    samples: dict[str, list] = {"gateway plant (SimRobot.step)": [], "controller (ImpedanceController.step)": [],
                                "trajectory (TrajectoryGenerator.step)": [], "FT estimator (FtEstimator.step)": [],
                                "recorder, per message (SessionRecorder.handle)": []}
    names = list(samples)
    _timed(composition.gateway.sim, "step", samples[names[0]])
    _timed(composition.controller.core, "step", samples[names[1]])
    _timed(composition.trajectory.core, "step", samples[names[2]])
    _timed(composition.ft_estimator.core, "step", samples[names[3]])
    _timed(recorder.core, "handle", samples[names[4]])
    recorder.start()
    try:
        run_lockstep(composition.gateway, 300)
        for values in samples.values():
            values.clear()  # warm-up (first calls, caches) out
        goal = {"goal_id": "bench", "frame": "relative_base", "pose": {"position_m": [0.0, 0.05, 0.0],
                                                                      "quat_wxyz": [1.0, 0.0, 0.0, 0.0]}}
        bus.get(composition.keys.trajectory_goal, encode(msgspec.convert(goal, TrajectoryGoal)))
        _start_spiral(composition)
        with quiet_gc():
            run_lockstep(composition.gateway, 300 + steps)
    finally:
        composition.stop()
        recorder.stop("stop")
        bus.close()
    figures = {name: stats_us([d for _, d in values]) for name, values in samples.items()}
    per_step = sum(f["median_us"] * (len(samples[n]) / max(1, len(samples[names[0]]))) for n, f in figures.items())
    result = {"services": figures, "sum_of_medians_per_step_us": per_step, "thesis_loop_us": THESIS_LOOP_US,
              "steps": steps}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        result["markdown"] = str(_write_markdown(out / "compute_per_step.md", result))
        result["plot"] = str(_write_plot(out / "compute_per_step.png", samples))
    return result


def _write_markdown(path: Path, r: dict) -> Path:
    lines = ["# Compute per step of each service", "",
             f"A composed lockstep session of {r['steps']} steps (1 kHz robot time) with a goal and a spiral running and "
             "the recorder on; each core's step timed with `time.perf_counter_ns` in the same run.", "",
             "| service | median [us] | p99 [us] | calls |", "|---|---:|---:|---:|"]
    for name, s in r["services"].items():
        lines.append(f"| {name} | {s['median_us']:.1f} | {s['p99_us']:.1f} | {s['n']} |")
    lo, hi = r["thesis_loop_us"]
    lines += ["", f"Sum of the medians per robot step (the recorder's per message times messages per step): "
              f"{r['sum_of_medians_per_step_us']:.0f} us; the thesis' controller loop: {lo:.0f}-{hi:.0f} us per cycle "
              "(Appendix C, Figure C.1), which is why it ran FRI at 500 Hz.", "",
              "![compute per step over time](compute_per_step.png)", ""]
    path.write_text("\n".join(lines))
    return path


def _write_plot(path: Path, samples: dict[str, list]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 5))
    start = min(values[0][0] for values in samples.values() if values)
    for name, values in samples.items():
        if values:
            t = (np.array([v[0] for v in values]) - start) * 1e-9
            ax.plot(t, np.array([v[1] for v in values]) * 1e-3, ".", markersize=1.5, label=name)
    ax.axhspan(*THESIS_LOOP_US, color="grey", alpha=0.3, label="thesis: controller loop 0.9-1.0 ms (Fig. C.1)")
    ax.set_yscale("log")
    ax.set_xlabel("wall time in the session [s]")
    ax.set_ylabel("compute per call [us]")
    ax.set_title("Compute per step of each service (composed lockstep, goal + spiral, recorder on)")
    ax.legend(loc="upper right", fontsize=8, markerscale=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# -- the report ----------------------------------------------------------------------------------------------


def _v(x: dict | None) -> str:
    return "failed" if not x else f"{x['steps_per_s']:8.0f} ({x['sim_s_per_wall_s']:5.2f})"


def _ratio(a: dict | None, b: dict | None) -> str:
    return "" if not a or not b else f"{a['steps_per_s'] / b['steps_per_s']:.2f}"


def _run(results: dict, name: str, func, *args):
    try:
        results[name] = func(*args)
    except Exception as exc:  # noqa: BLE001 - one failed figure must not lose the others
        results[name] = None
        results[f"{name}_error"] = f"{type(exc).__name__}: {exc}"
        print(f"  {name}: failed: {exc}", flush=True)
    return results[name]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench/bench_layouts.py", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs (noisier)")
    parser.add_argument("--out", metavar="DIR", default=str(REPO / "bench" / "out"),
                        help="where the per-service table (Markdown) and plot (PNG) go (default: %(default)s)")
    parser.add_argument("--json", metavar="OUT", help="also write the figures as JSON")
    parser.add_argument("--realtime-s", type=float, help="seconds of each impctl up --mode realtime run (aim: 60)")
    parser.add_argument("--skip-up", action="store_true", help="leave out the impctl up runs (section 2's first half)")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # the finally blocks stop the children it started
    quick = args.quick
    load = os.getloadavg()
    print(f"layouts benchmark: {os.cpu_count()} cores, load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, "
          f"Python {sys.version.split()[0]}", flush=True)
    workdir = Path(tempfile.mkdtemp(prefix="bench_layouts_"))
    r: dict = {}
    window = 2.0 if quick else 5.0

    _run(r, "all_four", lockstep_all_four, 1500 if quick else 5000, 300)
    _run(r, "inprocess", lockstep_inprocess, window, 300)
    _run(r, "zenoh", lockstep_zenoh, window, 300, workdir)
    from common.codec import encode
    from services.gateway.sim_core import SimRobot

    sim = SimRobot()
    state = encode(sim.state("lockstep"))
    command = b'{"seq":0,"stamp_ns":0,"source":"controller","tau_nm":[0.0,0.0,0.0,0.0,0.0,0.0,0.0]}'
    _run(r, "dgram", lockstep_dgram, window, 300, True, state, command)
    t = Table("1. Lockstep at 1 kHz  (steps/s; sim s per wall s, 1.00 = real time)", "steps/s (sim s/s)",
              "steps/s (sim s/s)")
    t.row("composed, all four services, spiral (aim >= 15x)", _v(r["all_four"]), "gateway + controller, one thread",
          _v(r["inprocess"]), _ratio(r["all_four"], r["inprocess"]))
    t.row("zenoh processes: router + gateway + controller", _v(r["zenoh"]), "raw dgram pair, same compute (aim >= 0.6x)",
          _v(r["dgram"]), _ratio(r["zenoh"], r["dgram"]))

    realtime_s = args.realtime_s or (10.0 if quick else 30.0)
    if not args.skip_up:
        for layout in ("composed", "split"):
            _run(r, f"up_lockstep_{layout}", up_lockstep, workdir, layout, window)
        for layout in ("composed", "split"):
            _run(r, f"up_realtime_{layout}", up_realtime, workdir, layout, realtime_s)
    _run(r, "realtime_composed", realtime_composed, window)
    _run(r, "realtime_split", realtime_zenoh, window, workdir)
    t = Table("2. impctl up end to end, and realtime 1 kHz", "composed", "split")
    if not args.skip_up:
        c, s = r.get("up_lockstep_composed"), r.get("up_lockstep_split")
        t.row("impctl up, lockstep, recorder on, spiral: sim s/s (aim >= 1.0)",
              f"{c['sim_s_per_wall_s']:.2f}" if c else "failed", "", f"{s['sim_s_per_wall_s']:.2f}" if s else "failed", "")
        for name in ("composed", "split"):
            x = r.get(f"up_realtime_{name}")
            if x:
                note(f"impctl up --mode realtime, {name}, {realtime_s:g} s, every service + recorder, goal + spiral: "
                     f"{x['fresh_share']:.2%} fresh (aim >= 99.9 %), {x['late']} late, {x['missed']} missed, "
                     f"{x['steps_per_s']:.0f} steps/s, watchdog holds {x['watchdog_holds']} (aim 0); goal 5 cm "
                     f"{x['goal_state']} in {_seconds(x['goal_s'])} (planned {_seconds(x['goal_planned_s'])})")
    rc, rs = r.get("realtime_composed"), r.get("realtime_split")
    if rc:
        note(f"realtime gateway + controller composed in one process: {rc['fresh'] / max(1, rc['cycles']):.2%} fresh, "
             f"{rc['steps_per_s']:.0f} steps/s (aim 100 %, 1000 steps/s)")
    if rs:
        note(f"realtime, controller in its own process: {rs['served_share']:.2%} served, "
             f"{rs['fresh'] / max(1, rs['cycles']):.2%} fresh, {rs['steps_per_s']:.0f} steps/s (aim >= 99 % served, "
             ">= 90 % fresh)")

    per = _run(r, "compute_per_step", compute_per_step, 1000 if quick else 4000, Path(args.out))
    if per:
        t = Table("3. Compute per step of each service (composed lockstep, goal + spiral, recorder on)",
                  "median / p99 us", "thesis loop")
        for name, s in per["services"].items():
            t.row(name, f"{s['median_us']:8.1f} / {s['p99_us']:8.1f}", "", "900-1000 us", "")
        note(f"sum of medians per step {per['sum_of_medians_per_step_us']:.0f} us; Markdown {per.get('markdown')}, "
             f"plot {per.get('plot')}")
    load = os.getloadavg()
    print(f"\nload at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (a busy machine makes every figure worse)")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
