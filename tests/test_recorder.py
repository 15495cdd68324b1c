"""The recorder's core and node on the in-process bus: schemas, file layout, gap counting, splitting,
Foxglove transforms, control and recovery of a cut file. Every file is read back with the mcap reader."""

from __future__ import annotations

import io
import json
import random
import re
import time
from pathlib import Path

import jsonschema
import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from common.codec import encode
from common.config import StackConfig
from common.geometry import matrix_from_quat
from common.messages import JointTorqueCommand, Pose, RobotState
from common.registry import KEY_TYPES
from services.composed import record_composed_session
from services.impctl import cli
from services.playback.recover import recover
from services.playback.source import open_recording
from services.recorder.mcap_fast import fast_messages
from services.recorder.node import RecorderNode
from services.recorder.schemas import message_schema
from services.recorder.stats import Header, SessionStats
from services.recorder.taps import TappedLocalBus
from services.recorder.writer import RecordingFile, SessionRecorder
from services.scenario.core import load_script

SCRIPT = """
[[step]]
at_seq = 50
key = "controller/config"
payload = { stiffness_translational_n_m = [800.0, 300.0, 800.0] }
[[step]]
at_seq = 120
key = "sim/perturb"
payload = { wrench = [0.0, 8.0, -3.0, 0.0, 0.0, 0.5], duration_s = 0.2 }
[[step]]
at_seq = 300
key = "controller/reference"
payload = { pose_base = { position_m = [0.55, 0.03, 0.42], quat_wxyz = [0.0, 0.0, 1.0, 0.0] } }
"""
STEPS = 600


def _config(**recorder) -> StackConfig:
    return msgspec.convert({"gateway": {"lockstep_participants": ["scenario"]}, "recorder": recorder}, StackConfig)


def _read(path: Path) -> list[tuple[str, str, int, int, int, bytes]]:
    """(topic, via, log time, publish time, sequence, data) of every message, with the mcap reader."""
    with path.open("rb") as f:
        reader = make_reader(f)
        return [(c.topic, c.metadata.get("via", ""), m.log_time, m.publish_time, m.sequence, m.data)
                for _, c, m in reader.iter_messages(log_time_order=False)]


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    """A composed lockstep session with a script, every key recorded, small chunks (several per file)."""
    out = tmp_path_factory.mktemp("rec")
    paths = record_composed_session(_config(chunk_size_bytes=64 * 1024), STEPS, out, script=load_script(text=SCRIPT),
                                    session_id="unit")
    assert len(paths) == 1
    return paths[0]


def test_every_key_has_a_valid_schema_without_references_and_its_messages_validate(session):
    by_topic: dict[str, list[bytes]] = {}
    for topic, _, _, _, _, data in _read(session):
        by_topic.setdefault(topic, []).append(data)
    for key, message_type in KEY_TYPES.items():
        schema = json.loads(message_schema(message_type))
        jsonschema.Draft202012Validator.check_schema(schema)
        assert "$ref" not in json.dumps(schema)
        assert schema["title"] == message_type.__name__
        validator = jsonschema.Draft202012Validator(schema)
        for payload in by_topic.get(f"lab/iiwa/{key}", [])[::7]:
            validator.validate(json.loads(payload))
    state_schema = jsonschema.Draft202012Validator(json.loads(message_schema(RobotState)))
    sample = json.loads(by_topic["lab/iiwa/robot/state"][0])
    sample["q_rad"] = sample["q_rad"][:6]
    assert not state_schema.is_valid(sample)  # wrong length
    sample = json.loads(by_topic["lab/iiwa/robot/state"][0])
    sample["extra"] = 1
    assert not state_schema.is_valid(sample)  # unknown field
    with session.open("rb") as f:
        summary = make_reader(f).get_summary()
    names = {summary.schemas[c.schema_id].name for c in summary.channels.values() if c.schema_id}
    assert {"RobotState", "JointTorqueCommand", "ControllerStatus", "foxglove.FrameTransforms", "foxglove.SceneUpdate"} <= names
    assert all(c.message_encoding == "json" for c in summary.channels.values())
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}


def test_the_session_is_complete_with_inputs_seen_through_the_query_tap(session):
    messages = _read(session)
    seqs: dict[tuple[str, str], list[int]] = {}
    for topic, via, _, publish_time, _, data in messages:
        if not via:
            continue  # the derived Foxglove channels
        header = json.loads(data)
        seqs.setdefault((topic, via), []).append(header["seq"])
        if "stamp_ns" in header and topic.endswith(("robot/state", "robot/command")):
            assert publish_time == header["stamp_ns"]
    for key in ("robot/state", "robot/command", "controller/status", "clock/ack"):
        assert seqs[(f"lab/iiwa/{key}", "put")] == list(range(STEPS + 1)), key
    # Confirmed inputs travel as gets: the tap recorded their payloads on query channels.
    assert seqs[("lab/iiwa/controller/config", "query")] == [50]
    assert seqs[("lab/iiwa/controller/reference", "query")] == [300]
    assert seqs[("lab/iiwa/sim/perturb", "put")] == [120]
    log_times = [m[2] for m in messages]
    assert log_times == sorted(log_times)  # file order is arrival order
    with session.open("rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert msgspec.json.decode(meta["session"]["config"], type=StackConfig) == _config(chunk_size_bytes=64 * 1024)
    assert meta["session"]["mode"] == "lockstep" and meta["session"]["prefix"] == "lab/iiwa"
    assert "mcap" in json.loads(meta["session"]["versions"]) and meta["session"]["revision"]
    assert re.fullmatch(r"[0-9a-f]{64}", meta["session"]["model_sha256"])
    keys = json.loads(meta["recorder_summary"]["keys"])
    assert keys["robot/state"]["count"] == STEPS + 1 and keys["robot/state"]["gaps"] == 0
    assert int(meta["recorder_summary"]["messages"]) == len(messages)


def test_gap_counting_matches_the_seqs_that_were_left_out():
    rng = random.Random(7)
    stats = SessionStats(["robot/state"])
    sent = list(range(2000))
    dropped = set(rng.sample(range(1, 1999), 40))
    repeated = set(rng.sample(sorted(set(range(2000)) - dropped), 15))
    for seq in sent:
        if seq in dropped:
            continue
        stats.add("robot/state", msgspec.json.decode(b'{"seq":%d,"source":"gateway"}' % seq, type=Header))
        if seq in repeated:
            stats.add("robot/state", Header(seq=seq, source="gateway"))
    runs = sum(1 for s in sorted(dropped) if s - 1 not in dropped)
    key = stats.keys["robot/state"]
    assert key.missing == len(dropped)
    assert key.gaps == runs
    assert key.repeats == len(repeated)
    assert key.count == 2000 - len(dropped) + len(repeated)
    assert (key.first_seq, key.last_seq) == (0, 1999)


def _state(seq: int) -> bytes:
    """A state with varied numbers (so that compression leaves realistic sizes)."""
    rng = random.Random(seq)

    def joints() -> list[float]:
        return [rng.uniform(-1.0, 1.0) for _ in range(7)]

    pose = Pose([0.5, 0.0, 0.4], [0.0, 0.0, 1.0, 0.0])
    return encode(RobotState(seq=seq, stamp_ns=seq * 1_000_000, source="gateway", q_rad=joints(), dq_rad_s=joints(),
                             tau_measured_nm=joints(), tau_commanded_nm=joints(), tau_external_nm=joints(),
                             pose_flange_base=pose, pose_tool_base=pose))


def test_core_writes_every_message_byte_exact_with_its_times_and_counts_the_gaps(tmp_path):
    config = _config(transforms_rate_hz=0.0)
    core = SessionRecorder(config, directory=tmp_path, session_id="exact")
    t0 = 1_700_000_000_000_000_000
    path = core.open(t0)
    sent = []
    dropped = {5, 6, 7, 40}
    for seq in range(60):
        if seq in dropped:
            continue
        sent.append(("lab/iiwa/robot/state", _state(seq)))
        sent.append(("lab/iiwa/robot/command", encode(JointTorqueCommand(seq=seq, stamp_ns=seq * 1_000_000, tau_nm=[seq] * 7))))
    sent.append(("lab/iiwa/custom/thing", b'{"seq":3,"value":1}'))
    sent.append(("lab/iiwa/robot/state", b"not json at all"))
    for i, (key, payload) in enumerate(sent):
        core.handle(t0 + i * 1000, key, payload)
    core.close(t0 + 10**9, "stop")
    assert path.name == "20231114T221320Z_exact_000.mcap"
    got = _read(path)
    assert [(m[0], m[5]) for m in got] == sent
    assert [m[2] for m in got] == [t0 + i * 1000 for i in range(len(sent))]
    states = [m for m in got if m[0].endswith("robot/state")]
    assert [m[4] for m in states] == list(range(1, len(states) + 1))  # per-channel arrival counter
    assert [m[3] for m in states[:-1]] == [json.loads(m[5])["stamp_ns"] for m in states[:-1]]
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    custom = next(c for c in summary.channels.values() if c.topic == "lab/iiwa/custom/thing")
    assert custom.schema_id == 0 and custom.message_encoding == "json"
    keys = json.loads(meta["recorder_summary"]["keys"])
    assert keys["robot/state"]["missing"] == len(dropped) and keys["robot/state"]["gaps"] == 2
    assert keys["robot/state"]["undecodable"] == 1
    assert keys["robot/command"]["missing"] == len(dropped)
    assert meta["recorder_summary"]["session_missing"] == str(2 * len(dropped))


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_the_fast_message_path_writes_the_same_bytes_as_mcaps_own(session, compression, tmp_path):
    """The session's messages (several channels, times out of order across them) through mcap's Writer twice: with
    its own chunk builder and with ``FastChunkBuilder``; small chunks, so many chunks and indexes are compared."""
    with session.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(c.id, m.log_time, m.data, m.publish_time, m.sequence)
                    for _, c, m in reader.iter_messages(log_time_order=False)]
    rng = random.Random(3)
    messages += [(cid, t - rng.randrange(10**6), data, pt, seq) for cid, t, data, pt, seq in messages[:500]]
    files = []
    for fast in (False, True):
        out = io.BytesIO()
        writer = Writer(out, chunk_size=16 * 1024, compression=compression)
        if fast:
            assert fast_messages(writer) is None
        writer.start(profile="", library="test")
        for schema in summary.schemas.values():
            writer.register_schema(schema.name, schema.encoding, schema.data)
        for channel in summary.channels.values():
            writer.register_channel(channel.topic, channel.message_encoding, channel.schema_id, channel.metadata)
        for cid, log_time, data, publish_time, sequence in messages:
            writer.add_message(cid, log_time, data, publish_time, sequence)
        writer.finish()
        files.append(out.getvalue())
    # A plain bool: pytest's diff of two whole files would take minutes; the first differing byte says enough.
    same = files[0] == files[1]
    first = next((i for i, (a, b) in enumerate(zip(*files, strict=False)) if a != b), min(map(len, files)))
    assert same, f"the fast path's file ({len(files[1])} B) differs from mcap's ({len(files[0])} B) from byte {first}"
    fast_summary = make_reader(io.BytesIO(files[1])).get_summary()
    assert len(messages) > 3000 and len(fast_summary.chunk_indexes) > 20
    assert {c.compression for c in fast_summary.chunk_indexes} == {"zstd" if compression == CompressionType.ZSTD else ""}
    assert sum(fast_summary.statistics.channel_message_counts.values()) == len(messages)
    # The comparison can fail: one sequence number changed shows. (Compared with != so that pytest never builds a
    # diff of two whole files, which takes minutes.)
    out = io.BytesIO()
    writer = Writer(out, chunk_size=16 * 1024, compression=compression)
    fast_messages(writer)
    writer.start(profile="", library="test")
    for schema in summary.schemas.values():
        writer.register_schema(schema.name, schema.encoding, schema.data)
    for channel in summary.channels.values():
        writer.register_channel(channel.topic, channel.message_encoding, channel.schema_id, channel.metadata)
    for i, (cid, log_time, data, publish_time, sequence) in enumerate(messages):
        writer.add_message(cid, log_time, data, publish_time, sequence + (i == 777))
    writer.finish()
    assert out.getvalue() != files[0]
    assert fast_messages(writer) is not None  # a writer with chunked records already keeps its builder
    assert RecordingFile(tmp_path / "fast-check.mcap", {}, chunk_size=1024, compression="zstd").slow_path is None


def test_split_by_size_and_by_duration_keeps_every_message_once_in_order(tmp_path):
    config = _config(transforms_rate_hz=0.0, split_size_mb=0.05, chunk_size_bytes=16 * 1024)
    core = SessionRecorder(config, directory=tmp_path / "size", session_id="split")
    t0 = 1_700_000_000_000_000_000
    core.open(t0)
    sent = [("lab/iiwa/robot/state", _state(seq)) for seq in range(400)]
    for i, (key, payload) in enumerate(sent):
        core.handle(t0 + i, key, payload)
    core.close(t0 + 10**9, "stop")
    assert len(core.paths) >= 3
    assert [p.name[-9:] for p in core.paths] == [f"_{i:03d}.mcap" for i in range(len(core.paths))]
    got = [(m[0], m[5]) for p in core.paths for m in _read(p)]
    assert got == sent
    for i, p in enumerate(core.paths[:-1]):
        assert p.stat().st_size < 0.05e6 + 64 * 1024 + 20_000, i  # split soon after the limit
    with open_recording(core.paths[1]) as rec:
        assert rec.session["part"] == "1" and rec.session["session_id"] == "split"

    core = SessionRecorder(_config(transforms_rate_hz=0.0, split_duration_s=1.0), directory=tmp_path / "time")
    core.open(t0)
    for i in range(50):
        now = t0 + i * 100_000_000  # 10 Hz for 5 s
        core.tick(now)  # as the writer's loop: time-driven work between arrivals
        core.handle(now, "lab/iiwa/robot/state", _state(i))
    core.close(t0 + 5 * 10**9, "stop")
    counts = [len(_read(p)) for p in core.paths]
    assert sum(counts) == 50 and len(counts) == 5 and all(c == 10 for c in counts)


def test_foxglove_transforms_compose_to_the_recorded_tcp_pose(session):
    states = {}
    transforms = []
    derived: dict[str, list[dict]] = {}
    for topic, _, log_time, _, _, data in _read(session):
        if topic == "lab/iiwa/robot/state":
            states[log_time] = json.loads(data)
        elif topic == "lab/iiwa/foxglove/transforms":
            transforms.append((log_time, json.loads(data)))
        elif topic.startswith("lab/iiwa/foxglove/"):
            derived.setdefault(topic, []).append(json.loads(data))
    assert len(transforms) == STEPS // 20 + 1  # 50 Hz of a 1 kHz session
    log_time, message = transforms[-1]
    state = states[log_time]
    by_child = {t["child_frame_id"]: t for t in message["transforms"]}
    assert set(by_child) == {"link1", "link2", "link3", "link4", "link5", "link6", "link7", "flange", "tool", "tcp",
                             "reference"}
    frame, R, p = "tcp", np.eye(3), np.zeros(3)
    while frame in by_child:  # walk up to the base, composing child-in-parent transforms
        t = by_child[frame]
        q = t["rotation"]
        R_c = matrix_from_quat([q["w"], q["x"], q["y"], q["z"]])
        p = R_c @ p + np.array([t["translation"][k] for k in "xyz"])
        R = R_c @ R
        frame = t["parent_frame_id"]
    assert frame == "base"
    np.testing.assert_allclose(p, state["pose_tool_base"]["position_m"], atol=1e-9)
    np.testing.assert_allclose(R, matrix_from_quat(state["pose_tool_base"]["quat_wxyz"]), atol=1e-9)
    stamp = message["transforms"][0]["timestamp"]
    assert stamp["sec"] * 10**9 + stamp["nsec"] == log_time
    # The geometry (the live view's, from the same code) at the first state; the wrench arrows with every transform.
    geometry = derived["lab/iiwa/foxglove/arm"]
    assert len(geometry) >= 1
    frames = {e["frame_id"] for e in geometry[0]["entities"]}
    assert frames == {"base", "link1", "link2", "link3", "link4", "link5", "link6", "link7", "tool"}
    assert len(derived["lab/iiwa/foxglove/wrench"]) == len(transforms)


def test_node_control_start_split_stop_and_events(tmp_path):
    bus = TappedLocalBus()
    events = []
    bus.subscribe("lab/iiwa/events", lambda k, p: events.append(json.loads(p)))
    node = RecorderNode(bus, _config(transforms_rate_hz=0.0), directory=str(tmp_path), session_id="ctl", record=False)
    node.start()
    put = bus.publisher("lab/iiwa/robot/state")

    def control(action: str) -> dict:
        (key, reply, ok), = bus.get("lab/iiwa/recorder/control", payload=json.dumps({"action": action}).encode())
        assert ok, reply
        return json.loads(reply)

    put(_state(0))  # not recording yet: not kept
    assert control("status")["recording"] is False
    assert control("start")["recording"] is True
    for seq in range(1, 11):
        put(_state(seq))
    status = control("split")
    for seq in range(11, 15):
        put(_state(seq))
    assert control("stop")["recording"] is False
    paths = [Path(p) for p in status["paths"]]
    assert len(paths) == 2
    seqs = [[json.loads(m[5])["seq"] for m in _read(p) if m[0].endswith("robot/state")] for p in paths]
    assert seqs == [list(range(1, 11)), list(range(11, 15))]
    codes = [e["code"] for e in events if e["source"] == "recorder"]
    assert codes == ["recording_started", "recording_closed", "recording_started", "recording_closed"]
    (_, reply, ok), = bus.get("lab/iiwa/recorder/control", payload=b'{"action": "explode"}')
    assert not ok and b"start, stop, split, status" in reply
    node.stop()
    bus.close()


def test_a_recording_directory_that_cannot_be_made_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    core = SessionRecorder(_config(), directory=blocker / "sub")
    with pytest.raises(ValueError, match="cannot write a recording in"):
        core.open(time.time_ns())


def _chunk_messages(path: Path) -> list[tuple[int, int, list[bytes]]]:
    """(start offset, end offset, payloads) of every chunk, from the finished file's index (the library's reading)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, Message

    out = []
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(index.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            payloads = [r.data for r in breakup_chunk(chunk) if isinstance(r, Message)]
            out.append((index.chunk_start_offset, index.chunk_start_offset + index.chunk_length, payloads))
    return out


def test_recover_restores_exactly_the_chunks_written_before_the_cut(session, tmp_path):
    chunks = _chunk_messages(session)
    assert len(chunks) >= 4
    data = session.read_bytes()
    for n, cut in enumerate((chunks[1][1] + 3, (chunks[2][0] + chunks[2][1]) // 2, chunks[-1][1] - 1, chunks[-1][1] + 40)):
        cut_file = tmp_path / f"cut{n}.mcap"
        cut_file.write_bytes(data[:cut])
        expected = [p for start, end, payloads in chunks if end <= cut for p in payloads]
        result = recover(cut_file)
        assert result.messages == len(expected) and not result.complete_before
        assert result.chunks == sum(1 for _, end, _ in chunks if end <= cut)
        with open_recording(result.output) as rec:
            got = [m.data for _, m in rec.messages()]
            assert rec.session["session_id"] == "unit"  # metadata written before the cut comes along
            assert "recovery" in rec.metadata
        assert got == expected
    # Through impctl: a second recover refuses to overwrite, --force replaces.
    assert cli.main(["recover", str(tmp_path / "cut0.mcap")]) == 1
    assert cli.main(["--json", "recover", str(tmp_path / "cut0.mcap"), "--force"]) == 0
