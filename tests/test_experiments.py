"""Experiment framework pieces without a session: friction, delay line, scripts, angles, the CLI's errors."""

from __future__ import annotations

import json

import msgspec
import numpy as np
import pytest

from common.config import CommandDelayConfig, GatewayConfig, JointFrictionConfig, StackConfig
from common.geometry import quat_from_axis_angle
from services.experiments.analysis import rotation_error_euler_xyz
from services.experiments.scenario import Script
from services.experiments.singularity import direction_reversals
from services.gateway.delay import CommandDelay
from services.gateway.sim_core import SimRobot
from services.impctl import cli
from services.scenario.core import load_script


def test_the_stribeck_loss_falls_from_the_breakaway_to_the_coulomb_level():
    from services.gateway.friction import JointFriction

    config = JointFrictionConfig(enabled=True)
    sim = SimRobot(GatewayConfig(scene="empty"))
    friction = JointFriction(config, sim.model, sim.vadr)
    v_s = config.stribeck_velocity_rad_s
    loss = friction.loss_nm(np.array([0.0, v_s, 10 * v_s, 0, 0, 0, 0]))
    assert loss[0] == pytest.approx(config.stiction_nm[0])
    assert loss[1] == pytest.approx(config.coulomb_nm[1] + (config.stiction_nm[1] - config.coulomb_nm[1]) / np.e)
    assert loss[2] == pytest.approx(config.coulomb_nm[2], abs=1e-9)


def _joint7_after(torque_nm: float, friction: bool) -> float:
    gateway = msgspec.convert({"scene": "empty", "joint_friction": {"enabled": friction}}, GatewayConfig)
    sim = SimRobot(gateway)
    q0 = sim.q[6]
    tau = np.zeros(7)
    tau[6] = torque_nm
    for _ in range(300):
        sim.step(tau)
    return abs(sim.q[6] - q0)


def test_joint_friction_holds_a_joint_below_breakaway_and_lets_it_slip_above():
    stiction = JointFrictionConfig().stiction_nm[6]
    held, free = _joint7_after(0.8 * stiction, friction=True), _joint7_after(0.8 * stiction, friction=False)
    assert free > 0.05  # the same torque swings it without friction
    assert held < 2e-3 and held < 0.03 * free  # held, up to the creep of MuJoCo's soft friction-loss constraint
    assert _joint7_after(2.0 * stiction, friction=True) > 0.05


def test_friction_is_off_by_default_and_bad_values_are_refused():
    assert SimRobot(GatewayConfig(scene="empty")).friction is None
    with pytest.raises(msgspec.ValidationError, match="stiction_nm"):
        msgspec.convert({"gateway": {"joint_friction": {"stiction_nm": [0.1] * 7}}}, StackConfig)
    with pytest.raises(msgspec.ValidationError, match="coulomb_nm must not be negative"):
        msgspec.convert({"gateway": {"joint_friction": {"coulomb_nm": [-1.0] + [0.0] * 6}}}, StackConfig)


def test_the_delay_line_applies_each_command_k_steps_late():
    delay = CommandDelay(CommandDelayConfig(steps=3))
    out = [delay(np.full(7, float(k)))[0] for k in range(8)]
    assert out == [0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0]


def test_jitter_never_applies_an_older_command_after_a_newer_one_and_is_seeded():
    def run(seed: int) -> list[float]:
        delay = CommandDelay(CommandDelayConfig(steps=2, jitter_steps=3, seed=seed))
        return [delay(np.full(7, float(k)))[0] for k in range(200)]

    out = run(1)
    assert out == run(1) and out != run(2)
    assert all(b >= a for a, b in zip(out, out[1:], strict=False))
    lags = [k - v for k, v in enumerate(out) if k > 10]
    assert min(lags) >= 2 and max(lags) <= 5 + 3  # 2 steps plus up to 3 of jitter, plus waiting for the next arrival


def test_a_delayed_sim_gateway_applies_the_torque_later():
    delayed = msgspec.convert({"scene": "empty", "command_delay": {"steps": 5}}, GatewayConfig)
    sim = SimRobot(delayed)
    tau = np.zeros(7)
    tau[6] = 1.0
    sim.step(tau)
    assert sim.tau_commanded[6] == 0.0
    for _ in range(5):
        sim.step(tau)
    assert sim.tau_commanded[6] == 1.0


def test_a_script_is_the_scenario_service_toml_and_stamps_its_steps():
    script = (Script().at(0.02, "controller/config", stiffness_nullspace_nm_rad=5.0)
              .at(0.5, "sim/perturb", wrench=[1.0, 0.0, 0.0, 0.0, 0.0, 0.0], duration_s=0.1))
    built = script.build()
    assert sorted(built) == [20, 500]
    assert load_script(text=script.toml()) == built  # byte for byte the same inputs through the scenario service
    with pytest.raises(ValueError, match="not a scenario input"):
        Script().at(0.0, "robot/command", tau_nm=[0.0] * 7)
    with pytest.raises(msgspec.ValidationError, match="wrench"):
        Script().at(0.0, "sim/perturb", wrench=[1.0]).build()


def test_euler_xyz_error_of_a_known_rotation():
    q_ref = np.array([[1.0, 0.0, 0.0, 0.0]])
    q = quat_from_axis_angle([0.0, 1.0, 0.0], 0.3)
    assert rotation_error_euler_xyz(np.array([q]), q_ref)[0] == pytest.approx([0.0, 0.3, 0.0], abs=1e-12)
    q = quat_from_axis_angle([1.0, 0.0, 0.0], -0.2)
    assert rotation_error_euler_xyz(np.array([q]), q_ref)[0] == pytest.approx([-0.2, 0.0, 0.0], abs=1e-12)


def test_direction_reversals_count_oscillations_not_creep():
    t = np.linspace(0.0, 2.0, 2001)
    assert direction_reversals(np.exp(-t)) == 0
    assert direction_reversals(0.01 * np.sin(2 * np.pi * 2.0 * t)) == 8
    assert direction_reversals(0.0004 * np.sin(2 * np.pi * 2.0 * t)) == 0  # below the 1 mrad hysteresis


def test_list_names_every_experiment(capsys):
    assert cli.main(["experiment", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    names = [r["name"] for r in rows]
    assert names[:2] == ["tracking", "tracking_friction"]
    assert {"sliding", "translational_compliance", "rotational_compliance", "nullspace", "singularity", "out_of_reach",
            "delay", "computation_time"} <= set(names)
    tracking = rows[0]
    assert (tracking["sessions"], tracking["sessions_short"]) == (15, 2)  # 5 stiffnesses x 3 damping factors


def test_bad_requests_are_one_line_errors(tmp_path, capsys):
    assert cli.main(["experiment", "run", "nope", "--root", str(tmp_path)]) == 1
    assert "no experiment 'nope': use one of tracking" in capsys.readouterr().err
    assert cli.main(["experiment", "run", "tracking", "--mode", "lockstep", "--robot", "fri-mock", "--root",
                     str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "FRI runs on the robot's clock, it has no lockstep" in err
    assert cli.main(["experiment", "report", str(tmp_path / "missing.mcap")]) == 1
    assert "missing.mcap: no such recording" in capsys.readouterr().err
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    assert cli.main(["experiment", "report", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad.mcap" in err
    assert not list(tmp_path.glob("tracking*"))  # nothing was written


@pytest.mark.parametrize("scene", ["peg", "peg_rough"])
def test_peg_scenes_compile_with_the_peg_on_the_tool_and_step_without_warnings(scene):
    import mujoco

    from common.config import ToolConfig
    from common.robot_model import SimOptions, load_mujoco

    model = load_mujoco(ToolConfig(tcp_offset_m=[0.0, 0.0, 0.15]), SimOptions(scene=scene))
    peg = model.geom("peg_shaft")
    assert model.body(peg.bodyid[0]).parentid[0] == model.body("tool").id
    assert peg.size[0] == pytest.approx(0.010) and 2 * peg.size[1] == pytest.approx(0.06)
    slab = model.geom("hole_box_px")
    hole_half_width = slab.pos[0] - slab.size[0]
    assert 2 * hole_half_width == pytest.approx(0.025)  # 5 mm wider than the peg
    assert model.geom_friction[slab.id][0] == pytest.approx({"peg": 0.3, "peg_rough": 0.8}[scene])
    data = mujoco.MjData(model)
    for _ in range(500):
        mujoco.mj_step(model, data)
    assert all(w.number == 0 for w in data.warning) and np.all(np.isfinite(data.qpos))


@pytest.mark.parametrize("args", [["--mode", "realtime"], ["--robot", "fri-mock"]])
def test_an_experiment_that_needs_lockstep_is_refused_on_a_running_clock_in_one_line(tmp_path, capsys, args):
    assert cli.main(["experiment", "run", "delay", "--short", *args, "--root", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "delay cannot run with --mode realtime" in err and "exact delays of k steps" in err
    assert not list(tmp_path.iterdir())  # refused before anything ran or was written


def test_the_session_config_and_script_for_the_processes_load_back_exactly():
    from services.experiments import get
    from services.experiments.launch import config_toml, on_robot_steps, process_config, script_toml
    from services.experiments.spec import Options

    session = get("sliding").sessions(Options(short=True))[0]
    sim = process_config(session.config, "realtime", "sim")
    assert sim.gateway.mode == "realtime" and sim.gateway.backend == "sim" and sim.controller == session.config.controller
    fri = process_config(session.config, "realtime", "fri-mock")
    assert fri.gateway.backend == "fri" and fri.gateway.initial_q_rad == session.config.gateway.initial_q_rad
    assert fri.fri_mock.send_period_ms == 4 and fri.fri_mock.fair_missing_fraction == 0.4  # as deploy/robots/fri-mock.toml
    assert fri.ft.torque_source == "robot"
    from common.config import load_config

    assert load_config(text=config_toml(fri)) == fri
    assert load_script(text=script_toml(session)) == session.script
    moved = on_robot_steps(session, 4)
    assert moved.steps == round(session.steps / 4) and sorted(moved.script) == [0, 200]  # 1 ms and 0.8 s, in 4 ms steps
    assert [k for k, _ in moved.script[0]] == ["controller/reference", "controller/wrench"]
    assert json.loads(moved.script[200][0][1])["seq"] == 200
    assert load_script(text=script_toml(moved)) == moved.script


def test_an_anchored_scenario_starts_once_the_robot_is_under_control_and_sends_what_a_lost_state_held():
    from common.bus import LocalBus
    from common.keys import Keys
    from common.messages import Event, Pose, RobotState
    from services.scenario.node import ORIGIN_EVENT, ScenarioNode

    keys = Keys("lab", "iiwa")
    bus = LocalBus()
    sent: list[tuple[str, dict]] = []
    bus.subscribe(f"{keys.prefix}/sim/perturb", lambda k, p: sent.append((k, json.loads(p))))
    events: list[Event] = []
    bus.subscribe(keys.events, lambda k, p: events.append(msgspec.json.decode(p, type=Event)))
    script = (Script().at(0.0, "sim/perturb", wrench=[1.0, 0, 0, 0, 0, 0], duration_s=0.1)
              .at(0.003, "sim/perturb", wrench=[2.0, 0, 0, 0, 0, 0], duration_s=0.1)).build()
    ScenarioNode(bus, keys, script, ack=False, anchor=10)
    pose = Pose(position_m=[0.0, 0.0, 0.0], quat_wxyz=[1.0, 0.0, 0.0, 0.0])

    def state(seq: int, holding: bool = False) -> None:
        bus.publisher(keys.state)(msgspec.json.encode(RobotState(
            seq=seq, q_rad=[0.0] * 7, dq_rad_s=[0.0] * 7, tau_measured_nm=[0.0] * 7, tau_commanded_nm=[0.0] * 7,
            tau_external_nm=[0.0] * 7, pose_flange_base=pose, pose_tool_base=pose, holding=holding)))

    state(500, holding=True)  # held: the script does not start
    assert not events
    state(600)
    assert [(e.code, e.seq) for e in events] == [(ORIGIN_EVENT, 610)]
    state(609)
    assert not sent
    state(610)
    state(615)  # 611..614 were lost on the way: the input of 613 still goes
    assert [(p["wrench"][0], p["seq"]) for _, p in sent] == [(1.0, 610), (2.0, 613)]
    bus.close()
