"""``impctl experiment``: the thesis' experiments as scenarios, recorded and reported beside the thesis' figures.

    impctl experiment list
    impctl experiment run NAME [--runs N] [--mode lockstep|realtime] [--robot sim|fri-mock] [--short]
    impctl experiment run all
    impctl experiment report FILE.mcap [FILE.mcap ...] [--experiment NAME] [--out DIR]

Outputs land under ``recordings/experiments/<name>/<UTC start>/`` (``--root`` to change it): the recordings,
``report.md``, ``metrics.json`` and the PNGs; ``recordings/experiments/report.md`` indexes the newest of each.
A run exits 1 when an acceptance check fails, so CI can run it.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from services.impctl.errors import CliError

DEFAULT_ROOT = Path("recordings") / "experiments"


def register(command) -> None:
    p = command("experiment", cmd_experiment, "run the thesis' experiments and report them beside its figures",
                __doc__.split("\n\n", 1)[1].split("\n\n")[-1].strip(), with_globals=False)
    p.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="metrics as JSON on stdout")
    sub = p.add_subparsers(dest="experiment_command", metavar="ACTION", required=True)
    sub.add_parser("list", help="the experiments, their thesis figures and session counts")
    run = sub.add_parser("run", help="record an experiment's sessions and write its report")
    run.add_argument("name", help="an experiment name (see `list`) or `all`")
    run.add_argument("--runs", type=int, default=1, help="repeat N times; reports the command digest and the spread")
    run.add_argument("--mode", choices=["lockstep", "realtime"], default=None,
                     help="lockstep (the default in simulation: in one process, repeatable) or realtime (the real "
                          "processes on the 1 kHz clock; the only clock through fri-mock)")
    run.add_argument("--robot", dest="robot_kind", choices=["sim", "fri-mock"], default="sim",
                     help="the simulated robot behind the sim gateway, or fri-mock behind the FRI gateway (the "
                          "scenario as it runs on the real arm)")
    run.add_argument("--short", action="store_true", help="the reduced version CI runs (fewer gains, shorter holds)")
    run.add_argument("--seed", type=int, default=0, help="seed of randomised scenarios (peg start offsets)")
    run.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="output root (default: %(default)s)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    report = sub.add_parser("report", help="compute an experiment's report from recordings alone")
    report.add_argument("files", nargs="+", type=Path, metavar="FILE.mcap")
    report.add_argument("--experiment", help="the experiment (default: from the recordings' session id)")
    report.add_argument("--out", type=Path, help="where report.md, metrics.json and the PNGs go (default: beside the first file)")
    for q in (sub.choices["list"], run, report):
        q.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="JSON on stdout")


def cmd_experiment(args: argparse.Namespace) -> int:
    from services.experiments import ExperimentError
    from services.playback.source import RecordingError

    try:
        return {"list": _list, "run": _run, "report": _report}[args.experiment_command](args)
    except (ExperimentError, RecordingError) as exc:
        raise CliError(str(exc)) from None


def _list(args: argparse.Namespace) -> int:
    from services.experiments import EXPERIMENTS, Options

    rows = [{"name": e.name, "title": e.title, "figure": e.figure, "sessions": len(e.sessions(Options())),
             "sessions_short": len(e.sessions(Options(short=True)))} for e in EXPERIMENTS.values()]
    if getattr(args, "json", False):
        print(json.dumps(rows))
        return 0
    width = max(len(r["name"]) for r in rows)
    for r in rows:
        print(f"{r['name']:<{width}}  {r['figure']:<38}  {r['sessions']:>3} sessions  {r['title']}")
    return 0


def _print_outcome(args: argparse.Namespace, documents: list[dict]) -> None:
    if getattr(args, "json", False):
        print(json.dumps(documents[0] if len(documents) == 1 else documents))
        return
    for doc in documents:
        print(f"{doc['experiment']}: {'pass' if doc['passed'] else 'FAIL'}  ({doc['title']}; {doc['mode']}, {doc['robot']})")
        for c in doc["checks"]:
            verdict = "n/a " if c["passed"] is None else ("pass" if c["passed"] else "FAIL")
            print(f"  {verdict}  {c['metric']}: {c['ours']}  [thesis: {c['thesis']}; acceptance: {c['criterion']}]")


def _run(args: argparse.Namespace) -> int:
    from services.experiments import EXPERIMENTS, Options, get
    from services.experiments.launch import refusal, resolve_mode
    from services.experiments.runner import progress_bar, run_experiment

    names = list(EXPERIMENTS) if args.name == "all" else [args.name]
    experiments = [get(n) for n in names]
    if args.name == "all":  # what cannot run on this clock or robot is left out, and said so; a named one is refused
        mode = resolve_mode(args.mode, args.robot_kind)
        for experiment in [e for e in experiments if refusal(e, mode, args.robot_kind)]:
            print(f"impctl experiment: skipped {refusal(experiment, mode, args.robot_kind)}", file=sys.stderr)
            experiments.remove(experiment)
    options = Options(short=args.short, seed=args.seed)
    documents = []
    # A SIGTERM ends the run as Ctrl-C does: the processes of a session are stopped by their PIDs on the way out.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143)) if main else None
    try:
        for experiment in experiments:
            progress = None if args.no_progress else progress_bar(sys.stderr)
            outcome = run_experiment(experiment, args.root, options, runs=args.runs, mode=args.mode,
                                     robot=args.robot_kind, progress=progress)
            outcome.document["report"] = str(outcome.report)
            documents.append(outcome.document)
            if not getattr(args, "json", False):
                print(f"report: {outcome.report}")
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)
    _print_outcome(args, documents)
    return 0 if all(d["passed"] for d in documents) else 1


def _report(args: argparse.Namespace) -> int:
    from services.experiments import experiment_for_session, get
    from services.experiments.recording import load_session
    from services.experiments.runner import report_files

    for f in args.files:
        if not f.is_file():
            raise CliError(f"{f}: no such recording")
    if args.experiment:
        experiment = get(args.experiment)
    else:
        experiment = experiment_for_session(load_session(args.files[0]).session_id)
    outcome = report_files(experiment, list(args.files), args.out or args.files[0].parent)
    outcome.document["report"] = str(outcome.report)
    if not getattr(args, "json", False):
        print(f"report: {outcome.report}")
    _print_outcome(args, [outcome.document])
    return 0 if outcome.document["passed"] else 1
