"""Translational and rotational compliance, Figures 5.6 and 5.7: scripted pushes at the TCP stand in for the hand.

Translational (5.6): 20 N/m, 200 N m/rad; forces along x, y, z and a diagonal, each held until the arm settles,
then a 4 s shake at 2.5 Hz along x. The position gives way by centimetres while the rotation hardly moves.
Rotational (5.7): 2000 N/m, 2 N m/rad; torques about x, y and z. The orientation gives way by more than 20
degrees while the position stays within millimetres. In the steady part of every hold (the last 40 %) the
estimated wrench is compared with the applied one (ground truth of the simulation).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from services.experiments.analysis import norms, rotation_angle, window
from services.experiments.compliance_plot import compliance_figure
from services.experiments.recording import SessionData, at_seq
from services.experiments.scenario import Script, session_config
from services.experiments.spec import Check, Experiment, Options, Session, Summary

STEADY_SHARE = 0.4


RAMP_S, RAMP_STEPS = 0.5, 10


def ramped_push(script: Script, t: float, wrench: list[float], hold_s: float, body: str = "tcp",
                point_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> float:
    """A push as a hand gives it: up in ``RAMP_S`` (a staircase), held ``hold_s``, down again; returns its end [s].
    Only the held part lasts 1 s or more, which is how the analysis finds the steady phases."""
    dt = RAMP_S / RAMP_STEPS
    for i in range(RAMP_STEPS):
        script.at(t + i * dt, "sim/perturb", wrench=[(i + 0.5) / RAMP_STEPS * w for w in wrench], body=body,
                  point_m=list(point_m), frame="base", duration_s=dt)
    t += RAMP_S
    script.at(t, "sim/perturb", wrench=wrench, body=body, point_m=list(point_m), frame="base", duration_s=hold_s)
    t += hold_s
    for i in range(RAMP_STEPS):
        script.at(t + i * dt, "sim/perturb", wrench=[(RAMP_STEPS - i - 0.5) / RAMP_STEPS * w for w in wrench],
                  body=body, point_m=list(point_m), frame="base", duration_s=dt)
    return t + RAMP_S


def _pushes(script: Script, t0: float, wrenches: list[list[float]], hold_s: float, rest_s: float) -> float:
    t = t0
    for w in wrenches:
        t = ramped_push(script, t, w, hold_s) + rest_s
    return t


def translational_sessions(options: Options) -> list[Session]:
    hold, rest = (1.5, 0.5) if options.short else (4.0, 2.0)
    forces = [[1.2, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.8, 0.8, 0.0]]
    if options.short:
        forces = forces[:1]
    script = Script()
    t = _pushes(script, 0.5, [[*f, 0.0, 0.0, 0.0] for f in forces], hold, rest)
    shake_s, frequency_hz = (1.2 if options.short else 4.0), 2.5
    half = 0.5 / frequency_hz
    for i in range(int(shake_s / half)):
        script.at(t + i * half, "sim/perturb", wrench=[1.5 if i % 2 == 0 else -1.5, 0, 0, 0, 0, 0], body="tcp",
                  frame="base", duration_s=half)
    t += shake_s + rest
    config = session_config(controller={"stiffness_translational_n_m": [20.0] * 3,
                                        "stiffness_rotational_nm_rad": [200.0] * 3})
    return [Session("K20-R200", config, int(t * 1000), script.build())]


FRI_MOCK_HOLD_FACTOR = 2.0
"""Through fri-mock each torque is held twice as long: the robot's own joint damping in torque mode (1 N m s/rad,
deploy/robots/fri-mock.toml) beside the 2 N m/rad spring makes the rotation settle with a time constant of about 2 s,
and a 3 s hold reached 20.0 deg of the 25.8 deg the spring gives way to 0.9 N m (sim, without it: within 3 s)."""


def rotational_sessions(options: Options) -> list[Session]:
    hold, rest = (3.0, 1.0) if options.short else (4.0, 2.0)
    if options.robot == "fri-mock":
        hold *= FRI_MOCK_HOLD_FACTOR
    torques = [[0.9, 0.0, 0.0], [0.0, 0.9, 0.0], [0.0, 0.0, 0.9]]
    if options.short:
        torques = torques[:1]
    script = Script()
    t = _pushes(script, 0.5, [[0.0, 0.0, 0.0, *m] for m in torques], hold, rest)
    config = session_config(controller={"stiffness_translational_n_m": [2000.0] * 3,
                                        "stiffness_rotational_nm_rad": [2.0] * 3, "damping_design": "unit_mass"})
    return [Session("K2000-R2", config, int(t * 1000), script.build())]


def analyse(data: SessionData) -> dict[str, Any]:
    t = data.t(data.status["seq"])
    rows = at_seq(data.state, data.status["seq"])
    angle = rotation_angle(data.state["quat"][rows], data.status["quat_ref"])
    position = norms(data.status["pose_error"][:, :3])
    t_ft, t_tr = data.t(data.ft["seq"]), data.t(data.truth["seq"])
    holds = []
    for p in data.inputs_on("sim/perturb"):
        duration = float(p.payload.get("duration_s") or 0.0)
        if duration < 1.0:
            continue  # the shake: no steady phase
        start = data.t(p.seq) + data.period_s
        lo, hi = start + (1 - STEADY_SHARE) * duration, start + duration - 0.01
        estimate = data.ft["wrench"][window(t_ft, lo, hi)].mean(axis=0)
        applied = data.truth["applied"][window(t_tr, lo, hi)].mean(axis=0)
        force = np.linalg.norm(applied[:3]) > 0
        part = slice(0, 3) if force else slice(3, 6)
        holds.append({"start_s": start, "applied": applied.tolist(), "estimated": estimate.tolist(),
                      "relative_error": float(np.linalg.norm(estimate[part] - applied[part]) / np.linalg.norm(applied[part])),
                      "deviation_m": float(position[window(t, lo, hi)].mean()),
                      "deviation_deg": float(np.degrees(angle[window(t, lo, hi)].mean()))})
    return {"stiffness_translational_n_m": data.config.controller.stiffness_translational_n_m[0],
            "stiffness_rotational_nm_rad": data.config.controller.stiffness_rotational_nm_rad[0],
            "max_position_error_m": float(position.max()), "max_rotation_error_deg": float(np.degrees(angle.max())),
            "holds": holds, "worst_estimate_error": max((h["relative_error"] for h in holds), default=float("nan")),
            "finite": bool(np.isfinite(data.status["tau"]).all())}


def translational_summary(datas: list[SessionData], ms: list[dict[str, Any]]) -> Summary:
    m = ms[0]
    checks = [
        Check("max position deviation", f"{m['max_position_error_m'] * 1e2:.1f} cm",
              "moved freely, error increases noticeably (Fig. 5.6)", "> 2 cm", m["max_position_error_m"] > 0.02),
        Check("max rotation error", f"{m['max_rotation_error_deg']:.2f} deg", "relatively small (Fig. 5.6)", "< 2 deg",
              m["max_rotation_error_deg"] < 2.0),
        Check("estimated vs applied force, steady phases", f"{m['worst_estimate_error'] * 100:.2f} % (worst)",
              "forces estimated by the FT observer (Fig. 5.6)", "within 5 %", m["worst_estimate_error"] < 0.05),
    ]
    return Summary({k: m[k] for k in ("max_position_error_m", "max_rotation_error_deg", "worst_estimate_error")}, checks)


def rotational_summary(datas: list[SessionData], ms: list[dict[str, Any]]) -> Summary:
    m = ms[0]
    checks = [
        Check("max rotation deviation", f"{m['max_rotation_error_deg']:.1f} deg",
              "orientation deviates through little effort (Fig. 5.7)", "> 20 deg", m["max_rotation_error_deg"] > 20.0),
        Check("max position error", f"{m['max_position_error_m'] * 1e3:.2f} mm", "relatively small (Fig. 5.7)", "< 2 mm",
              m["max_position_error_m"] < 2e-3),
        Check("estimated vs applied torque, steady phases", f"{m['worst_estimate_error'] * 100:.2f} % (worst)",
              "torques estimated by the FT observer (Fig. 5.7)", "within 5 %", m["worst_estimate_error"] < 0.05),
    ]
    notes = ["Damping uses the thesis' design (`damping_design = \"unit_mass\"`, D = 2 zeta sqrt(K), diagonal). With the "
             "stack's default inertia-shaped damping the same pushes moved the TCP by about 5 mm: that damping matrix is "
             "full, so the fast rotation a 2 N m/rad spring allows is damped partly by forces at the TCP."]
    return Summary({k: m[k] for k in ("max_position_error_m", "max_rotation_error_deg", "worst_estimate_error")}, checks,
                   notes)


def _plot(name: str, title: str):
    def plot(datas: list[SessionData], ms: list[dict[str, Any]], outdir: Path) -> list[Path]:
        return [compliance_figure(d, outdir / f"{name}.png", title) for d in datas]
    return plot


TRANSLATIONAL = Experiment("translational_compliance", "Translational compliance: pushes and a shake at the TCP",
                           "Figure 5.6", __doc__.split("\n\n")[1], translational_sessions, analyse,
                           translational_summary, _plot("translational_compliance", "Translational compliance, 20 N/m"))
ROTATIONAL = Experiment("rotational_compliance", "Rotational compliance: torques about each axis", "Figure 5.7",
                        __doc__.split("\n\n")[1], rotational_sessions, analyse, rotational_summary,
                        _plot("rotational_compliance", "Rotational compliance, 2 N m/rad"))
