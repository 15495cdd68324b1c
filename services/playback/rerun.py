"""``impctl rerun``: feed a recording's inputs of one service through its core, offline, into a new recording.

The new file holds every recorded message except that service's own outputs, and beside them the outputs
the core computes now, each written right after the input that produced it with that input's log time.
So ``impctl diff ORIGINAL RERUN`` compares the service's recorded behaviour with its behaviour now
(another revision, or a changed config via ``--set``), on exactly the same inputs.

A service takes part through one small adapter (``services/playback/rerun_<service>.py`` defining
``Adapter``): the keys it reads, which recorded messages are its outputs, and ``feed`` that maps one
recorded input to the messages its node would have published, in the order it would have published them.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import msgspec
from mcap.writer import CompressionType, Writer

from common.config import ConfigError, StackConfig, load_config, set_fields
from services.playback.source import Recording, RecordingError, open_recording, session_config_json
from services.recorder.metadata import SESSION_METADATA, package_versions, project_revision
from services.recorder.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING, message_schema
from services.recorder.stats import read_header

SERVICES = ("controller", "trajectory", "ft_estimator")
RERUN_METADATA = "rerun"


class Adapter(Protocol):
    service: str
    input_keys: frozenset[str]
    """Canonical relative keys fed to the core (``robot/state``, ``controller/config``, ...)."""

    def is_output(self, canonical_key: str, source: str) -> bool:
        """True for a recorded message this service published (left out of the new file)."""

    required_keys: frozenset[str]
    """Keys without which a re-run means nothing (``robot/state``)."""

    def feed(self, canonical_key: str, payload: bytes, via: str) -> list[tuple[str, bytes]]:
        """The node's reaction to one input (``via`` = ``put`` or ``query``): ``(canonical relative key,
        payload)`` in publication order."""

    # Optional: ``prepare(recording)`` before the first ``feed`` (to read where the live service took each
    # input, ``rerun_inputs.InputPlacement``), and ``finish()`` after the last, returning outputs still due.


def load_adapter(service: str, config: StackConfig) -> Adapter:
    if service not in SERVICES:
        raise RecordingError(f"unknown service {service!r}: rerun knows {', '.join(SERVICES)}")
    module_name = f"services.playback.rerun_{service}"
    if importlib.util.find_spec(module_name) is None:
        raise RecordingError(f"rerun for {service} is not available: there is no adapter {module_name} "
                             f"for the {service} core yet")
    module = importlib.import_module(module_name)
    return module.Adapter(config)


def apply_overrides(config_json: str, overrides: list[str]) -> StackConfig:
    """The session config with ``section.field=VALUE`` overrides (VALUE as JSON, else a string), validated."""
    data = json.loads(config_json)
    try:
        set_fields(data, overrides)
    except ConfigError as exc:
        raise RecordingError(str(exc)) from None
    try:
        return msgspec.convert(data, StackConfig)
    except msgspec.ValidationError as exc:
        raise RecordingError(f"config with the overrides is not valid: {exc}") from None


def session_config(recording: Recording, config_path: str | None, overrides: list[str]) -> StackConfig:
    if config_path:
        try:
            base = msgspec.json.encode(load_config(config_path)).decode()
        except ConfigError as exc:
            raise RecordingError(str(exc)) from None
    else:
        base = session_config_json(recording)
        try:
            msgspec.json.decode(base, type=StackConfig)
        except msgspec.ValidationError as exc:
            raise RecordingError(f"{recording.path}: its session config does not load with this version of the stack "
                                 f"({exc}); pass --config FILE") from None
    return apply_overrides(base, overrides)


@dataclass
class RerunResult:
    source: str
    output: str
    service: str
    inputs: int
    outputs_recorded: int
    """The service's messages in the source, left out."""
    outputs_new: int
    copied: int
    overrides: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def default_output(path: Path, service: str) -> Path:
    name = path.name[:-5] if path.name.endswith(".mcap") else path.name
    return path.with_name(f"{name}.rerun-{service}.mcap")


def rerun(path: str | Path, service: str, output: str | Path | None = None, *, overrides: list[str] | None = None,
          config_path: str | None = None, overwrite: bool = False) -> RerunResult:
    path = Path(path)
    overrides = list(overrides or [])
    out = Path(output) if output is not None else default_output(path, service)
    with open_recording(path) as recording:
        if out.exists() and not overwrite:
            raise RecordingError(f"{out}: exists already (use --force to replace it)")
        if out.resolve() == path.resolve():
            raise RecordingError(f"{out}: the output must not be the recording being re-run")
        config = session_config(recording, config_path, overrides)
        adapter = load_adapter(service, config)
        fed_channels = [c for c in recording.channels.values() if not c.derived and c.canonical_key in adapter.input_keys]
        present = {c.canonical_key for c in fed_channels}
        missing = sorted(k for k in adapter.required_keys if k not in present)
        if missing:
            raise RecordingError(f"{path}: has no {', '.join(missing)}: the {service} re-run needs it "
                                 f"(keys in the file: {', '.join(recording.keys()) or 'none'})")
        recording.check_schemas({c.relative_key for c in fed_channels})
        tmp = out.with_name(out.name + ".part")
        try:
            with tmp.open("wb") as stream:
                result = _write(recording, adapter, stream, out, overrides)
            tmp.replace(out)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise RecordingError(f"{out}: cannot write: {exc.strerror or exc}") from None
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    return result


def _write(recording: Recording, adapter: Adapter, stream, out: Path, overrides: list[str]) -> RerunResult:
    writer = Writer(stream, compression=CompressionType.ZSTD)
    writer.start(profile="", library=f"impedance-stack rerun {adapter.service}")
    session = dict(recording.session)
    if session:
        writer.add_metadata(SESSION_METADATA, session)
    schema_ids: dict[tuple[str, bytes], int] = {}
    channel_ids: dict[int, int] = {}
    output_channels: dict[str, int] = {}
    prefix = recording.prefix

    def schema_id(name: str, encoding: str, data: bytes) -> int:
        if not name and not data:
            return 0
        if (name, data) not in schema_ids:
            schema_ids[(name, data)] = writer.register_schema(name=name, encoding=encoding, data=data)
        return schema_ids[(name, data)]

    def copied_channel(channel) -> int:
        if channel.id not in channel_ids:
            channel_ids[channel.id] = writer.register_channel(
                topic=channel.topic, message_encoding=channel.message_encoding,
                schema_id=schema_id(channel.schema_name, channel.schema_encoding, channel.schema_data),
                metadata=dict(channel.metadata))
        return channel_ids[channel.id]

    def output_channel(canonical: str) -> int:
        if canonical not in output_channels:
            from common.registry import KEY_TYPES

            message_type = KEY_TYPES[canonical]
            topic = f"{prefix}/{canonical}" if prefix else canonical
            output_channels[canonical] = writer.register_channel(
                topic=topic, message_encoding=MESSAGE_ENCODING,
                schema_id=schema_id(message_type.__name__, SCHEMA_ENCODING, message_schema(message_type)),
                metadata={"key": canonical, "via": "put", "type": message_type.__name__, "rerun": adapter.service})
        return output_channels[canonical]

    inputs = recorded_outputs = new_outputs = copied = 0
    sequence: dict[int, int] = {}
    if hasattr(adapter, "prepare"):
        adapter.prepare(recording)
    last_log_time = 0

    def add(channel_id: int, log_time: int, publish_time: int, data: bytes) -> None:
        sequence[channel_id] = (sequence.get(channel_id, 0) + 1) & 0xFFFFFFFF
        writer.add_message(channel_id=channel_id, log_time=log_time, data=data, publish_time=publish_time,
                           sequence=sequence[channel_id])

    for channel, message in recording.messages():
        canonical = channel.canonical_key
        if not channel.derived and canonical is not None:
            header = read_header(message.data)
            if adapter.is_output(canonical, header.source if header else ""):
                recorded_outputs += 1
                continue
        add(copied_channel(channel), message.log_time, message.publish_time, message.data)
        copied += 1
        last_log_time = message.log_time
        if channel.derived or canonical not in adapter.input_keys:
            continue
        inputs += 1
        for out_key, payload in adapter.feed(canonical, message.data, channel.via):
            header = read_header(payload)
            add(output_channel(out_key), message.log_time, header.stamp_ns if header else 0, payload)
            new_outputs += 1
    for out_key, payload in adapter.finish() if hasattr(adapter, "finish") else []:
        header = read_header(payload)
        add(output_channel(out_key), last_log_time, header.stamp_ns if header else 0, payload)
        new_outputs += 1
    result = RerunResult(source=str(recording.path), output=str(out), service=adapter.service, inputs=inputs,
                         outputs_recorded=recorded_outputs, outputs_new=new_outputs, copied=copied, overrides=overrides)
    writer.add_metadata(RERUN_METADATA, {
        "service": adapter.service, "source": str(recording.path), "overrides": json.dumps(overrides),
        "inputs": str(inputs), "outputs_recorded": str(recorded_outputs), "outputs_new": str(new_outputs),
        "revision": project_revision(), "versions": json.dumps(package_versions())})
    writer.finish()
    return result
