"""The recorder's core: messages in, MCAP files out. No bus, no threads, no clock of its own.

File layout (one file per session part):
- one channel per key and way of arrival (``via`` = ``put`` for samples, ``query`` for the payload of a
  confirming get), topic = the full key; message encoding ``json``, schema encoding ``jsonschema`` generated
  from the key's msgspec type (keys the stack does not know get a schema-less JSON channel);
- log time = arrival (wall clock, ns since the Unix epoch), publish time = the message's ``stamp_ns``
  (robot clock), MCAP sequence = a per-channel arrival counter;
- zstd chunks, closed by size and at least every ``chunk_flush_s``, written straight to the OS, so a
  killed recorder leaves every chunk it had closed readable by ``impctl recover``;
- a ``session`` metadata record at the start (config, mode, model, versions, revision) and a
  ``recorder_summary`` metadata record at the end (per-key counts and sequence gaps);
- derived Foxglove channels (frame transforms, arm scene) marked ``derived`` in their channel metadata.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
from mcap.writer import CompressionType, Writer

from common.config import StackConfig
from services.recorder.foxglove import ARM_INPUTS, LOG_TOPIC, SCENE_TOPIC, TRANSFORMS_TOPIC, WRENCH_TOPIC, ArmScene
from services.recorder.keys import canonical_key, message_type, relative_key
from services.recorder.mcap_fast import fast_messages
from services.recorder.metadata import SESSION_METADATA, SUMMARY_METADATA, session_metadata
from services.recorder.naming import check_session_id, last_part, new_session_id, recording_path
from services.recorder.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING, foxglove_schema, message_schema
from services.recorder.stats import SessionStats, read_header

_log = logging.getLogger(__name__)

PROFILE = ""
LIBRARY = "impedance-stack recorder"


class _DirectFile:
    """Writes go straight to the OS, without a user-space buffer: what was written survives a SIGKILL."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._position = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]
        self._position += len(data)
        return len(data)

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        pass  # nothing is buffered here

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class RecordingFile:
    """One MCAP file being written."""

    def __init__(self, path: Path, metadata: dict[str, str], *, chunk_size: int, compression: str) -> None:
        self.path = path
        self._file = _DirectFile(path)
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=CompressionType.ZSTD if compression == "zstd" else CompressionType.NONE)
        self.slow_path = fast_messages(self._writer)
        """Why the library's own message path is used (None: the fast builder, same bytes)."""
        if self.slow_path is not None:
            _log.warning("recording with mcap's own message path (slower, same bytes): %s", self.slow_path)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._writer.add_metadata(SESSION_METADATA, metadata)
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._sequence: dict[int, int] = {}
        self.messages = 0
        self.stats: SessionStats | None = None

    @property
    def bytes_written(self) -> int:
        return self._file.tell()

    def _schema_id(self, name: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name=name, encoding=SCHEMA_ENCODING, data=data)
        return self._schemas[name]

    def channel(self, topic: str, via: str, relative: str) -> int:
        channel_id = self._channels.get((topic, via))
        if channel_id is None:
            message_type_ = message_type(relative)
            schema_id = 0 if message_type_ is None else self._schema_id(message_type_.__name__, message_schema(message_type_))
            metadata = {"key": relative, "via": via, "type": "" if message_type_ is None else message_type_.__name__}
            channel_id = self._writer.register_channel(topic=topic, message_encoding=MESSAGE_ENCODING,
                                                       schema_id=schema_id, metadata=metadata)
            self._channels[(topic, via)] = channel_id
        return channel_id

    def derived_channel(self, topic: str, schema_name: str) -> int:
        channel_id = self._channels.get((topic, "derived"))
        if channel_id is None:
            schema_id = self._schema_id(schema_name, foxglove_schema(schema_name))
            channel_id = self._writer.register_channel(topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=schema_id,
                                                       metadata={"derived": "foxglove", "type": schema_name})
            self._channels[(topic, "derived")] = channel_id
        return channel_id

    def add(self, channel_id: int, log_time_ns: int, publish_time_ns: int, payload: bytes) -> None:
        sequence = (self._sequence.get(channel_id, 0) + 1) & 0xFFFFFFFF
        self._sequence[channel_id] = sequence
        self._writer.add_message(channel_id=channel_id, log_time=log_time_ns, data=payload,
                                 publish_time=publish_time_ns, sequence=sequence)
        self.messages += 1

    def flush(self) -> None:
        self._writer.flush()

    def finish(self, summary: dict[str, str]) -> None:
        try:
            self._writer.add_metadata(SUMMARY_METADATA, summary)
            self._writer.finish()
        finally:
            self._file.close()


@dataclass(frozen=True)
class Handled:
    """What one incoming message did: the gap it revealed (steps missing before it) and its key."""

    relative_key: str
    missing: int


@dataclass(frozen=True)
class _Route:
    """What a (key, way of arrival) maps to, worked out once: the per-message path only looks it up."""

    relative: str
    canonical: str
    stats_key: str
    arm_input: bool
    nothing_missing: Handled


class SessionRecorder:
    """Writes one session into one or more MCAP files (split by size or duration, or on request)."""

    def __init__(self, config: StackConfig, *, directory: str | Path | None = None, session_id: str | None = None,
                 config_file: str | None = None, key_exprs: list[str] | None = None, prefix: str | None = None) -> None:
        self.config = config
        self.params = config.recorder
        self.prefix = prefix.strip("/") if prefix else f"{config.ns}/{config.robot}"
        """Recorded keys are stored relative to this (``<ns>/<robot>``, or another root such as a replay's prefix)."""
        self.key_exprs = key_exprs if key_exprs is not None else [e.replace("{prefix}", self.prefix)
                                                                   for e in self.params.key_exprs]
        self.directory = Path(directory if directory is not None else self.params.directory)
        self.session_id = check_session_id(session_id) if session_id else new_session_id(config.robot)
        self.config_file = config_file
        self.session_stats = SessionStats(self.params.stream_keys)
        self.paths: list[Path] = []
        self.file: RecordingFile | None = None
        self.session_started_ns: int | None = None
        self.part = -1
        if session_id and (earlier := last_part(self.directory, self.session_id)) is not None:
            # Restarted (after a crash, by a restart policy): the session goes on in its next part.
            self.session_started_ns, self.part = earlier
        self._file_started_ns = 0
        self._last_flush_ns = 0
        self._arm: ArmScene | None = None
        self._arm_failed: str | None = None
        self.max_backlog = 0
        self._routes: dict[tuple[str, str], _Route] = {}
        self._split_bytes = self.params.split_size_mb * 1e6 if self.params.split_size_mb > 0 else 0.0

    # -- files ----------------------------------------------------------------------------------

    @property
    def recording(self) -> bool:
        return self.file is not None

    def open(self, now_ns: int) -> Path:
        """Start a new file (the next part of the session); a file already open is finished first."""
        if self.file is not None:
            self.close(now_ns, "split")
        if self.session_started_ns is None:
            self.session_started_ns = now_ns
        self.part += 1
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            path = recording_path(self.directory, self.session_started_ns, self.session_id, self.part)
            metadata = session_metadata(self.config, session_id=self.session_id, part=self.part, prefix=self.prefix,
                                        key_exprs=self.key_exprs, started_ns=now_ns, config_file=self.config_file)
            self.file = RecordingFile(path, metadata, chunk_size=self.params.chunk_size_bytes,
                                      compression=self.params.compression)
        except FileExistsError:
            raise ValueError(f"recording file {path} exists already; choose another session id") from None
        except OSError as exc:
            raise ValueError(f"cannot write a recording in {self.directory}: {exc.strerror or exc}") from None
        self.file.stats = SessionStats(self.params.stream_keys)
        if self._arm is not None:
            self._arm.new_file()
        self.paths.append(path)
        self._file_started_ns = self._last_flush_ns = now_ns
        return path

    def close(self, now_ns: int, reason: str) -> Path | None:
        """Finish the current file with its summary; returns its path (None when none was open)."""
        file, self.file = self.file, None
        if file is None:
            return None
        stats = file.stats
        summary = {
            "messages": str(file.messages),
            "keys": msgspec.json.encode(stats.as_dict()).decode(),
            "gaps": str(stats.gaps),
            "missing": str(stats.missing),
            "session_messages": str(self.session_stats.messages),
            "session_gaps": str(self.session_stats.gaps),
            "session_missing": str(self.session_stats.missing),
            "max_backlog": str(self.max_backlog),
            "finished_by": reason,
            "finished_unix_ns": str(now_ns),
            "duration_wall_s": f"{(now_ns - self._file_started_ns) * 1e-9:.3f}",
            "foxglove": self._arm_failed or ("on" if self.params.transforms_rate_hz > 0 else "off"),
        }
        file.finish(summary)
        return file.path

    # -- messages -------------------------------------------------------------------------------

    def _arm_scene(self) -> ArmScene | None:
        if self._arm is None and self._arm_failed is None and self.params.transforms_rate_hz > 0:
            try:
                self._arm = ArmScene(self.config.tool, self.config.gateway.control_rate_hz, self.params.transforms_rate_hz,
                                     self.config.gateway.scene)
            except Exception as exc:  # a model that does not build must not stop the recording; say why in the summary
                self._arm_failed = f"off: {exc}"
        return self._arm

    def _route(self, key: str, via: str) -> _Route:
        route = self._routes.get((key, via))
        if route is None:
            relative = relative_key(key, self.prefix)
            canonical = canonical_key(relative) or relative
            route = self._routes[(key, via)] = _Route(
                relative, canonical, relative if via == "put" else f"{relative}?{via}",
                canonical in ARM_INPUTS and via == "put", Handled(relative, 0))
        return route

    def handle(self, log_time_ns: int, key: str, payload: bytes, via: str = "put") -> Handled:
        """Record one message that arrived at ``log_time_ns``; returns the gap it revealed."""
        file = self.file
        route = self._route(key, via)
        if file is None:
            return route.nothing_missing
        header = read_header(payload)
        missing = self.session_stats.add(route.stats_key, header) if via == "put" else 0
        file.stats.add(route.stats_key, header)
        file.add(file.channel(key, via, route.relative), log_time_ns, 0 if header is None else header.stamp_ns, payload)
        if route.arm_input and header is not None:
            arm = self._arm_scene()
            if arm is not None and arm.wants(header.seq, route.canonical):
                self._write_arm(arm, key, route.relative, route.canonical, payload, log_time_ns, header.stamp_ns)
        if self._split_bytes and file.bytes_written >= self._split_bytes:
            self.open(log_time_ns)
        return Handled(route.relative, missing) if missing else route.nothing_missing

    def _write_arm(self, arm: ArmScene, key: str, relative: str, canonical: str, payload: bytes, log_time_ns: int,
                   stamp_ns: int) -> None:
        derived = arm.on_input(canonical, payload, log_time_ns)
        if not derived:
            return
        root = key[: len(key) - len(canonical_key(relative) or relative)].rstrip("/")
        for topic, schema_name, body in derived:
            full = f"{root}/{topic}" if root else topic
            self.file.add(self.file.derived_channel(full, schema_name), log_time_ns, stamp_ns, body)

    def tick(self, now_ns: int) -> Path | None:
        """Time-driven work: close a chunk every ``chunk_flush_s``; split by duration. Returns a new file's path."""
        if self.file is None:
            return None
        if self.params.split_duration_s > 0 and now_ns - self._file_started_ns >= self.params.split_duration_s * 1e9:
            return self.open(now_ns)
        if now_ns - self._last_flush_ns >= self.params.chunk_flush_s * 1e9:
            self.file.flush()
            self._last_flush_ns = now_ns
        return None

    def status(self) -> dict[str, Any]:
        file = self.file
        return {
            "recording": file is not None,
            "path": str(file.path) if file else None,
            "session_id": self.session_id,
            "part": self.part,
            "paths": [str(p) for p in self.paths],
            "messages": file.messages if file else 0,
            "bytes": file.bytes_written if file else 0,
            "session_messages": self.session_stats.messages,
            "session_gaps": self.session_stats.gaps,
            "session_missing": self.session_stats.missing,
            "key_exprs": self.key_exprs,
        }


# Re-exported for the topic names of the derived channels.
DERIVED_TOPICS = (TRANSFORMS_TOPIC, SCENE_TOPIC, WRENCH_TOPIC, LOG_TOPIC)
