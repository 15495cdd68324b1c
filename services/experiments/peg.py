"""Peg-in-hole with a spiral search, Figures 5.11/5.12: a 20 mm peg, a box with a 25 mm hole, seeded start offsets.

The peg (``common/models/iiwa14/peg_tool.xml``) starts 2 cm above the box (``scene_peg.xml``: top face at z = 0.25 m,
hole at (0.55, 0)), offset from the hole by a seeded random vector of up to 1 cm. Gains as in the thesis: 300 N/m
in x and y, close to zero (5 N/m) in z with a 5 N downward force, 100/100/5 N m/rad, zero nullspace stiffness. An
Archimedean spiral (rings 4 mm apart, out to 15 mm, 12 mm/s) searches while the peg presses on the box. Inserted:
the peg tip at least 15 mm below the box surface. Contact: the tip within 1 mm of the surface. The search runs at
two contact frictions of peg and box (0.3: ``peg``; 0.8: ``peg_rough``), and with joint friction on when asked.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from common.config import WORKING_POSE_RAD, ToolConfig
from services.experiments import plots
from services.experiments.recording import SessionData, at_seq
from services.experiments.scenario import Script, session_config, start_q, tcp_pose
from services.experiments.spec import Check, Experiment, Options, Session, Summary

HOLE_XY_M = (0.55, 0.0)
BOX_TOP_Z_M = 0.25
INSERTED_DEPTH_M = 0.015
CONTACT_TOLERANCE_M = 0.001
START_HEIGHT_M = 0.02
MAX_OFFSET_M = 0.01
PEG_TOOL = {"tcp_offset_m": [0.0, 0.0, 0.15], "mass_kg": 0.2}
SCENES = {"peg": 0.3, "peg_rough": 0.8}
SEEDS = 20
THESIS_CONTACT_S, THESIS_INSERTED_S = 2.0, 18.0
PRESS_N = 5.0
SPIRAL_RADIUS_M, RING_SPACING_M = 0.015, 0.004
THESIS_STIFFNESS_XY = 300.0
VARIANTS = (("peg", THESIS_STIFFNESS_XY), ("peg_rough", THESIS_STIFFNESS_XY), ("peg_rough", 1000.0))
"""(scene, x/y stiffness [N/m]): the thesis' gains at both frictions, and the rough box with the stiffness that
keeps the friction lag (mu F / K) under the spiral's ring spacing."""
SEARCH_FROM_S = 1.5
"""The spiral starts at 1 s; its first half second is the start-up."""


def _offsets(seed: int, count: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    radius = MAX_OFFSET_M * np.sqrt(rng.uniform(0.0, 1.0, count))  # uniform over the disc
    angle = rng.uniform(0.0, 2 * np.pi, count)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)


def sessions(options: Options) -> list[Session]:
    tool = ToolConfig(**PEG_TOOL)
    quat = tcp_pose(WORKING_POSE_RAD, tool)[1]
    duration = 12.0 if options.short else 20.0
    variants = VARIANTS[:1] if options.short else VARIANTS
    out = []
    for scene, stiffness_xy in variants:
        for i, (dx, dy) in enumerate(_offsets(options.seed, 1 if options.short else SEEDS)):
            start = [HOLE_XY_M[0] + dx, HOLE_XY_M[1] + dy, BOX_TOP_Z_M + START_HEIGHT_M]
            q0 = start_q(start, quat, tool)
            config = session_config(
                tool=PEG_TOOL,
                gateway={"scene": scene, "initial_q_rad": q0, "joint_friction": {"enabled": options.friction}},
                controller={"stiffness_translational_n_m": [stiffness_xy, stiffness_xy, 5.0],
                            "stiffness_rotational_nm_rad": [100.0, 100.0, 5.0], "stiffness_nullspace_nm_rad": 0.0})
            script = (Script()
                      .at(0.05, "controller/wrench", wrench=[0.0, 0.0, -PRESS_N, 0.0, 0.0, 0.0], frame="base")
                      .at(1.0, "trajectory/overlay", overlay_id="spiral", kind="spiral", radius_m=SPIRAL_RADIUS_M,
                          speed_m_s=0.012, ring_spacing_m=RING_SPACING_M, normal=[0.0, 0.0, 1.0], frame="base"))
            label = f"{_group(scene, stiffness_xy).replace('_', '-')}-s{options.seed}-{i:02d}"
            out.append(Session(label, config, int(duration * 1000), script.build()))
    return out


def _group(scene: str, stiffness_xy: float) -> str:
    """The name a variant's sessions are reported under: the scene, with the stiffness where not the thesis'."""
    return scene if stiffness_xy == THESIS_STIFFNESS_XY else f"{scene}_k{stiffness_xy:g}"


def analyse(data: SessionData) -> dict[str, Any]:
    ts = data.t(data.state["seq"])
    z = data.state["p"][:, 2]
    contact = np.flatnonzero(z <= BOX_TOP_Z_M + CONTACT_TOLERANCE_M)
    inserted = np.flatnonzero(z <= BOX_TOP_Z_M - INSERTED_DEPTH_M)
    xy0 = data.state["p"][0, :2]
    stiffness_xy = float(data.config.controller.stiffness_translational_n_m[0])
    return {"scene": data.config.gateway.scene, "group": _group(data.config.gateway.scene, stiffness_xy),
            "stiffness_xy_n_m": stiffness_xy, "friction_contact": SCENES.get(data.config.gateway.scene),
            "joint_friction": data.config.gateway.joint_friction.enabled,
            "start_offset_m": float(np.linalg.norm(xy0 - np.asarray(HOLE_XY_M))),
            **_search(data, ts, inserted[0] if len(inserted) else len(ts)),
            "contact_s": float(ts[contact[0]]) if len(contact) else None,
            "inserted_s": float(ts[inserted[0]]) if len(inserted) else None, "inserted": bool(len(inserted)),
            "depth_final_m": float(BOX_TOP_Z_M - z[-1])}


def _search(data: SessionData, ts: np.ndarray, end: int) -> dict[str, float | None]:
    """How the peg followed the spiral while it searched (from the overlay's start to insertion): its median xy
    distance from the reference (the lag contact friction holds it back by) and how far from its start it got."""
    window = np.flatnonzero((ts >= SEARCH_FROM_S) & (np.arange(len(ts)) < end))
    if not len(window) or not len(data.status["seq"]):
        return {"search_lag_m": None, "search_reach_m": None}
    seqs = data.state["seq"][window]
    p_ref = data.status["p_ref"][at_seq(data.status, seqs)]
    p = data.state["p"][window]
    return {"search_lag_m": float(np.median(np.linalg.norm(p[:, :2] - p_ref[:, :2], axis=1))),
            "search_reach_m": float(np.max(np.linalg.norm(p[:, :2] - p[0, :2], axis=1)))}


def summarise(datas: list[SessionData], ms: list[dict[str, Any]]) -> Summary:
    checks, metrics, notes = [], {}, []
    for group in sorted({m["group"] for m in ms}):
        rows = [m for m in ms if m["group"] == group]
        rate = sum(m["inserted"] for m in rows) / len(rows)
        ins = [m["inserted_s"] for m in rows if m["inserted"]]
        con = [m["contact_s"] for m in rows if m["contact_s"] is not None]
        friction, stiffness = rows[0]["friction_contact"], rows[0]["stiffness_xy_n_m"]
        lags = [m["search_lag_m"] for m in rows if m["search_lag_m"] is not None]
        reaches = [m["search_reach_m"] for m in rows if m["search_reach_m"] is not None]
        # Sliding on the box, the peg trails the reference by the spring stretch that overcomes friction; on the
        # spiral's outer ring (radius R) it then runs on an inner circle of radius sqrt(R^2 - lag^2).
        lag_m = friction * PRESS_N / stiffness if friction is not None else None
        outer_m = float(np.sqrt(max(SPIRAL_RADIUS_M ** 2 - lag_m ** 2, 0.0))) if lag_m is not None else None
        metrics[group] = {"success_rate": rate, "runs": len(rows), "friction_contact": friction,
                          "stiffness_xy_n_m": stiffness,
                          "contact_median_s": float(np.median(con)) if con else None,
                          "inserted_median_s": float(np.median(ins)) if ins else None,
                          "inserted_max_s": float(np.max(ins)) if ins else None,
                          "search_lag_median_m": float(np.median(lags)) if lags else None,
                          "search_reach_max_m": float(np.max(reaches)) if reaches else None,
                          "friction_lag_m": lag_m, "outer_ring_reach_m": outer_m}
        where = f"contact friction {friction:g}, {stiffness:g} N/m"
        thesis_gains = stiffness == THESIS_STIFFNESS_XY
        judged = friction == min(SCENES.values()) or not thesis_gains
        checks.append(Check(f"inserted, {where}", f"{rate * 100:.0f} % of {len(rows)}",
                            "inserted after sliding on the box (Fig. 5.11)" if thesis_gains else
                            "(not in the thesis: the remedy for a rough box)",
                            ">= 95 %" if judged else "reported", rate >= 0.95 if judged else None))
        if lags and lag_m is not None:
            checks.append(Check(f"lag behind the spiral (median) / furthest from the start, {where}",
                                f"{np.median(lags) * 1e3:.1f} mm / {np.max(reaches) * 1e3:.1f} mm",
                                f"friction lag mu F / K = {lag_m * 1e3:.1f} mm; outer ring reach "
                                f"sqrt(R^2 - lag^2) = {outer_m * 1e3:.1f} mm", "reported", None))
        if ins:
            checks.append(Check(f"time to contact / insertion (median, max), {where}",
                                f"{metrics[group]['contact_median_s']:.1f} s / {np.median(ins):.1f} s, {np.max(ins):.1f} s",
                                f"contact from about {THESIS_CONTACT_S:g} s, search until about {THESIS_INSERTED_S:g} s "
                                "(sim); about twice as long on the robot", "reported", None))
        if not judged and rate < 0.95:
            missed = sorted(m["start_offset_m"] * 1e3 for m in rows if not m["inserted"])
            notes.append(f"With the thesis' gains on the rough box ({where}) {rate * 100:.0f} % went in. Sliding, the "
                         f"peg trails the spiral by the spring stretch that overcomes friction, mu F / K = {lag_m * 1e3:.1f} mm "
                         f"({np.median(lags) * 1e3:.1f} mm measured, median over the search), so on the spiral's "
                         f"{SPIRAL_RADIUS_M * 1e3:g} mm outer ring it circles at about {outer_m * 1e3:.1f} mm "
                         f"(furthest measured {np.max(reaches) * 1e3:.1f} mm) and a hole further out is never crossed: the "
                         f"missed holes lay {', '.join(f'{v:.1f}' for v in missed)} mm from the start. A stiffer x/y "
                         "spring, which keeps the lag under the ring spacing, is the remedy (the next variant).")
    notes.append("The thesis' real peg search took about twice as long as its simulation and it blamed stiction and the "
                 "unknown contact friction; run with joint friction on (`impctl experiment run peg_in_hole_friction`) and "
                 "compare the medians above.")
    return Summary(metrics, checks, notes)


def plot(datas: list[SessionData], ms: list[dict[str, Any]], outdir: Path) -> list[Path]:
    """Figure 5.11: the xy path (start magenta, end cyan) and z over time, for the first session of each scene."""
    out = []
    for group in sorted({m["group"] for m in ms}):
        data, m = next((d, m) for d, m in zip(datas, ms, strict=True) if m["group"] == group)
        fig, ax = plots.figure(2, height=3.0)
        p = data.state["p"]
        ax[0, 0].plot(p[:, 0], p[:, 1], color="k", lw=0.8)
        ax[0, 0].plot(*p[0, :2], "o", color="magenta", label="start")
        ax[0, 0].plot(*p[-1, :2], "o", color="cyan", label="end")
        ax[0, 0].add_patch(plots.plt.Rectangle((HOLE_XY_M[0] - 0.0125, HOLE_XY_M[1] - 0.0125), 0.025, 0.025, fill=False,
                                               ls="--", color="tab:blue", label="hole (25 mm)"))
        ax[0, 0].add_patch(plots.plt.Rectangle((HOLE_XY_M[0] - 0.0025, HOLE_XY_M[1] - 0.0025), 0.005, 0.005, fill=False,
                                               ls=":", color="tab:green", label="where the peg's axis fits"))
        ax[0, 0].set_aspect("equal")
        ax[0, 0].set_xlabel("x [m]")
        ax[0, 0].set_ylabel("y [m]")
        ax[0, 0].legend(loc="upper right", fontsize=7)
        ax[1, 0].plot(data.t(data.state["seq"]), p[:, 2], color="k", lw=0.9)
        ax[1, 0].axhline(BOX_TOP_Z_M, color="tab:blue", ls="--", lw=0.7)
        ax[1, 0].set_xlabel("time [s]")
        ax[1, 0].set_ylabel("peg tip z [m]")
        for a in ax[:, 0]:
            a.grid(True, alpha=0.3)
        ax[0, 0].set_title(f"{m['scene']}: contact friction {m['friction_contact']:g}, {m['stiffness_xy_n_m']:g} N/m",
                           fontsize=9)
        out.append(plots.save(fig, outdir / f"{group}_path.png"))
    return out


PEG = Experiment("peg_in_hole", "Peg-in-hole with a spiral search", "Figures 5.11/5.12", " ".join(__doc__.split()),
                 sessions, analyse, summarise, plot)


def _friction_sessions(options: Options) -> list[Session]:
    from dataclasses import replace

    return sessions(replace(options, friction=True))


PEG_FRICTION = Experiment("peg_in_hole_friction", "Peg-in-hole with joint friction on (future work 7.1)",
                          "Figure 5.12 (real robot), discussion 6.1", "The peg-in-hole scenario with the joints' Coulomb, "
                          "viscous and stiction terms on, beside the thesis' real search (about twice as long).",
                          _friction_sessions, analyse, summarise, plot)
