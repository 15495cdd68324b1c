"""Delay and stability (future work 7.1): the largest stiffness whose 5 cm step response stays stable, against
a command delay of 0, 1, 2, 5 and 10 ms, for both damping designs.

The sim gateway delays every command by k control periods (``[gateway.command_delay]``). Each session steps the
reference 5 cm along x (no reference filter) at one stiffness and records 1.2 s. Stable means: every value finite
and bounded (error below 0.2 m), overshoot below 50 % of the step, and the oscillation decaying (over the last
0.3 s the error stays within 20 % of the step). The table gives the largest stable stiffness of the grid.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from common.config import WORKING_POSE_RAD
from services.experiments import plots
from services.experiments.recording import SessionData
from services.experiments.scenario import Script, session_config, tcp_pose
from services.experiments.spec import Check, Experiment, Options, Session, Summary

DELAYS_MS = (0, 1, 2, 5, 10)
DESIGNS = ("inertia", "unit_mass")
STIFFNESS_N_M = (250.0, 500.0, 1000.0, 2000.0, 3500.0, 5000.0)
STEP_M = 0.05
STEP_AT_S, DURATION_S = 0.1, 1.2


def sessions(options: Options) -> list[Session]:
    p0, quat = tcp_pose(WORKING_POSE_RAD)
    delays, designs, gains = (((0, 10), ("inertia",), (500.0, 5000.0)) if options.short
                              else (DELAYS_MS, DESIGNS, STIFFNESS_N_M))
    out = []
    for delay in delays:
        for design in designs:
            for k in gains:
                config = session_config(
                    gateway={"command_delay": {"steps": delay}},  # 1 kHz: one step is 1 ms
                    controller={"stiffness_translational_n_m": [k] * 3, "damping_design": design, "reference_filter_s": 0.0})
                script = Script().at(STEP_AT_S, "controller/reference",
                                     pose_base={"position_m": [p0[0] + STEP_M, p0[1], p0[2]], "quat_wxyz": quat})
                label = f"d{delay}-{'I' if design == 'inertia' else 'U'}-K{k:g}"
                out.append(Session(label, config, int(DURATION_S * 1000), script.build(), services=("trajectory",
                                                                                                     "ft_estimator")))
    return out


def analyse(data: SessionData) -> dict[str, Any]:
    ref = data.inputs_on("controller/reference", "scenario")[0]
    target = np.asarray(ref.payload["pose_base"]["position_m"])
    p = data.state["p"]
    ts = data.t(data.state["seq"])
    start = p[0]
    direction = (target - start) / np.linalg.norm(target - start)
    progress = (p - start) @ direction
    step = float(np.linalg.norm(target - start))
    error = np.linalg.norm(p - target, axis=1)
    finite = bool(np.isfinite(p).all() and np.isfinite(data.state["tau_commanded"]).all())
    overshoot = float(max(0.0, progress.max() - step) / step)
    tail = ts >= ts[-1] - 0.3
    tail_error = float(error[tail].max() / step)
    bounded = bool(finite and error.max() < 0.2)
    c = data.config
    return {"delay_ms": c.gateway.command_delay.steps * 1e3 / c.gateway.control_rate_hz,
            "damping_design": c.controller.damping_design, "stiffness_n_m": c.controller.stiffness_translational_n_m[0],
            "overshoot": overshoot, "tail_error_share": tail_error, "bounded": bounded,
            "stable": bool(bounded and overshoot < 0.5 and tail_error < 0.2)}


def _table(ms: list[dict[str, Any]]) -> dict[str, dict[str, float | None]]:
    out: dict[str, dict[str, float | None]] = {}
    for design in sorted({m["damping_design"] for m in ms}):
        out[design] = {}
        for delay in sorted({m["delay_ms"] for m in ms}):
            stable = [m["stiffness_n_m"] for m in ms if m["damping_design"] == design and m["delay_ms"] == delay
                      and m["stable"]]
            out[design][f"{delay:g}"] = max(stable) if stable else None
    return out


def summarise(datas: list[SessionData], ms: list[dict[str, Any]]) -> Summary:
    table = _table(ms)
    checks = []
    for design, row in table.items():
        values = [row[d] or 0.0 for d in sorted(row, key=float)]
        checks.append(Check(f"largest stable K ({design} damping), per delay [ms]",
                            ", ".join(f"{d}: {row[d]:g}" if row[d] else f"{d}: none" for d in sorted(row, key=float)),
                            "not measured (future work: how computation time affects stability)",
                            "does not grow with delay", all(a >= b for a, b in zip(values, values[1:], strict=False))))
    zero = [m for m in ms if m["delay_ms"] == 0 and m["stiffness_n_m"] <= 1000.0]
    checks.append(Check("no delay, K <= 1000 N/m", "stable" if all(m["stable"] for m in zero) else "unstable", "-",
                        "stable", all(m["stable"] for m in zero)))
    lines = ["| delay [ms] | " + " | ".join(f"{d} damping: largest stable K [N/m]" for d in table) + " |",
             "|---|" + "---|" * len(table)]
    for delay in sorted(next(iter(table.values())), key=float):
        lines.append(f"| {delay} | " + " | ".join(f"{table[d][delay]:g}" if table[d][delay] else "none (grid)"
                                                   for d in table) + " |")
    grid = sorted({m["stiffness_n_m"] for m in ms})
    notes = ["\n".join(lines), f"Stiffness grid: {', '.join(f'{k:g}' for k in grid)} N/m; the top of the grid is the "
             "controller's bound, so a value equal to it means stable at every stiffness tried."]
    return Summary({"largest_stable_stiffness_n_m": table}, checks, notes)


def plot(datas: list[SessionData], ms: list[dict[str, Any]], outdir: Path) -> list[Path]:
    table = _table(ms)
    fig, ax = plots.figure(1, 2, width=11.0, height=3.4)
    for design, row in table.items():
        delays = sorted(row, key=float)
        ax[0, 0].plot([float(d) for d in delays], [row[d] or 0.0 for d in delays], marker="o", label=design)
    ax[0, 0].set_xlabel("command delay [ms]")
    ax[0, 0].set_ylabel("largest stable K [N/m]")
    ax[0, 0].legend(loc="upper right", fontsize=8)
    ax[0, 0].grid(True, alpha=0.3)
    for data, m in zip(datas, ms, strict=True):
        if m["damping_design"] == "inertia":
            p = data.state["p"][:, 0] - data.state["p"][0, 0]
            ax[0, 1].plot(data.t(data.state["seq"]), p * 1e3, lw=0.7,
                          label=f"{m['delay_ms']:g} ms, {m['stiffness_n_m']:g} N/m{'' if m['stable'] else ' (unstable)'}")
    ax[0, 1].set_ylim(-20, 120)
    ax[0, 1].set_xlabel("time [s]")
    ax[0, 1].set_ylabel("x step response [mm] (inertia damping)")
    ax[0, 1].legend(loc="upper right", fontsize=5, ncol=2)
    ax[0, 1].grid(True, alpha=0.3)
    return [plots.save(fig, outdir / "delay_stability.png")]


DELAY = Experiment("delay", "Command delay against the largest stable stiffness", "future work 7.1 (computation time)",
                   " ".join(__doc__.split()), sessions, analyse, summarise, plot,
                   needs_lockstep="it finds the stable stiffness for exact delays of k steps added by the lockstep sim "
                                  "gateway; a running clock adds late and missed cycles of its own, so a stability "
                                  "boundary would be put on the wrong delay (run it with --mode lockstep --robot sim)",
                   speed_unjudged="the sessions beyond the stability boundary are meant to go unstable")
