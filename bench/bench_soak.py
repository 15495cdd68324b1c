#!/usr/bin/env python
"""Soak: the whole stack under ``impctl up`` for minutes, lockstep at full speed and realtime at 1 kHz.

    python bench/bench_soak.py [--minutes 10] [--mode lockstep|realtime|both] [--json OUT]

For each mode, every service and the recorder run for the given time while this script samples, every few
seconds, each process's resident memory (``VmRSS``) and open file descriptors from ``/proc``. It reports:

- gaps on every recorded key (the recorder's own summary; lockstep must have none anywhere),
- resident memory growth of each process after the warm-up (first fifth of the run, at least 10 s), which must
  stay under 10 %, and the change in open file descriptors over the same span, which must be none,
- the recording's size per minute, the steps per second (lockstep; beside real time), and in realtime the
  cycles the gateway counted fresh, late and missed (from the last robot state).

Figures on a busy machine are disturbed by the other load; the load average is printed at the start and end.
The test suite runs a 60 s version (tests/test_soak.py). Child processes are stopped by PID.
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

REPO = Path(__file__).resolve().parents[1]
for _path in (str(REPO), str(REPO / "bench")):
    if _path not in sys.path:
        sys.path.insert(0, _path)

RSS_GROWTH_LIMIT = 0.10
BACKLOG_KEPT_UP = 5000
"""Messages waiting in the recorder at most for it to count as keeping up: beyond, its memory holds the queue (it
never drops), which is load, not a leak; its growth is then reported, not judged."""


def _proc_sample(pid: int) -> tuple[int, int] | None:
    """(resident memory in kB, open file descriptors) of a live process, or None when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
        return rss, len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, StopIteration, ValueError):
        return None


def _growth(samples: list[tuple[float, int, int]], warm_s: float) -> dict:
    """Memory and fd change from just after the warm-up to the end (each end a median, see below)."""
    after = [s for s in samples if s[0] >= warm_s]
    if len(after) < 6:
        return {"rss_kb_start": None, "rss_kb_end": None, "rss_growth": None, "fds_start": None, "fds_end": None}

    def median(values: list[int]) -> int:
        return sorted(values)[len(values) // 2]

    # Each end is the median over a tenth of the samples (at least three): the recorder's size swings with its
    # queue between hand-backs of freed memory, and a growth figure must not depend on where in a swing it is read.
    n = max(3, len(after) // 10)
    rss0, rss1 = median([s[1] for s in after[:n]]), median([s[1] for s in after[-n:]])
    # Resident memory at each tenth of the run after the warm-up: a growth that levels off (a high-water mark of
    # queues and allocator pools) reads differently from one that keeps climbing (a leak).
    series = [after[min(len(after) - 1, i * (len(after) - 1) // 10)][1] for i in range(11)]
    return {"rss_kb_start": rss0, "rss_kb_end": rss1, "rss_growth": (rss1 - rss0) / rss0, "rss_kb_series": series,
            "rss_kb_peak": max(s[1] for s in after), "fds_start": median([s[2] for s in after[:3]]),
            "fds_end": median([s[2] for s in after[-3:]])}


def _outbox_dropped(files: list[Path]) -> int:
    """Puts the robot process dropped on a congested transport, as its ``bus_outbox_dropped`` events recorded them
    (each carries the running total as its ``seq``): the gaps a recording may have without a loss going unsaid."""
    from services.playback.source import open_recording

    total = 0
    for path in files:
        with open_recording(path) as recording:
            ids = [c.id for c in recording.channels.values() if c.relative_key == "events"]
            for _, message in recording.messages(ids):
                event = json.loads(message.data)
                if event.get("code") == "bus_outbox_dropped":
                    total = max(total, int(event["seq"]))
    return total


def soak(workdir: Path, mode: str, seconds: float, sample_s: float = 2.0) -> dict:
    from bench_faults import Launch, States, _open_bus
    from bench_stack import free_port

    port = free_port()
    launch = Launch(workdir, port, "--mode", mode)
    bus = None
    r: dict = {"mode": mode, "seconds": seconds}
    samples: dict[str, list[tuple[float, int, int]]] = {}
    try:
        ready = launch.wait_for("ready", timeout_s=180)
        pids = ready["pids"]
        bus, _ = _open_bus(f"tcp/127.0.0.1:{port}", 10)
        last_state: dict = {}
        bus.subscribe("lab/iiwa/robot/state", lambda k, p: last_state.update(raw=p))
        States(bus, "lab/iiwa/robot/state")  # keeps a subscriber like a person's status view would
        t0 = time.monotonic()
        seq0 = None
        while time.monotonic() - t0 < seconds:
            now = time.monotonic() - t0
            for name, pid in pids.items():
                sample = _proc_sample(pid)
                if sample is not None:
                    samples.setdefault(name, []).append((now, *sample))
            if seq0 is None and "raw" in last_state:
                seq0, t_seq0 = json.loads(last_state["raw"])["seq"], time.monotonic()
            time.sleep(sample_s)
        state = json.loads(last_state["raw"]) if "raw" in last_state else {}
        if seq0 is not None and state:
            r["steps_per_s"] = (state["seq"] - seq0) / (time.monotonic() - t_seq0)
        r["cycles"] = {k: state.get(f"cycles_{k}") for k in ("fresh", "late", "missed")}
        r["restarts"] = [e for e in launch.events if e.get("event") in ("service_exit", "service_restart")]
    finally:
        if bus is not None:
            bus.close()
        r["up_exit_code"] = launch.stop()
    warm_s = max(10.0, seconds / 5)
    r["processes"] = {name: _growth(s, warm_s) for name, s in samples.items()}
    files = sorted((workdir / "rec").glob("*.mcap"))
    r["files"] = [f.name for f in files]
    keys: dict[str, dict] = {}
    duration_s = 0.0
    size = 0
    for path in files:
        info = subprocess.run([sys.executable, "-m", "services.impctl", "--json", "info", str(path)], cwd=REPO,
                              capture_output=True, text=True, timeout=120)
        data = json.loads(info.stdout)
        duration_s += data["duration_s"] or 0.0
        size += data["size_bytes"]
        summary = (data.get("metadata") or {}).get("recorder_summary") or {}
        r["recorder_max_backlog"] = max(r.get("recorder_max_backlog", 0), int(summary.get("max_backlog", 0)))
        for k in data["keys"]:
            entry = keys.setdefault(k["key"], {"messages": 0, "gaps": 0, "missing": 0})
            entry["messages"] += k["messages"]
            entry["gaps"] += k["gaps"] or 0
            entry["missing"] += k["missing"] or 0
    r["keys"] = keys
    r["outbox_dropped"] = _outbox_dropped(files)
    r["recording_mb_per_min"] = size / 1e6 / (duration_s / 60.0) if duration_s else None
    r["recording_duration_s"] = duration_s
    return r


def print_report(r: dict) -> None:
    print(f"\n== {r['mode']}: {r['seconds']:g} s with every service and the recorder (impctl up)")
    if r["mode"] == "lockstep" and r.get("steps_per_s"):
        print(f"steps per second {r['steps_per_s']:.0f} (real time would be 1000)")
    if r["mode"] == "realtime":
        c = r["cycles"]
        total = sum(v or 0 for v in c.values())
        print(f"gateway cycles: fresh {c['fresh']}, late {c['late']}, missed {c['missed']}"
              + (f" ({100.0 * (c['missed'] or 0) / total:.1f} % missed)" if total else ""))
    print(f"recording {r['recording_mb_per_min']:.2f} MB per minute over {r['recording_duration_s']:.0f} s "
          f"({len(r['files'])} file(s)); the recorder's largest backlog {r.get('recorder_max_backlog')} messages; "
          f"restarts during the run: {len(r['restarts'])}; puts the robot process dropped on a congested transport "
          f"(its bus_outbox_dropped events): {r['outbox_dropped']}")
    print(f"{'key':28s} {'messages':>9s} {'gaps':>5s} {'missing':>8s}")
    for key, k in sorted(r["keys"].items()):
        print(f"{key:28s} {k['messages']:9d} {k['gaps']:5d} {k['missing']:8d}")
    print(f"{'process':14s} {'RSS start kB':>12s} {'end kB':>8s} {'growth':>7s} {'fds start':>9s} {'end':>4s}")
    for name, p in r["processes"].items():
        growth = f"{100 * p['rss_growth']:+.1f}%" if p["rss_growth"] is not None else "n/a"
        print(f"{name:14s} {p['rss_kb_start'] or 0:12d} {p['rss_kb_end'] or 0:8d} {growth:>7s} "
              f"{p['fds_start'] or 0:9d} {p['fds_end'] or 0:4d}")
    print("RSS [MB] at each tenth of the run after the warm-up:")
    for name, p in r["processes"].items():
        if p.get("rss_kb_series"):
            print(f"  {name:14s} " + " ".join(f"{kb / 1024:6.1f}" for kb in p["rss_kb_series"]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0, help="per mode (default: %(default)s)")
    parser.add_argument("--mode", choices=["lockstep", "realtime", "both"], default="both")
    parser.add_argument("--json", metavar="OUT", help="also write the figures as JSON")
    args = parser.parse_args(argv)
    print(f"bench_soak: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    results, failed = [], False
    for mode in (("lockstep", "realtime") if args.mode == "both" else (args.mode,)):
        with tempfile.TemporaryDirectory(prefix=f"soak-{mode}-") as tmp:
            r = soak(Path(tmp), mode, args.minutes * 60.0)
        print_report(r)
        bad = [n for n, p in r["processes"].items() if p["rss_growth"] is not None and p["rss_growth"] >= RSS_GROWTH_LIMIT
               and not (n == "recorder" and r.get("recorder_max_backlog", 0) > BACKLOG_KEPT_UP)]
        bad += [f"{n} fds" for n, p in r["processes"].items() if p["fds_end"] is not None and p["fds_end"] > p["fds_start"]]
        if mode == "lockstep":
            bad += [f"gaps on {k}" for k, v in r["keys"].items() if v["gaps"]]
        if bad:
            failed = True
            print("FAILED: " + ", ".join(bad))
        results.append(r)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    sys.exit(main())
