"""Running an experiment: record its sessions, compute the report from the files, repeat for ``--runs``.

``--mode lockstep --robot sim`` (the default) records in one process, deterministically; ``--mode realtime`` and
``--robot fri-mock`` run the real processes (``session.py``). Repeated lockstep runs must give identical commands
(a digest says so); repeated runs on a clock give the spread of every metric. An experiment that means nothing on
the clock or robot asked for is refused with the reason (``launch.refusal``).

Layout: ``<root>/<name>/<UTC start>/`` holds the recordings (``run<k>/`` subfolders with ``runs > 1``),
``report.md``, ``metrics.json`` and the PNGs; ``<root>/report.md`` indexes the newest run of every experiment.
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from common.config import FriConfig
from common.robot_limits import VELOCITY_LIMIT_RAD_S
from services.experiments.recording import SessionData, load_session
from services.experiments.report import metrics_document, write_index, write_report
from services.experiments.spec import Check, Experiment, ExperimentError, Options, Summary

Progress = Callable[[int, int, str], None]


def command_digest(data: SessionData) -> str:
    """SHA-256 over the session's ``robot/command`` payloads in order: equal digests mean identical commands. A
    session on a running clock starts at a different step each time: its headers are counted from its origin."""
    h = hashlib.sha256()
    for payload in data.commands:
        if data.origin_seq:
            command = msgspec.json.decode(payload)
            command["seq"] -= data.origin_seq
            command["stamp_ns"] = command.get("stamp_ns", 0) - data.origin_stamp_ns
            payload = msgspec.json.encode(command)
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


def run_kind(data: SessionData) -> tuple[str, str]:
    """(mode, robot) of a recording, from its config: the FRI backend with ``sim/truth`` is fri-mock (the real
    robot has no ground truth)."""
    gateway = data.config.gateway
    robot = "sim" if gateway.backend == "sim" else ("fri-mock" if len(data.truth["seq"]) else "fri")
    return gateway.mode, robot


def clock_summary(data: SessionData) -> dict[str, Any]:
    """How the clock went in the session: states recorded against the steps it spans, held and late steps."""
    seq, state = data.state["seq"], data.state
    steps = int((data.end_seq if data.end_seq is not None else seq[-1]) - seq[0] + 1) if len(seq) else 0
    delta = (lambda k: int(state[k][-1] - state[k][0])) if len(seq) else (lambda k: 0)
    return {"period_ms": data.period_s * 1e3, "steps": steps, "states": len(seq),
            "held_steps": int(state["holding"].sum()) if len(seq) else 0,
            "cycles_late": delta("cycles_late"), "cycles_missed": delta("cycles_missed")}


def joint_speed(data: SessionData) -> dict[str, Any]:
    """The fastest any joint moved in the session, as a share of its maximum velocity, and which joint."""
    if not len(data.state["seq"]):
        return {"max_share_of_vmax": 0.0, "joint": None, "at_s": None}
    share = np.abs(data.state["dq"]) / VELOCITY_LIMIT_RAD_S
    step, joint = np.unravel_index(int(np.argmax(share)), share.shape)
    return {"max_share_of_vmax": float(share[step, joint]), "joint": int(joint) + 1,
            "at_s": float(data.t(data.state["seq"][step : step + 1])[0])}


def _speed_check(experiment: Experiment, per_session: list[dict[str, Any]]) -> Check:
    """Every experiment's joints against the speed at which the FRI gateway holds the arm: a scenario that passes in
    simulation beyond it would be stopped on the robot."""
    guard = FriConfig().velocity_limit_fraction
    worst = max(per_session, key=lambda m: m["joint_speed"]["max_share_of_vmax"])
    w = worst["joint_speed"]
    ours = (f"{w['max_share_of_vmax']:.2f} x vmax, joint {w['joint']} at {w['at_s']:.2f} s ({worst['label']})"
            if w["joint"] is not None else "no states")
    judged = not experiment.speed_unjudged
    return Check("fastest joint (share of its maximum velocity)", ours,
                 "within the arm's limits" if judged else experiment.speed_unjudged,
                 f"< {guard:g} (the FRI gateway's guard)" if judged else "reported",
                 w["max_share_of_vmax"] < guard if judged else None)


def analyse_files(experiment: Experiment, datas: list[SessionData]) -> tuple[list[dict[str, Any]], Summary]:
    per_session = [{"session_id": d.session_id, "label": d.label, "digest": command_digest(d),
                    "clock": clock_summary(d), "joint_speed": joint_speed(d), **experiment.analyse(d)} for d in datas]
    summary = experiment.summarise(datas, per_session)
    if per_session:
        summary.checks.append(_speed_check(experiment, per_session))
    return per_session, summary


def _clock_lines(per_session: list[dict[str, Any]], mode: str, robot: str) -> list[str]:
    lines = ["## Run", "", f"Mode **{mode}**, robot **{robot}**.", ""]
    if mode == "lockstep":
        return lines
    lines += ["Per session: the steps it spans, the states recorded (fewer where the transport lost one, or the FRI "
              "gateway dropped monitoring messages it could not answer in time), the steps the robot was held, and "
              "the sim gateway's late and missed cycles:", "",
              "| session | step [ms] | steps | states recorded | held steps | late cycles | missed cycles |",
              "|---|---|---|---|---|---|---|"]
    for m in per_session:
        c = m["clock"]
        lines.append(f"| {m['label']} | {c['period_ms']:g} | {c['steps']} | {c['states']} | {c['held_steps']} | "
                     f"{c['cycles_late']} | {c['cycles_missed']} |")
    return [*lines, ""]


def report_files(experiment: Experiment, files: list[Path], outdir: Path,
                 extra: dict[str, Any] | None = None, extra_lines: list[str] | None = None) -> Outcome:
    """Compute the report from recordings alone and write it (with plots and metrics) into ``outdir``; the mode
    and robot come from the recordings too."""
    datas = [load_session(f) for f in files]
    per_session, summary = analyse_files(experiment, datas)
    kinds = sorted({run_kind(d) for d in datas})
    mode, robot = (", ".join(sorted({k[i] for k in kinds})) for i in (0, 1))
    outdir.mkdir(parents=True, exist_ok=True)
    plots = experiment.plot(datas, per_session, outdir)
    document = metrics_document(experiment, files, per_session, summary, {"mode": mode, "robot": robot, **(extra or {})})
    lines = [*_clock_lines(per_session, mode, robot), *(extra_lines or [])]
    report = write_report(experiment, outdir, files, summary, plots, document, lines)
    return Outcome(outdir, files, document, report)


def _numbers(value: Any, prefix: str = "") -> dict[str, float]:
    """The numeric leaves of ``value`` (nested dicts), by dotted path; flags, text and lists are not metrics."""
    if isinstance(value, dict):
        out: dict[str, float] = {}
        for k, v in value.items():
            out.update(_numbers(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(value, int | float) and not isinstance(value, bool):
        return {prefix: float(value)}
    return {}


SESSION_IDS = ("session_id", "label", "digest", "file", "clock")
"""Per-session entries that are not metrics of the experiment (the clock has its own table)."""


def _spread(documents: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean and standard deviation over runs of every numeric metric: the summary's, then each session's (by its
    label), where every run has it."""
    tables = []
    for d in documents:
        table = _numbers(d["metrics"])
        for session in d["sessions"]:
            table.update(_numbers({k: v for k, v in session.items() if k not in SESSION_IDS}, session["label"]))
        tables.append(table)
    out: dict[str, dict[str, float]] = {}
    for name in tables[0]:
        values = [t.get(name) for t in tables]
        if all(v is not None for v in values):
            out[name] = {"mean": float(np.mean(values)), "std": float(np.std(values))}
    return out


def run_experiment(experiment: Experiment, root: Path, options: Options | None = None, *, runs: int = 1,
                   mode: str | None = None, robot: str = "sim", progress: Progress | None = None) -> Outcome:
    """Record every session of ``experiment`` ``runs`` times under ``root/<name>/<UTC start>/`` and report.
    ``mode``: None is lockstep in simulation, realtime through fri-mock (FRI has no other clock)."""
    from services.experiments.launch import refusal, resolve_mode
    from services.experiments.session import record

    if runs < 1:
        raise ExperimentError(f"--runs {runs}: must be at least 1")
    mode = resolve_mode(mode, robot)
    why = refusal(experiment, mode, robot)
    if why:
        raise ExperimentError(why)
    options = dataclasses.replace(options or Options(), robot=robot)
    sessions = experiment.sessions(options)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    outdir = root / experiment.name / stamp
    suffix = 1
    while outdir.exists():
        suffix += 1
        outdir = root / experiment.name / f"{stamp}-{suffix}"
    outdir.mkdir(parents=True)
    retries: list[str] = []

    def retried(why: str) -> None:
        retries.append(why)
        print(f"impctl experiment: {why}", file=sys.stderr, flush=True)

    total, done = len(sessions) * runs, 0
    run_files: list[list[Path]] = []
    for k in range(1, runs + 1):
        directory = outdir / f"run{k}" if runs > 1 else outdir
        directory.mkdir(exist_ok=True)
        files = []
        for session in sessions:
            if progress:
                progress(done, total, f"{experiment.name} {session.label}" + (f" run {k}" if runs > 1 else ""))
            files.append(record(session, directory, f"{experiment.name}--{session.label}", mode=mode, robot=robot,
                                on_retry=retried))
            done += 1
        run_files.append(files)
    if progress:
        progress(total, total, f"{experiment.name} done")
    # Said in the report: which sessions the clock spoiled and were recorded again (their files are in discarded/).
    retry_lines = ["## Sessions recorded again", "", *[f"- {why}" for why in retries], ""] if retries else []
    if runs == 1:
        outcome = report_files(experiment, run_files[0], outdir, extra={"retries": retries}, extra_lines=retry_lines)
    else:
        documents = [report_files(experiment, files, outdir / f"run{k}").document for k, files in enumerate(run_files, 1)]
        digests = [[s["digest"] for s in d["sessions"]] for d in documents]
        identical = all(d == digests[0] for d in digests)
        extra = {"runs": runs, "commands_identical": identical, "digests": digests, "spread": _spread(documents),
                 "retries": retries}
        lines = ["## Repeatability", ""]
        if mode == "lockstep":
            lines += [f"{runs} runs, lockstep. Commands of every session identical across runs: "
                      f"**{'yes' if identical else 'no'}** (SHA-256 over every `robot/command` payload in order):", ""]
        else:
            lines += [f"{runs} runs, {mode} through {robot}. On a running clock the commands may differ from run to "
                      f"run (here identical: **{'yes' if identical else 'no'}**, with each session's headers counted "
                      "from its origin); what counts is the spread of each metric below. SHA-256 over every "
                      "`robot/command` payload in order:", ""]
        lines += [f"- run {k}: " + ", ".join(d[:12] for d in row) for k, row in enumerate(digests, 1)]
        lines += ["", "| metric | mean | standard deviation |", "|---|---|---|"]
        lines += [f"| {n} | {s['mean']:.6g} | {s['std']:.3g} |" for n, s in extra["spread"].items()]
        lines.append("")
        outcome = report_files(experiment, run_files[0], outdir, extra=extra, extra_lines=[*lines, *retry_lines])
        outcome.files = [f for files in run_files for f in files]
    write_index(root)
    return outcome
