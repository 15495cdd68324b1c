"""The realtime sim gateway's switches between command, zero overlay and hold are cross-fades, never steps: the
pure fade, then a realtime gateway whose controller stops answering and comes back."""

from __future__ import annotations

import threading
import time

import msgspec
import numpy as np
import pytest

from common.bus import LocalBus
from common.codec import decode, encode
from common.config import StackConfig
from common.keys import Keys
from common.messages import JointTorqueCommand, RobotState
from services.gateway.torque_fade import TorqueFade


def test_a_switch_is_a_linear_cross_fade_over_the_given_steps():
    fade = TorqueFade(fade_steps=9)
    command = np.array([0.0, 38.0, 0.0, -10.0, 0.0, 0.0, 0.0])
    first = [fade.apply("command", command).copy() for _ in range(10)]  # fades in from zero, as after a switch
    assert first[0][1] == pytest.approx(3.8) and np.array_equal(first[-1], command)
    out = [fade.apply("zero", np.zeros(7)).copy() for _ in range(11)]
    # Nine blended steps, 38/10 N m apart, then zero exactly.
    assert np.allclose([o[1] for o in out], [38.0 * (1 - k / 10) for k in range(1, 11)] + [0.0], atol=1e-12)
    assert out[-1].tolist() == [0.0] * 7
    steps = np.abs(np.diff(np.array([*first, *out]), axis=0)).max(axis=0)
    assert steps[1] == pytest.approx(3.8) and steps[3] == pytest.approx(1.0)


def test_a_fade_follows_a_moving_target_and_restarts_from_what_was_applied():
    fade = TorqueFade(fade_steps=3)
    for _ in range(4):
        fade.apply("hold", np.full(7, 2.0))
    a = fade.apply("command", np.full(7, 10.0))  # a = 1/4
    assert a[0] == pytest.approx(4.0)
    b = fade.apply("command", np.full(7, 14.0))  # a = 2/4, the target moved
    assert b[0] == pytest.approx(8.0)
    c = fade.apply("zero", np.zeros(7))  # a new switch mid-fade starts from the torque applied last
    assert c[0] == pytest.approx(6.0)
    assert TorqueFade(0).apply("command", np.ones(7))[0] == 1.0  # no fade: at once
    with pytest.raises(ValueError, match="fade_steps"):
        TorqueFade(-1)


def test_the_realtime_gateway_fades_out_when_commands_stop_and_in_when_they_return():
    """The robot does not compensate gravity here, so the controller's command carries it (tens of N m on joint
    2): without the fade it vanished in one step when the commands stopped, and came back in one."""
    from services.gateway.node import GatewayNode

    config = msgspec.convert({"gateway": {"mode": "realtime", "scene": "empty", "gravity_compensation": False,
                                          "watchdog_timeout_s": 0.03, "torque_fade_s": 0.02}}, StackConfig)
    keys = Keys(config.ns, config.robot)
    bus = LocalBus()
    answering = threading.Event()
    answering.set()
    states: list[RobotState] = []
    put_command = bus.publisher(keys.command)
    gateway = GatewayNode(bus, config)
    q0 = gateway.sim.q.copy()
    gravity_j2_nm = abs(gateway.sim.gravity_torque()[1])

    def controller(key, payload):  # gravity plus a joint PD about the start: the arm stays put
        state = decode(payload, RobotState)
        states.append(state)
        if answering.is_set():
            tau = gateway.sim.gravity_torque() + 200.0 * (q0 - np.asarray(state.q_rad)) - 20.0 * np.asarray(state.dq_rad_s)
            put_command(encode(JointTorqueCommand(seq=state.seq, tau_nm=tau.tolist())))

    bus.subscribe(keys.state, controller)
    gateway.start()
    try:
        time.sleep(0.3)
        answering.clear()  # the controller stops: zero overlay, then the watchdog holds
        deadline = time.monotonic() + 5
        while not (states and states[-1].holding) and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)
        answering.set()  # back: the hold ends
        time.sleep(0.3)
    finally:
        gateway.stop()
    applied = np.array([s.tau_commanded_nm for s in states])
    holding = [s.holding for s in states]
    assert gravity_j2_nm > 20.0
    assert any(holding) and not holding[-1], "the watchdog held and let go"
    # Fade steps: 20 at 1 kHz, so no step changes joint 2 by much more than a twenty-first of its gravity torque
    # (the margin: gravity and the servo move a little as the arm sags during the missed steps).
    per_step = np.abs(np.diff(applied, axis=0)).max(axis=0)
    assert per_step[1] < 1.3 * gravity_j2_nm / 21, (per_step, gravity_j2_nm)
    assert min(abs(a[1]) for a in applied) < 0.1 * gravity_j2_nm  # it did fade out (zero overlay)
    assert abs(applied[-1][1]) == pytest.approx(gravity_j2_nm, rel=0.1)  # and the command is back in full
