#!/usr/bin/env python
"""Benchmark of the FRI gateway: the time from a monitoring message's arrival to the gateway's reply.

    python bench/bench_fri.py [--quick] [--json OUT] [--period-ms 1] [--spin-us 0]

1. The gateway core alone, in this process, on messages recorded from fri-mock: what one datagram costs
   (decode, checks, reply) and what the published state costs after the reply.
2. The whole FRI path as processes at the chosen send period (1 ms by default): zenoh router, FRI gateway,
   impedance controller and fri-mock. The gateway timestamps each datagram's arrival in the kernel
   (SO_TIMESTAMPNS) and reports, per step, the time until its reply left (``RobotState.fri.reply_latency_us``):
   median and p99 over the steps while commanding is active, beside the send period. The emulator's own
   round trip (its send to the reply's arrival) is reported too, and so are the shares of fresh commands.
   Reference, timed in the same run: the round trip of a raw UDP echo between two Python processes, paced
   at the same period. Run twice: the gateway's UDP thread under the normal scheduler, and under SCHED_FIFO 50
   (``[fri] thread_priority``, as a robot PC would run it).
3. The same in the composed layout (``--layout composed``: one robot process runs the gateway with the controller,
   trajectory generator and FT estimator, the controller inside the reply path), against fri-mock with its strict
   (default) quality rules: the share of replies that carry the command computed from the very state they answer
   (``fri.command_age_s == 0``), whether commanding ever ended, and the reply latency.

Child processes are started by this script on free loopback ports and stopped by PID in ``finally``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import msgspec  # noqa: E402
import numpy as np  # noqa: E402
from bench_stack import child_env, free_port, stop_pid, wait_for_text  # noqa: E402


def stats(values_us) -> dict:
    a = np.asarray(values_us, dtype=float)
    if a.size == 0:
        return {"median_us": float("nan"), "p99_us": float("nan"), "n": 0}
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "n": int(a.size)}


def fmt(s: dict) -> str:
    return f"{s['median_us']:8.1f} / {s['p99_us']:8.1f} us (n={s['n']})"


# -- 1. the core alone --------------------------------------------------------------------------------------


def bench_core(n: int) -> dict:
    from common.config import StackConfig
    from services.fri_mock.core import MockController
    from services.gateway.fri_core import FriGatewayCore, PinocchioKinematics

    config = msgspec.convert({"fri_mock": {"send_period_ms": 1}}, StackConfig)
    mock = MockController(config)
    recorder = FriGatewayCore(config.fri)
    messages = []
    tick_ns, take_ns = [], []  # fri-mock's own cycle while commanding: tick, and taking the gateway's reply
    t = 0
    while len(messages) < n:  # a session up to commanding, then n more messages
        a = time.perf_counter_ns()
        data = mock.tick(t)
        b = time.perf_counter_ns()
        mock.mark_sent(t)
        reply = recorder.on_datagram(data, t)
        c = time.perf_counter_ns()
        if reply is not None:
            mock.on_datagram(reply, t + 100_000)
        d = time.perf_counter_ns()
        if mock.session == 4:
            messages.append(data)
            tick_ns.append(b - a)
            if reply is not None:
                take_ns.append(d - c)
        t += mock.period_ns
    core = FriGatewayCore(config.fri, PinocchioKinematics(config.tool))
    from common.codec import encode
    from common.messages import JointTorqueCommand

    reply_ns, state_ns = [], []
    for i, data in enumerate(messages):
        a = time.perf_counter_ns()
        core.on_datagram(data, i)
        b = time.perf_counter_ns()
        encode(core.state())
        c = time.perf_counter_ns()
        core.submit_command(JointTorqueCommand(seq=core.seq, tau_nm=[0.1] * 7))
        core.drain_events()
        reply_ns.append(b - a)
        state_ns.append(c - b)
    return {"on_datagram": stats(np.asarray(reply_ns) * 1e-3), "state_and_encode": stats(np.asarray(state_ns) * 1e-3),
            "message_bytes": len(messages[-1]), "mock_tick": stats(np.asarray(tick_ns) * 1e-3),
            "mock_take_reply": stats(np.asarray(take_ns) * 1e-3), "reply_path": bench_reply_path(config, messages)}


def bench_reply_path(mock_config, messages: list[bytes]) -> dict:
    """The composed robot process's cycle in this process, on the recorded messages: the node's own reply path
    (take the message, the control state, the controller's step, the reply) and what follows the reply (the
    published state, which runs the trajectory generator and the FT estimator on the in-process bus, then the
    controller's messages). No sockets: the phases the reply latency is made of, without waking or the GIL."""
    from common.bus import LocalBus
    from common.config import StackConfig
    from services.composed import Composition

    config = msgspec.convert({"gateway": {"backend": "fri", "mode": "realtime"},
                              "fri": {"bind_address": "127.0.0.1", "port": free_port(socket.SOCK_DGRAM)},
                              "fri_mock": msgspec.to_builtins(mock_config.fri_mock)}, StackConfig)
    bus = LocalBus()
    node = Composition(bus, config).gateway
    core = node.core
    before_ns, after_ns = [], []
    clock = time.perf_counter_ns
    try:
        for i, data in enumerate(messages):
            now_ns = i * 1_000_000
            a = clock()
            reply = node._answer(data, now_ns, 0)
            b = clock()
            node._publish(core.state() if core.accepted else None, core.drain_events())
            node._release()
            c = clock()
            if reply is not None and i >= len(messages) // 5:  # after the start guard and the first steps
                before_ns.append(b - a)
                after_ns.append(c - b)
    finally:
        node.sock.close()
    return {"before_reply": stats(np.asarray(before_ns) * 1e-3), "after_reply": stats(np.asarray(after_ns) * 1e-3)}


# -- 2. the reference: a raw UDP echo between two processes ---------------------------------------------------


ECHO = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", int(sys.argv[1])))
s.settimeout(10.0)
while True:
    try:
        data, addr = s.recvfrom(2048)
    except TimeoutError:
        break
    if data == b"stop":
        break
    s.sendto(data, addr)
"""


def bench_udp_echo(n: int, period_s: float) -> dict:
    port = free_port(socket.SOCK_DGRAM)
    proc = subprocess.Popen([sys.executable, "-c", ECHO, str(port)], env=child_env())
    rtt = []
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(1.0)
            payload = b"x" * 464
            for _ in range(50):  # until the echo listens
                try:
                    s.sendto(payload, ("127.0.0.1", port))
                    s.recvfrom(2048)
                    break
                except (TimeoutError, ConnectionRefusedError):
                    time.sleep(0.1)
            start = time.perf_counter_ns()
            for k in range(n):
                deadline = start + int(k * period_s * 1e9)
                while time.perf_counter_ns() < deadline:
                    if deadline - time.perf_counter_ns() > 300_000:
                        time.sleep(0.0001)
                a = time.perf_counter_ns()
                s.sendto(payload, ("127.0.0.1", port))
                try:
                    s.recvfrom(2048)
                except TimeoutError:
                    continue
                rtt.append((time.perf_counter_ns() - a) * 1e-3)
            s.sendto(b"stop", ("127.0.0.1", port))
    finally:
        stop_pid(proc)
    return stats(rtt)


# -- 3. the whole FRI path -------------------------------------------------------------------------------------


def bench_stack(duration_s: float, period_ms: int, spin_us: float, priority: int = 0, layout: str = "split") -> dict:
    from common.bus import ZenohBus
    from common.codec import decode
    from common.config import BusConfig
    from common.keys import Keys
    from common.messages import FriMockStatus, RobotState

    keys = Keys()
    tcp = free_port()
    udp = free_port(socket.SOCK_DGRAM)
    endpoint = f"tcp/127.0.0.1:{tcp}"
    config = {
        "bus": {"endpoint": endpoint},
        "gateway": {"backend": "fri", "mode": "realtime"},
        "fri": {"bind_address": "127.0.0.1", "port": udp, "spin_us": spin_us, "thread_priority": priority},
        # Split: relaxed quality rules, so that a stall of this shared machine does not end the measurement.
        # Composed: the emulator's strict defaults, as the aim asks.
        "fri_mock": {"gateway_port": udp, "send_period_ms": period_ms, "publish_truth": False,
                     **({"poor_consecutive_missing": 1000, "poor_missing_fraction": 0.9, "fair_missing_fraction": 0.8,
                         "fair_late_fraction": 0.9} if layout == "split" else {})},
    }
    tmp = Path(tempfile.mkdtemp(prefix="bench_fri_"))
    path = tmp / "session.toml"
    path.write_bytes(msgspec.toml.encode(config))
    procs: list[subprocess.Popen] = []
    bus = None
    states: list[bytes] = []
    statuses: list[bytes] = []

    def start(*args: str) -> None:
        log = open(tmp / f"{args[1]}.log", "wb")  # noqa: SIM115 - lives as long as the child
        procs.append(subprocess.Popen([sys.executable, *args], env=child_env(), cwd=REPO, stdout=log, stderr=subprocess.STDOUT))

    try:
        start("-m", "services.router", "--listen", endpoint)
        wait_for_text(tmp / "services.router.log", "listening", procs[0], "router", 60)
        if layout == "composed":
            start("-m", "services.gateway", "--config", str(path), "--layout", "composed")
        else:
            start("-m", "services.gateway", "--config", str(path))
            start("-m", "services.controller", "--config", str(path))
        bus = ZenohBus(BusConfig(endpoint=endpoint), mode="client")
        deadline = time.monotonic() + 60
        while len(bus.alive(keys.alive_all)) < (4 if layout == "composed" else 2) and time.monotonic() < deadline:
            time.sleep(0.1)
        bus.subscribe(keys.state, lambda k, p: states.append(p))
        bus.subscribe(keys.fri_mock_status, lambda k, p: statuses.append(p))
        start("-m", "services.fri_mock", "--config", str(path))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if states and decode(states[-1], RobotState).fri.session_state == "COMMANDING_ACTIVE":
                break
            time.sleep(0.05)
        n0, s0 = len(states), len(statuses)
        t0 = time.monotonic()
        time.sleep(duration_s)
        wall_s = time.monotonic() - t0
        window = [decode(p, RobotState) for p in states[n0:]]
        mock = [decode(p, FriMockStatus) for p in statuses[s0:]]
    finally:
        if bus is not None:
            bus.close()
        for proc in reversed(procs):
            stop_pid(proc)
    active = [s for s in window if s.fri.session_state == "COMMANDING_ACTIVE" and s.fri.replied]
    latency = stats([s.fri.reply_latency_us for s in active])
    applying = [s for s in active if not s.holding]
    own_state = sum(1 for s in applying if s.fri.command_age_s == 0.0)
    fresh = late = missed = 0
    if len(window) > 1:
        fresh = window[-1].cycles_fresh - window[0].cycles_fresh
        late = window[-1].cycles_late - window[0].cycles_late
        missed = window[-1].cycles_missed - window[0].cycles_missed
    robot_s = (window[-1].stamp_ns - window[0].stamp_ns) * 1e-9 if len(window) > 1 else 0.0
    return {
        "period_us": period_ms * 1000.0,
        "reply_latency": latency,
        "share_active": len(active) / max(1, len(window)),
        "emulator_round_trip_median_us": float(np.median([m.latency_median_us for m in mock])) if mock else float("nan"),
        "emulator_round_trip_p99_us": float(np.max([m.latency_p99_us for m in mock])) if mock else float("nan"),
        "commands_fresh_late_missed": [fresh, late, missed],
        "monitoring_lost": window[-1].fri.monitoring_lost - window[0].fri.monitoring_lost if len(window) > 1 else 0,
        "robot_time_per_wall_s": robot_s / wall_s if wall_s else 0.0,
        "spin_us": spin_us,
        "thread_priority": priority,
        "layout": layout,
        "replies_from_own_state": own_state / max(1, len(applying)),
        "replies_applying": len(applying),
        "commanding_ended": sum(1 for a, b in zip(window[:-1], window[1:], strict=True)
                                if a.fri.session_state == "COMMANDING_ACTIVE"
                                and b.fri.session_state != "COMMANDING_ACTIVE"),
        "steps": len(window),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench/bench_fri.py", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs (noisier)")
    parser.add_argument("--json", metavar="OUT", help="also write the figures as JSON")
    parser.add_argument("--period-ms", type=int, default=1, help="fri-mock's send period (default: 1)")
    parser.add_argument("--spin-us", type=float, default=250.0,
                        help="[fri] spin_us of the gateway (default: 250, the cap under SCHED_FIFO at 1 ms)")
    parser.add_argument("--priority", type=int, default=None,
                        help="[fri] thread_priority of the gateway (default: one run with 0, one with 50)")
    parser.add_argument("--layout", choices=["split", "composed", "both"], default="both",
                        help="which layouts to run (default: both)")
    parser.add_argument("--duration", type=float, help="seconds per run (default: 15, 4 with --quick; the aim: 60)")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # the finally blocks stop the children it started
    n = 2000 if args.quick else 10000
    duration = args.duration or (4.0 if args.quick else 15.0)
    load = os.getloadavg()
    print(f"FRI gateway benchmark: {os.cpu_count()} cores, load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, "
          f"Python {sys.version.split()[0]}", flush=True)
    results: dict = {}
    core = bench_core(n)
    results["core"] = core
    print("\n1. gateway core alone (in process, messages recorded from fri-mock, "
          f"{core['message_bytes']} B each)")
    print(f"  on_datagram (decode, checks, reply)      median / p99 {fmt(core['on_datagram'])}")
    print(f"  state() + JSON encode, after the reply     median / p99 {fmt(core['state_and_encode'])}")
    rp = core["reply_path"]
    print("  composed reply path (take, control state, controller step, reply)  median / p99 "
          f"{fmt(rp['before_reply'])}")
    print("    after the reply (published state: trajectory, FT estimator; the controller's messages)  median / p99 "
          f"{fmt(rp['after_reply'])}")
    print("  fri-mock's own cycle, in process (what the emulated controller costs this machine per send period):")
    print(f"    tick (close the cycle, walk the session, step the plant, build the message)  median / p99 "
          f"{fmt(core['mock_tick'])}")
    print(f"    take a reply (decode, validate)                                             median / p99 "
          f"{fmt(core['mock_take_reply'])}")
    echo = bench_udp_echo(n // 2, args.period_ms * 1e-3)
    results["udp_echo_reference"] = echo
    priorities = [args.priority] if args.priority is not None else [0, 50]
    results["stack"] = {}
    layouts = ["split", "composed"] if args.layout == "both" else [args.layout]
    for layout, priority in ((la, p) for la in layouts for p in priorities):
        stack = bench_stack(duration, args.period_ms, args.spin_us, priority, layout)
        results["stack"][f"{layout}_priority_{priority}"] = stack
        lat = stack["reply_latency"]
        sched = f"SCHED_FIFO {priority}" if priority else "the normal scheduler"
        if layout == "split":
            print(f"\n2. the FRI path as processes (router, FRI gateway, controller, fri-mock), send period "
                  f"{args.period_ms} ms, {duration:g} s, gateway UDP thread under {sched}")
        else:
            aim = 100 if priority else 200
            print(f"\n3. composed: one robot process (FRI gateway with the controller in its reply path, trajectory, "
                  f"FT estimator), fri-mock with its strict quality rules, send period {args.period_ms} ms, "
                  f"{duration:g} s, UDP thread under {sched}")
            print(f"  replies computed from the state they answer: {stack['replies_from_own_state']:.2%} of "
                  f"{stack['replies_applying']} applying (aim >= 99.9 %); commanding ended "
                  f"{stack['commanding_ended']} time(s) (aim: never); reply latency aim: median <= {aim} us")
        print(f"  reply latency: datagram arrival (kernel) -> reply sent   median / p99 {fmt(lat)}")
        print(f"    = {lat['median_us'] / stack['period_us'] * 100:.1f} % / {lat['p99_us'] / stack['period_us'] * 100:.1f} % "
              f"of the {stack['period_us']:g} us send period (aim: median under 200 us)")
        print(f"  emulator round trip (send -> reply arrival)            median {stack['emulator_round_trip_median_us']:.1f} us, "
              f"worst window p99 {stack['emulator_round_trip_p99_us']:.1f} us")
        print(f"  reference: raw UDP echo between two processes, paced   median / p99 {fmt(echo)}")
        f, lt, m = stack["commands_fresh_late_missed"]
        total = max(1, f + lt + m)
        print(f"  controller commands fresh / late / missed: {f / total:.1%} / {lt / total:.1%} / {m / total:.1%}; "
              f"monitoring lost {stack['monitoring_lost']}; steps in COMMANDING_ACTIVE {stack['share_active']:.1%}; "
              f"robot time per wall second {stack['robot_time_per_wall_s']:.2f}")
    load = os.getloadavg()
    print(f"\nload at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
