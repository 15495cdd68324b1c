"""``impctl recover``: rebuild a recording whose writer was killed, from every chunk that was fully written.

The file is walked record by record from the start (the MCAP records' own opcode and length, no index,
no sorting by time); a record that runs past the end of the file is the cut where the writer died.
Every complete chunk is opened with its CRC checked (a damaged one is reported and skipped); its schemas,
channels and messages, and the metadata and attachments written between chunks, go into a new file in
their original order, which the mcap writer finishes with a summary and indexes like any other recording.
"""

from __future__ import annotations

import io
import struct
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from services.playback.source import MAGIC, READ_ERRORS, RecordingError, _describe, check_mcap
from services.recorder.metadata import project_revision

RECOVERY_METADATA = "recovery"


@dataclass
class RecoverResult:
    source: str
    output: str
    complete_before: bool
    """The source had its footer already (nothing was cut)."""
    chunks: int
    chunks_damaged: int
    messages: int
    channels: int
    metadata_records: int
    bytes_read: int
    bytes_lost: int
    """Bytes after the last complete record (the cut-off part of the chunk being written)."""
    last_log_time_ns: int | None

    def as_dict(self) -> dict:
        return asdict(self)


def _records(data: memoryview, size: int):
    """``(opcode, offset, content)`` of every complete record after the magic; stops at the cut."""
    position = len(MAGIC)
    while position + 9 <= size:
        opcode = data[position]
        (length,) = struct.unpack_from("<Q", data, position + 1)
        end = position + 9 + length
        if end > size:
            return
        yield opcode, position, data[position + 9:end]
        position = end
        if opcode == Opcode.FOOTER:
            return


def default_output(path: Path) -> Path:
    name = path.name[:-5] if path.name.endswith(".mcap") else path.name
    return path.with_name(f"{name}.recovered.mcap")


def recover(path: str | Path, output: str | Path | None = None, *, overwrite: bool = False) -> RecoverResult:
    """Write a finished copy of ``path`` holding every fully written chunk; see the module docstring."""
    path = Path(path)
    size, complete = check_mcap(path)
    out = Path(output) if output is not None else default_output(path)
    if out.resolve() == path.resolve():
        raise RecordingError(f"{out}: the output must not be the file being recovered")
    if out.exists() and not overwrite:
        raise RecordingError(f"{out}: exists already (use --force to replace it)")
    data = memoryview(path.read_bytes())
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    pending_channels: dict[int, Channel] = {}
    seen_schemas: dict[int, Schema] = {}
    chunks = damaged = messages = metadata_records = 0
    last_end = len(MAGIC)
    last_log_time: int | None = None
    tmp = out.with_name(out.name + ".part")
    try:
        stream = tmp.open("wb")
    except OSError as exc:
        raise RecordingError(f"{out}: cannot write: {exc.strerror or exc}") from None
    with stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="impedance-stack recover")

        def schema_id(old: int) -> int:
            if old == 0:
                return 0
            if old not in schemas:
                s = seen_schemas[old]
                schemas[old] = writer.register_schema(name=s.name, encoding=s.encoding, data=s.data)
            return schemas[old]

        def add(record) -> None:
            nonlocal messages, last_log_time
            if isinstance(record, Schema):
                seen_schemas.setdefault(record.id, record)
            elif isinstance(record, Channel):
                pending_channels.setdefault(record.id, record)
            elif isinstance(record, Message):
                if record.channel_id not in channels:
                    channel = pending_channels.get(record.channel_id)
                    if channel is None:
                        return  # a message whose channel record was lost cannot be decoded; skip it
                    channels[record.channel_id] = writer.register_channel(
                        topic=channel.topic, message_encoding=channel.message_encoding,
                        schema_id=schema_id(channel.schema_id) if channel.schema_id in seen_schemas else 0,
                        metadata=dict(channel.metadata))
                writer.add_message(channel_id=channels[record.channel_id], log_time=record.log_time, data=record.data,
                                   publish_time=record.publish_time, sequence=record.sequence)
                messages += 1
                last_log_time = record.log_time

        for opcode, offset, content in _records(data, size):
            last_end = offset + 9 + len(content)
            stream_in = ReadDataStream(io.BytesIO(content))
            try:
                if opcode == Opcode.CHUNK:
                    chunk = Chunk.read(stream_in)
                    try:
                        inner = breakup_chunk(chunk, validate_crc=True)
                    except READ_ERRORS:
                        damaged += 1
                        continue
                    chunks += 1
                    for record in inner:
                        add(record)
                elif opcode == Opcode.SCHEMA:
                    add(Schema.read(stream_in))
                elif opcode == Opcode.CHANNEL:
                    add(Channel.read(stream_in))
                elif opcode == Opcode.MESSAGE:
                    add(Message.read(stream_in, len(content)))
                elif opcode == Opcode.METADATA:
                    record = Metadata.read(stream_in)
                    writer.add_metadata(record.name, dict(record.metadata))
                    metadata_records += 1
                elif opcode == Opcode.ATTACHMENT:
                    record = Attachment.read(stream_in)
                    writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
            except READ_ERRORS:
                damaged += 1
        result = RecoverResult(source=str(path), output=str(out), complete_before=complete, chunks=chunks,
                               chunks_damaged=damaged, messages=messages, channels=len(channels),
                               metadata_records=metadata_records, bytes_read=size,
                               bytes_lost=0 if complete else size - last_end, last_log_time_ns=last_log_time)
        writer.add_metadata(RECOVERY_METADATA, {
            "source": str(path), "recovered_unix_ns": str(time.time_ns()), "revision": project_revision(),
            **{k: str(v) for k, v in result.as_dict().items() if k not in ("source", "output")}})
        writer.finish()
    if messages == 0:
        tmp.unlink(missing_ok=True)
        raise RecordingError(f"{path}: no complete chunk with messages was found ({size} bytes): nothing to recover")
    try:
        tmp.replace(out)
    except OSError as exc:
        raise RecordingError(f"{out}: cannot write: {_describe(exc)}") from None
    return result
