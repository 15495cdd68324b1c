"""Sliding, Figure 5.5: a commanded force into the table while the TCP slides along it.

The TCP starts just above the table (z = 0.205 m, the table top is z = 0.20 m) with 1000 N/m in x and y and 20 N/m
normal to the table, the reference on the table top so the spring adds almost nothing, and a commanded force
of 5, 8, 10 and 12.5 N downwards. The trajectory generator then moves the reference 10 cm along y at 5 cm/s. In
the cruise phase the estimated normal force, the commanded one and the simulated contact force are compared.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from services.experiments import plots
from services.experiments.analysis import rel_error, window
from services.experiments.recording import SessionData
from services.experiments.scenario import Script, session_config, start_q, tcp_pose
from services.experiments.spec import Check, Experiment, Options, Session, Summary

START_M = [0.55, -0.05, 0.205]
TABLE_Z_M = 0.20
FORCES_N = (5.0, 8.0, 10.0, 12.5)
SPEED_M_S, ACCEL_M_S2 = 0.05, 0.25
SETTLE_S = 0.3


def sessions(options: Options) -> list[Session]:
    q0 = start_q(START_M)
    quat = tcp_pose(q0)[1]
    distance = 0.06 if options.short else 0.10
    out = []
    for force in (FORCES_N[0], FORCES_N[-1]) if options.short else FORCES_N:
        config = session_config(gateway={"initial_q_rad": q0, "joint_friction": {"enabled": options.friction}},
                                controller={"stiffness_translational_n_m": [1000.0, 1000.0, 20.0],
                                            "reference_filter_s": 0.0})
        script = (Script()
                  .at(0.001, "controller/reference", pose_base={"position_m": [*START_M[:2], TABLE_Z_M], "quat_wxyz": quat})
                  .at(0.001, "controller/wrench", wrench=[0.0, 0.0, -force, 0.0, 0.0, 0.0], frame="base")
                  .at(0.8, "trajectory/goal", goal_id="slide", frame="relative_base", v_max_m_s=SPEED_M_S,
                      a_max_m_s2=ACCEL_M_S2, pose={"position_m": [0.0, distance, 0.0], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]}))
        duration = 0.8 + distance / SPEED_M_S + SPEED_M_S / ACCEL_M_S2 + 0.3
        out.append(Session(f"F{force:g}".replace(".", "p"), config, int(duration * 1000), script.build()))
    return out


def _cruise(data: SessionData) -> tuple[float, float]:
    goal = data.inputs_on("trajectory/goal")[0]
    v, a = goal.payload["v_max_m_s"], goal.payload["a_max_m_s2"]
    distance = abs(goal.payload["pose"]["position_m"][1])
    t_acc = v / a
    start = data.t(goal.seq)
    return start + t_acc + SETTLE_S, start + distance / v  # the deceleration starts at distance / v (trapezoid)


def analyse(data: SessionData) -> dict[str, Any]:
    commanded = -data.inputs_on("controller/wrench")[0].payload["wrench"][2]
    lo, hi = _cruise(data)
    ft = data.ft["wrench"][window(data.t(data.ft["seq"]), lo, hi)]
    contact = data.truth["contact"][window(data.t(data.truth["seq"]), lo, hi)]
    states = window(data.t(data.state["seq"]), lo, hi)
    y = data.state["p"][states, 1]
    speed = (y[-1] - y[0]) / (len(y) * data.period_s)
    estimated, simulated = float(ft[:, 2].mean()), float(contact[:, 2].mean())
    return {"force_commanded_n": commanded, "force_estimated_n": estimated, "force_contact_n": simulated,
            "estimate_vs_commanded": rel_error(estimated, commanded), "estimate_vs_contact": rel_error(estimated, simulated),
            "slide_speed_m_s": float(speed), "z_mean_m": float(data.state["p"][states, 2].mean()),
            "reliable": bool(np.all(data.ft["reliable"][window(data.t(data.ft["seq"]), lo, hi)] > 0.5))}


def summarise(datas: list[SessionData], ms: list[dict[str, Any]]) -> Summary:
    worst_c = max(m["estimate_vs_commanded"] for m in ms)
    worst_s = max(m["estimate_vs_contact"] for m in ms)
    speeds = [m["slide_speed_m_s"] for m in ms]
    checks = [
        Check("estimated vs commanded normal force", ", ".join(f"{m['force_commanded_n']:g} N: {m['force_estimated_n']:.2f} N"
                                                              for m in ms),
              "right direction, somewhat correct but offset magnitudes (Fig. 5.5)", "within 5 %", worst_c < 0.05),
        Check("estimated vs simulated contact force", f"{worst_s * 100:.2f} % (worst)", "no ground truth on the robot",
              "within 5 %", worst_s < 0.05),
        Check("it slides", ", ".join(f"{s * 100:.2f} cm/s" for s in speeds), "sliding motion on the table (Fig. 5.5)",
              "5 cm/s within 5 %", all(abs(s - SPEED_M_S) < 0.05 * SPEED_M_S for s in speeds)),
        Check("estimate flagged reliable while sliding", str(all(m["reliable"] for m in ms)), "-", "all reliable",
              all(m["reliable"] for m in ms)),
    ]
    return Summary({"worst_estimate_vs_commanded": worst_c, "worst_estimate_vs_contact": worst_s}, checks)


def plot(datas: list[SessionData], ms: list[dict[str, Any]], outdir: Path) -> list[Path]:
    """Figure 5.5: per force, the force the robot applies on the table along base z (commanded, estimated,
    simulated contact) on top and the TCP height below."""
    fig, ax = plots.figure(2, len(datas), width=3.2 * len(datas), height=2.6)
    for col, (data, m) in enumerate(zip(datas, ms, strict=True)):
        t_ft, t_tr, t_st = data.t(data.ft["seq"]), data.t(data.truth["seq"]), data.t(data.state["seq"])
        # The commanded wrench is what the robot applies; the estimate and the contact are what acts on the robot.
        ax[0, col].plot(t_st, data.status["wrench_commanded"][:, 2], color="k", lw=1.0, label="commanded")
        ax[0, col].plot(t_ft, -data.ft["wrench"][:, 2], color="tab:red", lw=0.8, label="estimated")
        n = 20  # the contact solver's force jitters from step to step while sliding: a 20 ms mean
        contact = np.convolve(-data.truth["contact"][:, 2], np.ones(n) / n, mode="same")
        ax[0, col].plot(t_tr, contact, color="tab:blue", lw=0.8, ls=":", label="contact (sim, 20 ms mean)")
        ax[0, col].set_title(f"{m['force_commanded_n']:g} N", fontsize=9)
        ax[1, col].plot(t_st, data.state["p"][:, 2] * 1e3, color="k", lw=0.9)
        ax[1, col].set_xlabel("time [s]")
        for a in ax[:, col]:
            a.grid(True, alpha=0.3)
    ax[0, 0].set_ylabel("F_z [N] (robot on table)")
    ax[1, 0].set_ylabel("z [mm]")
    ax[0, 0].legend(loc="upper right", fontsize=7)
    return [plots.save(fig, outdir / "sliding.png")]


SLIDING = Experiment("sliding", "Sliding on the table with a commanded force", "Figure 5.5", " ".join(__doc__.split()),
                     sessions, analyse, summarise, plot)
