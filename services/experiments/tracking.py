"""Tracking, Figures 5.1-5.4: a 20 cm move along y with the orientation kept, for stiffness x damping factor.

One session per (K, damping factor): the trajectory generator moves the reference 0.2 m along base y with the
default trapezoid; the position error (measured minus reference, eq. 2.25b) gives the peak during the move and
the stationary error after it. With joint friction on, the same scenario shows the real robot's stationary error.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from services.experiments import plots
from services.experiments.analysis import norms
from services.experiments.recording import SessionData
from services.experiments.scenario import Script, session_config
from services.experiments.spec import Check, Experiment, Options, Session, Summary

STIFFNESS_N_M = (100.0, 200.0, 250.0, 500.0, 1000.0)
DAMPING = (0.7, 0.85, 1.0)
MOVE_M = 0.2
GOAL_AT_S = 0.1
FINAL_WINDOW_S = 0.2


def gains(options: Options) -> list[tuple[float, float]]:
    if options.short:
        return [(250.0, 1.0), (1000.0, 1.0)]
    return [(k, z) for z in DAMPING for k in STIFFNESS_N_M]


def sessions(options: Options) -> list[Session]:
    duration_s = 3.0 if options.short else 3.4
    out = []
    for k, z in gains(options):
        config = session_config(
            gateway={"joint_friction": {"enabled": options.friction}},
            controller={"stiffness_translational_n_m": [k] * 3, "damping_factor_translational": [z] * 3,
                        "damping_factor_rotational": [z] * 3})
        script = Script().at(GOAL_AT_S, "trajectory/goal", goal_id=f"y20-K{k:g}-z{z:g}", frame="relative_base",
                             pose={"position_m": [0.0, MOVE_M, 0.0], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]})
        out.append(Session(f"K{k:g}-z{z:g}".replace(".", "p"), config, int(duration_s * 1000), script.build()))
    return out


def analyse(data: SessionData) -> dict[str, Any]:
    c = data.config.controller
    goal = data.inputs_on("trajectory/goal")[0]
    i0 = int(np.searchsorted(data.state["seq"], goal.seq))
    target = data.state["p"][i0] + np.asarray(goal.payload["pose"]["position_m"])
    t = data.t(data.status["seq"])
    error = data.status["pose_error"][:, :3]
    tail = data.t(data.state["seq"]) >= data.t(data.state["seq"][-1]) - FINAL_WINDOW_S
    final = data.state["p"][tail].mean(axis=0) - target
    done = [s.seq for s in data.trajectory if s.state == "done"]
    return {"stiffness_n_m": c.stiffness_translational_n_m[1], "damping_factor": c.damping_factor_translational[1],
            "friction": data.config.gateway.joint_friction.enabled,
            "peak_error_m": float(norms(error).max()), "peak_error_axis_m": np.abs(error).max(axis=0).tolist(),
            "final_error_m": float(np.linalg.norm(final)), "final_error_axis_m": final.tolist(),
            "done_s": float(data.t(done[0])) if done else None, "duration_s": float(t[-1])}


def summarise(datas: list[SessionData], ms: list[dict[str, Any]]) -> Summary:
    friction = any(m["friction"] for m in ms)
    rows = {(m["stiffness_n_m"], m["damping_factor"]): m for m in ms}
    checks: list[Check] = []
    worst_final = max(m["final_error_m"] for m in ms)
    if not friction:
        checks.append(Check("final error, all gains", f"{worst_final * 1e3:.3f} mm", "virtually none (Fig. 5.3b, DART)",
                            "< 1 mm", worst_final < 1e-3))
        for z in sorted({z for _, z in rows}):
            ks = sorted(k for k, zz in rows if zz == z)
            peaks = [rows[(k, z)]["peak_error_m"] for k in ks]
            if len(ks) > 1:
                checks.append(Check(f"peak error falls with K (damping {z:g})",
                                    ", ".join(f"{k:g}: {p * 1e3:.1f} mm" for k, p in zip(ks, peaks, strict=True)),
                                    "deviation decreases as stiffness increases (Fig. 5.1b)", "strictly decreasing",
                                    all(a > b for a, b in zip(peaks, peaks[1:], strict=False))))
        at250 = [m["peak_error_m"] for (k, _), m in rows.items() if k == 250.0]
        if at250:
            checks.append(Check("peak error at 250 N/m", f"{max(at250) * 1e2:.2f} cm", "not more than 2 cm (Fig. 5.1b)",
                                "< 2 cm", max(at250) < 0.02))
    else:
        low = [m["final_error_m"] for (k, _), m in rows.items() if k <= 200.0]
        if low:
            checks.append(Check("stationary error, K <= 200 N/m, joint friction on", f"{max(low) * 1e2:.2f} cm",
                                "about 2 cm below 200 N/m on the robot (Fig. 5.4)", "> 2 mm (friction shows)",
                                max(low) > 2e-3))
        z1 = [m["final_error_m"] for (k, z), m in rows.items() if k == 250.0 and z == 1.0]
        if z1:
            checks.append(Check("stationary error, 250 N/m, damping 1.0, friction on", f"{z1[0] * 1e3:.1f} mm",
                                "a noticeable stationary error (Fig. 5.2)", "reported", None))
    notes = []
    if friction:
        notes.append("Joint friction: the simulated joints carry Coulomb, viscous and stiction terms "
                     "(`[gateway.joint_friction]`, estimates sized to the thesis' real-robot observation, not an "
                     "identification). The spring force K e must exceed the breakaway torque mapped to the TCP before "
                     "the arm moves on, so the stationary error scales like 1/K: this is what the thesis attributes its "
                     "real-robot errors to. The damping factor changes the approach, not the friction band, so the "
                     "stationary error depends on it only through where in the band the arm stops.")
    table = ["| K [N/m] | damping | peak error [mm] | final error [mm] | done at [s] |", "|---|---|---|---|---|"]
    for (k, z), m in sorted(rows.items()):
        done = f"{m['done_s']:.2f}" if m["done_s"] is not None else "-"
        table.append(f"| {k:g} | {z:g} | {m['peak_error_m'] * 1e3:.2f} | {m['final_error_m'] * 1e3:.3f} | {done} |")
    notes.append("\n".join(table))
    metrics = {"worst_final_error_m": worst_final, "friction": friction,
               "table": [{k: m[k] for k in ("stiffness_n_m", "damping_factor", "peak_error_m", "final_error_m")} for m in ms]}
    return Summary(metrics, checks, notes)


def plot(datas: list[SessionData], ms: list[dict[str, Any]], outdir: Path) -> list[Path]:
    """Figure 5.1a/5.3a (y position and stiffness over the sessions run one after another, per damping factor) and
    Figure 5.1b (the per-axis position error, one panel per damping factor)."""
    dampings = sorted({m["damping_factor"] for m in ms})
    fig_a, ax_a = plots.figure(2 * len(dampings))
    fig_b, ax_b = plots.figure(len(dampings))
    for row, z in enumerate(dampings):
        offset = 0.0
        for data, m in sorted(((d, m) for d, m in zip(datas, ms, strict=True) if m["damping_factor"] == z),
                              key=lambda dm: dm[1]["stiffness_n_m"]):
            t = data.t(data.status["seq"]) + offset
            ts = data.t(data.state["seq"]) + offset
            ax_a[2 * row, 0].plot(ts, data.state["p"][:, 1], color="k", lw=0.9)
            ax_a[2 * row, 0].plot(t, data.status["p_ref"][:, 1], color="tab:orange", lw=0.9, ls="--")
            ax_a[2 * row + 1, 0].plot(t, data.status["stiffness"][:, 1], color="k", lw=0.9)
            e = data.status["pose_error"][:, :3]
            for i, colour in enumerate(plots.COLOURS):
                ax_b[row, 0].plot(t, e[:, i] * 1e3, color=colour, lw=0.9, label=plots.AXES[i] if offset == 0 else None)
            ax_b[row, 0].axvline(offset, color="0.7", lw=0.6)
            ax_b[row, 0].text(offset + 0.05, 0.0, f"{m['stiffness_n_m']:g} N/m", fontsize=7, va="bottom")
            offset = t[-1] + data.period_s
        ax_a[2 * row, 0].set_ylabel("y [m]")
        ax_a[2 * row, 0].set_title(f"damping factor {z:g}: TCP y (black) and reference (dashed)", fontsize=9)
        ax_a[2 * row + 1, 0].set_ylabel("K [N/m]")
        ax_b[row, 0].set_ylabel("error [mm]")
        ax_b[row, 0].set_title(f"damping factor {z:g}", fontsize=9)
        ax_b[row, 0].legend(loc="upper right", fontsize=7, ncol=3)
        ax_b[row, 0].grid(True, alpha=0.3)
    ax_a[-1, 0].set_xlabel("time [s]")
    ax_b[-1, 0].set_xlabel("time [s]")
    return [plots.save(fig_a, outdir / "position_and_stiffness.png"), plots.save(fig_b, outdir / "position_error.png")]


TRACKING = Experiment("tracking", "Tracking a 20 cm move for stiffness x damping", "Figures 5.1-5.4",
                      __doc__.split("\n\n", 1)[1].strip(), sessions, analyse, summarise, plot)


def _friction_sessions(options: Options) -> list[Session]:
    from dataclasses import replace

    return sessions(replace(options, friction=True))


TRACKING_FRICTION = Experiment("tracking_friction", "Tracking with joint friction on (future work 7.1)",
                               "Figures 5.2 and 5.4 (real robot), discussion 6.1",
                               "The tracking scenario with the simulated joints' Coulomb, viscous and stiction terms on "
                               "(`[gateway.joint_friction]`), beside the thesis' real-robot stationary errors.",
                               _friction_sessions, analyse, summarise, plot)
