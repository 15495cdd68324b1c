"""Out of reach, Figure 5.10: a reference mostly beyond reach along x, for K = 300, 500 and 800 N/m.

The reference is ramped from the working pose 0.45 m along base x (to x = 1.0 m with the tool pointing down, about
20 cm past what the arm reaches in that orientation) by scripted reference updates, then held. The error clamp
is opened to 1 m so the spring force is K e. In the stationary phase (the last second) the report gives the error
along x, the force the FT estimator reads, the spring force the controller commands, and F/e beside the set K.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from common.config import WORKING_POSE_RAD
from common.robot_model import POSITION_LIMIT_RAD
from services.experiments import plots
from services.experiments.analysis import window
from services.experiments.recording import SessionData
from services.experiments.scenario import Script, session_config, tcp_pose
from services.experiments.spec import Check, Experiment, Options, Session, Summary

STIFFNESS_N_M = (300.0, 500.0, 800.0)
REACH_X_M = 0.45
THESIS_F_N, THESIS_E_M, THESIS_K = 95.0, 0.185, 500.0


def sessions(options: Options) -> list[Session]:
    p0, quat = tcp_pose(WORKING_POSE_RAD)
    ramp_s, hold_s = (2.0, 3.0) if options.short else (3.0, 5.0)
    out = []
    for k in (500.0,) if options.short else STIFFNESS_N_M:
        script = Script()
        n = int(ramp_s / 0.02)
        for i in range(1, n + 1):
            s = i / n
            s = s * s * (3.0 - 2.0 * s)  # smoothstep: no jump in the reference's speed at either end
            script.at(0.2 + i * 0.02, "controller/reference",
                      pose_base={"position_m": [p0[0] + s * REACH_X_M, p0[1], p0[2]], "quat_wxyz": quat})
        config = session_config(gateway={"scene": "empty"},
                                controller={"stiffness_translational_n_m": [k] * 3, "error_clamp_translational_m": 1.0})
        out.append(Session(f"K{k:g}", config, int((0.2 + ramp_s + hold_s) * 1000), script.build()))
    return out


def analyse(data: SessionData) -> dict[str, Any]:
    t = data.t(data.status["seq"])
    end = t[-1]
    steady = window(t, end - 1.0, end + 1.0)
    k = data.config.controller.stiffness_translational_n_m[0]
    error_x = float(-data.status["pose_error"][steady, 0].mean())  # reference minus measured
    ft_steady = window(data.t(data.ft["seq"]), end - 1.0, end + 1.0)
    # The estimator gives what the environment applies; the arm pulls the other way.
    force_est = float(-data.ft["wrench"][ft_steady, 0].mean())
    q = data.state["q"][window(data.t(data.state["seq"]), end - 1.0, end + 1.0)].mean(axis=0)
    sigma = float(data.ft["sigma_min"][ft_steady].mean())
    return {"stiffness_n_m": k, "error_x_m": error_x, "force_estimated_x_n": force_est,
            "force_spring_x_n": k * error_x, "stiffness_from_estimate_n_m": force_est / error_x if error_x else float("nan"),
            "q_stationary_rad": q.tolist(), "sigma_min": sigma,
            "joint_limit_margin_rad": float(np.min(POSITION_LIMIT_RAD - np.abs(q))),
            "reliable_share": float(np.mean(data.ft["reliable"][ft_steady])),
            "tcp_x_m": float(data.state["p"][-1, 0]), "finite": bool(np.isfinite(data.status["tau"]).all())}


def summarise(datas: list[SessionData], ms: list[dict[str, Any]]) -> Summary:
    checks = []
    for m in ms:
        checks.append(Check(f"K = {m['stiffness_n_m']:g} N/m: error x, estimated F x, F/e",
                            f"{m['error_x_m'] * 100:.1f} cm, {m['force_estimated_x_n']:.1f} N, "
                            f"{m['stiffness_from_estimate_n_m']:.0f} N/m",
                            f"{THESIS_E_M * 100:.1f} cm, {THESIS_F_N:.0f} N, {THESIS_F_N / THESIS_E_M:.0f} N/m at 500 N/m"
                            if m["stiffness_n_m"] == THESIS_K else "not tried (the thesis' open question)",
                            "stable, finite, error > 10 cm", m["finite"] and m["error_x_m"] > 0.1))
    elbow = ", ".join(f"{m['q_stationary_rad'][3]:.3f}" for m in ms)
    margin = min(m["joint_limit_margin_rad"] for m in ms)
    notes = ["The controller's spring pulls with K e (" + ", ".join(
        f"{m['force_spring_x_n']:.0f} N at {m['stiffness_n_m']:g} N/m" for m in ms) + f"). The arm ends stretched, elbow "
        f"straight (q4 = {elbow} rad), {'no joint at its limit' if margin > 0.05 else 'a joint at its limit'} (closest "
        f"{margin:.2f} rad). Along the stretched arm the Jacobian's transpose maps the pull to almost no joint torque: the "
        "structure carries it, the arm is in equilibrium, and nothing outside the robot pushes back. So the FT estimate, "
        "which sees only external joint torques, reads about zero, and flags itself unreliable (smallest singular value "
        f"{min(m['sigma_min'] for m in ms):.3f}, reliable in {max(m['reliable_share'] for m in ms) * 100:.0f} % of the "
        "stationary samples). F/e from the estimate is therefore not K in this simulation. The thesis' 95 N / 0.185 m = "
        "514 N/m came from the real robot's external-torque estimate, which also contains model and friction errors at a "
        "pose where they are amplified by the near-singular mapping; the simulation cannot say whether that agreement "
        "with K was more than a coincidence. The reference is also saturated to the workspace radius (1 m from the "
        "shoulder), which shortens the error from the 0.45 m asked."]
    return Summary({f"K{m['stiffness_n_m']:g}": {k: m[k] for k in ("error_x_m", "force_estimated_x_n", "force_spring_x_n",
                                                                    "stiffness_from_estimate_n_m")} for m in ms},
                   checks, notes)


def plot(datas: list[SessionData], ms: list[dict[str, Any]], outdir: Path) -> list[Path]:
    """Figure 5.10: TCP position and reference, translational error, estimated force, one column per stiffness."""
    fig, ax = plots.figure(3, len(datas), width=4.0 * len(datas), height=2.4)
    for col, (data, m) in enumerate(zip(datas, ms, strict=True)):
        t = data.t(data.status["seq"])
        plots.xyz(ax[0, col], data.t(data.state["seq"]), data.state["p"], "p", "m")
        ax[0, col].plot(t, data.status["p_ref"][:, 0], color="tab:red", ls="--", lw=0.8)
        plots.xyz(ax[1, col], t, -data.status["pose_error"][:, :3], "ref - p", "m")
        plots.xyz(ax[2, col], data.t(data.ft["seq"]), -data.ft["wrench"][:, :3], "F est. (arm)", "N")
        ax[0, col].set_title(f"K = {m['stiffness_n_m']:g} N/m", fontsize=9)
        ax[2, col].set_xlabel("time [s]")
    return [plots.save(fig, outdir / "out_of_reach.png")]


REACH = Experiment("out_of_reach", "A reference out of reach along x, at three stiffnesses", "Figure 5.10, discussion 6.1",
                   " ".join(__doc__.split()), sessions, analyse, summarise, plot)
