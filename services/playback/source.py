"""Opening a recording for info, replay, re-run and diff: checked up front, with one-line errors.

``open_recording`` refuses what cannot be read as a finished recording of this stack (no such file, not
MCAP, no footer, a damaged summary) with a ``RecordingError`` that names the file and says what to do.
Messages come in file order, which for the recorder's files is arrival order (log time).
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Chunk, Message, Schema

from services.recorder.keys import canonical_key, message_type, relative_key
from services.recorder.metadata import SESSION_METADATA, SUMMARY_METADATA

MAGIC = b"\x89MCAP0\r\n"
FOOTER_OPCODE = 0x02
MESSAGE_OPCODE = Opcode.MESSAGE
FOOTER_RECORD_SIZE = 1 + 8 + 20  # opcode, length, summary start, summary offset start, crc


class RecordingError(Exception):
    """A recording that cannot be used as asked; the message is one line naming the file and the reason."""


try:  # the errors a damaged file can raise inside the mcap reader
    from zstandard import ZstdError as _ZstdError
except ImportError:  # pragma: no cover - zstandard comes with the project
    _ZstdError = McapError
READ_ERRORS = (McapError, struct.error, EOFError, ValueError, KeyError, _ZstdError, OSError)


@dataclass(frozen=True)
class ChannelInfo:
    """One channel: its topic (the zenoh key), what the stack knows of it, and its schema."""

    id: int
    topic: str
    relative_key: str
    canonical_key: str | None
    via: str
    derived: bool
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    metadata: dict[str, str]

    @property
    def expected_type(self) -> str | None:
        message_type_ = message_type(self.relative_key)
        return None if message_type_ is None else message_type_.__name__


@dataclass
class Recording:
    """An open, checked recording."""

    path: Path
    size: int
    library: str
    channels: dict[int, ChannelInfo]
    metadata: dict[str, dict[str, str]]
    chunk_count: int
    compression: list[str]
    message_count: int
    channel_counts: dict[int, int]
    start_ns: int
    end_ns: int
    prefix: str
    _stream: io.BufferedReader = field(repr=False)
    _reader: SeekingReader = field(repr=False)

    @property
    def session(self) -> dict[str, str]:
        return self.metadata.get(SESSION_METADATA, {})

    @property
    def recorder_summary(self) -> dict[str, str]:
        return self.metadata.get(SUMMARY_METADATA, {})

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) * 1e-9

    def keys(self, *, derived: bool = False) -> list[str]:
        """Relative keys in the file (derived Foxglove channels only when asked)."""
        return sorted({c.relative_key for c in self.channels.values() if c.derived == derived})

    def messages(self, channel_ids: Iterable[int] | None = None) -> Iterator[tuple[ChannelInfo, Message]]:
        """Every message (of the given channels) in file order; a damaged chunk raises ``RecordingError``."""
        wanted = None if channel_ids is None else set(channel_ids)
        topics = None if wanted is None else sorted({self.channels[i].topic for i in wanted})
        channels = self.channels
        try:
            for _, channel, message in self._reader.iter_messages(topics=topics, log_time_order=False):
                if wanted is None or channel.id in wanted:
                    yield channels[channel.id], message
        except READ_ERRORS as exc:
            raise RecordingError(f"{self.path}: a chunk is damaged ({_describe(exc)}); "
                                 "`impctl recover` keeps the intact ones") from None

    def raw_messages(self, channel_ids: Iterable[int] | None = None) -> Iterator[tuple[int, int, int, bytes]]:
        """``(channel id, log time, publish time, data)`` of every message, in file order, fast.

        The mcap library reads the chunk index and each chunk record; the messages inside a chunk's
        decompressed bytes are then split here with one ``struct.unpack_from`` each, about ten times
        faster than building the library's record objects (the tests check both give the same messages).
        Files without a chunk index fall back to ``messages``.
        """
        wanted = None if channel_ids is None else frozenset(channel_ids)
        indexes = sorted(self._reader.get_summary().chunk_indexes if self._reader.get_summary() else [],
                         key=lambda c: c.chunk_start_offset)
        if not indexes:
            for channel, message in self.messages(wanted):
                yield channel.id, message.log_time, message.publish_time, message.data
            return
        unpack = struct.Struct("<HIQQ").unpack_from
        length_of = struct.Struct("<Q").unpack_from
        try:
            for index in indexes:
                if wanted is not None and index.message_index_offsets and not wanted & index.message_index_offsets.keys():
                    continue
                self._stream.seek(index.chunk_start_offset + 9)
                chunk = Chunk.read(ReadDataStream(io.BytesIO(self._stream.read(index.chunk_length - 9))))
                data = _decompress(chunk)
                position, end = 0, len(data)
                while position < end:
                    opcode = data[position]
                    (length,) = length_of(data, position + 1)
                    body = position + 9
                    if opcode == MESSAGE_OPCODE:
                        channel_id, _, log_time, publish_time = unpack(data, body)
                        if wanted is None or channel_id in wanted:
                            yield channel_id, log_time, publish_time, data[body + 22: body + length]
                    position = body + length
        except READ_ERRORS as exc:
            raise RecordingError(f"{self.path}: a chunk is damaged ({_describe(exc)}); "
                                 "`impctl recover` keeps the intact ones") from None

    def check_schemas(self, relative_keys: Iterable[str] | None = None) -> None:
        """Raise ``RecordingError`` when a channel of a known key has another schema or encoding than the stack's."""
        wanted = None if relative_keys is None else set(relative_keys)
        for channel in self.channels.values():
            if channel.derived or (wanted is not None and channel.relative_key not in wanted):
                continue
            if channel.message_encoding != "json":
                raise RecordingError(f"{self.path}: channel {channel.topic} has message encoding "
                                     f"{channel.message_encoding!r}; this stack reads 'json'")
            expected = channel.expected_type
            if expected is not None and channel.schema_name != expected:
                found = channel.schema_name or "no schema"
                raise RecordingError(f"{self.path}: channel {channel.topic} has schema {found!r}, "
                                     f"but {channel.canonical_key} carries {expected}: the schema does not match")

    def close(self) -> None:
        self._stream.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _describe(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise McapError(f"unsupported chunk compression {chunk.compression!r}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapError("chunk CRC does not match its data")
    return data


def check_mcap(path: Path) -> tuple[int, bool]:
    """Size, and whether the file ends in a footer; raises ``RecordingError`` when it is no MCAP file."""
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if not path.is_file():
        raise RecordingError(f"{path}: not a file")
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(len(MAGIC))
            if size >= len(MAGIC) * 2 + FOOTER_RECORD_SIZE:
                f.seek(size - len(MAGIC) - FOOTER_RECORD_SIZE)
                tail = f.read(FOOTER_RECORD_SIZE + len(MAGIC))
            else:
                tail = b""
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if head != MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
    complete = (len(tail) == FOOTER_RECORD_SIZE + len(MAGIC) and tail.endswith(MAGIC) and tail[0] == FOOTER_OPCODE
                and struct.unpack_from("<Q", tail, 1)[0] == 20)
    return size, complete


def open_recording(path: str | Path) -> Recording:
    """Open and check a finished recording; raises ``RecordingError`` with what is wrong and what to do."""
    path = Path(path)
    size, complete = check_mcap(path)
    if not complete:
        raise RecordingError(f"{path}: truncated, it has no footer (was its writer killed?): "
                             f"`impctl recover {path}` rebuilds every chunk that was fully written")
    stream = path.open("rb")
    try:
        reader = SeekingReader(stream)
        header = reader.get_header()
        summary = reader.get_summary()
        if summary is None:
            summary = _linear_summary(stream)
        metadata: dict[str, dict[str, str]] = {}
        for record in reader.iter_metadata():
            metadata[record.name] = dict(record.metadata)
        prefix = metadata.get(SESSION_METADATA, {}).get("prefix", "")
        schemas: dict[int, Schema] = summary.schemas
        channels = {cid: _channel_info(c, schemas.get(c.schema_id), prefix) for cid, c in summary.channels.items()}
        stats = summary.statistics
        if stats is not None:
            counts = dict(stats.channel_message_counts)
            message_count, start_ns, end_ns = stats.message_count, stats.message_start_time, stats.message_end_time
        else:
            counts, message_count, start_ns, end_ns = _count(reader, channels)
    except RecordingError:
        stream.close()
        raise
    except READ_ERRORS as exc:
        stream.close()
        raise RecordingError(f"{path}: damaged MCAP file ({_describe(exc)}); try `impctl recover {path}`") from None
    return Recording(path=path, size=size, library=header.library, channels=channels, metadata=metadata,
                     chunk_count=len(summary.chunk_indexes),
                     compression=sorted({c.compression or "none" for c in summary.chunk_indexes}),
                     message_count=message_count, channel_counts=counts, start_ns=start_ns, end_ns=end_ns,
                     prefix=prefix, _stream=stream, _reader=reader)


def _channel_info(channel: Channel, schema: Schema | None, prefix: str = "") -> ChannelInfo:
    relative = relative_key(channel.topic, prefix) if prefix else channel.metadata.get("key", channel.topic)
    return ChannelInfo(
        id=channel.id, topic=channel.topic, relative_key=relative, canonical_key=canonical_key(relative),
        via=channel.metadata.get("via", "put"), derived="derived" in channel.metadata,
        message_encoding=channel.message_encoding, schema_name=schema.name if schema else "",
        schema_encoding=schema.encoding if schema else "", schema_data=schema.data if schema else b"",
        metadata=dict(channel.metadata))


def _linear_summary(stream: io.BufferedReader):
    """A summary built by reading the whole file, for files written without one."""
    from mcap.summary import Summary

    stream.seek(0)
    summary = Summary()
    for record in NonSeekingReader(stream).iter_messages(log_time_order=False):
        schema, channel, _ = record
        summary.channels.setdefault(channel.id, channel)
        if schema is not None:
            summary.schemas.setdefault(schema.id, schema)
    stream.seek(0)
    return summary


def _count(reader: SeekingReader, channels: dict[int, ChannelInfo]) -> tuple[dict[int, int], int, int, int]:
    counts: dict[int, int] = {}
    start, end, total = 0, 0, 0
    for _, channel, message in reader.iter_messages(log_time_order=False):
        counts[channel.id] = counts.get(channel.id, 0) + 1
        start = message.log_time if total == 0 else min(start, message.log_time)
        end = max(end, message.log_time)
        total += 1
    return counts, total, start, end


def session_config_json(recording: Recording) -> str:
    """The session config the recording was made with, as JSON text; ``RecordingError`` if it has none."""
    text = recording.session.get("config")
    if not text:
        raise RecordingError(f"{recording.path}: no session config in its metadata; pass --config FILE")
    try:
        json.loads(text)
    except ValueError:
        raise RecordingError(f"{recording.path}: its session config is not valid JSON; pass --config FILE") from None
    return text
