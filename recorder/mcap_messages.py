"""Messages into an open MCAP file at a fraction of mcap's own per-message cost.

mcap 1.6.0's ``Writer.add_message`` builds a ``Message`` object and writes it field by field
(seven small writes, two seeks and five ``struct.pack`` calls per message): half of the
recorder's CPU, about 100 us per 10 ms frame of fars145. :class:`MessageAppender` writes the same
record with one ``struct.pack`` into the writer's open chunk and keeps the writer's statistics,
the chunk's times and message indexes, and the chunk size check exactly as ``add_message`` does,
so the file is byte for byte the one ``add_message`` writes (``tests/recorder``). It relies on
mcap 1.6.0's private attributes (the version ``pyproject.toml`` pins, as
``recorder.chunk_index_spool`` does); on any other version, or an unchunked writer, it calls
``add_message``.
"""
from __future__ import annotations

import struct
from itertools import chain

import mcap
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

_MESSAGE_OPCODE = 0x05
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")   # opcode, record length, channel, sequence, log, publish
_MESSAGE_FIELDS_BYTES = 2 + 4 + 8 + 8
_PINNED_MCAP = "1.6.0"
_INDEX_HEAD = struct.Struct("<BQHI")       # opcode, record length, channel, length of the entries


class _PackedMessageIndex(MessageIndex):
    """A chunk's message index for one channel, written with one ``struct.pack`` for all its
    entries: mcap's ``MessageIndex.write`` makes two ``write8`` calls per message (a sixth of the
    recorder's cost at each chunk close). The same bytes: the record head, then (log time, offset)
    pairs as little-endian u64, in the order they were added."""

    def write(self, stream) -> None:
        n = len(self.records)
        stream.write(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + 16 * n, self.channel_id, 16 * n))
        if n:
            stream.write(struct.pack(f"<{2 * n}Q", *chain.from_iterable(self.records)))


class MessageAppender:
    """``add(channel_id, log_time, data, publish_time, sequence)``: ``writer.add_message``'s effect."""

    def __init__(self, writer: Writer) -> None:
        self._writer = writer
        chunk_builder = getattr(writer, "_Writer__chunk_builder", None)
        self.fast = getattr(mcap, "__version__", None) == _PINNED_MCAP and chunk_builder is not None
        if self.fast:
            self._chunk = chunk_builder
            self._stats = writer._Writer__statistics
            self._chunk_size = writer._Writer__chunk_size
            self._finalize = writer._Writer__maybe_finalize_chunk
        else:
            self.add = self._add_slow

    def _add_slow(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        self._writer.add_message(channel_id, log_time=log_time, data=data, publish_time=publish_time,
                                 sequence=sequence)

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        stats = self._stats
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        chunk = self._chunk
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        buffer = chunk.record_writer._buffer   # a new BytesIO after each chunk: not kept
        offset = buffer.tell()
        index = chunk.message_indices.get(channel_id)
        if index is None:
            index = chunk.message_indices[channel_id] = _PackedMessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, offset))
        chunk.num_messages += 1
        buffer.write(_MESSAGE_HEAD.pack(_MESSAGE_OPCODE, _MESSAGE_FIELDS_BYTES + len(data), channel_id,
                                        sequence, log_time, publish_time))
        buffer.write(data)
        if offset + 9 + _MESSAGE_FIELDS_BYTES + len(data) > self._chunk_size:
            self._finalize()
