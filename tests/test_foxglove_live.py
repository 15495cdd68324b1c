"""The Foxglove live view end to end: ``impctl up`` starts it with the stack, and a WebSocket client offering the
SDK's ``foxglove.sdk.v1`` subprotocol (the ``websockets`` package, on loopback, a free port) sees the channels
with their schemas, robot state at 50 Hz or more, sets the stiffness through the parameters (a bad one is rejected
and changes nothing) and sends a goal through the service."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import websockets

from common.bus import ZenohBus
from common.codec import decode
from common.config import BusConfig
from common.messages import ControllerConfig, ControllerStatus, RobotState
from common.registry import KEY_TYPES
from services.recorder.schemas import message_schema
from tests.procs import free_port

ROOT = Path(__file__).resolve().parents[1]
SUBPROTOCOL = "foxglove.sdk.v1"
STIFFNESS = "controller/stiffness_translational_n_m"
pytestmark = pytest.mark.slow


def _impctl(*args: str, timeout: float = 150) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT),
           "PATH": str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")}
    return subprocess.run([sys.executable, "-m", "services.impctl", *args], capture_output=True, text=True, cwd=ROOT,
                          env=env, timeout=timeout)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """``impctl up --detach`` with the live view on a free port; ``impctl down`` (and any survivor killed by PID) after."""
    tmp = tmp_path_factory.mktemp("fox")
    port, view_port = free_port(), free_port()
    state = ["--state-dir", str(tmp / "state")]
    result = _impctl("up", "--port", str(port), "--foxglove-port", str(view_port), "--recordings", str(tmp / "rec"),
                     "--detach", "--json", *state)
    assert result.returncode == 0, result.stderr
    ready = json.loads(result.stdout)
    pids = [s["pid"] for s in ready["services"].values()] + [ready["pid"]]
    try:
        assert "foxglove" in ready["services"]
        yield {"endpoint": f"tcp/127.0.0.1:{port}", "url": f"ws://127.0.0.1:{view_port}"}
    finally:
        _impctl("down", *state, timeout=90)
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


class Viewer:
    """A minimal Foxglove WebSocket client: JSON ops kept in order, message data counted per subscription."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.ops: list[dict] = []
        self.data: dict[int, list[tuple[int, bytes]]] = {}
        self.binary: list[bytes] = []

    async def pump(self, until, timeout_s: float) -> dict | None:
        """Read until ``until(op)`` holds for a JSON op (returned) or ``timeout_s`` passes (None)."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                message = await asyncio.wait_for(self.ws.recv(), left)
            except TimeoutError:
                return None
            if isinstance(message, str):
                op = json.loads(message)
                self.ops.append(op)
                if until(op):
                    return op
            elif message[0] == 1:  # message data: subscription id, log time, payload
                sub, log_time = struct.unpack_from("<IQ", message, 1)
                self.data.setdefault(sub, []).append((log_time, bytes(message[13:])))
            else:
                self.binary.append(bytes(message))
                if until(message):
                    return {"binary": bytes(message)}
        return None

    async def op(self, **body) -> None:
        await self.ws.send(json.dumps(body))

    def channels(self) -> dict[str, dict]:
        return {c["topic"]: c for op in self.ops if op["op"] == "advertise" for c in op["channels"]}


async def _connect(url: str) -> tuple:
    ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None)
    viewer = Viewer(ws)
    assert ws.subprotocol == SUBPROTOCOL
    assert await viewer.pump(lambda op: isinstance(op, dict) and op.get("op") == "advertiseServices", 10) is not None
    return ws, viewer


def test_a_viewer_sees_every_channel_with_its_schema_and_robot_state_at_50_hz_or_more(stack):
    async def run():
        with pytest.raises(websockets.InvalidStatus) as refused:  # the SDK's server speaks only its own subprotocol
            async with websockets.connect(stack["url"], subprotocols=["foxglove.websocket.v1"]):
                pass
        assert refused.value.response.status_code == 400
        ws, viewer = await _connect(stack["url"])
        async with ws:
            info = next(op for op in viewer.ops if op["op"] == "serverInfo")
            assert {"parameters", "services"} <= set(info["capabilities"])
            channels = viewer.channels()
            for key, message_type in KEY_TYPES.items():
                channel = channels[f"lab/iiwa/{key}"]
                assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
                assert channel["schemaName"] == f"lab.{message_type.__name__}"
                assert json.loads(channel["schema"]) == json.loads(message_schema(message_type))
            assert channels["lab/iiwa/foxglove/transforms"]["schemaName"] == "foxglove.FrameTransforms"
            assert channels["lab/iiwa/foxglove/arm"]["schemaName"] == "foxglove.SceneUpdate"
            topics = ["lab/iiwa/robot/state", "lab/iiwa/foxglove/transforms", "lab/iiwa/foxglove/arm"]
            await viewer.op(op="subscribe", subscriptions=[{"id": i, "channelId": channels[t]["id"]}
                                                           for i, t in enumerate(topics)])
            await viewer.pump(lambda op: False, 0.5)  # the subscriptions take hold
            viewer.data.clear()
            t0 = time.monotonic()
            await viewer.pump(lambda op: False, 2.0)
            elapsed = time.monotonic() - t0
        states = [decode(payload, RobotState) for _, payload in viewer.data.get(0, [])]
        rate_hz = len(states) / elapsed
        print(f"robot state through the live view: {rate_hz:.0f} Hz over {elapsed:.2f} s; "
              f"transforms {len(viewer.data.get(1, [])) / elapsed:.0f} Hz")
        assert rate_hz >= 50.0
        seqs = [s.seq for s in states]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        transforms = [json.loads(p) for _, p in viewer.data.get(1, [])]
        assert len(transforms) >= 10  # 50 Hz by default; a busy machine may give fewer
        assert {t["child_frame_id"] for t in transforms[-1]["transforms"]} >= {"link7", "flange", "tool", "tcp", "reference"}
        geometry = [json.loads(p) for _, p in viewer.data.get(2, [])]
        assert geometry and {e["frame_id"] for e in geometry[0]["entities"]} >= {"base", "link1", "link7", "tool"}

    asyncio.run(run())


@pytest.fixture(scope="module")
def bus(stack):
    """A zenoh client of the stack's router, to read what the controller says directly."""
    bus = ZenohBus(BusConfig(endpoint=stack["endpoint"]), mode="client")
    yield bus
    bus.close()


def _effective(bus) -> ControllerConfig:
    replies = [p for _, p, ok in bus.get("lab/iiwa/controller/config", timeout_s=5.0) if ok]
    assert replies, "the controller did not answer"
    return decode(replies[0], ControllerConfig)


def _parameter(op: dict, name: str):
    return next(p["value"] for p in op["parameters"] if p["name"] == name)


def test_stiffness_set_through_the_parameters_is_the_controllers_and_a_bad_one_changes_nothing(stack, bus):
    async def run():
        ws, viewer = await _connect(stack["url"])
        async with ws:
            channels = viewer.channels()
            await viewer.op(op="subscribe", subscriptions=[
                {"id": 9, "channelId": channels["lab/iiwa/controller/status"]["id"]},
                {"id": 8, "channelId": channels["lab/iiwa/controller/config"]["id"]}])
            await viewer.pump(lambda op: False, 0.5)  # the subscriptions take hold
            await viewer.op(op="setParameters", id="good",
                            parameters=[{"name": STIFFNESS, "value": [450.0, 550.0, 650.0], "type": "float64_array"}])
            reply = await viewer.pump(lambda op: op.get("id") == "good", 10)
            assert reply is not None and _parameter(reply, STIFFNESS) == [450.0, 550.0, 650.0]
            assert _effective(bus).stiffness_translational_n_m == [450.0, 550.0, 650.0]
            # The update itself (a confirming get, tapped) is on the config key's channel, as any viewer sees it.
            await viewer.pump(lambda op: False, 0.3)
            updates = [decode(p, ControllerConfig) for _, p in viewer.data.get(8, [])]
            assert [u.stiffness_translational_n_m for u in updates] == [[450.0, 550.0, 650.0]]
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:  # the stiffness filter (0.1 s of robot time) settles
                await viewer.pump(lambda op: False, 0.5)
                status = decode(viewer.data[9][-1][1], ControllerStatus)
                if status.stiffness_effective[:3] == pytest.approx([450.0, 550.0, 650.0], rel=1e-4):
                    break
            assert status.stiffness_effective[:3] == pytest.approx([450.0, 550.0, 650.0], rel=1e-4)
            # Below the minimum: the controller rejects it; the viewer is told and nothing changes.
            await viewer.op(op="setParameters", id="bad",
                            parameters=[{"name": STIFFNESS, "value": [-100.0, 550.0, 650.0], "type": "float64_array"}])
            reply = await viewer.pump(lambda op: op.get("id") == "bad", 10)
            assert reply is not None and _parameter(reply, STIFFNESS) == [450.0, 550.0, 650.0]
            problem = next(op for op in viewer.ops if op["op"] == "status")
            assert problem["level"] == 2 and "below its minimum" in problem["message"], problem
            # A wrong length does not even decode: the same decoder as the controller's refuses it here.
            await viewer.op(op="setParameters", id="short",
                            parameters=[{"name": STIFFNESS, "value": [300.0, 300.0], "type": "float64_array"}])
            reply = await viewer.pump(lambda op: op.get("id") == "short", 10)
            assert reply is not None and _parameter(reply, STIFFNESS) == [450.0, 550.0, 650.0]
            problems = [op for op in viewer.ops if op["op"] == "status"]
            assert "length >= 3" in problems[-1]["message"]
        assert _effective(bus).stiffness_translational_n_m == [450.0, 550.0, 650.0]

    asyncio.run(run())


def test_a_goal_through_the_foxglove_service(stack):
    async def run():
        ws, viewer = await _connect(stack["url"])
        async with ws:
            services = {s["name"]: s for op in viewer.ops if op["op"] == "advertiseServices" for s in op["services"]}
            goal = services["lab/iiwa/trajectory/goal"]
            assert goal["request"]["schemaName"] == "lab.TrajectoryGoal"

            async def call(call_id: int, body: dict):
                payload = json.dumps(body).encode()
                await ws.send(struct.pack("<BIII", 2, goal["id"], call_id, 4) + b"json" + payload)
                return await viewer.pump(lambda m: (isinstance(m, bytes) and m[0] == 3)
                                         or (isinstance(m, dict) and m.get("callId") == call_id), 10)

            done = await call(1, {"goal_id": "fox", "frame": "relative_base",
                                  "pose": {"position_m": [0.0, 0.02, 0.0], "quat_wxyz": [1, 0, 0, 0]}})
            assert done is not None and "binary" in done
            (encoding_length,) = struct.unpack_from("<I", done["binary"], 9)
            assert json.loads(done["binary"][13 + encoding_length:])["accepted"] is True
            failed = await call(2, {"goal_id": "fox2", "pose": {"position_m": [0.5, 0, 0.4], "quat_wxyz": [0, 0, 0, 0]}})
            assert failed is not None and failed["op"] == "serviceCallFailure" and "rejected" in failed["message"]

    asyncio.run(run())
