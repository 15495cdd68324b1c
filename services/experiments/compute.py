"""Computation time, Appendix C (Figure C.1): compute per loop over an experiment, beside the thesis' 0.9-1.0 ms.

The session is the tracking move at 500 N/m with a push during the hold. Two figures per step, both from the
recording: the controller's own law time (``controller/status`` ``tick_compute_us``, the thesis' "update loop":
kinematics, dynamics and the law), and the whole lockstep cycle of the composed session (gateway step, controller,
trajectory generator, FT estimator, scenario and recorder in one process), from the recorder's arrival times of
consecutive states. The other services publish no compute time of their own; the cycle time bounds their sum.
On a clock (``--mode realtime``, ``--robot fri-mock``) consecutive states are a period apart whatever the compute, so
the interval is reported as the clock's; through FRI the gateway's reply latency (kernel arrival of the robot's
datagram to the reply sent: the gateway and the controller in its reply path) is the compute figure instead.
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


def _replied(data: SessionData) -> np.ndarray:
    """The states an FRI gateway replied to (NaN: not FRI; 0: no reply for that state)."""
    latency_us = data.state["reply_latency_us"]
    return np.isfinite(latency_us) & (latency_us > 0)


def analyse(data: SessionData) -> dict[str, Any]:
    law_ms = data.status["compute_us"] * 1e-3
    cycle_ms = np.diff(data.state["log_time_s"]) * 1e3
    latency_us = data.state["reply_latency_us"][_replied(data)]
    return {"law_ms": _stats(law_ms), "cycle_ms": _stats(cycle_ms), "steps": int(len(law_ms)),
            "realtime_factor": float(data.period_s * len(cycle_ms) / max(np.sum(cycle_ms) * 1e-3, 1e-9)),
            "gateway_mode": data.config.gateway.mode,
            "reply_latency_ms": _stats(latency_us * 1e-3) if len(latency_us) else None}


def summarise(datas: list[SessionData], ms: list[dict[str, Any]]) -> Summary:
    m = ms[0]
    law, cycle = m["law_ms"], m["cycle_ms"]
    thesis = f"{THESIS_MS[0]}-{THESIS_MS[1]} ms per update loop, up to 1.25 ms (Fig. C.1)"
    lockstep = m.get("gateway_mode", "lockstep") == "lockstep"
    checks = [
        Check("controller law per step: median / p99", f"{law['median']:.3f} / {law['p99']:.3f} ms", thesis, "reported", None),
        Check("whole composed lockstep cycle: median / p99" if lockstep else
              "state-to-state interval on the robot's clock (its period, not compute): median / p99",
              f"{cycle['median']:.3f} / {cycle['p99']:.3f} ms", thesis if lockstep else "-", "reported", None),
    ]
    latency = m.get("reply_latency_ms")
    if latency is not None:
        checks.append(Check("FRI reply latency (datagram arrival to reply: gateway and controller): median / p99",
                            f"{latency['median']:.3f} / {latency['p99']:.3f} ms", thesis, "reported", None))
    checks.append(Check("every step timed", f"{m['steps']} steps", "-", "all > 0",
                        bool(law["median"] > 0 and cycle["median"] > 0)))
    if lockstep:
        notes = [f"Lockstep ran {m['realtime_factor']:.2f}x real time. The law's share of the cycle is "
                 f"{law['median'] / max(cycle['median'], 1e-9) * 100:.0f} % (medians); the rest is the simulation, the "
                 "other services and the recorder in the same process."]
    else:
        notes = ["On a clock consecutive states are a period apart whatever the compute takes, so the interval shows "
                 "the clock's regularity, not the cost of a loop" + (
                     "; the FRI reply latency is the time from the robot's datagram to the reply carrying the torque "
                     "computed from it." if latency is not None else ".")]
    notes.append("Measured on whatever machine ran the experiment and under its load; rerun on an idle machine before "
                 "comparing with the thesis' robot PC.")
    return Summary(m, checks, notes)


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    return np.convolve(x, np.ones(n) / n, mode="valid") if len(x) >= n else x


def plot(datas: list[SessionData], ms: list[dict[str, Any]], outdir: Path) -> list[Path]:
    """Figure C.1: compute per loop over time, raw (red) and a 20-sample moving average (black)."""
    data = datas[0]
    fig, ax = plots.figure(2, height=2.6)
    t = data.t(data.status["seq"])
    second = (data.t(data.state["seq"][1:]), np.diff(data.state["log_time_s"]) * 1e3,
              "composed cycle [ms]" if data.config.gateway.mode == "lockstep" else "state interval [ms]")
    if ms[0].get("reply_latency_ms") is not None:  # through FRI: the reply path's own time
        answered = _replied(data)
        second = (data.t(data.state["seq"][answered]), data.state["reply_latency_us"][answered] * 1e-3,
                  "FRI reply latency [ms]")
    series = [(t, data.status["compute_us"] * 1e-3, "controller law [ms]"), second]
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
