"""The PNGs of ``impctl plot``: a recording's motion, errors, forces, gains and joints, one figure per group.

Groups (each written to ``OUT-<group>.png``; a group whose keys the file lacks is left out):

- ``pose``: TCP position and roll/pitch/yaw (``robot/state``) against the controller's reference
  (``controller/status``), per axis;
- ``error``: the controller's pose error, translational [mm] and rotational [deg], with the norms;
- ``forces``: the commanded wrench (``controller/status``), the estimated external wrench (``ft/wrench``) and
  the simulated truth (``sim/truth``: applied perturbation plus contact), per axis;
- ``gains``: effective stiffness and damping, translational and rotational (plus the nullspace stiffness);
- ``joints``: joint positions against the position limits and measured/commanded torques against the torque
  limits;
- ``other``: keys chosen with ``--keys`` that no group above shows, every numeric field.

Every axis marks the recording's events (grey: info, orange: warning, red: error) at their robot time; the top
axis of each figure names them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.geometry import rpy_from_quat
from common.robot_model import POSITION_LIMIT_RAD, TORQUE_LIMIT_NM
from services.playback.plot import pyplot, save_figure
from services.playback.series import STATE_KEY, Series, check_window, load_series
from services.playback.source import Recording, RecordingError
from services.playback.tolerances import glob_match

MAX_POINTS = 4000
"""Samples per line at most (a figure ~1000 pixels wide shows no more); evenly strided."""
MAX_EVENT_LABELS = 25
AXES = ("x", "y", "z")
LEVEL_COLOURS = {"info": "0.55", "warning": "tab:orange", "error": "tab:red"}
HEADER_FIELDS = ("seq", "stamp_ns")

GROUP_KEYS: dict[str, tuple[str, ...]] = {
    "pose": (STATE_KEY, "controller/status"),
    "error": ("controller/status",),
    "forces": ("controller/status", "ft/wrench", "sim/truth"),
    "gains": ("controller/status",),
    "joints": (STATE_KEY,),
}
GROUPS = (*GROUP_KEYS, "other")
EVENTS_KEY = "events"


@dataclass
class PlotOptions:
    keys: list[str] | None = None
    """Relative key patterns (``*`` one chunk, ``**`` any): only lines from matching keys; None: all."""
    groups: list[str] | None = None
    start_s: float | None = None
    end_s: float | None = None
    dpi: int = 90


def output_paths(out: str | Path, groups: list[str]) -> dict[str, Path]:
    """``out.png`` -> ``{"pose": out-pose.png, ...}``."""
    out = Path(out)
    suffix = out.suffix or ".png"
    return {g: out.with_name(f"{out.stem if out.suffix else out.name}-{g}{suffix}") for g in groups}


def _stride(n: int) -> slice:
    return slice(None, None, max(1, -(-n // MAX_POINTS)))


def _line(ax, series: Series | None, values: np.ndarray | None, **style) -> bool:
    if series is None or values is None:
        return False
    pick = _stride(len(series))
    ax.plot(series.t_s[pick], values[pick], lw=1.0, **style)
    return True


class _Figures:
    """Builds each group's figure from the loaded series."""

    def __init__(self, series: dict[str, Series], events: Series | None) -> None:
        self.series = series
        self.events = events

    def get(self, key: str) -> Series | None:
        return self.series.get(key)

    # -- groups ---------------------------------------------------------------------------------

    def pose(self, plt):
        state, status = self.get(STATE_KEY), self.get("controller/status")
        fig, axes = plt.subplots(2, 3, figsize=(13, 6), sharex=True)
        for i, name in enumerate(AXES):
            ax = axes[0][i]
            _line(ax, state, state and state.numeric(f"pose_tool_base.position_m[{i}]"), label="TCP")
            _line(ax, status, status and status.numeric(f"reference_base.position_m[{i}]"), ls="--", label="reference")
            ax.set_title(f"position {name} [m]", fontsize=9)
        anchor = None  # both lines on the same branch of the angles
        for series, path, style in ((state, "pose_tool_base.quat_wxyz", {"label": "TCP"}),
                                    (status, "reference_base.quat_wxyz", {"ls": "--", "label": "reference"})):
            quat = series.vector(path, 4) if series is not None else None
            if quat is None:
                continue
            rpy = _rpy(quat, anchor)
            if anchor is None and len(rpy):
                anchor = rpy[0]
            for i, name in enumerate(("roll", "pitch", "yaw")):
                _line(axes[1][i], series, rpy[:, i], **style)
                axes[1][i].set_title(f"{name} [rad]", fontsize=9)
        return fig, axes

    def error(self, plt):
        status = self.get("controller/status")
        error = status.vector("pose_error", 6)
        fig, axes = plt.subplots(2, 1, figsize=(12, 6), sharex=True)
        for i, name in enumerate(AXES):
            _line(axes[0], status, error[:, i] * 1e3, label=name)
            _line(axes[1], status, np.degrees(error[:, 3 + i]), label=name)
        _line(axes[0], status, np.linalg.norm(error[:, :3], axis=1) * 1e3, color="black", label="|e|")
        _line(axes[1], status, np.degrees(np.linalg.norm(error[:, 3:], axis=1)), color="black", label="|e|")
        axes[0].set_title("pose error, translational [mm]", fontsize=9)
        axes[1].set_title("pose error, rotational [deg]", fontsize=9)
        return fig, axes

    def forces(self, plt):
        status, ft, truth = self.get("controller/status"), self.get("ft/wrench"), self.get("sim/truth")
        truth_wrench = None
        if truth is not None:
            applied, contact = truth.vector("wrench_applied_tool_base", 6), truth.vector("wrench_contact_tool_base", 6)
            if applied is not None and contact is not None:
                truth_wrench = applied + contact
        commanded = status.vector("wrench_commanded_base", 6) if status is not None else None
        estimated = ft.vector("wrench_tool_base", 6) if ft is not None else None
        fig, axes = plt.subplots(2, 3, figsize=(13, 6), sharex=True)
        for j in range(6):
            ax = axes[j // 3][j % 3]
            _line(ax, status, None if commanded is None else commanded[:, j], label="commanded (robot on environment)")
            _line(ax, ft, None if estimated is None else estimated[:, j], label="estimated (environment on tool)")
            _line(ax, truth, None if truth_wrench is None else truth_wrench[:, j], ls="--",
                  label="simulated truth (environment on tool)")
            unit = "N" if j < 3 else "N m"
            ax.set_title(f"{'force' if j < 3 else 'torque'} {AXES[j % 3]} [{unit}], base frame", fontsize=9)
        return fig, axes

    def gains(self, plt):
        status = self.get("controller/status")
        k, d = status.vector("stiffness_effective", 6), status.vector("damping_effective", 6)
        fig, axes = plt.subplots(2, 2, figsize=(12, 6), sharex=True)
        for i, name in enumerate(AXES):
            _line(axes[0][0], status, k[:, i], label=name)
            _line(axes[0][1], status, k[:, 3 + i], label=name)
            _line(axes[1][0], status, d[:, i], label=name)
            _line(axes[1][1], status, d[:, 3 + i], label=name)
        _line(axes[0][1], status, status.numeric("stiffness_nullspace_effective"), ls=":", color="black", label="nullspace")
        for ax, title in zip(axes.flat, ("stiffness, translational [N/m]", "stiffness, rotational [N m/rad]",
                                         "damping, translational [N s/m]", "damping, rotational [N m s/rad]"), strict=True):
            ax.set_title(f"effective {title}", fontsize=9)
        return fig, axes

    def joints(self, plt):
        state = self.get(STATE_KEY)
        q = state.vector("q_rad", 7)
        tau_measured, tau_commanded = state.vector("tau_measured_nm", 7), state.vector("tau_commanded_nm", 7)
        fig, axes = plt.subplots(7, 2, figsize=(12, 13), sharex=True)
        for j in range(7):
            left, right = axes[j]
            _line(left, state, q[:, j], label="q")
            for sign in (-1, 1):
                left.axhline(sign * POSITION_LIMIT_RAD[j], color="tab:red", lw=0.8, ls=":")
                right.axhline(sign * TORQUE_LIMIT_NM[j], color="tab:red", lw=0.8, ls=":")
            _line(right, state, None if tau_measured is None else tau_measured[:, j], label="measured")
            _line(right, state, None if tau_commanded is None else tau_commanded[:, j], ls="--", label="commanded")
            left.set_title(f"joint {j + 1} position [rad] (limit +-{POSITION_LIMIT_RAD[j]:.3f})", fontsize=9)
            right.set_title(f"joint {j + 1} torque [N m] (limit +-{TORQUE_LIMIT_NM[j]:g})", fontsize=9)
        return fig, axes

    def other(self, plt, keys: list[str]):
        fig, axes = plt.subplots(len(keys), 1, figsize=(12, 3 * len(keys)), sharex=True, squeeze=False)
        for ax, key in zip(axes[:, 0], keys, strict=True):
            series = self.series[key]
            fields = [p for p in series.columns.numeric if p not in HEADER_FIELDS and series.numeric(p) is not None]
            for path in fields[:12]:
                _line(ax, series, series.numeric(path), label=path)
            more = f" (first 12 of {len(fields)} numeric fields)" if len(fields) > 12 else ""
            ax.set_title(f"{key}{more}", fontsize=9)
        return fig, axes

    # -- common ---------------------------------------------------------------------------------

    def mark_events(self, axes) -> int:
        """Vertical lines at every event on every axis; the first axis names them. Returns how many."""
        events = self.events
        if events is None or not len(events):
            return 0
        levels = events.columns.exact.get("level")
        codes = events.columns.exact.get("code")
        flat = list(np.ravel(axes))
        for i, t in enumerate(events.t_s):
            colour = LEVEL_COLOURS.get(levels[i] if levels is not None else "", "0.55")
            for ax in flat:
                ax.axvline(t, color=colour, lw=0.7, alpha=0.7)
            if i < MAX_EVENT_LABELS and codes is not None:
                flat[0].annotate(str(codes[i]), (t, 1.0), xycoords=("data", "axes fraction"), rotation=90, fontsize=6,
                                 va="top", ha="right", color=colour)
        return len(events)


def _rpy(quat_wxyz: np.ndarray, anchor: np.ndarray | None = None) -> np.ndarray:
    """Roll/pitch/yaw of each row, unwrapped so that a turn through +-pi draws as a line, and shifted by whole
    turns to start within half a turn of ``anchor`` (the other line's first angles)."""
    rpy = np.array([rpy_from_quat(q) if np.all(np.isfinite(q)) else [np.nan] * 3 for q in quat_wxyz]).reshape(-1, 3)
    if not len(rpy) or not np.all(np.isfinite(rpy)):
        return rpy
    rpy = np.unwrap(rpy, axis=0)
    if anchor is not None:
        rpy -= 2 * np.pi * np.round((rpy[0] - anchor) / (2 * np.pi))
    return rpy


def _selected(pattern_list: list[str] | None, key: str) -> bool:
    return pattern_list is None or any(glob_match(p, key) for p in pattern_list)


def write_session_plots(recording: Recording, out: str | Path, options: PlotOptions | None = None) -> dict[str, Path]:
    """Write one PNG per group that has data; returns ``{group: path}`` (RecordingError when nothing to draw)."""
    o = options or PlotOptions()
    check_window(o.start_s, o.end_s)
    unknown = [g for g in (o.groups or []) if g not in GROUPS]
    if unknown:
        raise RecordingError(f"unknown plot group {', '.join(unknown)}; groups: {', '.join(GROUPS)}")
    in_file = recording.keys()
    if o.keys is not None:
        matched = [k for k in in_file if _selected(o.keys, k)]
        if not matched:
            raise RecordingError(f"{recording.path}: no key matches --keys {' '.join(o.keys)}; keys: {', '.join(in_file)}")
    grouped = sorted({k for keys in GROUP_KEYS.values() for k in keys})
    wanted = [k for k in grouped if _selected(o.keys, k)]
    others = [] if o.keys is None else [k for k in in_file if _selected(o.keys, k) and k not in grouped and k != EVENTS_KEY]
    series = load_series(recording, [*wanted, *others, EVENTS_KEY], o.start_s, o.end_s)
    events = series.pop(EVENTS_KEY, None)
    shown = {**GROUP_KEYS, "other": tuple(others)}  # a group is drawn when the window holds any of its keys
    groups = [g for g in (o.groups or GROUPS) if any(k in series for k in shown[g])]
    if not groups:
        window = "" if o.start_s is None and o.end_s is None else (
            f" in the window {o.start_s or 0:g}..{'end' if o.end_s is None else f'{o.end_s:g}'} s of robot time")
        raise RecordingError(f"{recording.path}: nothing to plot{window} (keys: {', '.join(in_file) or 'none'})")
    paths = output_paths(out, groups)
    figures = _Figures(series, events)
    plt = pyplot()
    build: dict[str, Callable] = {"pose": figures.pose, "error": figures.error, "forces": figures.forces,
                                  "gains": figures.gains, "joints": figures.joints}
    for group in groups:
        fig, axes = build[group](plt) if group != "other" else figures.other(plt, [k for k in others if k in series])
        figures.mark_events(axes)
        for ax in np.ravel(axes):
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, loc="best")
            ax.grid(True, lw=0.3)
        for ax in np.atleast_2d(axes)[-1]:
            ax.set_xlabel("robot time [s]")
        fig.suptitle(f"{Path(recording.path).name}: {group}", fontsize=10)
        fig.tight_layout()
        save_figure(plt, fig, paths[group], o.dpi)
    return paths
