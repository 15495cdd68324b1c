"""Bad input to every recording command: a clear one-line error and a non-zero exit, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import msgspec
import pytest
from mcap.writer import Writer

from common.config import StackConfig
from services.composed import record_composed_session
from services.impctl import cli
from services.playback.source import open_recording
from services.recorder.schemas import message_schema

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("bad")
    config = msgspec.convert({"recorder": {"chunk_size_bytes": 32 * 1024}}, StackConfig)
    (good,) = record_composed_session(config, 300, out, session_id="good")
    data = good.read_bytes()
    truncated = out / "truncated.mcap"
    truncated.write_bytes(data[: len(data) * 2 // 3])
    not_mcap = out / "notes.mcap"
    not_mcap.write_text("these are my notes, not a recording\n")
    empty = out / "empty.mcap"
    empty.write_bytes(b"")
    # The same session, but its robot/state channel claims another schema (and another file has no states).
    mismatched = out / "mismatched.mcap"
    no_state = out / "no_state.mcap"
    from common.messages import JointTorqueCommand

    with open_recording(good) as rec, mismatched.open("wb") as f1, no_state.open("wb") as f2:
        writers = [Writer(f1), Writer(f2)]
        ids: list[dict] = [{}, {}]
        for w in writers:
            w.start()
            w.add_metadata("session", rec.session)
        for channel, message in rec.messages():
            for n, w in enumerate(writers):
                if n == 1 and channel.relative_key == "robot/state":
                    continue
                if channel.id not in ids[n]:
                    name, data_ = channel.schema_name, channel.schema_data
                    if n == 0 and channel.relative_key == "robot/state":
                        name, data_ = "JointTorqueCommand", message_schema(JointTorqueCommand)
                    sid = w.register_schema(name, "jsonschema", data_) if name else 0
                    ids[n][channel.id] = w.register_channel(channel.topic, "json", sid, channel.metadata)
                w.add_message(ids[n][channel.id], message.log_time, message.data, message.publish_time)
        for w in writers:
            w.finish()
    return {"good": good, "truncated": truncated, "not_mcap": not_mcap, "empty": empty, "mismatched": mismatched,
            "no_state": no_state, "missing": out / "nowhere.mcap", "out": out}


def _run(capsys, *argv: str) -> tuple[int, str]:
    code = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    return code, err


CASES = [
    ("truncated", "truncated, it has no footer"),
    ("not_mcap", "not an MCAP file"),
    ("empty", "not an MCAP file"),
    ("missing", "no such file"),
]


@pytest.mark.parametrize("name, reason", CASES)
def test_unreadable_files_are_refused_by_every_command(files, capsys, tmp_path, name, reason):
    path = files[name]
    for argv, expected_code in (
        (["info", path], 1),
        (["replay", path, "--rate", "0"], 1),
        (["rerun", path, "--service", "controller", "-o", tmp_path / "o.mcap"], 1),
        (["diff", path, files["good"]], 2),
        (["diff", files["good"], path], 2),
    ):
        code, err = _run(capsys, *argv)
        assert code == expected_code, argv
        assert err.count("\n") == 1 and err.startswith("impctl: ") and reason in err, err
    if name == "truncated":
        assert "impctl recover" in err


def test_recover_refuses_what_is_not_mcap_and_a_file_without_any_chunk(files, capsys):
    code, err = _run(capsys, "recover", files["not_mcap"])
    assert code == 1 and "not an MCAP file" in err
    head = files["out"] / "head.mcap"
    head.write_bytes(files["good"].read_bytes()[:200])
    code, err = _run(capsys, "recover", head)
    assert code == 1 and "nothing to recover" in err and err.count("\n") == 1


def test_a_schema_that_does_not_match_is_named(files, capsys, tmp_path):
    code, err = _run(capsys, "rerun", files["mismatched"], "--service", "controller", "-o", tmp_path / "o.mcap")
    assert code == 1 and "has schema 'JointTorqueCommand', but robot/state carries RobotState" in err
    code, err = _run(capsys, "diff", files["good"], files["mismatched"])
    assert code == 2 and "key robot/state has schema RobotState" in err and "do not match" in err
    assert not (tmp_path / "o.mcap").exists()


def test_a_missing_key_is_named(files, capsys, tmp_path):
    code, err = _run(capsys, "rerun", files["no_state"], "--service", "controller", "-o", tmp_path / "o.mcap")
    assert code == 1 and "has no robot/state: the controller re-run needs it" in err
    code, err = _run(capsys, "diff", files["good"], files["good"], "--keys", "robot/stat")
    assert code == 2 and "no key matches --keys robot/stat" in err
    code, err = _run(capsys, "replay", files["good"], "--keys", "lab/iiwa/nothing/**")
    assert code == 1 and "no key matches the selection" in err
    code, err = _run(capsys, "replay", files["good"], "--start", "100")
    assert code == 1 and "no message in the time window" in err


@pytest.mark.parametrize("argv, reason", [
    (["--tol", "*.tau_nm[*]"], "expected PATTERN=ABS[,REL]"),
    (["--tol", "*=abc"], "is not a number"),
    (["--tol", "*=-1"], "must be a finite number >= 0"),
    (["--tol", "*=abs:1,speed:2"], "'speed' is neither abs nor rel"),
    (["--tolerances", "/nonexistent/tol.toml"], "cannot read the tolerance file"),
])
def test_bad_tolerances_are_usage_errors_of_the_diff(files, capsys, argv, reason):
    code, err = _run(capsys, "diff", files["good"], files["good"], *argv)
    assert code == 2 and reason in err and err.count("\n") == 1


def test_bad_replay_and_rerun_options(files, capsys, tmp_path):
    code, err = _run(capsys, "replay", files["good"], "--remap", "lab/iiwa")
    assert code == 1 and "expected FROM=TO" in err
    code, err = _run(capsys, "replay", files["good"], "--prefix", "a/*/b")
    assert code == 1 and "is not a valid key" in err
    code, err = _run(capsys, "rerun", files["good"], "--service", "controller", "-o", tmp_path / "o.mcap",
                     "--set", "controller.stiffness_translational_n_m=[1,2]")
    assert code == 1 and "not valid" in err and "stiffness_translational_n_m" in err
    code, err = _run(capsys, "rerun", files["good"], "--service", "controller", "-o", files["good"])
    assert code == 1 and "exists already" in err


def test_no_traceback_reaches_the_terminal(files):
    """The same refusal from a real process: one line on stderr, exit 1."""
    proc = subprocess.run([sys.executable, "-m", "services.impctl", "info", str(files["not_mcap"])], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1 and "not an MCAP file" in proc.stderr
