"""End to end: a 30 s lockstep session at 1 kHz with every service in its own process over a real zenoh router,
recorded by the recorder process (never a lockstep participant); then the same recording replayed over zenoh,
re-recorded and diffed, re-run through the controller core, and a second recorder killed mid-session and
recovered. One session serves every test of this module (about a minute on two busy cores).

Every key is published reliably with congestion control BLOCK, so none may lose a message, except
``ft/wrench``: the FT estimator publishes it as telemetry (congestion control DROP), and on this busy
2-core machine zenoh drops a few of those samples now and then before they reach the recorder (the same
samples reached a plain client through the router). There the test demands that the recorder reports
exactly the steps that are missing, and that they are few.
"""

from __future__ import annotations

import io
import json
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import pytest
import zstandard
from mcap.reader import make_reader

from common.bus import ZenohBus
from common.config import BusConfig
from common.keys import Keys
from services.impctl import cli
from services.playback.source import check_mcap, open_recording
from tests.procs import ROOT, Stack

# The module's session (30 000 lockstep steps, eight processes) takes about 2 min on an idle 2-core machine and
# more than 5 min on a loaded one: its fixture is timed with the first test.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

STEPS = 30_000
KILL_AT = 12_000
PARTICIPANTS = ["scenario", "trajectory", "ft_estimator"]
STREAM_KEYS = ("robot/state", "robot/command", "controller/status", "sim/truth", "clock/ack", "ft/wrench")
KEYS = Keys()
SCRIPT = """
[[step]]
at_seq = 1000
key = "controller/config"
payload = { stiffness_translational_n_m = [800.0, 300.0, 800.0], damping_factor_rotational = [0.8, 0.8, 0.8] }
[[step]]
at_seq = 3000
key = "trajectory/goal"
payload = { pose = { position_m = [0.0, 0.05, 0.03], quat_wxyz = [1.0, 0.0, 0.0, 0.0] }, frame = "relative_base" }
[[step]]
at_seq = 9000
key = "sim/perturb"
payload = { wrench = [0.0, 8.0, -3.0, 0.0, 0.0, 0.5], duration_s = 0.4 }
[[step]]
at_seq = 16000
key = "controller/wrench"
payload = { wrench = [0.0, 0.0, 4.0, 0.0, 0.0, 0.0], frame = "tool" }
[[step]]
at_seq = 24000
key = "controller/config"
payload = { stiffness_nullspace_nm_rad = 20.0 }
"""


class Seqs:
    """What a plain zenoh client saw of the states: every seq, to check the file against."""

    def __init__(self, bus) -> None:
        self.seen: list[int] = []
        self.ft: list[int] = []
        self.arrived = threading.Event()
        bus.subscribe(KEYS.state, self._on)
        bus.subscribe(KEYS.ft_wrench, lambda key, payload: self.ft.append(int(payload[7:payload.index(b",", 7)])))

    def _on(self, key: str, payload: bytes) -> None:
        self.seen.append(int(payload[7:payload.index(b",", 7)]))  # {"seq":N,...
        self.arrived.set()

    @property
    def last(self) -> int:
        return self.seen[-1] if self.seen else -1


def _recorder(stack: Stack, name: str, *args: str) -> subprocess.Popen:
    log = open(stack.tmp / f"{name}.log", "wb")  # noqa: SIM115 - kept open for the process's life
    stack._logs.append(log)
    return subprocess.Popen([sys.executable, "-m", "services.recorder", "--config", str(stack.config_path), *args],
                            cwd=ROOT, env=stack.env, stdout=log, stderr=subprocess.STDOUT)


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live")
    (tmp / "script.toml").write_text(SCRIPT)
    stack = Stack(tmp, {"gateway": {"lockstep_participants": PARTICIPANTS}, "recorder": {"chunk_flush_s": 0.25}})
    bus = None
    killed = None
    out = {"tmp": tmp, "stack": stack}
    try:
        stack.start("router")
        bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
        for service in ("controller", "trajectory", "ft_estimator"):
            stack.start(service)
        stack.start("scenario", "--script", str(tmp / "script.toml"))
        stack.start("recorder", "--out", str(tmp / "a"), "--session-id", "live")
        killed = _recorder(stack, "recorder_b", "--out", str(tmp / "b"), "--session-id", "killed")
        _wait(lambda: {"controller", "trajectory", "ft_estimator", "scenario", "recorder"}
              <= {k.rsplit("/", 1)[-1] for k in bus.alive(KEYS.alive_all)}, 60, "the services")
        time.sleep(1.0)  # let every subscription reach every peer before the clock starts
        seqs = Seqs(bus)
        t0 = time.monotonic()
        stack.start("gateway")
        _wait(lambda: seqs.last >= KILL_AT, 300, f"step {KILL_AT}")
        killed.send_signal(signal.SIGKILL)
        killed.wait(10)
        _wait(lambda: seqs.last >= STEPS, 480, f"step {STEPS}")
        out["wall_s"] = time.monotonic() - t0
        stack.kill("gateway", signal.SIGINT)
        time.sleep(1.0)  # the last answers reach the recorder
        stack.kill("recorder", signal.SIGTERM)
        out["recorder_rc"] = stack.procs["recorder"].returncode
        out["seen"] = list(seqs.seen)
        out["seen_ft"] = list(seqs.ft)
        out["a"] = sorted((tmp / "a").glob("*.mcap"))
        out["b"] = sorted((tmp / "b").glob("*.mcap"))
        out["scenario_log"] = stack.log("scenario")
        yield out
    finally:
        if bus is not None:
            bus.close()
        if killed is not None and killed.poll() is None:
            killed.kill()
            killed.wait(5)
        stack.stop()


def _messages(path: Path) -> list[tuple[str, str, int, bytes]]:
    with path.open("rb") as f:
        return [(c.topic, c.metadata.get("via", ""), m.log_time, m.data)
                for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


def _streams(messages) -> dict[tuple[str, str], list[int]]:
    out: dict[tuple[str, str], list[int]] = {}
    for topic, via, _, data in messages:
        if via != "put":
            continue
        header = json.loads(data)
        key = topic.removeprefix("lab/iiwa/")
        if key in STREAM_KEYS:
            out.setdefault((key, header["source"]), []).append(header["seq"])
    return out


def test_the_file_holds_every_message_of_every_key_with_valid_schemas_and_metadata(live):
    assert live["recorder_rc"] == 0 and len(live["a"]) == 1
    path = live["a"][0]
    messages = _messages(path)
    streams = _streams(messages)
    expected_sources = {("robot/state", "gateway"), ("robot/command", "controller"), ("controller/status", "controller"),
                        ("sim/truth", "gateway"), ("ft/wrench", "ft_estimator")} | {("clock/ack", p) for p in PARTICIPANTS}
    assert set(streams) == expected_sources
    missing_ft: list[int] = []
    for (key, source), seqs in streams.items():
        unique = sorted(set(seqs))
        missing = sorted(set(range(unique[0], unique[-1] + 1)) - set(unique))
        if key == "ft/wrench":
            # The one key published as droppable telemetry (congestion control DROP, see the module docstring):
            # zenoh may drop a sample before it reaches the recorder; the recorder must then say so, exactly.
            missing_ft = missing
            assert len(missing) <= STEPS // 200, (len(missing), missing[:20])
        else:
            assert not missing, (key, source, missing[:20])  # continuous: zero gaps
        assert unique[0] <= 1 and unique[-1] >= STEPS - 1, (key, source, unique[0], unique[-1])
        assert len(seqs) - len(unique) <= 3  # at most a few lockstep re-sends at start-up
    states = streams[("robot/state", "gateway")]
    assert set(live["seen"]) <= set(states)  # every state a plain client saw is in the file
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert summary.statistics.message_count == len(messages)
    keys = json.loads(meta["recorder_summary"]["keys"])
    assert all(keys[k]["gaps"] == 0 and keys[k]["missing"] == 0 for k in STREAM_KEYS if k != "ft/wrench")
    assert keys["ft/wrench"]["missing"] == len(missing_ft)
    assert meta["recorder_summary"]["session_missing"] == str(len(missing_ft))
    assert meta["recorder_summary"]["finished_by"] == "signal"
    config = json.loads(meta["session"]["config"])
    assert config["gateway"]["lockstep_participants"] == PARTICIPANTS and "recorder" not in PARTICIPANTS
    assert meta["session"]["mode"] == "lockstep" and meta["session"]["session_id"] == "live"
    assert json.loads(meta["session"]["versions"])["eclipse-zenoh"] and meta["session"]["revision"]
    # Schemas: valid JSON Schema, and every 50th message of each channel (every one of the sparse ones) validates.
    validators = {}
    for channel in summary.channels.values():
        schema = json.loads(summary.schemas[channel.schema_id].data)
        jsonschema.Draft202012Validator.check_schema(schema)
        validators[(channel.topic, channel.metadata.get("via", ""))] = jsonschema.Draft202012Validator(schema)
    counts: dict = {}
    for topic, via, _, data in messages:
        n = counts[(topic, via)] = counts.get((topic, via), 0) + 1
        if n % 50 == 1:
            validators[(topic, via)].validate(json.loads(data))
    # The inputs confirmed by gets are there, through the recorder's query tap.
    inputs = sorted((t.removeprefix("lab/iiwa/"), json.loads(d)["seq"]) for t, v, _, d in messages if v == "query"
                    and json.loads(d)["source"] == "scenario")
    assert inputs == [("controller/config", 1000), ("controller/config", 24000), ("controller/wrench", 16000),
                      ("trajectory/goal", 3000)]


def test_an_independent_mcap_reader_agrees_on_keys_and_counts(live):
    if shutil.which("node") is None:
        pytest.skip("node is not installed")
    if not (ROOT / "tests/js/node_modules/@mcap/core").is_dir():
        pytest.skip("the TypeScript reader is not installed: npm ci --prefix tests/js")
    path = live["a"][0]
    proc = subprocess.run(["node", str(ROOT / "tests/js/mcap_summary.mjs"), str(path)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    js = json.loads(proc.stdout)
    python: dict[str, dict] = {}
    with path.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():  # log-time order, as the indexed JS reader
            entry = python.setdefault(channel.topic, {"count": 0, "schema": schema.name, "first_seq": None})
            entry["count"] += 1
            seq = json.loads(message.data).get("seq")
            if seq is not None:
                entry["first_seq"] = seq if entry["first_seq"] is None else entry["first_seq"]
                entry["last_seq"] = seq
        chunks = len(reader.get_summary().chunk_indexes)
        metadata = [m.name for m in reader.iter_metadata()]
    assert sorted(js["topics"]) == sorted(python)
    for topic, entry in python.items():
        assert js["topics"][topic]["count"] == entry["count"] == js["stream"]["counts"][topic], topic
        assert js["topics"][topic]["schema"] == entry["schema"]
        assert js["topics"][topic]["first_seq"] == entry["first_seq"]
        assert js["topics"][topic]["last_seq"] == entry.get("last_seq")
    assert js["chunks"] == chunks > 10 and js["metadata"] == metadata == ["session", "recorder_summary"]
    assert js["stream"]["footer"] and js["statistics_messages"] == sum(e["count"] for e in python.values())


def test_sigterm_leaves_a_complete_indexed_file(live):
    path = live["a"][0]
    size, complete = check_mcap(path)
    assert complete
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    indexed = sum(len(ci.message_index_offsets) > 0 for ci in summary.chunk_indexes)
    assert indexed == len(summary.chunk_indexes) == summary.statistics.chunk_count
    assert summary.chunk_indexes[-1].chunk_start_offset + summary.chunk_indexes[-1].chunk_length < size


def _complete_chunks(data: bytes) -> list[bytes]:
    """Payloads of the messages in every chunk wholly inside ``data``: an MCAP walk of our own, sharing nothing
    with the recover command (record = opcode u8, length u64, body; chunk body per the MCAP spec)."""
    payloads = []
    pos = 8
    while pos + 9 <= len(data):
        opcode, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        body = pos + 9
        if body + length > len(data):
            break
        if opcode == 0x06:
            p = body + 8 + 8 + 8 + 4
            n = struct.unpack_from("<I", data, p)[0]
            compression = data[p + 4: p + 4 + n].decode()
            p += 4 + n
            size = struct.unpack_from("<Q", data, p)[0]
            records = data[p + 8: p + 8 + size]
            if compression == "zstd":
                records = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(records)).read()
            q = 0
            while q < len(records):
                op, ln = records[q], struct.unpack_from("<Q", records, q + 1)[0]
                if op == 0x05:
                    payloads.append(records[q + 9 + 22: q + 9 + ln])
                q += 9 + ln
        pos = body + length
    return payloads


def test_after_sigkill_recover_restores_every_chunk_that_was_fully_written(live, capsys):
    (path,) = live["b"]
    assert not check_mcap(path)[1]  # no footer: the writer was killed
    expected = _complete_chunks(path.read_bytes())
    assert cli.main(["info", str(path)]) == 1
    assert "impctl recover" in capsys.readouterr().err
    out = path.with_name("recovered.mcap")
    assert cli.main(["--json", "recover", str(path), "-o", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["messages"] == len(expected) and result["chunks_damaged"] == 0
    with open_recording(out) as rec:
        got = [m.data for _, m in rec.messages()]
    assert got == expected
    streams = _streams(_messages(out))
    states = sorted(set(streams[("robot/state", "gateway")]))
    assert states == list(range(states[0], states[-1] + 1)) and states[0] <= 1
    # Killed at step >= KILL_AT with a chunk closed every 0.25 s: little is lost.
    assert states[-1] >= KILL_AT - 1000


def test_replay_arrives_once_in_order_on_the_remapped_keys_and_its_recording_diffs_clean(live, capsys):
    stack: Stack = live["stack"]
    original = live["a"][0]
    tmp = live["tmp"]
    bus = ZenohBus(BusConfig(endpoint=stack.endpoint), mode="client")
    got: list[tuple[str, bytes]] = []
    bus.subscribe("replay/**", lambda key, payload: got.append((key, payload)))
    recorder = _recorder(stack, "recorder_c", "--out", str(tmp / "c"), "--session-id", "replayed",
                         "--key", "replay/lab/iiwa/**", "--prefix", "replay/lab/iiwa")
    try:
        _wait(lambda: "recorder" in {k.rsplit("/", 1)[-1] for k in bus.alive(KEYS.alive_all)}, 30, "the recorder")
        time.sleep(1.0)
        with open_recording(original) as rec:
            expected = [(f"replay/{c.topic}", m.data) for c, m in rec.messages() if not c.derived]
        proc = subprocess.run([sys.executable, "-m", "services.impctl", "--endpoint", stack.endpoint, "--json", "replay",
                               str(original), "--rate", "0", "--prefix", "replay", "--no-progress"], cwd=ROOT, env=stack.env,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        result = json.loads(proc.stdout)
        _wait(lambda: len(got) >= len(expected), 60, "the replayed messages")
        time.sleep(1.0)
        recorder.send_signal(signal.SIGTERM)
        assert recorder.wait(30) == 0
    finally:
        bus.close()
        if recorder.poll() is None:
            recorder.kill()
    assert result["sent"] == len(expected)
    assert got == expected  # every message once, in the recorded order, on the prefixed keys
    (replayed,) = sorted((tmp / "c").glob("*.mcap"))
    report = tmp / "replay_diff.json"
    assert cli.main(["diff", str(original), str(replayed), "--report", str(report)]) == 0
    data = json.loads(report.read_text())
    assert data["b"]["prefix"] == "replay/lab/iiwa" and data["keys_only_in_a"] == data["keys_only_in_b"] == []
    assert data["totals"]["matched"] > 200_000 and data["totals"]["unmatched_a"] == 0
    live["replay_speed"] = result["speed_x_realtime"]


def test_rerunning_the_controller_reproduces_the_recorded_commands_bit_for_bit(live, capsys):
    original = live["a"][0]
    out = live["tmp"] / "rerun.mcap"
    assert cli.main(["--json", "rerun", str(original), "--service", "controller", "-o", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["outputs_new"] == result["outputs_recorded"]
    report = live["tmp"] / "rerun.json"
    assert cli.main(["diff", str(original), str(out), "--report", str(report)]) == 0
    data = json.loads(report.read_text())
    command = data["keys"]["robot/command"]
    assert command["matched"] >= STEPS and command["identical_pairs"] == command["matched"] and not command["fields"]
    assert data["keys"]["controller/status"]["fields_ignored"] == 1  # tick_compute_us: wall time, not compared
