"""The thesis' compliance figure layout (Figures 5.6, 5.7, 5.8a): estimated forces (top left) and torques (bottom
left), position error (top right) and rotation error in Euler XYZ (bottom right), over time."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.experiments import plots
from services.experiments.analysis import rotation_error_euler_xyz
from services.experiments.recording import SessionData, at_seq


def compliance_figure(data: SessionData, path: Path, title: str, applied: bool = True) -> Path:
    fig, ax = plots.figure(2, 2, width=12.0, height=3.0)
    t_ft = data.t(data.ft["seq"])
    plots.xyz(ax[0, 0], t_ft, data.ft["wrench"][:, :3], "F est.", "N")
    plots.xyz(ax[1, 0], t_ft, data.ft["wrench"][:, 3:], "T est.", "N m")
    if applied and len(data.truth["seq"]):
        t_tr = data.t(data.truth["seq"])
        for i, colour in enumerate(plots.COLOURS):
            ax[0, 0].plot(t_tr, data.truth["applied"][:, i], color=colour, lw=0.6, ls=":")
            ax[1, 0].plot(t_tr, data.truth["applied"][:, 3 + i], color=colour, lw=0.6, ls=":")
    t = data.t(data.status["seq"])
    plots.xyz(ax[0, 1], t, data.status["pose_error"][:, :3], "pos. error", "m")
    rows = at_seq(data.state, data.status["seq"])
    euler = rotation_error_euler_xyz(data.state["quat"][rows], data.status["quat_ref"])
    plots.xyz(ax[1, 1], t, np.degrees(euler), "rot. error", "deg", names=("X", "Y", "Z"))
    for a in ax[1]:
        a.set_xlabel("time [s]")
    fig.suptitle(title + ("  (dotted: applied perturbation, ground truth)" if applied else ""), fontsize=10)
    return plots.save(fig, path)
