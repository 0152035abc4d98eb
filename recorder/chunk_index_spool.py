"""The MCAP writer's chunk indexes kept on disk until the file's summary is written.

``mcap.writer.Writer`` (1.6.0, pinned) keeps one ``ChunkIndex`` per closed chunk in a list in memory
for the summary it writes at ``finish()``: with a chunk closed every 2 s (what a kill -9 may lose)
and one message-index offset per channel in each, a real-time recorder with 50 channels grew by
about 7.6 MB an hour from that list alone (tracemalloc), more than the soak's 5 % allows. The spool
stands in for that list: ``append`` packs the index into an unlinked temporary file beside the
recording, and iterating reads them back one at a time, in order, when the summary is written, so
the file the writer produces is byte for byte the one it writes with its own list
(``tests/rig/test_recorder_memory.py``).
"""
from __future__ import annotations

import logging
import struct
import tempfile
from pathlib import Path
from typing import Iterator

from mcap.records import ChunkIndex

log = logging.getLogger("recorder")

_WRITER_LIST = "_Writer__chunk_indices"   # the private attribute of mcap 1.6.0's Writer
# start, end, chunk offset, chunk length, message-index length, compressed, uncompressed, #offsets, len(compression)
_HEAD = struct.Struct("<QQQQQQQHB")
_OFFSET = struct.Struct("<HQ")


class ChunkIndexSpool:
    """A list of ``ChunkIndex`` that holds only a file: ``append``, ``len`` and iteration."""

    def __init__(self, folder: Path | None = None) -> None:
        self._f = tempfile.TemporaryFile(dir=folder, prefix=".chunk_index_")
        self._n = 0

    def append(self, ci: ChunkIndex) -> None:
        comp = ci.compression.encode()
        offsets = ci.message_index_offsets
        self._f.write(_HEAD.pack(ci.message_start_time, ci.message_end_time, ci.chunk_start_offset, ci.chunk_length,
                                 ci.message_index_length, ci.compressed_size, ci.uncompressed_size,
                                 len(offsets), len(comp)))
        self._f.write(comp)
        self._f.write(b"".join(_OFFSET.pack(cid, off) for cid, off in offsets.items()))
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Iterator[ChunkIndex]:
        self._f.flush()
        pos = self._f.tell()
        self._f.seek(0)
        try:
            for _ in range(self._n):
                start, end, off, length, mi_len, csize, usize, n_off, n_comp = _HEAD.unpack(self._f.read(_HEAD.size))
                comp = self._f.read(n_comp).decode()
                raw = self._f.read(n_off * _OFFSET.size)
                offsets = dict(_OFFSET.iter_unpack(raw))
                yield ChunkIndex(chunk_length=length, chunk_start_offset=off, compression=comp, compressed_size=csize,
                                 message_end_time=end, message_index_length=mi_len, message_index_offsets=offsets,
                                 message_start_time=start, uncompressed_size=usize)
        finally:
            self._f.seek(pos)

    def close(self) -> None:
        self._f.close()


def spool_chunk_indexes(writer, folder: Path | None = None) -> ChunkIndexSpool | None:
    """Puts a spool in place of ``writer``'s in-memory chunk-index list (before its first chunk);
    None, with a warning, when this ``mcap`` keeps them elsewhere: the writer then keeps its own list."""
    current = getattr(writer, _WRITER_LIST, None)
    if not isinstance(current, list):
        log.warning("this mcap Writer has no %s list: its chunk indexes stay in memory (about 2 KB per chunk)",
                    _WRITER_LIST)
        return None
    spool = ChunkIndexSpool(folder)
    for ci in current:
        spool.append(ci)
    setattr(writer, _WRITER_LIST, spool)
    return spool
