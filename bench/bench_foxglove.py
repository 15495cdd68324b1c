"""Benchmark of the Foxglove live view: the cost of its derived messages and of forwarding a key to a viewer.

    python bench/bench_foxglove.py [--quick] [--json OUT]

1. Derived messages of one robot state (``ArmView.on_state``: frame transforms and wrench arrows, JSON-encoded),
   beside MuJoCo's forward kinematics of the same model (``mj_kinematics``), which it contains.
2. Forwarding: robot states handed to the running node as zenoh's ring hands them (the SDK's WebSocket server,
   one client subscribed over loopback), per message, beside the bare SDK ``Channel.log`` of the same bytes to a
   subscribed client; and how many a client offering ``foxglove.sdk.v1`` received.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import bench_env  # noqa: F401 - first: sets sys.path and the BLAS threads before numpy loads
import mujoco
import numpy as np
from bench_stack import OtherLoad, Table, cpu_model, free_port, note, other_load_note, stats_us, versions


def _states(n: int) -> list:
    from common.messages import Pose, RobotState
    from common.robot_model import POSITION_LIMIT_RAD

    rng = np.random.default_rng(7)
    zero = [0.0] * 7
    return [RobotState(seq=i, stamp_ns=i * 1_000_000, q_rad=(rng.uniform(-0.9, 0.9, 7) * POSITION_LIMIT_RAD).tolist(),
                       dq_rad_s=zero, tau_measured_nm=zero, tau_commanded_nm=zero, tau_external_nm=zero,
                       pose_flange_base=Pose([0.5, 0.0, 0.4], [0.0, 0.0, 1.0, 0.0]),
                       pose_tool_base=Pose([0.5, 0.0, 0.3], [0.0, 0.0, 1.0, 0.0])) for i in range(n)]


def derived_cost(n: int) -> dict:
    from common.robot_model import SimOptions, load_mujoco
    from services.foxglove.core import ArmView, encode_json

    model = load_mujoco(None, SimOptions(scene="table"))
    view = ArmView(model, geometry_period_ns=1 << 62)
    view.wrench_commanded_base = [0.0, 0.0, 5.0, 0.0, 0.0, 0.5]
    view.wrench_estimated_base = [1.0, 2.0, -3.0, 0.1, 0.0, 0.0]
    states = _states(n)
    view.on_state(states[0], 1)  # the geometry, once
    data = mujoco.MjData(model)
    gc.collect()
    derived, kinematics = [], []
    for i, state in enumerate(states):
        t0 = time.perf_counter_ns()
        for _, _, message in view.on_state(state, 2 + i):
            encode_json(message)
        t1 = time.perf_counter_ns()
        data.qpos[:7] = state.q_rad
        mujoco.mj_kinematics(model, data)
        t2 = time.perf_counter_ns()
        derived.append(t1 - t0)
        kinematics.append(t2 - t1)
    return {"derived": stats_us(derived), "mj_kinematics": stats_us(kinematics)}


def forwarding(n: int) -> dict:
    import foxglove
    import websockets

    from common.bus import LocalBus
    from common.codec import encode
    from common.config import StackConfig
    from services.foxglove.node import FoxgloveNode

    payloads = [encode(s) for s in _states(n)]
    bus = LocalBus()
    node = FoxgloveNode(bus, StackConfig(), port=free_port(), rate_hz=50.0)
    node.start()
    bare_ctx = foxglove.Context()
    bare = foxglove.Channel("bare", schema=foxglove.Schema(name="bare", encoding="jsonschema", data=b"{}"),
                            message_encoding="json", context=bare_ctx)
    bare_server = foxglove.start_server(port=free_port(), context=bare_ctx)
    received = {"node": 0, "bare": 0}
    ready = threading.Barrier(3)

    async def client(url: str, topic: str, name: str, stop: threading.Event) -> None:
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
            channels = {}
            while topic not in channels:
                op = json.loads(await ws.recv())
                if op["op"] == "advertise":
                    channels.update({c["topic"]: c["id"] for c in op["channels"]})
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channels[topic]}]}))
            await asyncio.sleep(0.3)
            await asyncio.get_running_loop().run_in_executor(None, ready.wait)
            while not stop.is_set():
                try:
                    message = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                if isinstance(message, bytes) and message[0] == 1:
                    received[name] += 1

    stop = threading.Event()
    threads = [threading.Thread(target=asyncio.run, args=(client(f"ws://127.0.0.1:{node.port}", "lab/iiwa/robot/state",
                                                                 "node", stop),)),
               threading.Thread(target=asyncio.run, args=(client(f"ws://127.0.0.1:{bare_server.port}", "bare", "bare",
                                                                 stop),))]
    for t in threads:
        t.start()
    ready.wait(30)
    key = "lab/iiwa/robot/state"
    node_ns, bare_ns = [], []
    def through_node(payload: bytes) -> None:
        node.on_sample(key, payload)  # what the node does with each sample zenoh hands it

    pair = [(through_node, node_ns), (bare.log, bare_ns)]
    for i, payload in enumerate(payloads):  # paced at 1 kHz, the control rate; who goes first alternates (wake-up cost)
        (call_a, into_a), (call_b, into_b) = pair if i % 2 == 0 else pair[::-1]
        t0 = time.perf_counter_ns()
        call_a(payload)
        t1 = time.perf_counter_ns()
        call_b(payload)
        t2 = time.perf_counter_ns()
        into_a.append(t1 - t0)
        into_b.append(t2 - t1)
        time.sleep(max(0.0, 1e-3 - (t2 - t0) * 1e-9))
    time.sleep(1.0)
    stop.set()
    for t in threads:
        t.join(10)
    node.stop()
    bare_server.stop()
    bus.close()
    return {"node": stats_us(node_ns), "bare": stats_us(bare_ns), "sent": n, "received": received}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python bench/bench_foxglove.py", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer states (a smoke run)")
    parser.add_argument("--json", metavar="OUT", help="also write the figures as JSON")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # the finally blocks stop the children it started
    n = 500 if args.quick else 3000
    print(f"bench_foxglove  {time.strftime('%Y-%m-%d %H:%M:%S')}  {'--quick' if args.quick else 'full run'}  "
          f"{os.cpu_count()} cores, {cpu_model()}, load {os.getloadavg()[0]:.2f}", flush=True)
    out: dict = {"versions": versions(), "quick": args.quick}
    load = OtherLoad()
    r = out["derived"] = derived_cost(n)
    table = Table("1. derived messages of one state (median / p99)", "ArmView.on_state + JSON", "mj_kinematics, same model", "")
    d, k = r["derived"], r["mj_kinematics"]
    table.row(f"transforms + wrench arrows ({n} states)", f"{d['median_us']:.1f} / {d['p99_us']:.1f} us", "mj_kinematics",
              f"{k['median_us']:.1f} / {k['p99_us']:.1f} us", f"{d['median_us'] / k['median_us']:.1f}x")
    r["other_load_cores"] = load.cores()
    other_load_note(r)
    load = OtherLoad()
    r = out["forwarding"] = forwarding(n)
    table = Table("2. a key forwarded to one viewer (1 kHz, median / p99)", "node.on_sample -> SDK", "bare Channel.log", "")
    f, b = r["node"], r["bare"]
    table.row("robot/state, per message", f"{f['median_us']:.1f} / {f['p99_us']:.1f} us", "same bytes, SDK only",
              f"{b['median_us']:.1f} / {b['p99_us']:.1f} us", f"{f['median_us'] / b['median_us']:.1f}x")
    note(f"received by the viewer: {r['received']['node']} of {r['sent']} (bare SDK: {r['received']['bare']})")
    r["other_load_cores"] = load.cores()
    other_load_note(r)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    print(f"\nload at the end {os.getloadavg()[0]:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
