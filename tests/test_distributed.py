"""The stack as separate processes over a real zenoh router: determinism, bad input, watchdog."""

import json
import signal
import threading
import time

import numpy as np
import pytest

from common.bus import ZenohBus
from common.codec import decode
from common.config import BusConfig
from common.keys import Keys
from common.messages import Event, RobotState
from services.composed import ComposedStack
from services.scenario.core import load_script
from tests.loop import make_config
from tests.procs import Stack

KEYS = Keys()
SCRIPT = """
[[step]]
at_seq = 150
key = "controller/config"
payload = { stiffness_translational_n_m = [800.0, 300.0, 800.0], damping_factor_rotational = [0.8, 0.8, 0.8] }
[[step]]
at_seq = 400
key = "sim/perturb"
payload = { wrench = [0.0, 8.0, -3.0, 0.0, 0.0, 0.5], duration_s = 0.4 }
[[step]]
at_seq = 900
key = "controller/reference"
payload = { pose_base = { position_m = [0.55, 0.03, 0.42], quat_wxyz = [0.0, 0.0, 1.0, 0.0] } }
[[step]]
at_seq = 1400
key = "controller/wrench"
payload = { wrench = [0.0, 0.0, 4.0, 0.0, 0.0, 0.0], frame = "tool" }
"""
STEPS = 2000


def _composed_commands() -> list[bytes]:
    config = make_config(gateway={"lockstep_participants": ["scenario"]})
    stack = ComposedStack(config, load_script(text=SCRIPT), raw=True)
    stack.run_lockstep(STEPS)
    assert stack.scenario.failures == []
    return stack.recorder.messages["robot/command"][: STEPS + 1]


def test_two_lockstep_runs_give_byte_identical_commands():
    a, b = _composed_commands(), _composed_commands()
    assert len(a) == STEPS + 1
    assert [json.loads(x)["seq"] for x in a] == list(range(STEPS + 1))
    assert a == b
    # The script really acted: the commands are not all alike.
    taus = np.array([json.loads(x)["tau_nm"] for x in a])
    assert np.ptp(taus[:, 1]) > 1.0


class Collector:
    def __init__(self, bus, key, limit=None):
        self.items: list[bytes] = []
        self.done = threading.Event()
        self.limit = limit
        bus.subscribe(key, self._on)

    def _on(self, key, payload):
        self.items.append(payload)
        if self.limit is not None and len(self.items) >= self.limit:
            self.done.set()


@pytest.mark.slow
def test_zenoh_processes_give_the_same_commands_as_the_in_process_bus(tmp_path):
    expected = _composed_commands()
    script_path = tmp_path / "script.toml"
    script_path.write_text(SCRIPT)
    stack = Stack(tmp_path, {"gateway": {"lockstep_participants": ["scenario"]}})
    bus = None
    try:
        stack.start("router")
        bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        commands = Collector(bus, KEYS.command)
        stack.start("controller")
        stack.start("scenario", "--script", str(script_path))
        deadline = time.monotonic() + 30
        while len(bus.alive(KEYS.alive_all)) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)  # let the subscribers' declarations reach every peer before the clock starts
        stack.start("gateway")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if commands.items and json.loads(commands.items[-1])["seq"] >= STEPS:
                break
            time.sleep(0.1)
        got = {}
        for payload in commands.items:
            got.setdefault(json.loads(payload)["seq"], payload)  # a re-sent state gets the same command again
    finally:
        if bus is not None:
            bus.close()
        stack.stop()
    assert [got.get(seq) for seq in range(STEPS + 1)] == expected


@pytest.mark.slow
def test_bad_input_across_processes_is_rejected_and_everything_keeps_running(tmp_path):
    stack = Stack(tmp_path)
    bus = None
    try:
        stack.start("router")
        stack.start("gateway")
        stack.start("controller")
        bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        events = Collector(bus, KEYS.events)
        states = Collector(bus, KEYS.state)
        deadline = time.monotonic() + 30
        while len(bus.alive(KEYS.alive_all)) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)
        before = bus.get(KEYS.controller_config)[0][1]
        bad = [
            (KEYS.controller_config, b'{"stiffness_translational_n_m": [1, 2'),
            (KEYS.controller_config, b'{"stiffness_translational_n_m": [100, 200]}'),
            (KEYS.controller_config, b'{"stiffness_rotational_nm_rad": [10, -1, 10]}'),
            (KEYS.controller_config, b'{"nope": 1}'),
            (KEYS.reference, b'{"pose_base": {"position_m": [NaN, 0, 0.4], "quat_wxyz": [1, 0, 0, 0]}}'),
            (KEYS.wrench, b'{"wrench": ["x", 0, 0, 0, 0, 0]}'),
            (KEYS.command, b'{"tau_nm": [1, 2, 3]}'),
            (KEYS.perturb, b'{"wrench": [0, 0, 0, 0, 0, 0], "body": "link42"}'),
        ]
        n0 = len(states.items)
        for key, payload in bad:
            bus.session.put(key, payload)
        time.sleep(1.0)
        rejected = [decode(e, Event) for e in events.items]
        rejected = [e for e in rejected if e.code == "rejected"]
        assert sorted(e.key for e in rejected) == sorted(k for k, _ in bad)
        assert bus.get(KEYS.controller_config)[0][1] == before
        assert len(states.items) > n0 + 100  # the session went on stepping
        assert all(stack.alive(s) for s in ("router", "gateway", "controller"))
    finally:
        if bus is not None:
            bus.close()
        stack.stop()


@pytest.mark.slow
def test_realtime_watchdog_holds_when_the_controller_is_killed(tmp_path):
    # 250 Hz: the cross-process Python loop keeps this deadline on a busy 2-core machine; the watchdog
    # logic is the same at any rate (counted in steps of robot time).
    rate_hz, timeout_s = 250.0, 0.05
    stack = Stack(tmp_path, {"gateway": {"mode": "realtime", "watchdog_timeout_s": timeout_s, "control_rate_hz": rate_hz}})
    bus = None
    try:
        stack.start("router")
        stack.start("controller")
        stack.start("gateway")
        bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        states = Collector(bus, KEYS.state)
        commands = Collector(bus, KEYS.command)
        events = Collector(bus, KEYS.events)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # wait until the controller is in charge
            if states.items and not decode(states.items[-1], RobotState).holding and len(commands.items) > 200:
                break
            time.sleep(0.1)
        # A wrench so that losing the controller really matters: the arm is held against it.
        bus.session.put(KEYS.wrench, b'{"wrench": [0, 0, -10, 0, 0, 0]}')
        time.sleep(1.0)
        n_before = len(states.items)
        kill_state = decode(states.items[-1], RobotState)
        assert not kill_state.holding, stack.log("gateway")
        stack.kill("controller", signal.SIGKILL)
        time.sleep(2.5)
        last_command_seq = max(json.loads(c)["seq"] for c in commands.items)
        after = [decode(p, RobotState) for p in states.items[n_before:]]
        holds = [e for e in (decode(x, Event) for x in events.items) if e.code == "watchdog_hold" and e.seq > kill_state.seq]
        assert holds, stack.log("gateway")
        assert "the controller stopped answering" in holds[0].message, holds[0].message  # the cause, named
        timeout_steps = timeout_s * rate_hz
        assert 0 < holds[0].seq - last_command_seq <= timeout_steps + 2
        p_kill = np.asarray(kill_state.pose_tool_base.position_m)
        window = [s for s in after if s.seq <= holds[0].seq + int(2.0 * rate_hz)]
        assert window[-1].seq >= holds[0].seq + int(1.9 * rate_hz)  # two seconds of holding were observed
        drift = max(np.linalg.norm(np.asarray(s.pose_tool_base.position_m) - p_kill) for s in window)
        assert drift < 5e-3
        assert all(s.holding for s in after if s.seq > holds[0].seq)
        assert stack.alive("gateway")
    finally:
        if bus is not None:
            bus.close()
        stack.stop()
