"""``impctl up``, ``impctl down``, ``impctl logs``: run deploy/compose.yaml as local processes.

``impctl sim`` is ``impctl up`` for the simulated arm without the recorder (router and the control services).
``--layout`` picks how the robot's services run: ``composed`` (the default) runs the gateway, controller,
trajectory generator and FT estimator in one robot process, every key still on zenoh; ``split`` runs one
process per service (compose profile ``split``)."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from common.keys import REPLAY_NS
from services.impctl.errors import CliError
from services.impctl.launcher import ROOT, LaunchError, port_in_use

DEFAULT_COMPOSE = ROOT / "deploy" / "compose.yaml"
ROBOTS = ("sim", "fri", "fri-mock")
LAYOUTS = ("composed", "split")
FOXGLOVE_SERVICE = "foxglove"


def register(command) -> None:
    p = command("up", cmd_up, "run deploy/compose.yaml (the whole stack) as local processes",
                "Run the services of a compose file as local processes: start order from depends_on, readiness "
                "from the health checks (liveliness tokens), restart policies honoured, a live status line, and on "
                "Ctrl-C or SIGTERM a shutdown in reverse order that lets the recorder finalise. --robot picks the "
                "robot config deploy/robots/<robot>.toml and enables the compose profile of that name; --layout "
                "split enables the profile split.",
                with_globals=False)
    _up_options(p)
    p.add_argument("--robot", choices=ROBOTS, default="sim", help="which robot: simulated, real (FRI) or the FRI emulator")
    p.add_argument("--address", metavar="IP", help="the robot controller's address (--robot fri): accept FRI from it only")
    p.add_argument("--fri-port", type=int, default=30200, help="UDP port of the FRI gateway (default: %(default)s)")
    p.add_argument("--force", action="store_true",
                   help="start even a launch this machine cannot keep at its rate (--layout split --mode realtime at "
                        f">= {SPLIT_REALTIME_MAX_HZ_SMALL:g} Hz on fewer than {SPLIT_REALTIME_MIN_CORES} cores)")
    p.add_argument("--without", action="append", default=[], metavar="SERVICE",
                   help="leave this service of the compose file out (and what waits for it does not wait)")
    p.add_argument("--secure", action="store_true",
                   help="run the secured router (TLS, a user and password per service and role, access control): "
                        "makes a local CA, certificates and credentials under STATE_DIR/secrets/ when absent")
    p.add_argument("--mtls", action="store_true", help="with --secure: also ask every process for its client certificate")
    p.add_argument("--bind", default="127.0.0.1", metavar="IP",
                   help="the address the router listens on (default: %(default)s, this machine only)")
    p.add_argument("--insecure", action="store_true",
                   help="let a real robot's router (--robot fri) listen beyond loopback without authentication")

    p = command("sim", cmd_sim, "`impctl up` for the simulated arm, without the recorder",
                "The same launch as `impctl up --robot sim --without recorder --no-foxglove`: the router and the "
                "control services of deploy/compose.yaml as local processes.", with_globals=False)
    _up_options(p)
    p.set_defaults(robot="sim", address=None, fri_port=30200, without=[], secure=False, mtls=False, bind="127.0.0.1",
                   insecure=False)

    p = command("down", cmd_down, "stop a launch started with `impctl up --detach`", with_globals=False)
    p.add_argument("--state-dir", default=".impctl", metavar="DIR", help="the launch's state directory (default: %(default)s)")
    p.add_argument("--timeout", type=float, default=60.0, metavar="S", help="how long to wait for it to stop")
    p.add_argument("--json", action="store_true", help="JSON on stdout")

    p = command("logs", cmd_logs, "print a service's output from an `impctl up` launch", with_globals=False)
    p.add_argument("service", help="service name, as in the compose file")
    p.add_argument("--state-dir", default=".impctl", metavar="DIR", help="the launch's state directory (default: %(default)s)")
    p.add_argument("-n", "--lines", type=int, default=50, help="how many lines from the end (default: %(default)s)")
    p.add_argument("-f", "--follow", action="store_true", help="keep printing new lines until Ctrl-C")
    p.add_argument("--json", action="store_true", help=argparse.SUPPRESS)


def _up_options(p: argparse.ArgumentParser) -> None:
    """The options ``impctl up`` and ``impctl sim`` share."""
    p.add_argument("-f", "--file", default=str(DEFAULT_COMPOSE), metavar="COMPOSE", help="compose file (default: %(default)s)")
    p.add_argument("--layout", choices=LAYOUTS, default="composed",
                   help="composed (default): gateway, controller, trajectory and FT estimator in one robot process; "
                        "split: one process per service")
    p.add_argument("--mode", choices=["lockstep", "realtime"], help="clock mode (default: the robot config's)")
    p.add_argument("--ns", default="lab", help="key namespace (default: %(default)s)")
    p.add_argument("--name", default="iiwa", help="robot name in the keys (default: %(default)s)")
    p.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1 (default: %(default)s)")
    p.add_argument("--profile", action="append", default=[], help="also enable this compose profile (repeatable)")
    p.add_argument("--config-dir", default=str(ROOT / "deploy" / "robots"), metavar="DIR",
                   help="where the robot configs are (default: %(default)s)")
    p.add_argument("--recordings", default=str(ROOT / "recordings"), metavar="DIR", help="where recordings land")
    p.add_argument("-d", "--detach", action="store_true", help="run in the background; stop with `impctl down`")
    p.add_argument("--state-dir", default=".impctl", metavar="DIR", help="state and logs of the launch (default: %(default)s)")
    p.add_argument("--duration", type=float, metavar="S", help="stop by itself after S seconds")
    p.add_argument("--start-timeout", type=float, default=90.0, metavar="S", help="how long start-up may take")
    p.add_argument("--json", action="store_true", help="JSON lines on stdout")
    p.add_argument("--no-echo", action="store_true", help="do not echo the services' output (it is in the logs)")
    p.add_argument("--foxglove-port", type=int, default=8765, metavar="P",
                   help="port of the Foxglove live view's WebSocket on 127.0.0.1 (default: %(default)s)")
    p.add_argument("--no-foxglove", action="store_true", help="do not start the Foxglove live view")


def interpolation_env(args: argparse.Namespace) -> dict[str, str]:
    """The variables compose.yaml reads, set for a launch on this machine."""
    scheme = "tls" if getattr(args, "secure", False) else "tcp"
    endpoint = f"{scheme}/127.0.0.1:{args.port}"
    bind = getattr(args, "bind", "127.0.0.1")
    env = dict(os.environ)
    env.update({"IMP_ROBOT": args.robot, "IMP_NS": args.ns, "IMP_NAME": args.name, "IMP_ENDPOINT": endpoint,
                "IMP_LISTEN": f"{scheme}/{f'[{bind}]' if ':' in bind else bind}:{args.port}",
                "IMP_CONFIG_DIR": str(Path(args.config_dir).resolve()),
                "IMP_RECORDINGS": str(Path(args.recordings).resolve())})
    env["IMP_LAYOUT"] = args.layout
    if getattr(args, "secure", False):
        env.update({"IMP_SECRETS": str(secrets_dir(args)), "IMP_MTLS": "yes" if args.mtls else "no"})
    env["IMP_INSECURE"] = "yes" if getattr(args, "insecure", False) else "no"
    # One recording session for the whole launch: a recorder restarted by its policy continues it in the next part.
    from services.recorder.naming import new_session_id

    env.setdefault("IMP_SESSION_ID", new_session_id(args.name))
    if args.mode:
        env["IMP_MODE"] = args.mode
    if args.address:
        env["IMP_FRI_ADDRESS"] = args.address
    env["IMP_FRI_PORT"] = str(args.fri_port)
    # fri-mock and the gateway on this machine talk over loopback; a real robot reaches the gateway from outside.
    env["IMP_FRI_BIND"] = "0.0.0.0" if args.robot == "fri" else "127.0.0.1"
    env["IMP_FRI_GATEWAY"] = "127.0.0.1"
    env["IMP_FOXGLOVE_HOST"] = "127.0.0.1"
    env["IMP_FOXGLOVE_PORT"] = str(getattr(args, "foxglove_port", 8765))
    env["IMP_BUS_MODE"] = "peer"  # local processes share one loopback: peers talk directly
    return env


#: The split layout in realtime runs seven processes, each control step crossing the router twice; on fewer cores than
#: this it does not keep a simulated clock of this rate or more (2 cores: 460 steps/s at 1 kHz, 0 % of cycles fresh).
SPLIT_REALTIME_MIN_CORES = 4
SPLIT_REALTIME_MAX_HZ_SMALL = 1000.0


def _check_split_realtime(args: argparse.Namespace, robot_config, mode: str) -> None:
    """Refuse (unless ``--force``) a split realtime simulation this machine cannot keep at its rate."""
    gateway = robot_config.gateway
    if args.layout != "split" or mode != "realtime" or gateway.backend != "sim" or getattr(args, "force", False):
        return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if cores < SPLIT_REALTIME_MIN_CORES and gateway.control_rate_hz >= SPLIT_REALTIME_MAX_HZ_SMALL:
        raise CliError(
            f"--layout split --mode realtime at {gateway.control_rate_hz:g} Hz needs at least {SPLIT_REALTIME_MIN_CORES} "
            f"cores and this machine gives {cores}: its seven processes would fall behind the clock (on 2 cores the "
            "gateway reaches about 460 steps/s) and the watchdog would hold the arm. Use the composed layout (the "
            "default), which keeps 1 kHz here; or a robot config with [gateway] control_rate_hz below "
            f"{SPLIT_REALTIME_MAX_HZ_SMALL:g}; or --force to start it anyway")


def secrets_dir(args: argparse.Namespace) -> Path:
    return Path(args.state_dir).resolve() / "secrets"


def _secure(args: argparse.Namespace, env: dict[str, str], deployment) -> None:
    """Refuse a real robot open to the network; with --secure, make the secrets and give each service its own."""
    from services.router.config import RouterConfigError, check_exposure

    try:
        check_exposure([env["IMP_LISTEN"]], args.secure, args.robot, args.insecure)
    except RouterConfigError as exc:
        raise CliError(f"{exc} (impctl up --secure)") from None
    if not args.secure:
        return
    from services.impctl.secrets import USERS, SecretsError, ensure_secrets

    try:
        secrets = ensure_secrets(secrets_dir(args), hosts=(args.bind,))
    except SecretsError as exc:
        raise CliError(str(exc)) from None
    view = deployment.services.get(FOXGLOVE_SERVICE)
    if view is not None:
        # Its WebSocket has no authentication of its own: whoever reaches it acts with the view's user (an operator's
        # inputs), so a secured launch keeps it on this machine.
        host = _option(view.command, "--host") or "127.0.0.1"
        port = _option(view.command, "--port") or str(args.foxglove_port)
        if not _is_loopback(host):
            raise CliError(f"the Foxglove live view would listen on {host}: its WebSocket has no authentication, so a "
                           f"secured launch binds it to loopback only (--host 127.0.0.1 in {deployment.path}), or leave "
                           f"it out with --no-foxglove")
        print(f"impctl up: the Foxglove live view runs as the user 'foxglove' (it may set the controller's config and "
              f"send trajectory goals and cancels, nothing else) on ws://{host}:{port}, loopback only: its WebSocket has "
              f"no authentication of its own, so anyone logged in on this machine can use it (from elsewhere: "
              f"ssh -L {port}:127.0.0.1:{port})", file=sys.stderr, flush=True)
    # The composed robot process (the compose service "gateway") runs the controller too: it is the user "robot".
    users = {"gateway": "robot"} if getattr(args, "layout", "split") == "composed" else {}
    for name, spec in deployment.services.items():
        user = users.get(name, name)
        if user in USERS:  # a service without a user of its own gets the viewer's rights (nothing it may send)
            spec.environment.setdefault("IMP_CREDENTIALS", str(secrets.credentials(user)))
    # This launcher's own session (health checks, the status line) only watches.
    os.environ["IMP_CREDENTIALS"] = str(secrets.credentials("viewer"))
    print(f"impctl up: secured (TLS at {env['IMP_ENDPOINT']}, a user per service, access control"
          f"{', mutual TLS' if args.mtls else ''}); as an operator: IMP_CREDENTIALS={secrets.credentials('operator')} "
          f"impctl --endpoint {env['IMP_ENDPOINT']} status", file=sys.stderr, flush=True)


def _option(command: list[str], name: str) -> str | None:
    """The value of ``name`` in an argv (``--host X`` or ``--host=X``; the last one counts), or None."""
    value = None
    for i, arg in enumerate(command):
        if arg == name and i + 1 < len(command):
            value = command[i + 1]
        elif arg.startswith(name + "="):
            value = arg[len(name) + 1:]
    return value


def _is_loopback(host: str) -> bool:
    import ipaddress

    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return host == "localhost"


def _robot_config(args: argparse.Namespace):
    """The robot config ``--robot`` names, loaded (so a bad one is refused before anything starts)."""
    from common.config import ConfigError, load_config

    path = Path(args.config_dir) / f"{args.robot}.toml"
    if not path.is_file():
        raise CliError(f"no robot config {path}: --robot {args.robot} needs it (see deploy/robots/)")
    try:
        return load_config(path)
    except ConfigError as exc:
        raise CliError(" ".join(str(exc).split())) from None


def _state_dir(args: argparse.Namespace) -> Path:
    path = Path(args.state_dir).resolve()
    path.mkdir(parents=True, exist_ok=True)
    return path


def _running(state_dir: Path) -> dict | None:
    """The state of the launch in ``state_dir`` if its supervisor still runs, else None (also when stale)."""
    from services.impctl.supervisor import launch_running

    try:
        data = json.loads((state_dir / "up.json").read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and launch_running(data) else None


def cmd_up(args: argparse.Namespace) -> int:
    from services.impctl.compose import ComposeError, load_compose
    from services.impctl.supervisor import Supervisor, UpOptions

    env = interpolation_env(args)
    profiles = {args.robot, *args.profile, *(["split"] if args.layout == "split" else [])}
    try:
        deployment = load_compose(args.file, env, profiles)
        left_out = [*args.without]
        if args.no_foxglove and FOXGLOVE_SERVICE in deployment.services and FOXGLOVE_SERVICE not in left_out:
            left_out.append(FOXGLOVE_SERVICE)
        deployment = without(deployment, left_out)
    except ComposeError as exc:
        raise CliError(" ".join(str(exc).split())) from None
    if args.ns == REPLAY_NS and "gateway" in deployment.services:
        raise CliError(f"--ns {REPLAY_NS}: that namespace is where replays go (impctl replay --remap lab={REPLAY_NS}), so "
                       f"no robot runs there; choose another --ns")
    robot_config = _robot_config(args)
    state_dir = _state_dir(args)
    other = _running(state_dir)
    if other is not None:
        raise CliError(f"a launch is already running from {state_dir} (pid {other['pid']}): `impctl down "
                       f"--state-dir {args.state_dir}` first, or use another --state-dir")
    if port_in_use(args.port):
        raise CliError(f"port {args.port} on 127.0.0.1 is already in use (another stack or zenoh router?): stop it, "
                       f"or choose another port with --port")
    if FOXGLOVE_SERVICE in deployment.services and port_in_use(args.foxglove_port):
        raise CliError(f"port {args.foxglove_port} on 127.0.0.1 is already in use (another Foxglove live view?): choose "
                       f"another with --foxglove-port, or leave the view out with --no-foxglove")
    _secure(args, env, deployment)
    if args.detach:
        return _detach(args, state_dir)
    mode = args.mode or robot_config.gateway.mode
    _check_split_realtime(args, robot_config, mode)
    options = UpOptions(prefix=f"{args.ns}/{args.name}", endpoint=env["IMP_ENDPOINT"], state_dir=state_dir,
                        duration_s=args.duration, start_timeout_s=args.start_timeout, json=args.json,
                        echo=not args.no_echo, description=f"{args.robot}, {mode}, {args.layout}")
    try:
        return Supervisor(deployment, options).run()
    except LaunchError as exc:
        raise CliError(str(exc)) from None


def cmd_sim(args: argparse.Namespace) -> int:
    args.without = [*args.without, "recorder"]
    args.no_foxglove = True  # the smaller launch: the router and the control services only
    return cmd_up(args)


def without(deployment, names: list[str]):
    """The deployment less the services ``names`` (each must be one of it); what depended on them starts
    without waiting for them."""
    from services.impctl.compose import ComposeError

    unknown = [n for n in names if n not in deployment.services]
    if unknown:
        raise ComposeError(f"{deployment.path}: --without {unknown[0]}: no such service (services: "
                           f"{', '.join(deployment.services)})")
    for name in names:
        deployment.services.pop(name)
        deployment.order.remove(name)
    for spec in deployment.services.values():
        spec.depends_on = {d: c for d, c in spec.depends_on.items() if d not in names}
    return deployment


def _detach(args: argparse.Namespace, state_dir: Path) -> int:
    argv = [sys.executable, "-m", "services.impctl", "up", "-f", args.file, "--robot", args.robot, "--ns", args.ns,
            "--name", args.name, "--port", str(args.port), "--config-dir", args.config_dir, "--recordings",
            args.recordings, "--state-dir", str(state_dir), "--start-timeout", str(args.start_timeout), "--no-echo"]
    argv += ["--fri-port", str(args.fri_port), "--layout", args.layout, "--foxglove-port", str(args.foxglove_port)]
    if args.no_foxglove:
        argv.append("--no-foxglove")
    for name in args.without:
        argv += ["--without", name]
    for flag, value in (("--mode", args.mode), ("--address", args.address), ("--duration", args.duration)):
        if value is not None:
            argv += [flag, str(value)]
    for profile in args.profile:
        argv += ["--profile", profile]
    argv += ["--bind", args.bind] + [flag for flag, on in (("--secure", args.secure), ("--mtls", args.mtls),
                                                         ("--insecure", args.insecure)) if on]
    (state_dir / "up.json").unlink(missing_ok=True)
    with open(state_dir / "up.log", "w") as log:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True, cwd=os.getcwd())
    deadline = time.monotonic() + args.start_timeout + 10.0
    while time.monotonic() < deadline:
        try:
            data = json.loads((state_dir / "up.json").read_text())
        except (OSError, ValueError):
            data = {}
        if data.get("state") == "ready":
            if args.json:
                print(json.dumps({"event": "ready", "pid": proc.pid, "state_dir": str(state_dir), **data}), flush=True)
            else:
                print(f"impctl up: ready in the background (pid {proc.pid}); `impctl logs SERVICE`, `impctl down` "
                      f"(state in {state_dir})")
            return 0
        if proc.poll() is not None or data.get("state") in ("failed", "stopped"):
            proc.wait(timeout=30)
            tail = (state_dir / "up.log").read_text(errors="replace").strip().splitlines()[-8:]
            raise CliError("the background launch failed: " + " | ".join(tail))
        time.sleep(0.2)
    raise CliError(f"the background launch did not get ready within {args.start_timeout:g} s (see {state_dir}/up.log)")


def cmd_down(args: argparse.Namespace) -> int:
    state_dir = Path(args.state_dir).resolve()
    data = _running(state_dir)
    if data is None:
        raise CliError(f"nothing is up from {state_dir} (no running launch recorded there)")
    pid = int(data["pid"])
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + args.timeout
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except OSError:
            break
        time.sleep(0.1)
    else:
        raise CliError(f"the launch (pid {pid}) did not stop within {args.timeout:g} s")
    try:
        final = json.loads((state_dir / "up.json").read_text())
    except (OSError, ValueError):
        final = {}
    if args.json:
        print(json.dumps({"event": "down", "pid": pid, **final}), flush=True)
    else:
        print(f"impctl down: stopped the launch (pid {pid}): " + ", ".join(final.get("services", {})))
    return 0


def cmd_logs(args: argparse.Namespace) -> int:
    state_dir = Path(args.state_dir).resolve()
    path = state_dir / "logs" / f"{args.service}.log"
    if not path.is_file():
        known = sorted(p.stem for p in (state_dir / "logs").glob("*.log")) if (state_dir / "logs").is_dir() else []
        raise CliError(f"no log for {args.service!r} in {state_dir / 'logs'}"
                       + (f" (services: {', '.join(known)})" if known else " (nothing was launched from there)"))
    with open(path, encoding="utf-8", errors="replace") as f:
        lines = f.readlines()
        sys.stdout.writelines(lines[-args.lines:] if args.lines > 0 else lines)
        sys.stdout.flush()
        if not args.follow:
            return 0
        try:
            while True:
                line = f.readline()
                if line:
                    sys.stdout.write(line)
                    sys.stdout.flush()
                else:
                    time.sleep(0.2)
        except KeyboardInterrupt:
            return 0
