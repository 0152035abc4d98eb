"""The recorder's memory does not grow with the run: chunk indexes spooled to disk, a drained backlog
handed back to the kernel. (The hour-long check is ``benchmarks/soak.py``; these are its causes.)"""
from __future__ import annotations

import io
import json
import subprocess
import sys
import textwrap
import tracemalloc
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from recorder.chunk_index_spool import ChunkIndexSpool, spool_chunk_indexes
from recorder.main import McapRecorder, _malloc_trim
from runtime.free_ports import free_port
from runtime.control_plane import encode_records

ROOT = Path(__file__).resolve().parents[2]
CHANNELS = 50


def _write(out, spool_folder: Path | None, chunks: int, channels: int = CHANNELS):
    """An MCAP like the recorder's: ``channels`` JSON channels, a chunk closed every 5 messages per channel."""
    w = Writer(out, chunk_size=4 * 1024 * 1024, compression=CompressionType.NONE)
    w.start(profile="", library="test")
    spool = spool_chunk_indexes(w, spool_folder) if spool_folder is not None else None
    sid = w.register_schema("s", "jsonschema", b"{}")
    ids = [w.register_channel(f"/c/{i}", "json", sid) for i in range(channels)]
    t = 0
    for _ in range(chunks):
        for _ in range(5):
            for cid in ids:
                w.add_message(cid, log_time=t, publish_time=t, data=b'{"x": %d}' % t)
                t += 1000
        w.flush()
    w.finish()
    return spool


def test_spooled_file_is_byte_for_byte_the_writers_own(tmp_path):
    own, spooled = io.BytesIO(), io.BytesIO()
    _write(own, None, chunks=300)
    spool = _write(spooled, tmp_path, chunks=300)
    assert isinstance(spool, ChunkIndexSpool) and len(spool) == 300
    assert spooled.getvalue() == own.getvalue()
    spooled.seek(0)
    reader = make_reader(spooled)
    summary = reader.get_summary()
    assert len(summary.chunk_indexes) == 300
    assert all(len(ci.message_index_offsets) == CHANNELS for ci in summary.chunk_indexes)
    assert sum(1 for _ in reader.iter_messages()) == 300 * 5 * CHANNELS
    assert list(tmp_path.iterdir()) == []   # the spool is an unlinked file: nothing left beside the recording


def _grown_kb(spool_folder: Path | None, chunks: int) -> float:
    """Memory still held by the writer after ``chunks`` closed chunks (before finish)."""
    w = Writer(io.BytesIO(), chunk_size=4 * 1024 * 1024, compression=CompressionType.NONE)
    w.start(profile="", library="test")
    if spool_folder is not None:
        spool_chunk_indexes(w, spool_folder)
    sid = w.register_schema("s", "jsonschema", b"{}")
    ids = [w.register_channel(f"/c/{i}", "json", sid) for i in range(CHANNELS)]
    out = w._Writer__stream   # the written bytes are the file's, not the writer's memory: drop them
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    for k in range(chunks):
        for cid in ids:
            w.add_message(cid, log_time=k, publish_time=k, data=b"{}")
        w.flush()
        out.seek(0)
        out.truncate()
    grown = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    return grown / 1024


def test_chunk_indexes_do_not_stay_in_memory(tmp_path):
    # 1800 chunks: an hour of the recorder's 2 s chunks
    in_memory, spooled = _grown_kb(None, 1800), _grown_kb(tmp_path, 1800)
    assert in_memory > 1500, in_memory           # the writer's own list: ~2 KB a chunk with 50 channels
    assert spooled < in_memory / 20, (spooled, in_memory)


def test_the_recorder_spools_and_its_file_reads_back(tmp_path):
    rec = McapRecorder(tmp_path)
    assert rec._chunk_index_spool is not None
    for k in range(40):
        rec.add_batch("plant", encode_records([(f"/t/{i}", k * 10_000_000, json.dumps({"k": k}).encode())
                                               for i in range(10)]))
        rec._w.flush()
    rec.close()
    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f)
        assert len(reader.get_summary().chunk_indexes) == 40
        assert sum(1 for _ in reader.iter_messages()) == 400
    assert rec.report()["queue_peak_batches"] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["can.log", "recorder.progress", "run.mcap"]


def test_a_drained_backlog_goes_back_to_the_kernel(tmp_path):
    """A backlog of 6,000 record batches queued by Zenoh's own threads (real router, real sessions,
    ``subscribe_queue`` as the recorder uses it) while the loop is held, then written: the allocator
    keeps what the backlog took (seen: +20 MB held after a 20 s backlog in a run at the rig's rate)
    until ``malloc_trim`` hands it back. In a fresh process, so the figures are its own."""
    if _malloc_trim() is None:
        pytest.skip("this C library has no malloc_trim")
    port = free_port()
    code = textwrap.dedent(f"""
        import json, sys, time
        from pathlib import Path
        from recorder.main import McapRecorder, _malloc_trim
        from runtime.control_plane import ControlPlane, encode_records, key_source, open_session
        def rss():
            for line in open("/proc/self/status"):
                if line.startswith("VmRSS"):
                    return int(line.split()[1]) / 1024
        ep = "tcp/127.0.0.1:{port}"
        router = ControlPlane(open_session("router", ep), "mem")
        pub = ControlPlane(open_session("client", ep), "mem")
        sub = ControlPlane(open_session("client", ep), "mem")
        q = sub.subscribe_queue("rec", "*")
        rec = McapRecorder(Path({str(tmp_path)!r}))
        batch = lambda k: encode_records([(f"/t/{{j}}", k, json.dumps({{"k": k, "x": [0.1 * j] * 8}}).encode())
                                          for j in range(12)])
        while q.empty():   # until the subscription has reached the router
            pub.put_bytes(encode_records([]), "rec", "probe")
            time.sleep(0.05)
        while not q.empty():
            q.get()
        for k in range(2000):   # the recorder keeping up
            pub.put_bytes(batch(k), "rec", "plant")
            while not q.empty():
                key, b = q.get()
                rec.add_batch(key_source(key), b)
        calm = rss()
        for k in range(6000):   # ... and held while 6,000 batches arrive
            pub.put_bytes(batch(k), "rec", "plant")
        deadline = time.monotonic() + 60
        while q.qsize() < 6000 and time.monotonic() < deadline:
            time.sleep(0.05)
        backlog = rss()
        while not q.empty():
            key, b = q.get()
            rec.add_batch(key_source(key), b)
        drained = rss()
        _malloc_trim()(0)
        print(json.dumps({{"calm": calm, "backlog": backlog, "drained": drained, "trimmed": rss(),
                          "written": rec.records_in}}))
        rec.close()
        for cp in (sub, pub, router):
            cp.close()
    """)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    m = json.loads(out.stdout.strip().splitlines()[-1])
    assert m["written"] == 8000 * 12, m
    assert m["backlog"] - m["calm"] > 5, m                 # the backlog took memory
    assert m["drained"] - m["trimmed"] > 3, m              # the allocator held it after the drain, then gave it back
