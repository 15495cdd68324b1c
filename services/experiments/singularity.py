"""Into and out of a singularity, Figure 5.9: the elbow driven straight, held, and driven out by a trajectory goal.

A trajectory goal to the TCP pose of a configuration with the elbow straight (q4 = 0: the axes of joints 3 and 5
co-linear, a true singularity of the 6x7 Jacobian; with the thesis' joints 5 and 7 aligned a 7-joint arm keeps full
rank) and the nullspace stiffness with that configuration as its target drive the arm in. It stays there (16 s, 4 s
short), then the nullspace stiffness goes to zero and the translational stiffness is quadrupled, and a trajectory
goal takes the TCP 15 cm back and 15 cm down, out of it. Oscillation is measured as the joints' direction
reversals (by more than 1 mrad) and the TCP's peak-to-peak motion over the hold after its first second; the
simulation has no external force at all, so any spike in the estimate is the estimator's own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from common.robot_model import TORQUE_LIMIT_NM
from services.experiments import plots
from services.experiments.analysis import norms, window
from services.experiments.recording import SessionData
from services.experiments.scenario import Script, session_config, tcp_pose
from services.experiments.spec import Check, Experiment, Options, Session, Summary

Q_SINGULAR_RAD = [0.0, 0.8, 0.0, 0.0, 0.0, 1.0, 0.0]
OUT_M = [-0.15, 0.0, -0.15]
K_START_N_M = 500.0
SIGMA_SINGULAR = 0.03
"""Below this smallest singular value of the 6x7 Jacobian [m or rad per rad] the arm counts as singular."""
EXIT_SPEED_M_S = 0.02
"""The way out, slow: leaving a straight elbow takes joint speeds of about the TCP's divided by the smallest singular
value. At the trajectory generator's default 0.2 m/s the elbow snapped out at 4-9 times the joints' maximum (sim),
beyond what the controller's joint-speed braking can hold within the torque limits; at 0.02 m/s the fastest joint
reaches 0.51 of its maximum, under the FRI gateway's 0.8 guard."""
APPROACH_S = {"sim": 5.0, "fri-mock": 12.0}
"""From the way in to the hold. The last millimetres into a straight elbow are a creep: the Cartesian spring's joint
torque vanishes there (about 0.03 N m on joint 4 at 3 mm). Through fri-mock the robot's own joint damping in torque
mode (1 N m s/rad, deploy/robots/fri-mock.toml) turns that into about 0.03 rad/s, so sigma_min reached 0.035 after 5 s
and 0.03 only after 9 s (sim: under 0.03 within 5 s)."""
EXIT_S = 12.0
"""From the exit goal to the end of the session: its 0.21 m at EXIT_SPEED_M_S, and a second to settle."""


def sessions(options: Options) -> list[Session]:
    hold_s = 2.5 if options.short else 16.0
    p_sing, q_sing = tcp_pose(Q_SINGULAR_RAD)
    script = Script()
    script.at(0.5, "controller/config", stiffness_nullspace_nm_rad=20.0, nullspace_target_rad=Q_SINGULAR_RAD)
    script.at(0.5, "trajectory/goal", goal_id="in", v_max_m_s=0.1, pose={"position_m": p_sing, "quat_wxyz": q_sing})
    t_change = 0.5 + APPROACH_S.get(options.robot, APPROACH_S["sim"]) + hold_s
    script.at(t_change, "controller/config", stiffness_nullspace_nm_rad=0.0,
              stiffness_translational_n_m=[4 * K_START_N_M] * 3)
    # Out along a short straight line (back and down): valid on either side of the straight elbow, where the arm may
    # have crossed on its way in.
    script.at(t_change + 1.0, "trajectory/goal", goal_id="out", frame="relative_base", v_max_m_s=EXIT_SPEED_M_S,
              pose={"position_m": OUT_M, "quat_wxyz": [1.0, 0.0, 0.0, 0.0]})
    config = session_config(gateway={"scene": "empty"},
                            controller={"stiffness_translational_n_m": [K_START_N_M] * 3, "stiffness_nullspace_nm_rad": 0.0})
    return [Session("elbow-straight", config, int((t_change + 1.0 + EXIT_S) * 1000), script.build())]


def direction_reversals(x: np.ndarray, hysteresis: float = 1e-3) -> int:
    """How often ``x`` turns back by more than ``hysteresis``: 0 for a monotone creep, 2 per cycle of an oscillation."""
    x = np.asarray(x, dtype=float)
    reversals, direction = 0, 0
    extreme = x[0] if len(x) else 0.0
    for v in x:
        if direction == 0:
            if abs(v - extreme) > hysteresis:
                direction, extreme = (1 if v > extreme else -1), v
        elif direction * (v - extreme) > 0:
            extreme = v
        elif abs(v - extreme) > hysteresis:
            reversals, direction, extreme = reversals + 1, -direction, v
    return reversals


def analyse(data: SessionData) -> dict[str, Any]:
    t_ft = data.t(data.ft["seq"])
    singular = data.ft["sigma_min"] < SIGMA_SINGULAR
    change = next(i for i in data.inputs_on("controller/config") if (i.payload.get("stiffness_translational_n_m")))
    t_change = data.t(change.seq)
    idx = np.flatnonzero(singular & (t_ft < t_change))
    t_in = float(t_ft[idx[0]]) if len(idx) else float("nan")
    out_idx = np.flatnonzero(~singular & (t_ft > t_change))
    t_out = float(t_ft[out_idx[0]]) if len(out_idx) else float("nan")
    ts = data.t(data.state["seq"])
    hold = window(ts, t_in + 1.0, t_change) if len(idx) else np.zeros(len(ts), bool)
    reversals = max(direction_reversals(data.state["q"][hold, j]) for j in range(7)) if hold.any() else -1
    p = data.state["p"][hold]
    p2p = float(np.max(p.max(axis=0) - p.min(axis=0))) if hold.any() else float("nan")
    torque_ratio = float(np.max(np.abs(data.state["tau_commanded"]) / TORQUE_LIMIT_NM))
    finite = all(np.isfinite(a).all() for a in (data.state["q"], data.state["tau_commanded"], data.status["tau"],
                                                 data.ft["wrench"]))
    force = norms(data.ft["wrench"][:, :3])

    def spike(t0: float) -> float:
        w = window(t_ft, t0 - 0.5, t0 + 1.0)
        return float(force[w].max()) if w.any() else float("nan")

    truth = float(np.abs(np.r_[data.truth["applied"].ravel(), data.truth["contact"].ravel()]).max())
    return {"singular_from_s": t_in, "singular_until_s": t_out, "singular_s": float(np.sum(singular) * data.period_s),
            "sigma_min_in_singularity": float(data.ft["sigma_min"][singular].min()) if singular.any() else float("nan"),
            "q4_min_abs_rad": float(np.abs(data.state["q"][:, 3]).min()),
            "unreliable_share_while_singular": float(np.mean(data.ft["reliable"][singular] < 0.5)) if singular.any() else 0.0,
            "hold_joint_reversals_max": reversals, "hold_tcp_peak_to_peak_m": p2p, "torque_to_limit_max": torque_ratio,
            "finite": bool(finite), "estimate_peak_at_entry_n": spike(t_in), "estimate_peak_at_change_n": spike(t_change),
            "estimate_peak_at_exit_n": spike(t_out), "unreliable_share_at_exit": float(np.mean(
                data.ft["reliable"][window(t_ft, t_out - 0.5, t_out + 1.0)] < 0.5)) if np.isfinite(t_out) else float("nan"),
            "estimate_peak_in_hold_n": float(force[window(t_ft, t_in + 1.0, t_change)].max()) if len(idx) else float("nan"),
            "true_external_max": truth, "stiffness_change_s": t_change}


def summarise(datas: list[SessionData], ms: list[dict[str, Any]]) -> Summary:
    m = ms[0]
    held = m["singular_until_s"] - m["singular_from_s"]
    checks = [
        Check("time in the singular configuration", f"{held:.1f} s (sigma_min down to {m['sigma_min_in_singularity']:.4f})",
              "12.5 s to 28.5 s (Fig. 5.9)", "entered, held, left", bool(np.isfinite(held) and held > 1.0)),
        Check("oscillation while singular: direction reversals of any joint (> 1 mrad); TCP peak-to-peak",
              f"{m['hold_joint_reversals_max']}; {m['hold_tcp_peak_to_peak_m'] * 1e3:.2f} mm",
              "no hints of oscillations or instability", "<= 1 reversal and < 5 mm",
              0 <= m["hold_joint_reversals_max"] <= 1 and m["hold_tcp_peak_to_peak_m"] < 5e-3),
        Check("commanded torque / joint limit (max)", f"{m['torque_to_limit_max']:.2f}", "-", "<= 1",
              m["torque_to_limit_max"] <= 1.0 + 1e-9),
        Check("every value finite", str(m["finite"]), "-", "True", m["finite"]),
        Check("FT estimate flagged unreliable while singular", f"{m['unreliable_share_while_singular'] * 100:.0f} %",
              "-", ">= 95 %", m["unreliable_share_while_singular"] >= 0.95),
        Check("estimate peak at entry / stiffness change / exit", f"{m['estimate_peak_at_entry_n']:.2f} N / "
              f"{m['estimate_peak_at_change_n']:.2f} N / {m['estimate_peak_at_exit_n']:.1f} N (true external: "
              f"{m['true_external_max']:.1f} N; flagged unreliable around the exit: {m['unreliable_share_at_exit'] * 100:.0f} %)",
              "spikes at entry (12.5 s) and at the stiffness change (30 s)", "reported", None),
    ]
    notes = ["Spikes: the simulation applies no external force (ground truth "
             f"{m['true_external_max']:.1f} N throughout), so whatever the estimate shows is the estimator's. Near the "
             "singularity it maps small joint-torque residuals (the observer's lag while the arm accelerates) through a "
             "pseudo-inverse of a nearly rank-deficient Jacobian, which amplifies them along the lost direction; the "
             "damping of that pseudo-inverse bounds them, and the reliability flag marks them. That is the likely "
             "explanation of the thesis' spikes at entry and at the stiffness change too: both are moments when the arm "
             "accelerates while singular. Here the largest spike is at the exit "
             f"({m['estimate_peak_at_exit_n']:.0f} N with no external force), where the stiffer spring pulls the arm "
             "across the straight elbow and the commanded torque reaches "
             f"{m['torque_to_limit_max'] * 100:.0f} % of a joint's limit (clamped there)."]
    return Summary({k: m[k] for k in ("singular_s", "hold_joint_reversals_max", "hold_tcp_peak_to_peak_m",
                                      "torque_to_limit_max", "unreliable_share_while_singular",
                                      "estimate_peak_at_entry_n", "estimate_peak_at_change_n",
                                      "estimate_peak_at_exit_n")}, checks, notes)


def plot(datas: list[SessionData], ms: list[dict[str, Any]], outdir: Path) -> list[Path]:
    """Figure 5.9: estimated forces, torques, then nullspace and translational stiffness over time (shaded: singular)."""
    data, m = datas[0], ms[0]
    fig, ax = plots.figure(4, height=2.2)
    t_ft = data.t(data.ft["seq"])
    plots.xyz(ax[0, 0], t_ft, data.ft["wrench"][:, :3], "F est.", "N")
    plots.xyz(ax[1, 0], t_ft, data.ft["wrench"][:, 3:], "T est.", "N m")
    t = data.t(data.status["seq"])
    ax[2, 0].plot(t, data.status["stiffness_nullspace"], color="k", lw=0.9, label="nullspace [N m/rad]")
    ax[2, 0].plot(t, data.status["stiffness"][:, 0] / 100.0, color="tab:red", lw=0.9, label="translational / 100 [N/m]")
    ax[2, 0].legend(loc="upper right", fontsize=7)
    ax[3, 0].semilogy(t_ft, data.ft["sigma_min"], color="k", lw=0.9)
    ax[3, 0].set_ylabel("sigma_min of J")
    for a in ax[:, 0]:
        a.axvspan(m["singular_from_s"], m["singular_until_s"], color="0.85", zorder=0)
        a.grid(True, alpha=0.3)
    ax[3, 0].set_xlabel("time [s]")
    return [plots.save(fig, outdir / "singularity.png")]


SINGULARITY = Experiment("singularity", "Into and out of a singular configuration", "Figure 5.9, Figure E.5",
                         " ".join(__doc__.split()), sessions, analyse, summarise, plot)
