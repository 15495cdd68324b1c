"""Running an experiment: record its sessions, compute the report from the files, repeat for ``--runs``.

Layout: ``<root>/<name>/<UTC start>/`` holds the recordings (``run<k>/`` subfolders with ``runs > 1``),
``report.md``, ``metrics.json`` and the PNGs; ``<root>/report.md`` indexes the newest run of every experiment.
"""

from __future__ import annotations

import hashlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.experiments.recording import SessionData, load_session
from services.experiments.report import metrics_document, write_index, write_report
from services.experiments.spec import Experiment, ExperimentError, Options, Summary

Progress = Callable[[int, int, str], None]


def command_digest(data: SessionData) -> str:
    """SHA-256 over the session's ``robot/command`` payloads in order: equal digests mean identical commands."""
    h = hashlib.sha256()
    for payload in data.commands:
        h.update(len(payload).to_bytes(4, "little"))
        h.update(payload)
    return h.hexdigest()


@dataclass
class Outcome:
    directory: Path
    files: list[Path]
    document: dict[str, Any]
    report: Path


def progress_bar(stream=sys.stderr, width: int = 30) -> Progress:
    """A one-line progress bar on ``stream`` (redrawn in place on a terminal, one line per step otherwise)."""
    start = time.monotonic()
    tty = stream.isatty()

    def show(done: int, total: int, what: str) -> None:
        filled = int(width * done / max(total, 1))
        line = f"[{'#' * filled}{'.' * (width - filled)}] {done}/{total} {time.monotonic() - start:6.1f} s  {what}"
        stream.write(("\r" + line.ljust(100)) if tty else line + "\n")
        if tty and done == total:
            stream.write("\n")
        stream.flush()

    return show


def analyse_files(experiment: Experiment, datas: list[SessionData]) -> tuple[list[dict[str, Any]], Summary]:
    per_session = [{"session_id": d.session_id, "label": d.label, "digest": command_digest(d), **experiment.analyse(d)}
                   for d in datas]
    return per_session, experiment.summarise(datas, per_session)


def report_files(experiment: Experiment, files: list[Path], outdir: Path,
                 extra: dict[str, Any] | None = None, extra_lines: list[str] | None = None) -> Outcome:
    """Compute the report from recordings alone and write it (with plots and metrics) into ``outdir``."""
    datas = [load_session(f) for f in files]
    per_session, summary = analyse_files(experiment, datas)
    outdir.mkdir(parents=True, exist_ok=True)
    plots = experiment.plot(datas, per_session, outdir)
    document = metrics_document(experiment, files, per_session, summary, extra)
    report = write_report(experiment, outdir, files, summary, plots, document, extra_lines)
    return Outcome(outdir, files, document, report)


def _spread(documents: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean and standard deviation of every numeric summary metric over runs."""
    out: dict[str, dict[str, float]] = {}
    for name in documents[0]["metrics"]:
        values = [d["metrics"].get(name) for d in documents]
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
            out[name] = {"mean": float(np.mean(values)), "std": float(np.std(values))}
    return out


def run_experiment(experiment: Experiment, root: Path, options: Options | None = None, *, runs: int = 1,
                   mode: str = "lockstep", robot: str = "sim", progress: Progress | None = None) -> Outcome:
    """Record every session of ``experiment`` ``runs`` times under ``root/<name>/<UTC start>/`` and report."""
    from services.experiments.session import record

    if runs < 1:
        raise ExperimentError(f"--runs {runs}: must be at least 1")
    if mode != "lockstep" or robot != "sim":
        raise ExperimentError(f"--mode {mode} --robot {robot}: only the composed lockstep simulation is available "
                              "here (--mode lockstep --robot sim); the recorded script runs on processes with "
                              "`python -m services.scenario --script FILE`")
    options = options or Options()
    sessions = experiment.sessions(options)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    outdir = root / experiment.name / stamp
    suffix = 1
    while outdir.exists():
        suffix += 1
        outdir = root / experiment.name / f"{stamp}-{suffix}"
    outdir.mkdir(parents=True)
    total, done = len(sessions) * runs, 0
    run_files: list[list[Path]] = []
    for k in range(1, runs + 1):
        directory = outdir / f"run{k}" if runs > 1 else outdir
        directory.mkdir(exist_ok=True)
        files = []
        for session in sessions:
            if progress:
                progress(done, total, f"{experiment.name} {session.label}" + (f" run {k}" if runs > 1 else ""))
            files.append(record(session, directory, f"{experiment.name}--{session.label}"))
            done += 1
        run_files.append(files)
    if progress:
        progress(total, total, f"{experiment.name} done")
    if runs == 1:
        outcome = report_files(experiment, run_files[0], outdir)
    else:
        documents = [report_files(experiment, files, outdir / f"run{k}").document for k, files in enumerate(run_files, 1)]
        digests = [[s["digest"] for s in d["sessions"]] for d in documents]
        identical = all(d == digests[0] for d in digests)
        extra = {"runs": runs, "mode": mode, "commands_identical": identical, "digests": digests,
                 "spread": _spread(documents)}
        lines = ["## Repeatability", "",
                 f"{runs} runs, {mode}. Commands of every session identical across runs: **{'yes' if identical else 'no'}** "
                 "(SHA-256 over every `robot/command` payload in order):", ""]
        lines += [f"- run {k}: " + ", ".join(d[:12] for d in row) for k, row in enumerate(digests, 1)]
        lines += ["", "| metric | mean | standard deviation |", "|---|---|---|"]
        lines += [f"| {n} | {s['mean']:.6g} | {s['std']:.3g} |" for n, s in extra["spread"].items()]
        lines.append("")
        outcome = report_files(experiment, run_files[0], outdir, extra=extra, extra_lines=lines)
        outcome.files = [f for files in run_files for f in files]
    write_index(root)
    return outcome
