"""The PNG of ``impctl diff --plot``: the worst fields of A and B over seq, and their difference.

One row per field: left, both recordings' values over the aligned seqs; right, ``|a - b|`` on a log axis
with the tolerance as a dashed line and the first divergent seq marked.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from services.playback.diff import DiffOptions, _sides, align_by_seq, align_by_time
from services.playback.flatten import flatten
from services.playback.source import RecordingError
from services.playback.tolerances import glob_match

MAX_POINTS = 4000


def _series(side_a, side_b, key: str, path: str, options: DiffOptions, max_points: int = MAX_POINTS):
    """Aligned seqs and both values of one field, at most ``max_points`` pairs evenly spread (a picture
    ~1000 pixels wide shows no more) plus every first divergence kept exactly."""
    ta, tb = side_a.tables[key], side_b.tables[key]
    by_time = any(glob_match(p, key) for p in options.align_time)
    aligned = align_by_time(ta, tb, options.time_bound_s) if by_time else align_by_seq(ta, tb)
    ia, ib = aligned["ia"], aligned["ib"]
    if len(ia) > max_points:
        pick = np.unique(np.linspace(0, len(ia) - 1, max_points).astype(np.int64))
        ia, ib = ia[pick], ib[pick]
    ca = flatten([ta.payloads[i] for i in ia.tolist()])
    cb = flatten([tb.payloads[j] for j in ib.tolist()])
    av = ca.numeric[path] if path in ca.numeric else np.full(len(ia), np.nan)
    bv = cb.numeric[path] if path in cb.numeric else np.full(len(ib), np.nan)
    return ta.seq[ia], av, bv


def pyplot():
    """matplotlib's pyplot on the Agg backend: files only, no display needed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(plt, fig, out: Path, dpi: int = 90) -> None:
    """Write ``fig`` to ``out`` and close it; a path that cannot be written is a ``RecordingError``."""
    try:
        fig.savefig(out, dpi=dpi)
    except OSError as exc:
        raise RecordingError(f"{out}: cannot write the plot: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


def write_plot(report: dict[str, Any], out: str | Path, options: DiffOptions, rows: int = 4, sides=None) -> Path:
    """Plot up to ``rows`` of the report's worst numeric fields; ``sides`` reuses already loaded files."""
    plt = pyplot()
    out = Path(out)
    numeric = [w for w in report["worst"] if w["kind"] == "numeric"][:rows]
    if sides is None and numeric:
        sides = _sides(report["a"]["file"], report["b"]["file"], DiffOptions(
            tolerances=options.tolerances, keys=sorted({w["key"] for w in numeric}), align_time=options.align_time,
            time_bound_s=options.time_bound_s, prefix_a=report["a"]["prefix"], prefix_b=report["b"]["prefix"]))
    fig, axes = plt.subplots(max(1, len(numeric)), 2, figsize=(12, 2.6 * max(1, len(numeric))), squeeze=False)
    if not numeric:
        axes[0][0].axis("off")
        axes[0][1].axis("off")
        axes[0][0].text(0.02, 0.5, "no numeric field differs:\n" + ("within tolerance" if report["equal"] else
                        "; ".join(report["reasons"])), fontsize=12, va="center")
    for row, w in enumerate(numeric):
        seq, av, bv = _series(*sides, w["key"], w["field"], options)
        left, right = axes[row]
        left.plot(seq, av, lw=1.0, label="A")
        left.plot(seq, bv, lw=1.0, ls="--", label="B")
        left.set_title(f"{w['key']}.{w['field']}", fontsize=9)
        left.set_xlabel("seq")
        left.legend(fontsize=8, loc="best")
        with np.errstate(invalid="ignore"):
            d = np.abs(av - bv)
        positive = np.where(d > 0, d, np.nan)
        if np.any(np.isfinite(positive)):
            right.semilogy(seq, positive, lw=1.0, color="tab:red")
        else:
            right.plot(seq, np.zeros_like(seq, dtype=float), lw=1.0, color="tab:red")
        entry = report["keys"][w["key"]]["fields"][w["field"]]
        if entry.get("abs_tol"):
            right.axhline(entry["abs_tol"], ls=":", color="grey", lw=1.0, label="abs tolerance")
        if w["first_divergent_seq"] is not None:
            right.axvline(w["first_divergent_seq"], color="black", lw=0.8, ls="--",
                          label=f"first divergent seq {w['first_divergent_seq']}")
            right.legend(fontsize=8, loc="best")
        right.set_title(f"|A - B|  max {w['max_abs']:.3g} at seq {w['at_seq']}", fontsize=9)
        right.set_xlabel("seq")
    fig.suptitle(f"A {Path(report['a']['file']).name}   vs   B {Path(report['b']['file']).name}", fontsize=10)
    fig.tight_layout()
    save_figure(plt, fig, out)
    return out
