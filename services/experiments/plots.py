"""Figure helpers: matplotlib without a display, one style for every experiment's PNGs."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

AXES = ("x", "y", "z")
COLOURS = ("tab:red", "tab:green", "tab:blue")


def figure(rows: int, cols: int = 1, width: float = 8.0, height: float = 2.4, **kw):
    fig, axes = plt.subplots(rows, cols, figsize=(width, height * rows), squeeze=False, **kw)
    return fig, axes


def save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def xyz(ax, t, values, label: str, unit: str, scale: float = 1.0, names=AXES) -> None:
    """Three components over time, x red, y green, z blue (the thesis' colours)."""
    for i, (name, colour) in enumerate(zip(names, COLOURS, strict=True)):
        ax.plot(t, values[:, i] * scale, color=colour, lw=0.9, label=f"{label} {name}")
    ax.set_ylabel(f"{label} [{unit}]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=7, ncol=3)
