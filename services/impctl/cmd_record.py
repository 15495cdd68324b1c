"""impctl commands of recording and playback: record, info, recover, replay, rerun, diff.

Errors with a file (missing, not MCAP, truncated, a schema that does not match, a key that is not there)
are one line on stderr and exit 1; ``diff`` exits 0 when the recordings agree within tolerance, 1 when
they do not and 2 when they could not be compared, so CI can tell a regression from a broken input.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from services.impctl.errors import CliError
from services.impctl.options import non_negative, print_json
from services.playback.source import RecordingError

DIFF_ERROR = 2


def _seconds(text: str) -> float:
    value = non_negative(text)
    if value == 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def register(command) -> None:
    """Add this module's commands to impctl's parser."""
    p = command("record", cmd_record, "record the session to MCAP (in this process, or control the recorder service)",
                "`impctl record` (or `record run`) records every key of the session in this process until Ctrl-C or "
                "--duration. `start` asks the running recorder service to start a file (and launches one in the "
                "background if none is alive), `stop` finishes it, `split` starts the next part, `status` shows it.")
    p.add_argument("action", nargs="?", default="run", choices=["run", "start", "stop", "split", "status"])
    p.add_argument("--duration", type=_seconds, metavar="S", help="run: stop after S seconds")
    p.add_argument("--out", metavar="DIR", help="directory for the files (default: [recorder] directory, recordings/)")
    p.add_argument("--key", action="append", metavar="EXPR",
                   help="key expression to record (repeatable; {prefix} = <ns>/<robot>)")
    p.add_argument("--prefix", metavar="P", help="prefix that keys are relative to (default <ns>/<robot>)")
    p.add_argument("--session-id", metavar="ID", help="session id in the file name")
    p.add_argument("--split-size-mb", type=non_negative, metavar="MB", help="start a new file after MB megabytes")
    p.add_argument("--split-duration", type=non_negative, metavar="S", help="start a new file after S seconds")
    p.add_argument("--config", metavar="FILE", help="session config (TOML) written into the file's metadata")

    p = command("info", cmd_info, "keys, counts, rates, gaps, duration and metadata of a recording")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--scan", action="store_true", help="read every message to count gaps and rates (default: the summary)")

    p = command("recover", cmd_recover, "rebuild a recording whose writer was killed, from every complete chunk")
    p.add_argument("file", metavar="FILE")
    p.add_argument("-o", "--output", metavar="OUT", help="output file (default: FILE with .recovered.mcap)")
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")

    p = command("replay", cmd_replay, "publish a recording onto zenoh (original timing, a rate, or as fast as possible)",
                "Publish a recording onto zenoh. Keys: --keys/--exclude select (zenoh key expressions on the full or "
                "relative key), --remap FROM=TO renames key prefixes, --prefix P puts P/ in front of every key so a "
                "replay can run beside a live robot. While it plays: space pauses and resumes, q stops (in a terminal); "
                "or a get on <prefix>/replay/control with {\"action\": \"pause\"|\"resume\"|\"stop\"|\"status\"}. On a "
                "secured router it publishes as the user replay, into the replay namespace only (--remap lab=replay).")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--rate", type=non_negative, default=1.0, help="speed factor (default 1; 0 = as fast as possible)")
    p.add_argument("--loop", nargs="?", type=int, const=0, default=1, metavar="N", help="play N times (no N: until stopped)")
    p.add_argument("--start", type=non_negative, metavar="S", help="start S seconds into the recording")
    p.add_argument("--end", type=non_negative, metavar="S", help="stop S seconds into the recording")
    p.add_argument("--keys", nargs="+", default=[], metavar="EXPR", help="only these keys")
    p.add_argument("--exclude", nargs="+", default=[], metavar="EXPR", help="not these keys")
    p.add_argument("--remap", action="append", default=[], metavar="FROM=TO", help="rename a key prefix (repeatable)")
    p.add_argument("--prefix", default="", metavar="P", help="put P/ in front of every key")
    p.add_argument("--no-queries", action="store_true", help="leave out recorded get payloads (confirmed inputs)")
    p.add_argument("--paused", action="store_true", help="start paused")
    p.add_argument("--max-lag-ms", type=non_negative, default=5.0, metavar="MS",
                   help="a message later than this moves the rest of the schedule on instead of the late ones being "
                        "sent back to back (default %(default)s; 0: always catch up)")
    p.add_argument("--spin-ms", type=non_negative, default=0.5, metavar="MS",
                   help="spin (instead of sleeping) the last MS before each deadline (default %(default)s; a large "
                        "value never sleeps: the tightest timing, at the cost of a busy core)")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress bar on stderr (default: when stderr is a terminal)")
    p.add_argument("--force", action="store_true", help="replay onto the original keys even while a stack is alive there")
    p.add_argument("--bus-mode", choices=["peer", "client"], default="peer",
                   help="zenoh mode: peer sends straight to the subscribers (default), client through the router")

    p = command("rerun", cmd_rerun, "feed a recording's inputs of one service through its core offline; write a new recording")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--service", required=True, choices=["controller", "trajectory", "ft_estimator"])
    p.add_argument("-o", "--output", metavar="OUT", help="output file (default: FILE with .rerun-SERVICE.mcap)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="config override (VALUE as JSON), e.g. controller.stiffness_nullspace_nm_rad=5 (repeatable)")
    p.add_argument("--config", metavar="FILE", help="use this session config instead of the recording's")
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")

    p = command("diff", cmd_diff, "compare two recordings field by field; exit 0 within tolerance, 1 beyond, 2 on errors",
                "Align the two recordings per key by seq (or by time: --align-time), compare every field with the "
                "tolerances (PATTERN=ABS[,REL]; patterns are globs over KEY.FIELD such as '*.tau_nm[*]'; the last "
                "matching rule wins; without one, fields must be equal), report keys in one file only, unmatched "
                "and dropped messages, timing, the worst differences and the first divergent seq of each field.")
    p.add_argument("a", metavar="A")
    p.add_argument("b", metavar="B")
    p.add_argument("--tol", action="append", default=[], metavar="PATTERN=ABS[,REL]", help="a tolerance rule (repeatable)")
    p.add_argument("--abs", type=non_negative, metavar="X", help="absolute tolerance of every numeric field")
    p.add_argument("--rel", type=non_negative, metavar="X", help="relative tolerance of every numeric field")
    p.add_argument("--tolerances", metavar="FILE", help="TOML file of rules ([[tolerance]] field/abs/rel, ignore = [...])")
    p.add_argument("--ignore", action="append", default=[], metavar="PATTERN", help="fields not compared (repeatable)")
    p.add_argument("--no-default-ignores", action="store_true", help="compare *.tick_compute_us (wall-clock) too")
    p.add_argument("--keys", nargs="+", default=[], metavar="GLOB", help="only these relative keys")
    p.add_argument("--exclude-keys", nargs="+", default=[], metavar="GLOB", help="not these relative keys")
    p.add_argument("--align-time", nargs="+", default=[], metavar="GLOB", help="keys aligned by nearest publish time")
    p.add_argument("--time-bound-ms", type=non_negative, default=0.5, metavar="MS",
                   help="largest time difference of a time-aligned pair (default %(default)s ms)")
    p.add_argument("--allow-missing-keys", action="store_true", help="keys in one file only do not fail the diff")
    p.add_argument("--allow-unmatched", action="store_true", help="unmatched messages do not fail the diff")
    p.add_argument("--prefix-a", metavar="P", help="key prefix of A (default: from its metadata)")
    p.add_argument("--prefix-b", metavar="P", help="key prefix of B (default: from its metadata)")
    p.add_argument("--report", metavar="FILE.json", help="write the full report as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="write a PNG of the worst fields")
    p.add_argument("--top", type=int, default=10, metavar="N", help="how many worst fields to list (default %(default)s)")


# -- record -----------------------------------------------------------------------------------------


def _session_config(args: argparse.Namespace):
    import msgspec

    from common.config import load_config

    config = load_config(args.config)
    changes: dict[str, Any] = {}
    if args.ns:
        changes["ns"] = args.ns
    if args.robot:
        changes["robot"] = args.robot
    recorder = msgspec.to_builtins(config.recorder)
    if args.split_size_mb is not None:
        recorder["split_size_mb"] = args.split_size_mb
    if args.split_duration is not None:
        recorder["split_duration_s"] = args.split_duration
    data = {**msgspec.to_builtins(config), **changes, "recorder": recorder}
    data["bus"] = {**data["bus"], "endpoint": args.endpoint}
    return msgspec.convert(data, type(config))


def cmd_record(args: argparse.Namespace) -> int:
    if args.action == "run":
        return _record_here(args)
    from services.impctl.client import Client

    with Client(args.endpoint, args.ns or "lab", args.robot or "iiwa", args.timeout) as client:
        if "recorder" not in client.alive():
            if args.action != "start":
                raise CliError(f"no recorder is alive on {client.keys.prefix}: start one with `impctl record start` "
                               "or `python -m services.recorder`")
            _launch_recorder(args, client)
        status = client.recorder_control(args.action, timeout_s=max(args.timeout, 10.0))
    if args.json:
        print_json(status)
    else:
        state = f"recording to {status['path']}" if status["recording"] else "not recording"
        print(f"recorder {status['session_id']}: {state}; {status['session_messages']} messages this session, "
              f"{status['session_gaps']} gap(s); files: {', '.join(status['paths']) or '-'}")
    return 0


def _launch_recorder(args: argparse.Namespace, client) -> None:
    """Start ``python -m services.recorder`` in the background, wait until it is alive."""
    from services.impctl.launcher import ROOT

    argv = [sys.executable, "-m", "services.recorder", "--endpoint", args.endpoint, "--exit-on-stop", "--paused"]
    for flag, value in (("--ns", args.ns), ("--robot", args.robot), ("--out", args.out), ("--config", args.config),
                        ("--session-id", args.session_id), ("--split-size-mb", args.split_size_mb),
                        ("--split-duration", args.split_duration)):
        if value is not None:
            argv += [flag, str(value)]
    for expr in args.key or []:
        argv += ["--key", expr]
    log_dir = Path(args.out or "recordings")
    log_dir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    with (log_dir / "recorder.log").open("ab") as log:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise CliError(f"the recorder exited at once (status {proc.returncode}); see {log_dir / 'recorder.log'}")
        if "recorder" in client.alive(timeout_s=0.5):
            return
        time.sleep(0.1)
    raise CliError(f"the recorder (pid {proc.pid}) did not come up within 15 s; see {log_dir / 'recorder.log'}")


def _record_here(args: argparse.Namespace) -> int:
    from services.impctl.client import Client
    from services.recorder.node import RecorderNode

    config = _session_config(args)
    sys.setswitchinterval(2e-4)  # as the recorder service: zenoh's threads never wait long for the GIL
    prefix = f"{config.ns}/{config.robot}"
    key_exprs = [e.replace("{prefix}", prefix) for e in args.key] if args.key else None
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        with Client(args.endpoint, config.ns, config.robot, args.timeout) as client:
            try:
                node = RecorderNode(client.bus, config, directory=args.out, session_id=args.session_id,
                                    config_file=args.config, key_exprs=key_exprs, prefix=args.prefix)
            except ValueError as exc:
                raise CliError(str(exc)) from None
            node.start()
            if not args.json:
                print(f"recording {', '.join(node.core.key_exprs)} to {node.core.file.path} (Ctrl-C to stop)", flush=True)
            try:
                stop.wait(args.duration)
            except KeyboardInterrupt:
                pass
            paths = node.stop("stop")
            stats = node.core.session_stats
    finally:
        signal.signal(signal.SIGTERM, previous)
    summary = {"files": paths, "messages": stats.messages, "gaps": stats.gaps, "missing": stats.missing,
               "keys": stats.as_dict()}
    if args.json:
        print_json(summary)
    else:
        print(f"wrote {', '.join(paths)}: {stats.messages} messages, {stats.gaps} gap(s), {stats.missing} step(s) missing")
    return 0


# -- info, recover ----------------------------------------------------------------------------------


def cmd_info(args: argparse.Namespace) -> int:
    from services.playback.info import format_info, recording_info

    try:
        info = recording_info(args.file, scan=args.scan)
    except RecordingError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print_json(info)
    else:
        print(format_info(info))
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from services.playback.recover import recover

    try:
        result = recover(args.file, args.output, overwrite=args.force)
    except RecordingError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print_json(result.as_dict())
    else:
        state = "it was complete" if result.complete_before else f"{result.bytes_lost} bytes after the last complete record lost"
        print(f"wrote {result.output}: {result.messages} messages from {result.chunks} complete chunk(s) "
              f"({result.chunks_damaged} damaged); {state}")
    return 0


# -- replay -----------------------------------------------------------------------------------------


class _Keyboard:
    """Space pauses and resumes, q stops, while stdin is a terminal (cbreak mode, restored on exit)."""

    def __init__(self, replayer) -> None:
        self.replayer = replayer
        self._saved = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> _Keyboard:
        if not sys.stdin.isatty():
            return self
        try:
            import termios
            import tty

            self._saved = termios.tcgetattr(sys.stdin.fileno())
            tty.setcbreak(sys.stdin.fileno())
        except (ImportError, OSError):
            return self
        self._thread = threading.Thread(target=self._read, daemon=True, name="replay-keys")
        self._thread.start()
        return self

    def _read(self) -> None:
        import select

        while not self.replayer._stop.is_set():
            ready, _, _ = select.select([sys.stdin], [], [], 0.1)
            if not ready:
                continue
            key = sys.stdin.read(1)
            if key == " ":
                self.replayer.resume() if self.replayer.paused else self.replayer.pause()
            elif key in ("q", "Q"):
                self.replayer.stop()

    def __exit__(self, *exc: object) -> None:
        if self._saved is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._saved)


def _progress_line(replayer, width: int = 30) -> str:
    total = max(replayer.duration_ns, 1)
    share = min(1.0, replayer.position_ns / total)
    bar = "#" * int(share * width) + "." * (width - int(share * width))
    state = " PAUSED (space resumes)" if replayer.paused else ""
    return (f"\r[{bar}] {share * 100:5.1f}%  {replayer.position_ns * 1e-9:7.2f}/{total * 1e-9:.2f} s  "
            f"{replayer.sent} sent  x{replayer.options.rate:g}{state}   ")


def cmd_replay(args: argparse.Namespace) -> int:
    from services.impctl.client import Client
    from services.playback.replay import Replayer, ReplayOptions, parse_remap
    from services.playback.source import open_recording

    if args.loop < 0:
        raise CliError("--loop N must be >= 0")
    try:
        options = ReplayOptions(rate=args.rate, loops=args.loop, start_s=args.start, end_s=args.end, keys=args.keys,
                                exclude=args.exclude, remap=[parse_remap(r) for r in args.remap], prefix=args.prefix,
                                queries=not args.no_queries, start_paused=args.paused, spin_s=args.spin_ms * 1e-3,
                                max_lag_s=args.max_lag_ms * 1e-3)
        recording = open_recording(args.file)
    except RecordingError as exc:
        raise CliError(str(exc)) from None
    with recording:
        try:
            replayer = Replayer(recording, None, options)  # a bad selection fails before connecting
        except RecordingError as exc:
            raise CliError(str(exc)) from None
        _check_secured_replay(replayer, recording.prefix or f"{args.ns or 'lab'}/{args.robot or 'iiwa'}", options)
        if args.bus_mode == "client":
            with Client(args.endpoint, args.ns or "lab", args.robot or "iiwa", args.timeout) as client:
                return _replay(args, recording, replayer, client)
        with _PeerClient(args) as client:
            return _replay(args, recording, replayer, client)


def _check_secured_replay(replayer, recorded_prefix: str, options) -> None:
    """With credentials (a secured router), publish only as the user ``replay`` and only into the replay namespace.

    Said here in one line before connecting, because the router drops the rest without a word. Another user is
    refused too: an operator may put inputs on a live robot's keys, so a replay with those rights could drive it."""
    from common.bus import BusError
    from common.bus.credentials import from_environment
    from common.keys import REPLAY_NS
    from services.playback.replay import REPLAY_USER, outside_namespace

    try:
        credentials = from_environment()
    except BusError as exc:
        raise CliError(str(exc)) from None
    if credentials.user is None:
        return  # an open router: the live-stack check below guards its keys
    if credentials.user != REPLAY_USER:
        raise CliError(f"impctl replay publishes as the user {REPLAY_USER!r} on a secured router, not as "
                       f"{credentials.user!r} (whose rights could let a replay drive a live robot): set IMP_CREDENTIALS "
                       f"to the replay user's file (.impctl/secrets/credentials/{REPLAY_USER}.toml)")
    keys = [*replayer.key_map.values(), _control_key(recorded_prefix, options)]
    outside = outside_namespace(keys, REPLAY_NS)
    if outside:
        chunks = recorded_prefix.split("/")
        hint = f"--remap {chunks[0]}={REPLAY_NS}" if len(chunks) == 2 else f"--prefix {REPLAY_NS}"
        raise CliError(f"the user {REPLAY_USER!r} may publish only under {REPLAY_NS}/ (the router drops the rest), but "
                       f"{len(outside)} key(s) are elsewhere ({outside[0]}{', ...' if len(outside) > 1 else ''}): add "
                       f"{hint}")


class _PeerClient:
    """What the replay needs of ``Client`` (bus, keys, timeout), on a zenoh peer session: samples then go
    straight to each subscriber instead of through the router (one hop less of latency and jitter)."""

    def __init__(self, args: argparse.Namespace) -> None:
        from common.bus import BusError, ZenohBus
        from common.config import BusConfig
        from common.keys import Keys
        from services.impctl.client import START_HINT, refused

        self.keys = Keys(args.ns or "lab", args.robot or "iiwa")
        self.timeout_s = args.timeout
        if refused(args.endpoint):
            raise CliError(f"cannot reach the zenoh router at {args.endpoint} (connection refused): {START_HINT}")
        try:
            self.bus = ZenohBus(BusConfig(endpoint=args.endpoint), mode="peer")
        except BusError:
            raise CliError(f"cannot reach the zenoh router at {args.endpoint}: {START_HINT}") from None

    def __enter__(self) -> _PeerClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.bus.close()


def _replay(args: argparse.Namespace, recording, replayer, client) -> int:
    options = replayer.options
    replayer.bind(client.bus)
    if replayer.unsubscribed and not args.json:
        print(f"impctl replay: nobody subscribes to {len(replayer.unsubscribed)} key(s) yet "
              f"({', '.join(replayer.unsubscribed[:3])}{' ...' if len(replayer.unsubscribed) > 3 else ''})",
              file=sys.stderr, flush=True)
    if not args.force:
        _refuse_live_targets(client, replayer)
    control_key = _control_key(recording.prefix or client.keys.prefix, options)
    client.bus.queryable(control_key, lambda key, payload: _on_control(replayer, payload))
    show = sys.stderr.isatty() if args.progress is None else args.progress

    def progress(r) -> None:
        print(_progress_line(r), end="", file=sys.stderr, flush=True)

    # Ctrl-C and SIGTERM end the replay where it is; the summary is still printed.
    previous = {sig: signal.signal(sig, lambda *_: replayer.stop()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with _Keyboard(replayer):
            if not args.json:
                print(f"replaying {len(replayer.times)} messages of {args.file} onto {len(set(replayer.key_map.values()))} "
                      f"key(s) at x{args.rate:g}; control: {control_key}", file=sys.stderr, flush=True)
            result = replayer.run(progress if show else None)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if show:
        print(file=sys.stderr)
    time.sleep(0.5)  # let zenoh hand the last reliable samples over before the session closes
    replayer.close()
    data = {"sent": result.sent, "loops": result.loops_done, "wall_s": result.wall_s, "recorded_s": result.recorded_s,
            "speed_x_realtime": result.speed, "timing_error_us": result.timing_error_us, "stopped": result.stopped,
            "keys": result.keys, "unsubscribed": replayer.unsubscribed, "reanchored": result.reanchored}
    if args.json:
        print_json(data)
    else:
        timing = result.timing_error_us
        extra = f", send time error median {timing['median_us']:.0f} us, p99 {timing['p99_us']:.0f} us" if timing else ""
        print(f"sent {result.sent} messages in {result.wall_s:.2f} s ({result.speed:.1f}x real time){extra}")
    return 0


def _control_key(prefix: str, options) -> str:
    from services.playback.replay import output_key

    return output_key(f"{prefix}/replay/control", options.remap, options.prefix)


def _on_control(replayer, payload: bytes | None) -> bytes:
    try:
        action = json.loads(payload).get("action") if payload else "status"
    except (ValueError, AttributeError):
        action = None
    if action == "pause":
        replayer.pause()
    elif action == "resume":
        replayer.resume()
    elif action == "stop":
        replayer.stop()
    elif action != "status":
        raise ValueError('replay control wants {"action": "pause" | "resume" | "stop" | "status"}')
    return json.dumps({"paused": replayer.paused, "sent": replayer.sent, "position_s": replayer.position_ns * 1e-9,
                       "duration_s": replayer.duration_ns * 1e-9}).encode()


def _refuse_live_targets(client, replayer) -> None:
    """Replaying onto the keys of a live stack would drive it: refuse unless the keys were moved or --force."""
    moved = {topic for topic, out in replayer.key_map.items() if topic != out}
    prefixes = {"/".join(out.split("/")[:2]) for topic, out in replayer.key_map.items() if topic not in moved}
    for prefix in sorted(p for p in prefixes if p.count("/") == 1):
        alive = [k.rsplit("/", 1)[-1] for k in client.bus.alive(f"{prefix}/@alive/*", timeout_s=min(client.timeout_s, 1.0))]
        drivers = sorted(s for s in alive if s != "recorder")
        if drivers:
            raise CliError(f"a live stack is on {prefix} ({', '.join(drivers)}): replaying onto its keys would drive it; "
                           f"use --prefix or --remap, or --force")


# -- rerun, diff ------------------------------------------------------------------------------------


def cmd_rerun(args: argparse.Namespace) -> int:
    from services.playback.rerun import rerun

    try:
        result = rerun(args.file, args.service, args.output, overrides=args.set, config_path=args.config, overwrite=args.force)
    except RecordingError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print_json(result.as_dict())
    else:
        print(f"wrote {result.output}: {result.inputs} inputs through the {result.service} core, {result.outputs_new} new "
              f"outputs in place of {result.outputs_recorded} recorded ones, {result.copied} messages copied")
    return 0


def cmd_diff(args: argparse.Namespace) -> int:
    from services.playback.diff import DiffOptions, diff_files, format_report
    from services.playback.tolerances import Rule, Tolerances, load_file, parse_rule

    try:
        tolerances = load_file(args.tolerances) if args.tolerances else Tolerances()
        if args.no_default_ignores:
            tolerances.ignores = [p for p in tolerances.ignores if p not in ("*.tick_compute_us",)]
        if args.abs is not None or args.rel is not None:
            tolerances.rules.insert(0, Rule("*", args.abs or 0.0, args.rel or 0.0))
        tolerances.rules += [parse_rule(t) for t in args.tol]
        tolerances.ignores += args.ignore
        if args.top < 0:
            raise RecordingError("--top must be >= 0")
        options = DiffOptions(tolerances=tolerances, keys=args.keys, exclude_keys=args.exclude_keys,
                              align_time=args.align_time, time_bound_s=args.time_bound_ms * 1e-3,
                              allow_missing_keys=args.allow_missing_keys, allow_unmatched=args.allow_unmatched,
                              prefix_a=args.prefix_a, prefix_b=args.prefix_b, top=args.top)
        report, sides = diff_files(args.a, args.b, options)
        if args.report:
            try:
                Path(args.report).write_text(json.dumps(report, indent=1))
            except OSError as exc:
                raise RecordingError(f"{args.report}: cannot write the report: {exc.strerror or exc}") from None
        if args.plot:
            from services.playback.plot import write_plot

            write_plot(report, args.plot, options, sides=sides)
    except RecordingError as exc:
        raise CliError(str(exc), DIFF_ERROR) from None
    if args.json:
        print_json(report)
    else:
        print(format_report(report))
    return report["exit_code"]
