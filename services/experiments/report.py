"""An experiment's outputs: ``report.md``, ``metrics.json`` and the plots beside the recordings, and the index
``recordings/experiments/report.md`` with one summary table over the newest run of every experiment."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from services.experiments.spec import Check, Experiment, Summary


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def metrics_document(experiment: Experiment, files: list[Path], per_session: list[dict[str, Any]],
                     summary: Summary, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    return _jsonable({
        "experiment": experiment.name,
        "title": experiment.title,
        "figure": experiment.figure,
        "passed": all(c.passed is not False for c in summary.checks),
        "checks": [c.__dict__ for c in summary.checks],
        "metrics": summary.metrics,
        "sessions": [{"file": f.name, **m} for f, m in zip(files, per_session, strict=True)],
        **(extra or {}),
    })


def _table(checks: list[Check], link: str | None = None, name: str = "") -> list[str]:
    lines = []
    for c in checks:
        verdict = "n/a" if c.passed is None else ("pass" if c.passed else "**FAIL**")
        first = f"[{name}]({link}) | " if link else ""
        lines.append(f"| {first}{c.metric} | {c.ours} | {c.thesis} | {c.criterion} | {verdict} |")
    return lines


def write_report(experiment: Experiment, outdir: Path, files: list[Path], summary: Summary, plots: list[Path],
                 document: dict[str, Any], extra_lines: list[str] | None = None) -> Path:
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / "metrics.json").write_text(json.dumps(document, indent=2) + "\n")
    lines = [f"# {experiment.title}", "", f"Thesis: {experiment.figure}.", "", experiment.description, "",
             "| metric | ours | thesis | acceptance | result |", "|---|---|---|---|---|", *_table(summary.checks), ""]
    for note in summary.notes:
        lines += [note, ""]
    lines += [*(extra_lines or []), "## Plots", ""]
    lines += [f"![{p.stem}]({p.relative_to(outdir) if p.is_relative_to(outdir) else p})" for p in plots]
    lines += ["", "## Recordings", ""]
    lines += [f"- `{f.relative_to(outdir) if f.is_relative_to(outdir) else f}`" for f in files]
    more = " ..." if len(files) > 1 else ""
    lines += ["", f"Regenerate: `impctl experiment report {files[0] if files else 'FILE'}{more}`", ""]
    path = outdir / "report.md"
    path.write_text("\n".join(lines))
    return path


def write_index(root: Path) -> Path | None:
    """``root/report.md``: the newest run of each experiment under ``root/<name>/<stamp>/``, one table."""
    rows = []
    for name_dir in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        runs = sorted(p for p in name_dir.iterdir() if (p / "metrics.json").is_file())
        if not runs:
            continue
        newest = runs[-1]
        try:
            doc = json.loads((newest / "metrics.json").read_text())
        except ValueError:
            continue
        checks = [Check(**c) for c in doc.get("checks", [])]
        rows.append((doc.get("experiment", name_dir.name), doc.get("title", ""), newest, checks, doc.get("passed")))
    if not rows:
        return None
    lines = ["# Experiments: the thesis' chapter 5 and future work, reproduced", "",
             "Newest run of each experiment. Regenerate a row from its recordings with `impctl experiment report FILE...`.",
             "", "| experiment | result | run |", "|---|---|---|"]
    for name, title, run, _, passed in rows:
        lines.append(f"| [{name}]({run.relative_to(root)}/report.md): {title} | {'pass' if passed else '**FAIL**'} "
                     f"| {run.name} |")
    lines += ["", "## Summary", "", "| experiment | metric | ours | thesis | acceptance | result |",
              "|---|---|---|---|---|---|"]
    for name, _, run, checks, _ in rows:
        lines += _table(checks, f"{run.relative_to(root)}/report.md", name)
    path = root / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
