#!/usr/bin/env python
"""Benchmark of the stack: controller tick, lockstep throughput and realtime service, each beside an in-run reference.

    python bench/bench_stack.py [--quick] [--json OUT]

Every figure is measured in this run next to a reference measured in the same run on the same machine
(see bench/README.md for what each one means). Child processes (zenoh router, gateway, controller and
the raw-socket / pipe partners) are started by this script and stopped by PID in ``finally`` blocks.
"""

from __future__ import annotations

import argparse
import copy
import gc
import importlib.metadata
import json
import os
import platform
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
# Small matrices: one BLAS thread, as the services run (services/runtime.py sets the same).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

PERIOD_S = 1e-3  # 1 kHz, the default control rate
NS = 1e-9


# -- small helpers ------------------------------------------------------------------------------------


def stats_us(samples_ns) -> dict:
    a = np.asarray(samples_ns, dtype=float) * 1e-3
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "n": int(a.size)}


def fmt_us(s: dict) -> str:
    return f"{s['median_us']:8.1f} / {s['p99_us']:8.1f} us"


@contextmanager
def quiet_gc() -> Iterator[None]:
    """Collect, then freeze what exists (recorded data) so collections during timing scan only new garbage.

    The collector stays enabled: the garbage a tick creates is collected as in the services."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    env.setdefault("IMP_LOG_LEVEL", "WARNING")
    return env


def stop_pid(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """SIGTERM the child by its PID, wait, SIGKILL it if it did not exit."""
    if proc.poll() is not None:
        return
    try:
        os.kill(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        try:
            os.kill(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            return
        proc.wait(timeout_s)


def spawn_helper(kind: str, fds: list[int]) -> subprocess.Popen:
    """This script as a child (``--child KIND``) with the given descriptors inherited."""
    args = [sys.executable, str(Path(__file__).resolve()), "--child", kind, "--fds", ",".join(map(str, fds))]
    return subprocess.Popen(args, pass_fds=fds, env=child_env(), cwd=REPO, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL)


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A free TCP (or, with ``socket.SOCK_DGRAM``, UDP) port on loopback."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Table:
    """Fixed columns: figure | value | reference | reference value | ratio | aim (where the figure has one)."""

    WIDTHS = (42, 24, 34, 22, 8, 14)

    def __init__(self, title: str, value_header: str, ref_header: str, ratio_header: str = "ratio",
                 aim_header: str = "") -> None:
        print(f"\n{title}", flush=True)
        self.row("figure", value_header, "reference (same run)", ref_header, ratio_header, aim_header)
        print("  " + "-" * (sum(self.WIDTHS) + 2 * (len(self.WIDTHS) - 1)), flush=True)

    def row(self, figure: str, value: str, ref: str = "", ref_value: str = "", ratio: str = "", aim: str = "") -> None:
        w = self.WIDTHS
        print(f"  {figure:<{w[0]}}  {value:>{w[1]}}  {ref:<{w[2]}}  {ref_value:>{w[3]}}  {ratio:>{w[4]}}  {aim:<{w[5]}}",
              flush=True)


def note(text: str) -> None:
    print(f"  note: {text}", flush=True)


class OtherLoad:
    """CPU the rest of the machine used while a section ran, in cores: busy time from /proc/stat minus this
    process's and its reaped children's CPU time. Well above 0 means someone else's work shared the cores."""

    def __init__(self) -> None:
        self.start = self._sample()

    @staticmethod
    def _sample() -> tuple[float, float, float]:
        try:
            fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
            busy = (sum(fields[:8]) - fields[3] - fields[4] - fields[7]) / os.sysconf("SC_CLK_TCK")  # no idle/iowait/steal
        except (OSError, ValueError, IndexError):
            busy = float("nan")
        own = sum(getattr(resource.getrusage(who), f) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
                  for f in ("ru_utime", "ru_stime"))
        return time.monotonic(), busy, own

    def cores(self) -> float:
        (t0, b0, o0), (t1, b1, o1) = self.start, self._sample()
        return max(0.0, ((b1 - b0) - (o1 - o0)) / max(t1 - t0, 1e-9))


def other_load_note(r: dict) -> None:
    cores = r.get("other_load_cores")
    if cores is not None:
        warn = "  <- other work shared the cores: figures are disturbed" if cores > 0.15 else ""
        note(f"other processes used {cores:.2f} cores on average during this section{warn}")


# -- 1. controller tick ---------------------------------------------------------------------------------


def record_trajectory(n: int) -> dict:
    """Closed loop SimRobot + ImpedanceController with a reference that steps +-4 cm every 1000 ticks.

    Keeps every state, every law call (inputs and output) and the reference schedule, so replays
    can repeat exactly the same computation; times SimRobot.step on the way."""
    from common.config import ControllerParams
    from common.messages import Pose, PoseReference
    from common.robot_model import load_pinocchio
    from services.controller.core import ImpedanceController
    from services.gateway.sim_core import SimRobot

    pin_model = load_pinocchio()
    params = ControllerParams()
    sim = SimRobot()
    # The readable step calls the law once per step, so its calls can be recorded (the compiled step gives the
    # same numbers: tests/test_fast_step.py).
    ctrl = ImpedanceController(pin_model, params, fast=False)
    law_calls: list[tuple[tuple, dict, object]] = []
    compute = ctrl.law.compute

    def recording_compute(*args, **kwargs):
        out = compute(*args, **kwargs)
        law_calls.append((copy.deepcopy(args), copy.deepcopy(kwargs), copy.deepcopy(out)))
        return out

    ctrl.law.compute = recording_compute
    start = sim.state().pose_tool_base
    schedule: dict[int, PoseReference] = {}
    states, sim_ns, torques = [], [], []
    tau = np.zeros(7)
    for k in range(n):
        if k % 1000 == 100:
            dy = 0.04 if (k // 1000) % 2 == 0 else -0.04
            position = [start.position_m[0], start.position_m[1] + dy, start.position_m[2]]
            schedule[k] = PoseReference(pose_base=Pose(position, list(start.quat_wxyz)), seq=sim.seq, source="bench")
            ctrl.submit(copy.deepcopy(schedule[k]))
        state = sim.state()
        states.append(state)
        tau = np.asarray(ctrl.step(state).command.tau_nm)
        torques.append(tau)
        t0 = time.perf_counter_ns()
        sim.step(tau)
        sim_ns.append(time.perf_counter_ns() - t0)
    return {"pin_model": pin_model, "params": params, "states": states, "law_calls": law_calls,
            "schedule": schedule, "sim_step_ns": sim_ns, "torques": torques, "final_q": sim.state().q_rad}


def _chain_terms_call(pin_model, frame_id: int, options: int):
    """The compiled step's model terms for ``options`` (``step_kernel.chain_terms``, what ``control_step_chain``
    computes before the law) as one call into preallocated buffers."""
    from common import chain_dynamics
    from services.controller import step_kernel

    chain = chain_dynamics.chain_array(pin_model, frame_id)
    n = pin_model.nv
    kin, H, J, Minv = chain_dynamics.kin_array(chain), np.empty((4, 4)), np.empty((6, n)), np.empty((n, n))
    coriolis, g = np.empty(n), np.empty(n)
    return lambda q, dq: step_kernel.chain_terms(chain, kin, q, dq, options, H, J, Minv, coriolis, g)


def bench_tick(ticks: int, warm: int) -> dict:
    from common.codec import decode, encode
    from common.messages import JointTorqueCommand, RobotState
    from services.controller.core import ImpedanceController
    from services.controller.fast_law import FastImpedanceLaw
    from services.controller.law import ImpedanceLaw
    from services.gateway.sim_core import SimRobot

    n = warm + ticks
    traj = record_trajectory(n)
    states, schedule = traj["states"], traj["schedule"]
    payloads = [encode(s) for s in states]

    def controller(fast: bool | None = None) -> ImpedanceController:
        return ImpedanceController(traj["pin_model"], copy.deepcopy(traj["params"]), fast=fast)

    clock = time.perf_counter_ns
    # Timer overhead (two back-to-back reads).
    timer = []
    for _ in range(20000):
        a = clock()
        timer.append(clock() - a)

    # Replay: the node's work per state, each part timed (decode, step, encode command, encode status).
    ctrl = controller()
    dec_ns, step_ns, enc_cmd_ns, enc_status_ns, node_ns, commands = [], [], [], [], [], []
    with quiet_gc():
        for k in range(n):
            if k in schedule:
                ctrl.submit(copy.deepcopy(schedule[k]))
            t0 = clock()
            state = decode(payloads[k], RobotState)
            t1 = clock()
            result = ctrl.step(state)
            t2 = clock()
            command = encode(result.command)
            t3 = clock()
            encode(result.status)
            t4 = clock()
            dec_ns.append(t1 - t0)
            step_ns.append(t2 - t1)
            enc_cmd_ns.append(t3 - t2)
            enc_status_ns.append(t4 - t3)
            node_ns.append(t4 - t0)
            commands.append(command)

    # The law alone, on the recorded inputs, with its own Pinocchio data: the controller's (compiled) law and
    # the readable reference formulation it is tested against.
    law_ns, law_ref_ns = [], []
    for law, samples in ((FastImpedanceLaw(traj["pin_model"]), law_ns), (ImpedanceLaw(traj["pin_model"]), law_ref_ns)):
        with quiet_gc():
            for args, kwargs, _ in traj["law_calls"]:
                t0 = clock()
                law.compute(*args, **kwargs)
                samples.append(clock() - t0)

    # The readable step (fast=False), and its overhead: the same steps with the law replaced by its recorded
    # output (filters, guard, messages).
    readable_ns = []
    ctrl = controller(fast=False)
    with quiet_gc():
        for k in range(n):
            if k in schedule:
                ctrl.submit(copy.deepcopy(schedule[k]))
            t0 = clock()
            ctrl.step(states[k])
            readable_ns.append(clock() - t0)
    # The model terms on the recorded states: Pinocchio's (what the readable step's law asks for), and the compiled
    # step's own (common.chain_dynamics), each as one call from Python would cost them.
    terms_law = FastImpedanceLaw(traj["pin_model"], self_check=False)
    chain_terms = _chain_terms_call(traj["pin_model"], terms_law.frame_id, ctrl._options)  # the session's options
    terms_ns, chain_ns = [], []
    with quiet_gc():
        for state in states:
            q, dq = np.asarray(state.q_rad), np.asarray(state.dq_rad_s)
            t0 = clock()
            terms_law.model_terms(q, dq, True, traj["params"].coriolis_compensation,
                                     traj["params"].gravity_compensation)
            t1 = clock()
            chain_terms(q, dq)
            chain_ns.append(clock() - t1)
            terms_ns.append(t1 - t0)
    ctrl = controller(fast=False)
    outputs = iter([copy.deepcopy(out) for _, _, out in traj["law_calls"]])
    ctrl.law.compute = lambda *a, **k: next(outputs)
    overhead_ns = []
    with quiet_gc():
        for k in range(n):
            if k in schedule:
                ctrl.submit(copy.deepcopy(schedule[k]))
            state = states[k]
            t0 = clock()
            ctrl.step(state)
            overhead_ns.append(clock() - t0)

    # RobotState encode; JointTorqueCommand decode (what the gateway does with the answer).
    enc_state_ns, dec_cmd_ns = [], []
    with quiet_gc():
        for k in range(n):
            t0 = clock()
            encode(states[k])
            t1 = clock()
            decode(commands[k], JointTorqueCommand)
            t2 = clock()
            enc_state_ns.append(t1 - t0)
            dec_cmd_ns.append(t2 - t1)

    # mujoco.mj_step of the same model on the recorded trajectory (state and torque set outside the timing),
    # interleaved with SimRobot.step replaying the recorded torques, so that both see the same machine and caches.
    import mujoco

    sim = SimRobot()
    model, data = sim.model, sim.data
    plant = SimRobot()
    mj_ns, plant_ns = [], []
    with quiet_gc():
        for state, tau in zip(states, traj["torques"], strict=True):
            data.qpos[sim.qadr] = state.q_rad
            data.qvel[sim.vadr] = state.dq_rad_s
            data.ctrl[:] = state.tau_measured_nm
            t0 = clock()
            mujoco.mj_step(model, data)
            t1 = clock()
            plant.step(tau)
            t2 = clock()
            mj_ns.append(t1 - t0)
            plant_ns.append(t2 - t1)
    # The replay is the recorded session itself (MuJoCo is deterministic): the plant stepped the same states.
    assert plant.state().q_rad == traj["final_q"], "the plant's replay left the recorded trajectory"

    cut = slice(warm, None)
    law_cut = slice(len(traj["law_calls"]) - ticks, None)
    return {
        "ticks": ticks,
        "warmup": warm,
        "timer_overhead_ns": float(np.median(timer)),
        "controller_step": stats_us(step_ns[cut]),
        "mj_step": stats_us(mj_ns[cut]),
        "sim_robot_step": stats_us(plant_ns[cut]),
        "sim_robot_step_closed_loop": stats_us(traj["sim_step_ns"][cut]),
        "law_compute": stats_us(law_ns[law_cut]),
        "law_reference": stats_us(law_ref_ns[law_cut]),
        "law_compiled": FastImpedanceLaw(traj["pin_model"], self_check=False).compiled,
        "core_overhead": stats_us(overhead_ns[cut]),
        "readable_step": stats_us(readable_ns[cut]),
        "model_terms": stats_us(terms_ns[cut]),
        "model_terms_chain": stats_us(chain_ns[cut]),
        "step_compiled": controller().fast,
        "robot_state_encode": stats_us(enc_state_ns[cut]),
        "robot_state_decode": stats_us(dec_ns[cut]),
        "command_encode": stats_us(enc_cmd_ns[cut]),
        "command_decode": stats_us(dec_cmd_ns[cut]),
        "status_encode": stats_us(enc_status_ns[cut]),
        "controller_node_work": stats_us(node_ns[cut]),
        "robot_state_bytes": len(payloads[-1]),
        "command_bytes": len(commands[-1]),
        "sample_state_payload": payloads[-1],
        "sample_command_payload": commands[-1],
    }


def bench_services(steps: int) -> dict:
    """Trajectory generator and FT estimator steps in a closed loop (sim, controller, trajectory, estimator):
    a 10 cm goal, then a spiral overlay; the trajectory step is timed while it moves the reference."""
    import mujoco

    from common.config import FtParams, TrajectoryParams
    from common.messages import Pose, TrajectoryGoal, TrajectoryOverlay
    from common.robot_model import load_pinocchio
    from services.controller.core import ImpedanceController
    from services.ft_estimator.core import FtEstimator
    from services.gateway.sim_core import SimRobot
    from services.trajectory.core import TrajectoryGenerator

    pin_model = load_pinocchio()
    sim = SimRobot()
    ctrl = ImpedanceController(pin_model)
    traj = TrajectoryGenerator(pin_model, TrajectoryParams())
    ft = FtEstimator(pin_model, FtParams())
    clock = time.perf_counter_ns
    traj_ns, ft_ns, mj_ns = [], [], []
    reference_data = mujoco.MjData(sim.model)
    start = sim.state().pose_tool_base
    states, inputs = [], {}  # kept for the replay below
    with quiet_gc():
        for k in range(steps):
            state = sim.state()
            states.append(state)
            if k == 10:
                inputs[k] = (ctrl.current("reference"),
                             TrajectoryGoal(pose=Pose([start.position_m[0], start.position_m[1] + 0.1,
                                                       start.position_m[2]], list(start.quat_wxyz)), seq=state.seq))
                traj.set_reference(inputs[k][0])
                traj.submit(inputs[k][1])
            elif k == steps // 2:
                inputs[k] = (None, TrajectoryOverlay(kind="spiral", radius_m=0.02, speed_m_s=0.05,
                                                     ring_spacing_m=0.005, seq=state.seq))
                traj.submit(inputs[k][1])
            t0 = clock()
            out = traj.step(state)
            t1 = clock()
            ft.step(state)
            t2 = clock()
            if out.reference is not None:
                ctrl.submit(out.reference)
                if k > 20:
                    traj_ns.append(t1 - t0)
            if k > 20:
                ft_ns.append(t2 - t1)
            sim.step(np.asarray(ctrl.step(state).command.tau_nm))
            reference_data.qpos[:] = sim.data.qpos  # the in-run reference: one mj_step of the plant's model here
            reference_data.qvel[:] = sim.data.qvel
            t3 = clock()
            mujoco.mj_step(sim.model, reference_data)
            mj_ns.append(clock() - t3)
    # The same steps replayed by a fresh generator and estimator on the recorded states (both are deterministic),
    # each timed beside one mj_step of the recorded state: alone, as in a service process of its own.
    traj_alone, ft_alone = TrajectoryGenerator(pin_model, TrajectoryParams()), FtEstimator(pin_model, FtParams())
    traj_replay_ns, ft_replay_ns, mj_replay_ns = [], [], []
    with quiet_gc():
        for k, state in enumerate(states):
            if k in inputs:
                reference, message = inputs[k]
                if reference is not None:
                    traj_alone.set_reference(reference)
                traj_alone.submit(message)
            reference_data.qpos[sim.qadr] = state.q_rad
            reference_data.qvel[sim.vadr] = state.dq_rad_s
            t0 = clock()
            mujoco.mj_step(sim.model, reference_data)
            t1 = clock()
            out = traj_alone.step(state)
            t2 = clock()
            ft_alone.step(state)
            t3 = clock()
            mj_replay_ns.append(t1 - t0)
            if out.reference is not None and k > 20:
                traj_replay_ns.append(t2 - t1)
            if k > 20:
                ft_replay_ns.append(t3 - t2)
    assert len(traj_replay_ns) == len(traj_ns), "the replayed generator moved on other steps than in the loop"
    return {"steps": steps, "trajectory_step_moving": stats_us(traj_ns), "ft_step": stats_us(ft_ns),
            "mj_step": stats_us(mj_ns), "trajectory_step_moving_replay": stats_us(traj_replay_ns),
            "ft_step_replay": stats_us(ft_replay_ns), "mj_step_replay": stats_us(mj_replay_ns)}


def print_services(r: dict) -> None:
    t = Table(f"1b. Service steps  ({r['steps']} closed-loop steps: a 10 cm goal, then a spiral overlay; median / p99)",
              "median / p99", "median / p99", "ratio med", "aim")
    for name, key, mj_key in (("TrajectoryGenerator.step while moving", "trajectory_step_moving", "mj_step"),
                              ("  replayed alone", "trajectory_step_moving_replay", "mj_step_replay"),
                              ("FtEstimator.step", "ft_step", "mj_step"),
                              ("  replayed alone", "ft_step_replay", "mj_step_replay")):
        s, mj = r[key], r[mj_key]
        t.row(name, fmt_us(s), "mujoco.mj_step (same model)", fmt_us(mj), f"{s['median_us'] / mj['median_us']:.2f}x",
              f"med <= 20 us {'ok' if s['median_us'] <= 20.0 else 'MISSED'}")
    note("in the closed loop each step runs between the controller's and the plant's; replayed alone, a fresh "
         "generator and estimator step the recorded states, each beside an mj_step of the same state")


def _aim(ok: bool, text: str) -> str:
    return f"{text} {'ok' if ok else 'MISSED'}"


def print_tick(r: dict) -> None:
    t = Table(f"1. Controller tick  ({r['ticks']} ticks after {r['warmup']} warm-up, closed-loop trajectory with "
              f"+-4 cm reference steps; median / p99)", "median / p99", "median / p99", "ratio med", "aim")
    mj, step = r["mj_step"], r["controller_step"]
    mj_med = mj["median_us"]

    def ratio(a: dict, b: dict) -> str:
        return f"{a['median_us'] / b['median_us']:.2f}x"

    def share(a: dict, b: dict) -> str:
        return f"{100 * a['median_us'] / b['median_us']:.0f}%"

    step_name = "ImpedanceController.step" if r["step_compiled"] else "ImpedanceController.step (NO numba: readable)"
    t.row(step_name, fmt_us(step), "mujoco.mj_step (same model)", fmt_us(mj), ratio(step, mj),
          _aim(step["median_us"] <= 3 * mj_med and step["p99_us"] <= 10 * mj_med, "med <= 3x, p99 <= 10x"))
    t.row("SimRobot.step (gateway plant step)", fmt_us(r["sim_robot_step"]), "mujoco.mj_step (same model)",
          fmt_us(mj), ratio(r["sim_robot_step"], mj), _aim(r["sim_robot_step"]["median_us"] <= 2 * mj_med, "med <= 2x"))
    t.row("  in the closed loop (after each controller step)", fmt_us(r["sim_robot_step_closed_loop"]),
          "mujoco.mj_step (same model)", fmt_us(mj), ratio(r["sim_robot_step_closed_loop"], mj))
    t.row("  readable step (fast=False, the tests' oracle)", fmt_us(r["readable_step"]), "ImpedanceController.step",
          fmt_us(step), ratio(r["readable_step"], step))
    t.row("  its model terms (chain_dynamics: J, M^-1, C dq)", fmt_us(r["model_terms_chain"]), "ImpedanceController.step",
          fmt_us(step), share(r["model_terms_chain"], step))
    t.row("  the same from Pinocchio (the readable step's)", fmt_us(r["model_terms"]), "its model terms",
          fmt_us(r["model_terms_chain"]), ratio(r["model_terms"], r["model_terms_chain"]))
    law_name = "FastImpedanceLaw" if r["law_compiled"] else "FastImpedanceLaw (NO numba: reference)"
    t.row(f"  law alone: {law_name}.compute", fmt_us(r["law_compute"]), "readable step", fmt_us(r["readable_step"]),
          share(r["law_compute"], r["readable_step"]))
    t.row("  reference law (NumPy, the tests' oracle)", fmt_us(r["law_reference"]), f"{law_name}",
          fmt_us(r["law_compute"]), ratio(r["law_reference"], r["law_compute"]))
    t.row("  readable step's overhead (law stubbed)", fmt_us(r["core_overhead"]), "readable step",
          fmt_us(r["readable_step"]), share(r["core_overhead"], r["readable_step"]))
    t.row(f"RobotState encode ({r['robot_state_bytes']} B JSON)", fmt_us(r["robot_state_encode"]),
          "mujoco.mj_step (same model)", fmt_us(mj), ratio(r["robot_state_encode"], mj))
    t.row("RobotState decode (typed + finite check)", fmt_us(r["robot_state_decode"]), "mujoco.mj_step (same model)",
          fmt_us(mj), ratio(r["robot_state_decode"], mj), _aim(r["robot_state_decode"]["median_us"] <= mj_med, "med <= 1x"))
    t.row(f"JointTorqueCommand encode ({r['command_bytes']} B)", fmt_us(r["command_encode"]),
          "mujoco.mj_step (same model)", fmt_us(mj), ratio(r["command_encode"], mj))
    t.row("JointTorqueCommand decode", fmt_us(r["command_decode"]), "mujoco.mj_step (same model)", fmt_us(mj),
          ratio(r["command_decode"], mj))
    t.row("ControllerStatus encode", fmt_us(r["status_encode"]), "mujoco.mj_step (same model)", fmt_us(mj),
          ratio(r["status_encode"], mj))
    t.row("controller node work per state", fmt_us(r["controller_node_work"]), "1 kHz period", "1000.0 us",
          share(r["controller_node_work"], {"median_us": 1000.0}),
          _aim(r["controller_node_work"]["median_us"] <= 50.0, "med <= 50 us"))
    other_load_note(r)
    note("node work = decode state + step + encode command + encode status, timed as one span; "
         f"timer overhead {r['timer_overhead_ns']:.0f} ns per span (not subtracted)")
    note("SimRobot.step replays the session's torques, each step timed right after the mj_step reference's, so both "
         "see the same machine and caches; in the closed loop it runs after a (readable, recording) controller step")


# -- 2. lockstep throughput ----------------------------------------------------------------------------


class StateWatch:
    """A zenoh client subscribed to robot/state that keeps only the latest payload (cheap callback)."""

    def __init__(self, endpoint: str, key: str) -> None:
        from common.bus.zenoh_bus import ZenohBus
        from common.config import BusConfig

        self._lock = threading.Lock()
        self.latest: tuple[int, bytes] | None = None
        self.count = 0
        self.bus = ZenohBus(BusConfig(endpoint=endpoint, mode="client"))
        self.bus.subscribe(key, self._on)

    def _on(self, key: str, payload: bytes) -> None:
        now = time.perf_counter_ns()
        with self._lock:
            self.latest = (now, payload)
            self.count += 1

    def snapshot(self):
        """(receive time ns, decoded RobotState, samples so far) of the latest state, or None."""
        from common.codec import decode
        from common.messages import RobotState

        with self._lock:
            latest, count = self.latest, self.count
        if latest is None:
            return None
        return latest[0], decode(latest[1], RobotState), count

    def wait(self, predicate: Callable, timeout_s: float, procs: list, required: bool = True) -> tuple | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for name, proc, log in procs:
                if proc.poll() is not None:
                    raise RuntimeError(f"{name} exited with {proc.returncode}: {tail(log)}")
            snap = self.snapshot()
            if snap is not None and predicate(snap[1]):
                return snap
            time.sleep(0.02)
        snap = self.snapshot()
        if not required:
            return None
        raise RuntimeError(f"timed out after {timeout_s:.0f} s waiting for the stack (last state: "
                           f"{None if snap is None else snap[1].seq}); logs: "
                           + " | ".join(f"{name}: {tail(log)}" for name, _, log in procs))

    def close(self) -> None:
        self.bus.close()


def tail(path: Path, chars: int = 400) -> str:
    try:
        text = path.read_text(errors="replace").strip()
    except OSError:
        return "(no log)"
    return text[-chars:].replace("\n", " / ") or "(empty)"


def wait_for_text(path: Path, text: str, proc: subprocess.Popen, name: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if text in path.read_text(errors="replace"):
                return
        except OSError:
            pass
        if proc.poll() is not None:
            raise RuntimeError(f"{name} exited with {proc.returncode}: {tail(path)}")
        time.sleep(0.02)
    raise RuntimeError(f"{name} did not print {text!r} in {timeout_s:.0f} s: {tail(path)}")


@contextmanager
def zenoh_stack(mode: str, workdir: Path) -> Iterator[tuple[StateWatch, list]]:
    """Router + gateway + controller as processes on a free loopback port, and a StateWatch client."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = workdir / f"stack-{mode}.toml"
    text = f'[bus]\nendpoint = "{endpoint}"\n'
    if mode == "realtime":
        text += '\n[gateway]\nmode = "realtime"\n'
    config.write_text(text)
    procs: list[tuple[str, subprocess.Popen, Path]] = []
    watch = None

    def start(name: str, args: list[str]) -> tuple[subprocess.Popen, Path]:
        log = workdir / f"{name}-{mode}.log"
        with open(log, "wb") as out:
            proc = subprocess.Popen([sys.executable, "-m", *args], env=child_env(), cwd=REPO,
                                    stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        procs.append((name, proc, log))
        return proc, log

    try:
        proc, log = start("router", ["services.router", "--listen", endpoint])
        wait_for_text(log, "listening", proc, "router", 30)
        watch = StateWatch(endpoint, "lab/iiwa/robot/state")
        for name in ("gateway", "controller"):
            proc, log = start(name, [f"services.{name}", "--config", str(config)])
        for name, proc, log in procs[1:]:
            wait_for_text(log, "running as", proc, name, 60)
        yield watch, procs
    finally:
        if watch is not None:
            watch.close()
        for _, proc, _ in reversed(procs):  # controller, gateway, router
            stop_pid(proc)


def lockstep_zenoh(window_s: float, warm_steps: int, workdir: Path) -> dict:
    with zenoh_stack("lockstep", workdir) as (watch, procs):
        watch.wait(lambda s: s.seq >= warm_steps, 60, procs)
        t0, s0, c0 = watch.snapshot()
        time.sleep(window_s)
        t1, s1, c1 = watch.snapshot()
    steps = s1.seq - s0.seq
    rate = steps / ((t1 - t0) * NS)
    return {"steps_per_s": rate, "sim_s_per_wall_s": rate * PERIOD_S, "steps": steps, "window_s": (t1 - t0) * NS,
            "states_seen": c1 - c0}


def lockstep_composed(steps: int, warm_steps: int) -> dict:
    from common.config import StackConfig
    from services.composed import ComposedStack

    stack = ComposedStack(StackConfig(), record=())
    try:
        stack.run_lockstep(warm_steps)
        seq0 = stack.gateway.sim.seq
        with quiet_gc():
            t0 = time.perf_counter_ns()
            stack.run_lockstep(warm_steps + steps)
            t1 = time.perf_counter_ns()
        done = stack.gateway.sim.seq - seq0
    finally:
        stack.close()
    if done != steps:
        raise RuntimeError(f"composed lockstep made {done} steps, expected {steps}")
    rate = steps / ((t1 - t0) * NS)
    return {"steps_per_s": rate, "sim_s_per_wall_s": rate * PERIOD_S, "steps": steps, "window_s": (t1 - t0) * NS}


def _gateway_work():
    """The gateway's part of one lockstep step, as a closure: decode the command, step, encode state and truth."""
    from common.codec import decode, encode
    from common.messages import JointTorqueCommand
    from services.gateway.sim_core import SimRobot

    sim = SimRobot()

    def publish() -> bytes:
        payload = encode(sim.state("lockstep"))
        encode(sim.truth())
        return payload

    def on_command(payload: bytes) -> bytes:
        sim.step(np.asarray(decode(payload, JointTorqueCommand).tau_nm))
        return publish()

    return publish, on_command


def _controller_work():
    """The controller node's part: decode the state, step, encode command and status."""
    from common.codec import decode, encode
    from common.messages import RobotState
    from common.robot_model import load_pinocchio
    from services.controller.core import ImpedanceController

    ctrl = ImpedanceController(load_pinocchio())

    def on_state(payload: bytes) -> bytes:
        result = ctrl.step(decode(payload, RobotState))
        command = encode(result.command)
        encode(result.status)
        return command

    return on_state


def lockstep_inprocess(window_s: float, warm_steps: int) -> dict:
    """Gateway work and controller work alternating in one thread: the same compute, no transport at all."""
    publish, on_command = _gateway_work()
    on_state = _controller_work()
    state = publish()
    for _ in range(warm_steps):
        state = on_command(on_state(state))
    n = 0
    with quiet_gc():
        t0 = time.perf_counter_ns()
        end = t0 + int(window_s * 1e9)
        while True:
            state = on_command(on_state(state))
            n += 1
            t1 = time.perf_counter_ns()
            if t1 >= end:
                break
    rate = n / ((t1 - t0) * NS)
    return {"steps_per_s": rate, "sim_s_per_wall_s": rate * PERIOD_S, "steps": n, "window_s": (t1 - t0) * NS}


def lockstep_dgram(window_s: float, warm_steps: int, compute: bool, state_payload: bytes, command_payload: bytes) -> dict:
    """Two processes over a Unix datagram socket pair: this one the gateway, a child the controller.

    ``compute``: the parent steps a SimRobot and encodes its state, the child runs a real controller step.
    Otherwise fixed payloads of the real sizes go back and forth: the IPC floor."""
    parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    proc = None
    try:
        proc = spawn_helper("dgram-ctrl" if compute else "dgram-echo", [child.fileno()])
        child.close()
        parent.settimeout(60.0)
        if not compute:
            parent.send(command_payload)  # the reply the child echoes
        if parent.recv(64) != b"ready":
            raise RuntimeError("dgram child did not start")
        if compute:
            publish, on_command = _gateway_work()
            state = publish()
        else:
            state = state_payload

            def on_command(payload: bytes) -> bytes:
                return state_payload
        send, recv = parent.send, parent.recv
        for _ in range(warm_steps):
            send(state)
            state = on_command(recv(65536))
        rtt: list[int] = []
        n = 0
        clock = time.perf_counter_ns
        with quiet_gc():
            t0 = clock()
            end = t0 + int(window_s * 1e9)
            while True:
                a = clock()
                send(state)
                reply = recv(65536)
                rtt.append(clock() - a)
                state = on_command(reply)
                n += 1
                t1 = clock()
                if t1 >= end:
                    break
        send(b"quit")
        proc.wait(10)
    finally:
        parent.close()
        if proc is not None:
            stop_pid(proc)
    rate = n / ((t1 - t0) * NS)
    return {"steps_per_s": rate, "sim_s_per_wall_s": rate * PERIOD_S, "steps": n, "window_s": (t1 - t0) * NS,
            "round_trip": stats_us(rtt), "state_bytes": len(state_payload), "command_bytes": len(command_payload)}


def print_lockstep(r: dict) -> None:
    t = Table("2. Lockstep throughput at 1 kHz  (steps/s; sim s per wall s = steps/s x 1 ms, 1.00 = real time)",
              "steps/s (sim s/s)", "steps/s (sim s/s)")

    def v(x: dict | None) -> str:
        return "failed" if not x else f"{x['steps_per_s']:8.0f} ({x['sim_s_per_wall_s']:5.2f})"

    def ratio(a: dict | None, b: dict | None) -> str:
        if not a or not b:
            return ""
        x = a["steps_per_s"] / b["steps_per_s"]
        return f"{x:.2f}" if x >= 0.1 else f"{x:.3f}"

    z, c, d, f, i = r.get("zenoh"), r.get("composed"), r.get("dgram_compute"), r.get("dgram_floor"), r.get("inprocess")
    t.row("(a) zenoh: router + gateway + controller", v(z), "(c) raw dgram pair, same compute", v(d), ratio(z, d))
    t.row("(a) zenoh: router + gateway + controller", v(z), "(c') raw dgram pair, no compute", v(f), ratio(z, f))
    t.row("(b) composed in one process (LocalBus)", v(c), "(d) same compute, one thread", v(i), ratio(c, i))
    t.row("(c) raw dgram pair, same compute", v(d), "(d) same compute, one thread", v(i), ratio(d, i))
    t.row("(a) zenoh: router + gateway + controller", v(z), "(b) composed in one process", v(c), ratio(z, c))
    other_load_note(r)
    if f:
        note(f"(c') round trip over the socket pair ({f['state_bytes']} B state out, {f['command_bytes']} B command "
             f"back), median / p99: {fmt_us(f['round_trip'])}")
    if z:
        note(f"(a) measured by a zenoh client over {z['window_s']:.1f} s from seq; it saw {z['states_seen']} of "
             f"{z['steps']} states (it only keeps the latest)")


# -- 3. realtime ----------------------------------------------------------------------------------------


def _served(c0: tuple[int, int, int], c1: tuple[int, int, int], seq0: int, seq1: int, dt_s: float) -> dict:
    fresh, late, missed = (b - a for a, b in zip(c0, c1, strict=True))
    total = fresh + late + missed
    return {"served_share": (fresh + late) / total if total else float("nan"), "fresh": fresh, "late": late,
            "missed": missed, "cycles": total, "steps_per_s": (seq1 - seq0) / dt_s, "window_s": dt_s}


def realtime_zenoh(window_s: float, workdir: Path) -> dict:
    with zenoh_stack("realtime", workdir) as (watch, procs):
        # The clock runs from the gateway's start: wait for its first states, then until the controller's
        # commands are applied (at most 15 s: a controller that never answers in time is a result, not an error).
        watch.wait(lambda s: s.seq > 0, 60, procs)
        answered = watch.wait(lambda s: s.cycles_fresh + s.cycles_late >= 100, 15, procs, required=False) is not None
        time.sleep(0.5)
        t0, s0, _ = watch.snapshot()
        time.sleep(window_s)
        t1, s1, _ = watch.snapshot()
    def counts(s):
        return s.cycles_fresh, s.cycles_late, s.cycles_missed

    out = _served(counts(s0), counts(s1), s0.seq, s1.seq, (t1 - t0) * NS)
    life = counts(s1)
    out["since_start"] = {"fresh": life[0], "late": life[1], "missed": life[2],
                          "served_share": (life[0] + life[1]) / max(1, sum(life))}
    out["settled_before_window"] = answered
    return out


def realtime_composed(window_s: float) -> dict:
    import msgspec

    from common.config import StackConfig
    from services.composed import ComposedStack

    config = StackConfig()
    config = msgspec.structs.replace(config, gateway=msgspec.structs.replace(config.gateway, mode="realtime"))
    stack = ComposedStack(config, record=())
    gateway = stack.gateway
    try:
        gateway.start()
        time.sleep(0.5)
        c0, seq0, t0 = gateway.supervisor.counts, gateway.sim.seq, time.perf_counter_ns()
        time.sleep(window_s)
        c1, seq1, t1 = gateway.supervisor.counts, gateway.sim.seq, time.perf_counter_ns()
        gateway.stop()
        life = gateway.supervisor.counts
    finally:
        stack.close()
    out = _served(c0, c1, seq0, seq1, (t1 - t0) * NS)
    out["since_start"] = {"fresh": life[0], "late": life[1], "missed": life[2],
                          "served_share": (life[0] + life[1]) / max(1, sum(life))}
    return out


def pipe_round_trip(n: int, warm: int, window_us: float) -> dict:
    """os.pipe pair with a child echoing what it reads; one byte per round trip."""
    r1, w1 = os.pipe()
    r2, w2 = os.pipe()
    proc = None
    try:
        proc = spawn_helper("pipe-echo", [r1, w2])
        os.close(r1)
        os.close(w2)
        r1 = w2 = -1
        rtt = []
        clock = time.perf_counter_ns
        with quiet_gc():
            for i in range(warm + n):
                a = clock()
                os.write(w1, b"x")
                if os.read(r2, 1) != b"x":
                    raise RuntimeError("pipe echo child answered wrong")
                if i >= warm:
                    rtt.append(clock() - a)
        os.close(w1)
        w1 = -1
        proc.wait(10)
    finally:
        for fd in (r1, w1, r2, w2):
            if fd >= 0:
                os.close(fd)
        if proc is not None:
            stop_pid(proc)
    out = stats_us(rtt)
    out["within_window_share"] = float(np.mean(np.asarray(rtt) * 1e-3 <= window_us))
    out["window_us"] = window_us
    return out


def print_realtime(r: dict) -> None:
    t = Table("3. Realtime mode at 1 kHz  (served = (fresh + late) / all cycles in the window, after start-up)",
              "served (fresh/late/miss)", "value")
    p = r.get("pipe")
    ref = "raw pipe RTT <= command window" if p else ""
    ref_v = f"{100 * p['within_window_share']:.2f}%" if p else ""

    def v(x: dict | None) -> str:
        return "failed" if not x else f"{100 * x['served_share']:6.2f}% ({x['fresh']}/{x['late']}/{x['missed']})"

    for key, label in (("zenoh", "(a) controller in its own process (zenoh)"),
                       ("composed", "(b) controller composed into the gateway")):
        x = r.get(key)
        t.row(label, v(x), ref, ref_v, f"{x['served_share'] / p['within_window_share']:.3f}" if x and p else "")
        if x:
            t.row("    achieved rate", f"{x['steps_per_s']:8.1f} steps/s", "1 kHz schedule", "1000.0 steps/s",
                  f"{x['steps_per_s'] / 1000.0:.3f}")
    if p:
        t.row("raw pipe round trip (os.pipe, 1 B echo)", fmt_us(p), "command window (0.8 x period)",
              f"{p['window_us']:.1f} us", f"{p['median_us'] / p['window_us']:.3f}")
    other_load_note(r)
    for key in ("zenoh", "composed"):
        x = r.get(key)
        if x:
            s = x["since_start"]
            if x.get("settled_before_window") is False:
                note("(a) the controller's commands were not being applied 15 s after start: measured anyway")
            note(f"({'a' if key == 'zenoh' else 'b'}) since the gateway started: {100 * s['served_share']:.2f}% served "
                 f"({s['fresh']}/{s['late']}/{s['missed']}), start-up included; window {x['window_s']:.1f} s")


# -- children -------------------------------------------------------------------------------------------


def child_main(kind: str, fds: list[int]) -> int:
    if kind == "pipe-echo":
        r, w = fds
        while True:
            data = os.read(r, 65536)
            if not data:
                return 0
            os.write(w, data)
    sock = socket.socket(fileno=fds[0])
    if kind == "dgram-echo":
        reply = sock.recv(65536)
        sock.send(b"ready")
        while True:
            data = sock.recv(65536)
            if data == b"quit" or not data:
                return 0
            sock.send(reply)
    if kind == "dgram-ctrl":
        on_state = _controller_work()
        sock.send(b"ready")
        while True:
            data = sock.recv(65536)
            if data == b"quit" or not data:
                return 0
            sock.send(on_state(data))
    raise SystemExit(f"unknown child kind {kind!r}")


# -- main -----------------------------------------------------------------------------------------------


def versions() -> dict:
    out = {"python": platform.python_version()}
    for name, dist in (("numpy", "numpy"), ("mujoco", "mujoco"), ("pinocchio", "pin"), ("zenoh", "eclipse-zenoh"),
                       ("msgspec", "msgspec")):
        try:
            out[name] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "?"
    try:
        import pinocchio

        out["pinocchio"] = pinocchio.__version__
    except Exception:  # the distribution's version is good enough
        pass
    return out


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python bench/bench_stack.py", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short windows (a smoke run in under a minute)")
    parser.add_argument("--json", metavar="OUT", help="also write every figure as JSON to OUT")
    parser.add_argument("--core-only", action="store_true",
                        help="only the in-process figures (controller tick, plant step, decode, service steps)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--fds", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        return child_main(args.child, [int(x) for x in args.fds.split(",")])

    # SIGTERM runs the finally blocks (children are stopped) instead of killing this process outright.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    q = args.quick
    ticks, warm = (1000, 200) if q else (5000, 500)
    service_steps = 1500 if q else 4000
    window = 1.5 if q else 5.0
    composed_steps = 1500 if q else 5000
    pipe_n = 2000 if q else 10000

    started = time.time()
    v = versions()
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    meta = {"quick": q, "started_unix": started, "cores": os.cpu_count(), "cores_usable": affinity,
            "cpu": cpu_model(), "platform": platform.platform(), "versions": v,
            "loadavg_start": list(os.getloadavg())}
    print(f"bench_stack  {time.strftime('%Y-%m-%d %H:%M:%S')}  {'--quick' if q else 'full run'}")
    print(f"machine: {meta['platform']}; {meta['cpu']}; cores: {meta['cores']} (usable {affinity}); "
          f"load avg {', '.join(f'{x:.2f}' for x in meta['loadavg_start'])}")
    print("versions: " + "  ".join(f"{k} {val}" for k, val in v.items()))
    print(f"BLAS threads: OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}; control rate 1 kHz "
          f"(period {PERIOD_S * 1e6:.0f} us)", flush=True)

    results: dict = {"meta": meta, "tick": None, "lockstep": {}, "realtime": {}, "errors": []}

    def attempt(section: str, fn: Callable[[], dict]) -> dict | None:
        try:
            return fn()
        except Exception as exc:  # one broken figure must not hide the others
            results["errors"].append(f"{section}: {type(exc).__name__}: {exc}")
            print(f"  ! {section} failed: {type(exc).__name__}: {exc}", flush=True)
            return None

    with tempfile.TemporaryDirectory(prefix="bench_stack_") as tmp:
        workdir = Path(tmp)
        load = OtherLoad()
        tick = attempt("tick", lambda: bench_tick(ticks, warm))
        if tick:
            tick["other_load_cores"] = load.cores()
            print_tick(tick)
            state_payload, command_payload = tick.pop("sample_state_payload"), tick.pop("sample_command_payload")
        else:
            state_payload, command_payload = b"{}" * 700, b"{}" * 100
        results["tick"] = tick
        load = OtherLoad()
        services = attempt("services", lambda: bench_services(service_steps))
        if services:
            services["other_load_cores"] = load.cores()
            print_services(services)
            other_load_note(services)
        results["services"] = services
        if args.core_only:
            return _finish(args, results, meta, started)

        ls = results["lockstep"]
        load = OtherLoad()
        ls["zenoh"] = attempt("lockstep zenoh", lambda: lockstep_zenoh(window, 300, workdir))
        ls["composed"] = attempt("lockstep composed", lambda: lockstep_composed(composed_steps, 300))
        ls["dgram_compute"] = attempt("lockstep dgram compute",
                                      lambda: lockstep_dgram(window, 300, True, state_payload, command_payload))
        ls["dgram_floor"] = attempt("lockstep dgram floor",
                                    lambda: lockstep_dgram(window, 300, False, state_payload, command_payload))
        ls["inprocess"] = attempt("lockstep in-process", lambda: lockstep_inprocess(window, 300))
        ls["other_load_cores"] = load.cores()
        print_lockstep(ls)
        for key in ("zenoh", "dgram_compute", "dgram_floor"):
            if ls.get(key) and ls.get("dgram_compute"):
                ls[key]["ratio_to_dgram_compute"] = ls[key]["steps_per_s"] / ls["dgram_compute"]["steps_per_s"]
        if ls.get("zenoh") and ls.get("dgram_floor"):
            ls["zenoh"]["ratio_to_dgram_floor"] = ls["zenoh"]["steps_per_s"] / ls["dgram_floor"]["steps_per_s"]

        rt = results["realtime"]
        load = OtherLoad()
        rt["zenoh"] = attempt("realtime zenoh", lambda: realtime_zenoh(window, workdir))
        rt["composed"] = attempt("realtime composed", lambda: realtime_composed(window))
        rt["pipe"] = attempt("pipe round trip", lambda: pipe_round_trip(pipe_n, 200, 0.8 * PERIOD_S * 1e6))
        rt["other_load_cores"] = load.cores()
        print_realtime(rt)

    return _finish(args, results, meta, started)


def _finish(args: argparse.Namespace, results: dict, meta: dict, started: float) -> int:
    meta["loadavg_end"] = list(os.getloadavg())
    meta["duration_s"] = time.time() - started
    print(f"\ndone in {meta['duration_s']:.0f} s; load avg at the end "
          f"{', '.join(f'{x:.2f}' for x in meta['loadavg_end'])}"
          + (f"; {len(results['errors'])} figure(s) failed" if results["errors"] else ""), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, default=str) + "\n")
        print(f"wrote {args.json}")
    return 1 if results["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
