"""Who may command the arm: the secured router (TLS, user/password, access control) with real processes.

A viewer's put on ``controller/config`` or ``robot/command`` is dropped by the router (the controller's values and
the gateway's clock do not move); the operator's config and the controller's command get through. A viewer reads the
effective config on the read-only key, whatever its get carries. The live view's user submits the view's inputs by
the confirming get and nothing else. A replay reaches the replay namespace only, never a robot's process. Wrong
password, unknown user, no credentials and an untrusted certificate are each refused in one line, by a service and
by impctl.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from common.bus import BusError, ZenohBus
from common.bus.credentials import load_file
from common.config import BusConfig
from common.keys import Keys
from services.impctl.secrets import USERS, ensure_secrets, read_users
from services.router.config import RouterConfigError, beyond_loopback, build, check_exposure
from tests.procs import ROOT, Stack, free_port, impctl_env

KEYS = Keys()


@pytest.fixture(scope="module")
def secrets_dir(tmp_path_factory):
    return ensure_secrets(tmp_path_factory.mktemp("secrets") / "secrets")


def _cred(secrets, user: str) -> dict[str, str]:
    return {"IMP_CREDENTIALS": str(secrets.credentials(user))}


def _bus(secrets, user: str, endpoint: str, mode: str = "client") -> ZenohBus:
    old = os.environ.get("IMP_CREDENTIALS")
    os.environ["IMP_CREDENTIALS"] = str(secrets.credentials(user))
    try:
        return ZenohBus(BusConfig(endpoint=endpoint), mode=mode)
    finally:
        if old is None:
            os.environ.pop("IMP_CREDENTIALS")
        else:
            os.environ["IMP_CREDENTIALS"] = old


def _secure_stack(tmp_path, secrets, config: dict | None = None) -> Stack:
    stack = Stack(tmp_path, config)
    stack.endpoint = f"tls/127.0.0.1:{stack.port}"
    stack.start("router", "--secrets", str(secrets.directory))
    return stack


def _wait_alive(bus, names: set[str], timeout_s: float = 90.0) -> None:  # start-up takes long on a busy machine
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        alive = {k.rsplit("/", 1)[-1] for k in bus.alive(KEYS.alive_all)}
        if names <= alive:
            return
        time.sleep(0.1)
    raise AssertionError(f"not alive after {timeout_s} s: {names - alive}")


# -- the secrets folder -----------------------------------------------------------------------------


def test_secrets_are_private_complete_and_kept(secrets_dir, tmp_path):
    d = secrets_dir.directory
    assert oct(d.stat().st_mode & 0o777) == "0o700"
    files = [p for p in d.rglob("*") if p.is_file()]
    assert len(files) == 5 + 4 * len(USERS)  # CA, router, users.txt; per user: credentials, zenoh config, cert, key
    assert all(p.stat().st_mode & 0o777 == 0o600 for p in files), [(p, oct(p.stat().st_mode)) for p in files]
    users = read_users(d / "users.txt")
    assert sorted(users) == sorted(USERS) and len(set(users.values())) == len(USERS)
    assert all(len(p) >= 32 for p in users.values())
    creds = load_file(secrets_dir.credentials("operator"))
    assert (creds.user, creds.password, creds.ca) == ("operator", users["operator"], str(d / "ca.pem"))
    before = {p: p.read_bytes() for p in files}
    ensure_secrets(d)  # a second launch keeps every secret handed out
    assert {p: p.read_bytes() for p in files} == before


def test_a_readable_credentials_file_is_refused(secrets_dir, tmp_path):
    leaky = tmp_path / "leaky.toml"
    leaky.write_text(secrets_dir.credentials("viewer").read_text())
    leaky.chmod(0o644)
    with pytest.raises(BusError, match="readable by others.*chmod 600"):
        load_file(leaky)


def test_a_real_robots_router_is_not_exposed_without_authentication(secrets_dir):
    assert beyond_loopback(["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/localhost:7447"]) == []
    assert beyond_loopback(["tcp/0.0.0.0:7447", "tcp/192.168.1.5:7447"]) == ["tcp/0.0.0.0:7447", "tcp/192.168.1.5:7447"]
    with pytest.raises(RouterConfigError, match="without authentication.*--insecure"):
        check_exposure(["tcp/0.0.0.0:7447"], False, "fri", insecure=False)
    check_exposure(["tcp/0.0.0.0:7447"], False, "fri", insecure=True)
    check_exposure(["tcp/0.0.0.0:7447"], False, "sim", insecure=False)
    check_exposure(["tls/0.0.0.0:7447"], True, "fri", insecure=False)
    # The router process refuses before it binds anything.
    out = subprocess.run([sys.executable, "-m", "services.router", "--listen", "tcp/0.0.0.0:1", "--robot", "fri"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "refusing to serve a real robot on tcp/0.0.0.0:1" in lines[0]
    # The real robot's router leaves the simulation's inputs out of its access control.
    sim = build(None, None, str(secrets_dir.directory), robot="sim").get_json("access_control/rules")
    fri = build(None, None, str(secrets_dir.directory), robot="fri").get_json("access_control/rules")
    assert "sim/perturb" in sim and "sim/perturb" not in fri and "robot/command" in fri


# -- access control, with real processes ------------------------------------------------------------


class Collector:
    def __init__(self, bus, key):
        self.items: list[dict] = []
        bus.subscribe(key, lambda k, p: self.items.append(json.loads(p)))


@pytest.mark.slow
def test_only_the_controller_may_command_the_arm(tmp_path, secrets_dir):
    # Lockstep with no participant but the controller, and no controller: the gateway steps only on a command.
    stack = _secure_stack(tmp_path, secrets_dir, {"gateway": {"lockstep_participants": []}})
    buses = []
    try:
        stack.start("gateway", "--endpoint", stack.endpoint, env=_cred(secrets_dir, "gateway"))
        others = ("viewer", "operator", "foxglove", "replay")
        viewer, operator, foxglove, replay = (_bus(secrets_dir, u, stack.endpoint) for u in others)
        controller = _bus(secrets_dir, "controller", stack.endpoint)
        buses += [viewer, operator, foxglove, replay, controller]
        states = Collector(viewer, KEYS.state)
        _wait_alive(viewer, {"gateway"})
        deadline = time.monotonic() + 10
        while not states.items and time.monotonic() < deadline:
            time.sleep(0.05)
        assert states.items and max(s["seq"] for s in states.items) == 0

        def command(seq: int) -> bytes:
            return json.dumps({"seq": seq, "source": "controller", "tau_nm": [0.0] * 7}).encode()

        for bus in (viewer, operator, foxglove, replay):
            bus.session.put(KEYS.command, command(0))
        time.sleep(1.0)
        assert max(s["seq"] for s in states.items) == 0, "a command from a viewer, operator, live view or replay moved the arm"
        controller.session.put(KEYS.command, command(0))
        deadline = time.monotonic() + 10
        while max(s["seq"] for s in states.items) < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert max(s["seq"] for s in states.items) == 1, stack.log("gateway")
        assert stack.alive("gateway") and stack.alive("router")
    finally:
        for bus in buses:
            bus.close()
        stack.stop()


@pytest.mark.slow
def test_a_viewer_reads_but_cannot_change_the_controller_the_live_view_and_an_operator_can(tmp_path, secrets_dir):
    stack = _secure_stack(tmp_path, secrets_dir, {"gateway": {"lockstep_participants": []}})
    buses = []
    try:
        stack.start("gateway", "--endpoint", stack.endpoint, env=_cred(secrets_dir, "gateway"))
        stack.start("controller", "--endpoint", stack.endpoint, env=_cred(secrets_dir, "controller"))
        viewer, operator = _bus(secrets_dir, "viewer", stack.endpoint), _bus(secrets_dir, "operator", stack.endpoint)
        foxglove = _bus(secrets_dir, "foxglove", stack.endpoint)
        buses += [viewer, operator, foxglove]
        commands = Collector(viewer, KEYS.command)
        _wait_alive(viewer, {"gateway", "controller"})
        deadline = time.monotonic() + 20
        while len(commands.items) < 50 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(commands.items) >= 50, stack.log("controller")  # the controller commands the arm: the loop runs

        def stiffness() -> list[float]:
            replies = operator.get(KEYS.controller_config)
            assert replies and replies[0][2], replies
            return json.loads(replies[0][1])["stiffness_translational_n_m"]

        def read(bus, payload: bytes | None = None) -> dict:
            """The effective config on the read-only key (one reply, from the controller)."""
            replies = bus.get(KEYS.controller_effective_config, payload=payload, timeout_s=2.0)
            assert len(replies) == 1 and replies[0][2], replies
            return json.loads(replies[0][1])

        before = stiffness()
        assert read(viewer) == json.loads(operator.get(KEYS.controller_config)[0][1])  # a viewer reads the config
        change = json.dumps({"stiffness_translational_n_m": [321.0, 322.0, 323.0]}).encode()
        viewer.session.put(KEYS.controller_config, change)
        assert viewer.get(KEYS.controller_config, payload=change, timeout_s=1.0) == []  # the confirming get, dropped
        assert viewer.get(KEYS.controller_config, timeout_s=1.0) == []  # input keys are the operator's to get
        # A wildcard that would reach controller/config too is not included in what a viewer may get: dropped whole.
        assert viewer.get(f"{KEYS.prefix}/controller/*", payload=change, timeout_s=1.0) == []
        # On the read-only key a payload is ignored, the viewer's and the operator's alike; a put there goes nowhere.
        assert read(viewer, change)["stiffness_translational_n_m"] == before
        assert read(operator, change)["stiffness_translational_n_m"] == before
        operator.session.put(KEYS.controller_effective_config, change)
        time.sleep(0.5)
        assert stiffness() == before and read(viewer)["stiffness_translational_n_m"] == before
        # The live view's user: the confirming get on controller/config is its (the Parameters panel), a put is not,
        # nor are the inputs it never sends.
        wrench_before = operator.get(KEYS.wrench)[0][1]
        foxglove.session.put(KEYS.controller_config, change)
        wrench = json.dumps({"wrench": [0.0, 0.0, 5.0, 0.0, 0.0, 0.0]}).encode()
        assert foxglove.get(KEYS.wrench, payload=wrench, timeout_s=1.0) == []
        time.sleep(0.5)
        assert stiffness() == before and operator.get(KEYS.wrench)[0][1] == wrench_before
        view_change = json.dumps({"stiffness_translational_n_m": [411.0, 412.0, 413.0]}).encode()
        [(_, reply, ok)] = foxglove.get(KEYS.controller_config, payload=view_change, timeout_s=2.0)
        assert ok and json.loads(reply)["accepted"] is True, reply
        deadline = time.monotonic() + 5
        while read(foxglove)["stiffness_translational_n_m"] != [411.0, 412.0, 413.0] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert read(foxglove)["stiffness_translational_n_m"] == [411.0, 412.0, 413.0]
        operator.session.put(KEYS.controller_config, change)
        deadline = time.monotonic() + 5
        while stiffness() != [321.0, 322.0, 323.0] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert stiffness() == [321.0, 322.0, 323.0]
        [(_, reply, ok)] = operator.get(KEYS.wrench, payload=wrench, timeout_s=2.0)  # that key answers who may send
        assert ok and json.loads(reply)["accepted"] is True, reply
        # Reading what only answers is everyone's.
        assert json.loads(viewer.get(f"{KEYS.prefix}/gateway/config")[0][1])["mode"] == "lockstep"
        assert all(stack.alive(s) for s in ("router", "gateway", "controller"))
    finally:
        for bus in buses:
            bus.close()
        stack.stop()


# -- refusals, in one line --------------------------------------------------------------------------


def _bad_credentials(secrets_dir, tmp_path) -> dict[str, tuple[dict[str, str], str]]:
    d = secrets_dir.directory
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(f'user = "viewer"\npassword = "not-the-password"\nca = "{d / "ca.pem"}"\n')
    unknown = tmp_path / "unknown.toml"
    unknown.write_text(f'user = "mallory"\npassword = "x"\nca = "{d / "ca.pem"}"\n')
    for f in (wrong, unknown):
        f.chmod(0o600)
    return {
        "wrong password": ({"IMP_CREDENTIALS": str(wrong)}, "refused user 'viewer'"),
        "unknown user": ({"IMP_CREDENTIALS": str(unknown)}, "refused user 'mallory'"),
        "no credentials": ({"IMP_TLS_CA": str(d / "ca.pem")}, "asks for a user and password, and none was given"),
    }


@pytest.mark.slow
def test_bad_credentials_are_refused_in_one_line_by_a_service_and_by_impctl(tmp_path, secrets_dir):
    other = ensure_secrets(tmp_path / "other")  # a CA the router does not know
    cases = _bad_credentials(secrets_dir, tmp_path)
    cases["untrusted certificate"] = (_cred(other, "viewer"), "does not trust")
    stack = _secure_stack(tmp_path, secrets_dir)
    try:
        env = {k: v for k, v in stack.env.items() if not k.startswith("IMP_")}
        runs = {}
        for case, (extra, expected) in cases.items():  # all at once: each is a process start-up of a few seconds
            for who, argv in (("service", ["services.trajectory", "--endpoint", stack.endpoint]),
                              ("impctl", ["services.impctl", "--endpoint", stack.endpoint, "status"])):
                runs[case, who] = (expected, subprocess.Popen([sys.executable, "-m", *argv], cwd=ROOT, env={**env, **extra},
                                                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        # zenoh opens a peer session even when the router refused it (with its default config): the bus says that no
        # router took it instead of running alone.
        peer_config = tmp_path / "peer.json5"
        peer_config.write_text(json.dumps({"mode": "peer", "connect": {"endpoints": [stack.endpoint]},
                                           "scouting": {"multicast": {"enabled": False}},
                                           "transport": {"link": {"tls": {"root_ca_certificate": str(secrets_dir.ca)}}}}))
        runs["peer without credentials", "service"] = ("opened, with no router", subprocess.Popen(
            [sys.executable, "-m", "services.trajectory", "--endpoint", stack.endpoint], cwd=ROOT,
            env={**env, "ZENOH_CONFIG": str(peer_config)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        for (case, who), (expected, proc) in runs.items():
            _, err = proc.communicate(timeout=120)
            lines = err.strip().splitlines()
            assert proc.returncode != 0 and len(lines) == 1 and expected in lines[0], (case, who, err)
    finally:
        stack.stop()



# -- impctl replay under --secure: the replay namespace only ---------------------------------------------


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A short composed session (gateway and controller, lockstep), recorded in one process."""
    import msgspec

    from common.config import StackConfig
    from services.composed import record_composed_session

    config = msgspec.convert({"gateway": {"lockstep_participants": []}}, StackConfig)
    (path,) = record_composed_session(config, 40, tmp_path_factory.mktemp("rec"), session_id="sec")
    return path


def _impctl_replay(secrets, user: str, endpoint: str, recording, *args: str, wait: bool = True):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "IMP_CREDENTIALS": str(secrets.credentials(user))}
    argv = [sys.executable, "-m", "services.impctl", "--endpoint", endpoint, "--json", "replay", str(recording), *args]
    if wait:
        return subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    return subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_impctl_replay_refuses_in_one_line_what_a_secured_router_would_drop(secrets_dir, recording):
    endpoint = f"tls/127.0.0.1:{free_port()}"  # nothing listens: both are refused before connecting
    onto_the_robot = _impctl_replay(secrets_dir, "replay", endpoint, recording, "--force")
    lines = onto_the_robot.stderr.strip().splitlines()
    assert onto_the_robot.returncode == 1 and len(lines) == 1, onto_the_robot.stderr
    assert "may publish only under replay/" in lines[0] and "lab/iiwa/" in lines[0] and "--remap lab=replay" in lines[0]
    as_operator = _impctl_replay(secrets_dir, "operator", endpoint, recording, "--remap", "lab=replay")
    lines = as_operator.stderr.strip().splitlines()
    assert as_operator.returncode == 1 and len(lines) == 1, as_operator.stderr
    assert "publishes as the user 'replay'" in lines[0] and "not as 'operator'" in lines[0]


def test_a_secured_launch_refuses_a_live_view_beyond_loopback(tmp_path):
    compose = tmp_path / "compose.yaml"
    text = (ROOT / "deploy" / "compose.yaml").read_text()
    assert '"--host", "${IMP_FOXGLOVE_HOST:-0.0.0.0}"' in text
    compose.write_text(text.replace('"--host", "${IMP_FOXGLOVE_HOST:-0.0.0.0}"', '"--host", "0.0.0.0"'))
    up = subprocess.run([sys.executable, "-m", "services.impctl", "up", "-f", str(compose), "--secure", "--port",
                         str(free_port()), "--foxglove-port", str(free_port()), "--state-dir", str(tmp_path / "state")],
                        cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = up.stderr.strip().splitlines()
    assert up.returncode == 1 and len(lines) == 1, up.stderr
    assert "would listen on 0.0.0.0" in lines[0] and "no authentication" in lines[0] and "--no-foxglove" in lines[0]
    assert not (tmp_path / "state" / "up.json").exists()


def test_no_robot_starts_in_the_replay_namespace(tmp_path):
    gateway = subprocess.run([sys.executable, "-m", "services.gateway", "--ns", "replay", "--endpoint",
                              f"tcp/127.0.0.1:{free_port()}"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = gateway.stderr.strip().splitlines()
    assert gateway.returncode == 2 and len(lines) == 1 and "'replay' is where replays go" in lines[0], gateway.stderr
    up = subprocess.run([sys.executable, "-m", "services.impctl", "up", "--ns", "replay", "--port", str(free_port()),
                         "--state-dir", str(tmp_path / "state")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = up.stderr.strip().splitlines()
    assert up.returncode == 1 and len(lines) == 1 and "--ns replay" in lines[0] and "replays go" in lines[0], up.stderr
    assert not (tmp_path / "state" / "up.json").exists()  # nothing was started


@pytest.mark.slow
def test_a_secured_replay_reaches_the_replay_namespace_and_the_router_refuses_the_robots_keys(tmp_path, secrets_dir,
                                                                                              recording):
    from services.playback.replay import Replayer, ReplayOptions
    from services.playback.source import open_recording

    stack = _secure_stack(tmp_path, secrets_dir)
    buses = []
    proc = None
    try:
        viewer, robot, operator = (_bus(secrets_dir, u, stack.endpoint) for u in ("viewer", "robot", "operator"))
        buses += [viewer, robot, operator]
        seen: dict[str, list[str]] = {"viewer": [], "robot": []}
        viewer.subscribe("**", lambda k, p: seen["viewer"].append(k))
        robot.subscribe("**", lambda k, p: seen["robot"].append(k))  # as the composed robot process would
        # Into the replay namespace, paused until the operator resumes it on its control key (there too).
        proc = _impctl_replay(secrets_dir, "replay", stack.endpoint, recording, "--remap", "lab=replay", "--rate", "0",
                              "--paused", wait=False)
        control = "replay/iiwa/replay/control"
        deadline, replies = time.monotonic() + 60, []
        while not replies and time.monotonic() < deadline and proc.poll() is None:
            replies = operator.get(control, payload=b'{"action": "status"}', timeout_s=1.0)
        assert replies and replies[0][2] and json.loads(replies[0][1])["paused"] is True, (replies, proc.poll())
        assert viewer.get(control, payload=b'{"action": "stop"}', timeout_s=1.0) == []  # not a viewer's to control
        [(_, reply, ok)] = operator.get(control, payload=b'{"action": "resume"}', timeout_s=2.0)
        assert ok, reply
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        result = json.loads(out)
        time.sleep(0.5)
        with open_recording(recording) as rec:
            recorded = sum(1 for c, _ in rec.messages() if not c.derived)
        assert result["sent"] == recorded > 0 and not result["stopped"]
        assert len(seen["viewer"]) == recorded and all(k.startswith("replay/iiwa/") for k in seen["viewer"])
        assert seen["robot"] == []  # nothing replayed reaches a robot's process, even under replay/
        # The same replay onto the recorded keys, by the library (impctl refuses it before connecting): the router
        # drops every sample, so a live robot's inputs are out of a replay's reach.
        seen["viewer"].clear()
        replay = _bus(secrets_dir, "replay", stack.endpoint)
        buses.append(replay)
        with open_recording(recording) as rec:
            replayer = Replayer(rec, replay, ReplayOptions(rate=0))
            assert all(k.startswith("lab/iiwa/") for k in replayer.key_map.values())
            refused = replayer.run()
            time.sleep(0.5)
            replayer.close()
        assert refused.sent == recorded and seen["viewer"] == [] and seen["robot"] == []
        assert stack.alive("router")
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
        for bus in buses:
            bus.close()
        stack.stop()


# -- impctl up --secure, and the README's session with credentials -----------------------------------


def _readme_secure_session(state_dir, port: int) -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- secure zenoh-cli session", 1)[1].split("```sh\n", 1)[1].split("```", 1)[0]
    # A busy machine takes seconds to start a zenoh client: the subscription gets longer.
    return [line.replace("127.0.0.1:7447", f"127.0.0.1:{port}").replace(".impctl/", f"{state_dir}/")
            .replace("timeout 5 ", "timeout 12 ")
            for line in block.splitlines() if line.strip() and not line.startswith("#")]


def _listening(port: int) -> set[str]:
    """The local addresses of this machine's TCP listeners on ``port`` (as /proc/net/tcp* spell them: 0100007F is
    127.0.0.1, 00000000 any address)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as f:
                rows = f.read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            local, state = row.split()[1], row.split()[3]
            address, hex_port = local.rsplit(":", 1)
            if state == "0A" and int(hex_port, 16) == port:
                found.add(address)
    return found


@pytest.mark.slow
def test_up_secure_runs_the_stack_the_live_view_and_the_readme_session_with_credentials(tmp_path):
    import asyncio

    from tests.test_foxglove_live import STIFFNESS, _connect, _parameter
    from tests.test_up import COMPOSED, STACK, _end_up, _start_up

    port, view_port = free_port(), free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    state_dir = tmp_path / "state"
    up, lines = _start_up(tmp_path, "--port", str(port), "--secure", "--recordings", str(tmp_path / "rec"),
                          foxglove_port=view_port)
    pids: list[int] = []
    bus = None
    try:
        ready = lines.wait_for("ready", timeout=150)
        assert set(ready["pids"]) == {*COMPOSED, "foxglove"}
        pids = list(ready["pids"].values())
        # The live view runs as its own user, its WebSocket on loopback only.
        with open(f"/proc/{ready['pids']['foxglove']}/environ", "rb") as f:
            view_env = dict(v.split(b"=", 1) for v in f.read().split(b"\0") if b"=" in v)
        assert view_env[b"IMP_CREDENTIALS"].endswith(b"/credentials/foxglove.toml")
        assert _listening(view_port) == {"0100007F"}
        secrets = state_dir / "secrets"
        assert oct(secrets.stat().st_mode & 0o777) == "0o700"
        session = _readme_secure_session(state_dir, port)
        prelude = "; ".join(line for line in session if "=" in line.split()[0])
        outputs = {}
        for line in session:
            if "=" in line.split()[0]:
                continue
            result = subprocess.run(["bash", "-c", f"{prelude}; {line}"], capture_output=True, text=True, timeout=60,
                                    env=impctl_env())
            assert result.returncode in (0, 124), (line, result.stderr[-500:])
            outputs[line] = result.stdout
        gateway = json.loads(next(v for k, v in outputs.items() if "gateway/config" in k).strip().splitlines()[-1])
        assert gateway["mode"] == "lockstep"
        state = json.loads(next(v for k, v in outputs.items() if "robot/state" in k).strip().splitlines()[0])
        assert state["seq"] > 0
        time.sleep(0.5)
        os.environ["IMP_CREDENTIALS"] = str(secrets / "credentials" / "operator.toml")
        try:
            bus = ZenohBus(BusConfig(endpoint=endpoint), mode="client")
        finally:
            del os.environ["IMP_CREDENTIALS"]
        config = json.loads(bus.get(KEYS.controller_config)[0][1])
        assert config["stiffness_translational_n_m"] == [800.0] * 3  # the operator's put, not the viewer's
        effective = json.loads(next(v for k, v in outputs.items() if "effective_config" in k).strip().splitlines()[-1])
        assert effective["stiffness_translational_n_m"] == [800.0] * 3  # the viewer read it
        # impctl reads the config on the read-only key: a viewer's status and config show it.
        as_viewer = {**impctl_env(), "IMP_CREDENTIALS": str(secrets / "credentials" / "viewer.toml")}
        status = subprocess.run([sys.executable, "-m", "services.impctl", "--endpoint", endpoint, "--json", "status"],
                                cwd=ROOT, capture_output=True, text=True, timeout=60, env=as_viewer)
        assert status.returncode == 0, status.stderr
        status = json.loads(status.stdout)
        assert all(s["alive"] for name, s in status["services"].items() if name in STACK)
        assert status["config"]["stiffness_translational_n_m"] == [800.0] * 3
        shown = subprocess.run([sys.executable, "-m", "services.impctl", "--endpoint", endpoint, "--json", "config"],
                               cwd=ROOT, capture_output=True, text=True, timeout=60, env=as_viewer)
        assert shown.returncode == 0 and json.loads(shown.stdout)["stiffness_translational_n_m"] == [800.0] * 3, shown

        async def through_the_view() -> None:  # the Parameters panel: reads on the read-only key, sets by its get
            ws, viewer = await _connect(f"ws://127.0.0.1:{view_port}")
            async with ws:
                await viewer.op(op="getParameters", parameterNames=[STIFFNESS], id="read")
                reply = await viewer.pump(lambda op: op.get("id") == "read", 10)
                assert reply is not None and _parameter(reply, STIFFNESS) == [800.0] * 3, viewer.ops[-3:]
                await viewer.op(op="setParameters", id="set",
                                parameters=[{"name": STIFFNESS, "value": [600.0, 610.0, 620.0], "type": "float64_array"}])
                reply = await viewer.pump(lambda op: op.get("id") == "set", 10)
                assert reply is not None and _parameter(reply, STIFFNESS) == [600.0, 610.0, 620.0], viewer.ops[-3:]

        asyncio.run(through_the_view())
        config = json.loads(bus.get(KEYS.controller_config)[0][1])
        assert config["stiffness_translational_n_m"] == [600.0, 610.0, 620.0]  # the controller's, set through the view
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=60) == 0, up.stderr.read()[-2000:]
        said = up.stderr.read()
        assert "runs as the user 'foxglove'" in said and "no authentication of its own" in said, said[-2000:]
        assert "left out" not in said
    finally:
        _end_up(up, lines, bus, pids)


def test_up_refuses_a_real_robot_open_to_the_network_without_authentication(tmp_path):
    out = subprocess.run([sys.executable, "-m", "services.impctl", "up", "--robot", "fri", "--bind", "0.0.0.0",
                          "--port", str(free_port()), "--state-dir", str(tmp_path / "state")],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 1 and len(lines) == 1, out.stderr
    assert "refusing to serve a real robot on tcp/0.0.0.0" in lines[0] and "--insecure" in lines[0]
    assert not (tmp_path / "state" / "up.json").exists()  # nothing was started


@pytest.mark.slow
def test_mutual_tls_refuses_a_client_without_a_trusted_certificate(tmp_path, secrets_dir):
    from common.bus.credentials import Credentials

    stack = Stack(tmp_path)
    stack.endpoint = f"tls/127.0.0.1:{stack.port}"
    stack.start("router", "--secrets", str(secrets_dir.directory), "--mtls")
    other = ensure_secrets(tmp_path / "other")
    users = read_users(secrets_dir.users_file)
    ca = str(secrets_dir.ca)
    try:
        with_cert = load_file(secrets_dir.credentials("viewer"))
        no_cert = Credentials("viewer", users["viewer"], ca, origin="test")
        foreign = Credentials("viewer", users["viewer"], ca, str(other.directory / "certs" / "viewer.pem"),
                              str(other.directory / "certs" / "viewer.key"), origin="test")
        import common.bus.zenoh_bus as zb

        for creds, ok in ((with_cert, True), (no_cert, False), (foreign, False)):
            old = zb.from_environment
            zb.from_environment = lambda creds=creds: creds
            try:
                bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
                bus.close()
                opened = True
            except BusError as exc:
                opened = False
                assert len(str(exc).splitlines()) == 1 and stack.endpoint in str(exc), str(exc)
            finally:
                zb.from_environment = old
            assert opened == ok, (creds.cert, ok)
    finally:
        stack.stop()
