"""A faster message path inside mcap's ``Writer``: the same bytes, one ``struct`` pack per message.

mcap's chunk builder writes each message record field by field (eight writes, a seek back to patch the
length), and each chunk's message index two writes per message: about half of the recorder's time per
message. ``FastChunkBuilder`` packs the record's fixed part in one call and writes the payload after it, and
its indexes pack all their entries at once. Everything else (chunking, compression, indexes, summary) stays the
library's. ``fast_messages`` swaps the builder into a new ``Writer``; where this mcap version keeps its builder
elsewhere, the writer stays as it is and the reason is returned, so the caller can say so. Byte-identical
output to the library's own path is tested (``tests/test_recorder.py``).
"""

from __future__ import annotations

import struct
from itertools import chain

from mcap._chunk_builder import ChunkBuilder
from mcap.opcode import Opcode
from mcap.records import Message, MessageIndex
from mcap.writer import Writer

# opcode, record length, channel id, sequence, log time, publish time (the MCAP message record's fixed part)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = _MESSAGE_HEAD.size - 9  # the record length counts what follows opcode and length
# opcode, record length, channel id, length of the (log time, offset) pairs that follow
_INDEX_HEAD = struct.Struct("<BQHI")
_BUILDER_ATTRIBUTE = "_Writer__chunk_builder"


class PackedMessageIndex(MessageIndex):
    """A chunk's message index for one channel, written with one pack for all its (log time, offset) pairs."""

    def write(self, stream) -> None:
        pairs = 16 * len(self.records)
        stream.write(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + pairs, self.channel_id, pairs))
        stream.write(struct.pack(f"<{2 * len(self.records)}Q", *chain.from_iterable(self.records)))


class FastChunkBuilder(ChunkBuilder):
    """mcap's chunk builder with the message record packed at once (same time range, index and bytes)."""

    def add_message(self, message: Message) -> None:
        log_time = message.log_time
        if self.num_messages == 0 or log_time < self.message_start_time:
            self.message_start_time = log_time
        if log_time > self.message_end_time:
            self.message_end_time = log_time
        channel_id = message.channel_id
        index = self.message_indices.get(channel_id)
        if index is None:
            index = self.message_indices[channel_id] = PackedMessageIndex(channel_id=channel_id, records=[])
        writer = self.record_writer
        index.records.append((log_time, writer.count))
        self.num_messages += 1
        data = message.data
        writer.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, message.sequence,
                                        log_time, message.publish_time))
        writer.write(data)


def fast_messages(writer: Writer) -> str | None:
    """Give a freshly made chunking ``writer`` the fast builder; returns None, or why it keeps the library's."""
    builder = getattr(writer, _BUILDER_ATTRIBUTE, None)
    if type(builder) is not ChunkBuilder:
        return f"mcap's Writer keeps no ChunkBuilder at {_BUILDER_ATTRIBUTE} (found {type(builder).__name__})"
    if builder.num_messages or builder.count:
        return "the writer has chunked records already"
    setattr(writer, _BUILDER_ATTRIBUTE, FastChunkBuilder())
    return None
