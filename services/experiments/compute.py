"""Computation time, Appendix C (Figure C.1): compute per loop over an experiment, beside the thesis' 0.9-1.0 ms.

The session is the tracking move at 500 N/m with a push during the hold. Two figures per step, both from the
recording: the controller's own law time (``controller/status`` ``tick_compute_us``, the thesis' "update loop":
kinematics, dynamics and the law), and the whole lockstep cycle of the composed session (gateway step, controller,
trajectory generator, FT estimator, scenario and recorder in one process), from the recorder's arrival times of
consecutive states. The other services publish no compute time of their own; the cycle time bounds their sum.
Wall-clock figures depend on the machine and its load: they are reported beside the thesis', not accepted.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from services.experiments import plots
from services.experiments.recording import SessionData
from services.experiments.scenario import Script, session_config
from services.experiments.spec import Check, Experiment, Options, Session, Summary

THESIS_MS = (0.9, 1.0)
MOVING_AVERAGE = 20  # the thesis' window (Figure C.1)


def sessions(options: Options) -> list[Session]:
    duration = 2.0 if options.short else 6.0
    script = (Script()
              .at(0.1, "trajectory/goal", goal_id="y20", frame="relative_base",
                  pose={"position_m": [0.0, 0.2, 0.0], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]})
              .at(duration - 0.6, "sim/perturb", wrench=[5.0, 0.0, 0.0, 0.0, 0.0, 0.0], duration_s=0.3))
    return [Session("K500", session_config(), int(duration * 1000), script.build())]


def _stats(x: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)), "max": float(np.max(x)),
            "mean": float(np.mean(x))}


def analyse(data: SessionData) -> dict[str, Any]:
    law_ms = data.status["compute_us"] * 1e-3
    cycle_ms = np.diff(data.state["log_time_s"]) * 1e3
    return {"law_ms": _stats(law_ms), "cycle_ms": _stats(cycle_ms), "steps": int(len(law_ms)),
            "realtime_factor": float(data.period_s * len(cycle_ms) / max(np.sum(cycle_ms) * 1e-3, 1e-9))}


def summarise(datas: list[SessionData], ms: list[dict[str, Any]]) -> Summary:
    m = ms[0]
    law, cycle = m["law_ms"], m["cycle_ms"]
    thesis = f"{THESIS_MS[0]}-{THESIS_MS[1]} ms per update loop, up to 1.25 ms (Fig. C.1)"
    checks = [
        Check("controller law per step: median / p99", f"{law['median']:.3f} / {law['p99']:.3f} ms", thesis, "reported", None),
        Check("whole composed lockstep cycle: median / p99", f"{cycle['median']:.3f} / {cycle['p99']:.3f} ms", thesis,
              "reported", None),
        Check("every step timed", f"{m['steps']} steps", "-", "all > 0", bool(law["median"] > 0 and cycle["median"] > 0)),
    ]
    notes = [f"Lockstep ran {m['realtime_factor']:.2f}x real time. The law's share of the cycle is "
             f"{law['median'] / max(cycle['median'], 1e-9) * 100:.0f} % (medians); the rest is the simulation, the "
             "other services and the recorder in the same process. Measured on whatever machine ran the experiment and "
             "under its load; rerun on an idle machine before comparing with the thesis' robot PC."]
    return Summary(m, checks, notes)


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    return np.convolve(x, np.ones(n) / n, mode="valid") if len(x) >= n else x


def plot(datas: list[SessionData], ms: list[dict[str, Any]], outdir: Path) -> list[Path]:
    """Figure C.1: compute per loop over time, raw (red) and a 20-sample moving average (black)."""
    data = datas[0]
    fig, ax = plots.figure(2, height=2.6)
    t = data.t(data.status["seq"])
    series = [(t, data.status["compute_us"] * 1e-3, "controller law [ms]"),
              (data.t(data.state["seq"][1:]), np.diff(data.state["log_time_s"]) * 1e3, "composed cycle [ms]")]
    for row, (ts, x, label) in enumerate(series):
        ax[row, 0].plot(ts, x, color="tab:red", lw=0.5, label="raw")
        ax[row, 0].plot(ts[MOVING_AVERAGE - 1:], _moving_average(x, MOVING_AVERAGE), color="k", lw=0.9,
                        label=f"moving average of {MOVING_AVERAGE}")
        ax[row, 0].axhspan(*THESIS_MS, color="tab:blue", alpha=0.15, label="thesis 0.9-1.0 ms")
        ax[row, 0].set_ylabel(label)
        ax[row, 0].legend(loc="upper right", fontsize=7)
        ax[row, 0].grid(True, alpha=0.3)
    ax[1, 0].set_xlabel("robot time [s]")
    return [plots.save(fig, outdir / "computation_time.png")]


COMPUTE = Experiment("computation_time", "Computation time per loop", "Appendix C, Figure C.1", " ".join(__doc__.split()),
                     sessions, analyse, summarise, plot)
