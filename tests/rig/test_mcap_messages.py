"""recorder.mcap_messages writes the very bytes mcap's own Writer.add_message writes."""
from __future__ import annotations

import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from recorder.mcap_messages import MessageAppender


def _file(use_appender: bool, messages, chunk_size: int, compression=CompressionType.NONE) -> bytes:
    out = io.BytesIO()
    w = Writer(out, chunk_size=chunk_size, compression=compression)
    w.start(profile="", library="test")
    sid = w.register_schema("s", "jsonschema", b"{}")
    ids = [w.register_channel(f"/c/{i}", "json", sid) for i in range(5)]
    add = MessageAppender(w).add if use_appender else None
    for i, (ch, log_time, publish_time, seq, data) in enumerate(messages):
        if use_appender:
            add(ids[ch], log_time, data, publish_time, seq)
        else:
            w.add_message(ids[ch], log_time=log_time, data=data, publish_time=publish_time, sequence=seq)
        if i % 97 == 96:
            w.flush()   # the recorder closes chunks by age, between messages
    w.finish()
    return out.getvalue()


def _messages(seed: int, n: int):
    rng = random.Random(seed)
    out = []
    for i in range(n):
        # times out of order too (the merge writes tick by tick, Foxglove's derived messages lag)
        log_time = rng.choice([0, 1, 2**63 - 1, rng.randrange(0, 10**12)])
        data = rng.choice([b"", b"{}", bytes(rng.randrange(256) for _ in range(rng.randrange(0, 600)))])
        out.append((rng.randrange(5), log_time, rng.randrange(0, 2**63), rng.randrange(0, 2**32), data))
    return out


@pytest.mark.parametrize("chunk_size", [64, 4096, 4 * 1024 * 1024])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_same_bytes_as_add_message(seed, chunk_size):
    messages = _messages(seed, 700)
    fast = _file(True, messages, chunk_size)
    assert MessageAppender(Writer(io.BytesIO())).fast   # the pinned mcap: the fast path is what ran
    assert fast == _file(False, messages, chunk_size)
    got = [(m.channel_id, m.log_time, m.publish_time, m.sequence, m.data)
           for _s, _c, m in make_reader(io.BytesIO(fast)).iter_messages(log_time_order=False)]
    assert [(g[1], g[2], g[3], g[4]) for g in got] == [(m[1], m[2], m[3], m[4]) for m in messages]


def test_no_messages_and_one_message():
    assert _file(True, [], 4096) == _file(False, [], 4096)
    one = [(0, 5, 6, 7, b"x")]
    assert _file(True, one, 4096) == _file(False, one, 4096)


def test_an_unchunked_writer_goes_through_add_message():
    out = io.BytesIO()
    w = Writer(out, use_chunking=False)
    w.start()
    appender = MessageAppender(w)
    assert not appender.fast
    sid = w.register_schema("s", "jsonschema", b"{}")
    appender.add(w.register_channel("/c", "json", sid), 1, b"{}", 1, 0)
    w.finish()
    assert [m.data for _s, _c, m in make_reader(io.BytesIO(out.getvalue())).iter_messages()] == [b"{}"]
