"""A recording read back as arrays: every experiment's metrics and plots are computed from this alone.

Times are robot time (``stamp_ns`` of the gateway's state), so a lockstep run, a realtime run and a recording
made on the robot through FRI read the same way. Inputs (configs, goals, perturbations, wrenches) come from
the recorded puts and confirmed queries, with the step they were stamped for.

A session recorded through the real processes on a running clock (realtime, or the robot through FRI) holds more
than the session: the stack ran before the scenario started and after it ended. The recording says where the
session lies: the scenario's ``scenario_origin`` event (its script's step 0) and the session recorder's
``session_end`` event. Only the steps between them are read, and robot time counts from the origin, so every
experiment's analysis reads such a recording as it reads a lockstep one. Through fri-mock, ``sim/truth`` is
stamped with the emulator's own step; it is moved onto the gateway's by the robot counter each state carries.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from common.config import StackConfig
from common.messages import ControllerStatus, Event, FtWrench, RobotState, SimTruth, TrajectoryStatus
from services.playback.source import RecordingError, open_recording

ORIGIN_EVENT = "scenario_origin"  # services.scenario.node: where the script's step 0 lies
END_EVENT = "session_end"  # services.experiments.processes: the step the session ended at

INPUT_KEYS = ("controller/config", "controller/reference", "controller/wrench", "sim/perturb", "trajectory/goal",
              "trajectory/cancel", "trajectory/overlay")


@dataclass
class Input:
    seq: int
    key: str
    payload: dict[str, Any]


@dataclass
class SessionData:
    """One recording, as arrays indexed by the gateway's step (rows of each key in seq order)."""

    path: Path
    session_id: str
    config: StackConfig
    period_s: float
    state: dict[str, np.ndarray] = field(default_factory=dict)
    status: dict[str, np.ndarray] = field(default_factory=dict)
    ft: dict[str, np.ndarray] = field(default_factory=dict)
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    trajectory: list[TrajectoryStatus] = field(default_factory=list)
    inputs: list[Input] = field(default_factory=list)
    commands: list[bytes] = field(default_factory=list)
    """Raw ``robot/command`` payloads in file order (the repeatability digest)."""
    origin_seq: int = 0
    """The step the session began at (0 for a lockstep session; see the module's doc)."""
    origin_stamp_ns: int = 0
    """Robot time of the first state of the session."""
    end_seq: int | None = None

    @property
    def experiment(self) -> str:
        return self.session_id.split("--")[0]

    @property
    def label(self) -> str:
        return self.session_id.split("--")[1] if "--" in self.session_id else ""

    def t(self, seq: np.ndarray) -> np.ndarray:
        """Robot time [s] of steps ``seq``, from the session's start."""
        return (np.asarray(seq, dtype=float) - self.origin_seq) * self.period_s

    def inputs_on(self, key: str, source: str | None = None) -> list[Input]:
        """Inputs on ``key`` in step order (only those from ``source`` when given, e.g. ``scenario``)."""
        return [i for i in self.inputs if i.key == key and (source is None or i.payload.get("source") == source)]


class _Header(msgspec.Struct):
    seq: int = 0


def _session_window(events: list[Event]) -> tuple[int, int | None]:
    origin = next((e.seq for e in events if e.code == ORIGIN_EVENT), 0)
    end = next((e.seq for e in events if e.code == END_EVENT and e.seq >= origin), None)
    return origin, end


def _truth_onto_gateway(truth: list[SimTruth], states: list[RobotState]) -> list[SimTruth]:
    """fri-mock's truth keyed by the gateway's step: its seq is the robot counter, which each FRI state carries."""
    offsets = [s.fri.robot_sequence_counter - s.seq for s in states if s.fri is not None]
    if not offsets or not truth:
        return truth
    offset = int(np.median(offsets))
    return [msgspec.structs.replace(t, seq=t.seq - offset) for t in truth if t.seq >= offset]


def _rows(items: list, fields: dict[str, Any]) -> dict[str, np.ndarray]:
    """Items sorted and de-duplicated by seq (the newest per seq wins, as a realtime gateway applies it)."""
    by_seq: dict[int, Any] = {}
    for item in items:
        by_seq[item.seq] = item
    ordered = [by_seq[k] for k in sorted(by_seq)]
    out = {"seq": np.array([m.seq for m in ordered], dtype=np.int64)}
    for name, get in fields.items():
        out[name] = np.array([get(m) for m in ordered], dtype=float) if ordered else np.zeros((0,))
    return out


def load_session(path: str | Path) -> SessionData:
    """Read one recording; ``RecordingError`` (one line naming the file) when it cannot be used."""
    path = Path(path)
    decoders = {"robot/state": msgspec.json.Decoder(RobotState), "controller/status": msgspec.json.Decoder(ControllerStatus),
                "ft/wrench": msgspec.json.Decoder(FtWrench), "sim/truth": msgspec.json.Decoder(SimTruth),
                "trajectory/status": msgspec.json.Decoder(TrajectoryStatus)}
    lists: dict[str, list] = {key: [] for key in decoders}
    inputs: list[Input] = []
    commands: list[tuple[int, bytes]] = []
    events: list[Event] = []
    event_decoder, header_decoder = msgspec.json.Decoder(Event), msgspec.json.Decoder(_Header)
    with open_recording(path) as rec:
        session = rec.session
        try:
            config = msgspec.json.decode(session.get("config", "{}").encode(), type=StackConfig)
        except (msgspec.ValidationError, msgspec.DecodeError) as exc:
            raise RecordingError(f"{path}: the session config in its metadata cannot be read: {exc}") from None
        channels = rec.channels
        state_log_ns: dict[int, int] = {}
        for channel_id, log_time, _, data in rec.raw_messages():
            channel = channels[channel_id]
            key = channel.relative_key
            if channel.derived:
                continue
            try:
                if key in decoders and channel.via == "put":
                    lists[key].append(decoders[key].decode(data))
                    if key == "robot/state":
                        state_log_ns.setdefault(lists[key][-1].seq, log_time)
                elif key in INPUT_KEYS:
                    payload = msgspec.json.decode(data)
                    inputs.append(Input(int(payload.get("seq", 0)), key, payload))
                elif key == "robot/command" and channel.via == "put":
                    commands.append((header_decoder.decode(data).seq, bytes(data)))
                elif key == "events" and channel.via == "put":
                    events.append(event_decoder.decode(data))
            except (msgspec.ValidationError, msgspec.DecodeError) as exc:
                raise RecordingError(f"{path}: a {key} message cannot be decoded: {exc}") from None
    if not lists["robot/state"]:
        raise RecordingError(f"{path}: no robot/state messages: not a recording of a robot session")
    lists["sim/truth"] = _truth_onto_gateway(lists["sim/truth"], lists["robot/state"])
    origin, end = _session_window(events)
    last = end if end is not None else float("inf")
    if origin or end is not None:
        for key in lists:
            lists[key] = [m for m in lists[key] if origin <= m.seq <= last]
        inputs = [i for i in inputs if origin <= i.seq <= last]
        if not lists["robot/state"]:
            raise RecordingError(f"{path}: no robot/state between the session's origin (step {origin}) and its end")
    period = lists["robot/state"][0].sample_time_s or 1.0 / config.gateway.control_rate_hz
    data = SessionData(path, session.get("session_id", path.stem), config, period, origin_seq=origin, end_seq=end,
                       origin_stamp_ns=min(m.stamp_ns for m in lists["robot/state"]) if origin else 0)
    data.state = _rows(lists["robot/state"], {
        "stamp_s": lambda m: m.stamp_ns * 1e-9, "q": lambda m: m.q_rad, "dq": lambda m: m.dq_rad_s,
        "tau_commanded": lambda m: m.tau_commanded_nm, "tau_measured": lambda m: m.tau_measured_nm,
        "p": lambda m: m.pose_tool_base.position_m, "quat": lambda m: m.pose_tool_base.quat_wxyz,
        "holding": lambda m: m.holding, "cycles_late": lambda m: m.cycles_late, "cycles_missed": lambda m: m.cycles_missed,
        "reply_latency_us": lambda m: m.fri.reply_latency_us if m.fri is not None else float("nan")})
    data.state["log_time_s"] = np.array([state_log_ns[k] * 1e-9 for k in data.state["seq"].tolist()])
    data.status = _rows(lists["controller/status"], {
        "pose_error": lambda m: m.pose_error, "p_ref": lambda m: m.reference_base.position_m,
        "quat_ref": lambda m: m.reference_base.quat_wxyz, "stiffness": lambda m: m.stiffness_effective,
        "stiffness_nullspace": lambda m: m.stiffness_nullspace_effective,
        "wrench_commanded": lambda m: m.wrench_commanded_base, "tau": lambda m: m.tau_nm,
        "torque_limited": lambda m: m.torque_limited, "compute_us": lambda m: m.tick_compute_us})
    data.ft = _rows(lists["ft/wrench"], {
        "wrench": lambda m: m.wrench_tool_base, "reliable": lambda m: m.reliable,
        "condition": lambda m: m.condition_number, "sigma_min": lambda m: m.sigma_min})
    data.truth = _rows(lists["sim/truth"], {
        "applied": lambda m: m.wrench_applied_tool_base, "contact": lambda m: m.wrench_contact_tool_base,
        "contact_count": lambda m: m.contact_count})
    data.trajectory = sorted(lists["trajectory/status"], key=lambda m: m.seq)
    data.inputs = sorted(inputs, key=lambda i: i.seq)
    data.commands = [body for seq, body in commands if origin <= seq <= last]
    return data


def at_seq(table: dict[str, np.ndarray], seq: np.ndarray) -> np.ndarray:
    """Row indices of ``table`` for the given seqs (the last row at or before each)."""
    return np.clip(np.searchsorted(table["seq"], seq, side="right") - 1, 0, max(0, len(table["seq"]) - 1))
