"""The estimator as a real process beside router, gateway and controller: ``ft/wrench``, ``ft/zero``, ``impctl ft``."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest

from common.bus import ZenohBus
from common.codec import decode
from common.config import BusConfig
from common.keys import Keys
from common.messages import Event, FtWrench
from tests.procs import ROOT, Stack

KEYS = Keys()


class Collector:
    def __init__(self, bus, key):
        self.items: list[bytes] = []
        self._lock = threading.Lock()
        bus.subscribe(key, self._on)

    def _on(self, key, payload):
        with self._lock:
            self.items.append(payload)

    def decoded(self, message_type):
        with self._lock:
            return [decode(p, message_type) for p in self.items]


def _impctl(stack: Stack, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.impctl", *args, "--endpoint", stack.endpoint, "--timeout", "10"],
                          cwd=ROOT, env=stack.env, capture_output=True, text=True, timeout=60)


def _wait_for(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


@pytest.mark.slow
def test_estimator_process_publishes_every_step_and_zeroes_on_request(tmp_path):
    # The estimator is a lockstep participant: the gateway waits for its ack, so every state gets an estimate.
    stack = Stack(tmp_path, {"gateway": {"scene": "empty", "lockstep_participants": ["ft_estimator"]}})
    bus = None
    try:
        stack.start("router")
        bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        wrenches = Collector(bus, KEYS.ft_wrench)
        events = Collector(bus, KEYS.events)
        stack.start("controller")
        stack.start("ft_estimator")
        _wait_for(lambda: len(bus.alive(KEYS.alive_all)) >= 2, 30, "controller and ft_estimator")
        time.sleep(0.5)  # let the subscribers' declarations reach every peer before the clock starts
        stack.start("gateway")
        _wait_for(lambda: len(wrenches.items) > 300, 60, "300 estimates")

        bus.session.put(KEYS.perturb, b'{"wrench": [0, 10, 0, 0, 0, 0]}')
        start = decode(wrenches.items[-1], FtWrench).seq
        _wait_for(lambda: decode(wrenches.items[-1], FtWrench).seq > start + 1500, 60, "1.5 s of robot time")
        pushed = decode(wrenches.items[-1], FtWrench)
        assert pushed.wrench_tool_base[1] == pytest.approx(10.0, abs=0.3) and pushed.reliable

        # impctl ft shows it; impctl ft --zero makes the push the bias.
        shown = _impctl(stack, "ft", "--json")
        assert shown.returncode == 0, shown.stderr
        assert json.loads(shown.stdout)["wrench_tool_base"][1] == pytest.approx(10.0, abs=0.3)
        zeroed = _impctl(stack, "ft", "--zero", "--window", "0.05", "--json")
        assert zeroed.returncode == 0, zeroed.stderr
        reply = json.loads(zeroed.stdout)
        assert reply["zeroed"] and reply["bias_seq"] > pushed.seq
        assert reply["bias_tool_base"][1] == pytest.approx(10.0, abs=0.3)
        assert abs(reply["wrench_tool_base"][1]) < 0.1
        table = _impctl(stack, "ft")
        assert table.returncode == 0 and "bias (base)" in table.stdout and "environment applies to the tool" in table.stdout

        # Bad input on ft/zero is rejected with a reason; everything keeps running.
        bus.session.put(KEYS.ft_zero, b'{"window_s": [1, 2]}')
        bad_window = _impctl(stack, "ft", "--zero", "--window", "-1")
        assert bad_window.returncode == 2 and "must be a finite number of seconds" in bad_window.stderr
        n = len(wrenches.items)
        _wait_for(lambda: len(wrenches.items) > n + 200, 30, "more estimates after bad input")
        rejected = [e for e in events.decoded(Event) if e.code == "rejected" and e.key == KEYS.ft_zero]
        assert len(rejected) == 1 and "window_s" in rejected[0].message
        assert all(stack.alive(s) for s in ("router", "gateway", "controller", "ft_estimator"))
    finally:
        if bus is not None:
            bus.close()
        stack.stop()
    seqs = [w.seq for w in wrenches.decoded(FtWrench)]
    distinct = sorted(set(seqs))
    assert distinct == list(range(distinct[0], distinct[-1] + 1))  # no step without its estimate
    zeroed_events = [e for e in events.decoded(Event) if e.code == "ft_zeroed"]
    assert len(zeroed_events) == 1 and zeroed_events[0].seq == reply["bias_seq"]
