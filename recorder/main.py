"""The recorder process (the lab's data logger): every record of the run into one ``run.mcap``.

Records arrive over Zenoh in batches from every process (``rig/<run>/rec/<proc>``): each CAN frame
and UDP datagram a process sent, in decoded form, plus telemetry and events. They go into MCAP
channels with JSON Schemas that Foxglove opens, and the CAN frames also into a candump ``can.log``.
Beside them the recorder writes the scene, the frames and (VVE) the GNSS fixes in Foxglove's own
schemas (``recorder.foxglove``: protobuf, ``/foxglove/*``), built from the records it receives; a
record it cannot convert is counted (``foxglove.unconvertible`` in its report), never a crash.

Time: every record carries the simulated time of its tick. A message's ``publish_time`` is that
simulated time (ns since the run's start); its ``log_time`` is the run's wall-clock start
(``config.json``'s ``wall_t0_ns``, taken once by the supervisor) plus it, in ns since the Unix
epoch, and so are the ``can.log`` timestamps: Foxglove's timeline and the field's tools (can-utils'
``log2asc``) see the date of the run, and two lockstep runs differ by that one offset. The MCAP
metadata record ``vve_rig.time`` holds the start.

A chunk (uncompressed) is closed and handed to the kernel ``CHUNK_MAX_AGE_S`` after the previous
one, or when it reaches ``CHUNK_BYTES``: a recorder killed mid-run leaves a file from which a
non-seeking reader recovers every record of every closed chunk (``recover_messages``), all but
the last two seconds at most; ``recorder.progress`` holds the records written up to the last close,
and the summary compares the two after a crash. (Closing a chunk after every batch, as the rig
once did, lost nothing at a kill, but the MCAP writer keeps an index entry per chunk in memory
for the file's summary: 400 chunks a second, a recorder that grew by 0.6 GB an hour.) Those index
entries now wait on disk (``recorder.chunk_index_spool``), so the recorder's memory does not grow
with the length of the run.

Memory after a backlog: on a loaded machine the recorder falls behind for a while and Zenoh's
thread queues the batches; once they are written the allocator keeps the freed memory, and the
recorder's RSS rose in steps through an hour's soak (110 to 134 MB). The loop hands freed memory
back to the kernel (glibc's ``malloc_trim``) every ``TRIM_EVERY_S`` when the queue is nearly
empty, and reports the deepest the queue got (``queue_peak_batches``).

At the end the supervisor sends ``finish`` with the number of records each process says it
published; the recorder drains until it holds all of them (or a timeout says how many are
missing), closes the file and reports its counts.
"""
from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import heapq
import json
import logging
import os
import queue
import re
import signal
import sys
import time
from collections import Counter
from pathlib import Path

from mcap.writer import CompressionType, Writer

from recorder.channels import schema_for
from recorder.chunk_index_spool import spool_chunk_indexes
from recorder.mcap_messages import MessageAppender
from recorder.recovery import PROGRESS, PROGRESS_FILE, TIME_METADATA
from runtime.control_plane import ControlPlane, decode_records, key_source, open_session, split_ticks
from runtime.gc_pauses import freeze_long_lived
from runtime.profiling import profiled
from runtime.run_config import RunConfig

# A CAN record as the rig's processes write it (transport.can_codec.recorded_form, compact JSON):
# its id and data lead, so its candump line needs no JSON parse (a parse per frame was a sixth of
# the recorder's CPU). Any other spelling of the record is parsed.
_CAN_RECORD_HEAD = re.compile(rb'\{\s*"frame_id"\s*:\s*(\d{1,9})\s*,\s*"data_hex"\s*:\s*"((?:[0-9a-fA-F]{2}){0,8})"')
_CAN_DATA_HEX = re.compile(r"(?:[0-9a-fA-F]{2}){0,8}")

_CANDUMP_IDS_MAX = 4096   # frame ids whose candump text is kept (a bus has a few dozen)

log = logging.getLogger("recorder")

CHUNK_BYTES = 4 * 1024 * 1024
# wall time between chunk closes: what a kill -9 may lose, at most, against one chunk index entry
# per close (about 0.6 KB each, spooled to disk until the summary: recorder.chunk_index_spool)
CHUNK_MAX_AGE_S = 2.0
FINISH_TIMEOUT_S = 10.0
TRIM_EVERY_S = 10.0      # malloc_trim costs well under a millisecond; a backlog's memory comes back within this
TRIM_BELOW_BATCHES = 4   # ... once the queue is this short again
# Real time: the recorder runs this much nicer than the processes with deadlines, so that a core
# goes to them first. At --rate-scale 10 on 2 cores (one benchmark of 3 runs each, 2026-12-25):
# 13 misses in 11676 frames without it, beside a bare loop's 1 in 4208; 4 in 11659 with it,
# beside 1 in 4216. With four busy loops beside it, its queue still never held more than 2 batches.
REALTIME_NICE = 10


def _malloc_trim():
    """glibc's ``malloc_trim(0)`` as a function, or None where the C library has none (musl, macOS)."""
    try:
        fn = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


class McapRecorder:
    """Writes records into run.mcap and CAN frames into can.log; pure file I/O, no Zenoh.

    ``wall_t0_ns``: the run's wall-clock start (ns since the epoch); ``log_time`` = it + the
    simulated time, ``publish_time`` = the simulated time (0 keeps both at the simulated time).
    ``foxglove``: a :class:`recorder.foxglove.FoxgloveScene` that adds Foxglove's messages, or None."""

    def __init__(self, run_dir: Path, can_channel: str = "vcan0", wall_t0_ns: int = 0, foxglove=None,
                 lockstep_processes: tuple[str, ...] = ()) -> None:
        self.wall_t0_ns = int(wall_t0_ns)
        self._merge_rank = {n: i for i, n in enumerate(lockstep_processes)}
        self._merge_heap: list = []
        self._merge_latest: dict[str, int] = {}
        self._merge_seq = 0
        self._merge_max = -1
        self.batches_merged_early = 0   # written before every process had passed their tick (a quiet process)
        self._f = open(run_dir / "run.mcap", "wb")
        self._w = Writer(self._f, chunk_size=CHUNK_BYTES, compression=CompressionType.NONE)
        self._w.start(profile="", library="vve-rig recorder")
        self._chunk_index_spool = spool_chunk_indexes(self._w, run_dir)
        self._add_message = MessageAppender(self._w).add
        self._w.add_metadata(TIME_METADATA, {
            "wall_t0_ns": str(self.wall_t0_ns),
            "log_time": "wall_t0_ns + simulated time, ns since the Unix epoch",
            "publish_time": "simulated time, ns since the run's start"})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.per_topic: Counter = Counter()   # also each topic's next sequence number
        self.per_source: Counter = Counter()
        self.bad_batches = 0
        self.candump_unreadable = 0   # /can/ records without a frame id and data: in run.mcap, not in can.log
        self._can_channel = can_channel
        self._candump = open(run_dir / "can.log", "w", encoding="ascii")
        self._candump_ids: dict[bytes, str] = {}   # a valid frame id as the record spells it: "vcan0 201#"
        self._candump_t: tuple[int | None, str] = (None, "")   # the last line's t_ns and its "(sec.usec) "
        self.records_written = 0
        self.records_in = 0
        self.queue_peak_batches = 0   # the deepest the receive queue got (set by the loop)
        self.memory_trims = 0
        self.busy_s = 0.0   # wall time spent in add_batch (with the waits for a CPU on a loaded machine)
        self.cpu_s = 0.0    # CPU time of the thread in add_batch: the recorder's own cost per record
        self._fox = foxglove
        self.foxglove_unconvertible: Counter = Counter()
        self._progress_fd = os.open(run_dir / PROGRESS_FILE, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.pwrite(self._progress_fd, PROGRESS.pack(0), 0)
        self._closed = False
        self._last_close = time.monotonic()
        if self._fox is not None:
            self._derive(self._fox.start, "/foxglove/map")
            self._w.flush()
            self._progress()

    def _channel(self, topic: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            if topic.startswith("/foxglove/"):
                from recorder.foxglove import schema_of
                sname, data = schema_of(topic)
                encoding, msg_encoding = "protobuf", "protobuf"
            else:
                sname, schema = schema_for(topic)
                data, encoding, msg_encoding = json.dumps(schema).encode(), "jsonschema", "json"
            sid = self._schemas.get(sname)
            if sid is None:
                sid = self._w.register_schema(sname, encoding, data)
                self._schemas[sname] = sid
            ch = self._w.register_channel(topic, msg_encoding, sid)
            self._channels[topic] = ch
        return ch

    def _write(self, topic: str, t_ns: int, data: bytes) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channel(topic)
        # a message's sequence number is the count of its topic's messages before it
        n = self.per_topic[topic]
        self._add_message(ch, self.wall_t0_ns + t_ns, data, t_ns, n)
        self.per_topic[topic] = n + 1
        self.records_written += 1

    def _unconvertible(self, topic: str, exc: Exception) -> None:
        """A record the Foxglove converter cannot read: counted (and said once per topic), never a crash."""
        self.foxglove_unconvertible[topic] += 1
        if self.foxglove_unconvertible[topic] == 1:
            log.warning("cannot convert %s for Foxglove (counted from now on): %s: %s", topic, type(exc).__name__, exc)

    def _derive(self, make, topic: str) -> None:
        """Writes the Foxglove messages ``make()`` returns; one that raises is counted under ``topic``."""
        try:
            derived = make()
        except Exception as exc:  # noqa: BLE001 - whatever a bad record makes the converter raise
            self._unconvertible(topic, exc)
            return
        for ftopic, ft_ns, fdata in derived:
            self._write(ftopic, ft_ns, fdata)

    def add_batch(self, source: str, batch: bytes) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            records = list(decode_records(batch))
        except (ValueError, UnicodeDecodeError) as exc:
            self.bad_batches += 1
            log.warning("dropped a malformed record batch from %s: %s", source, exc)
            return
        for tick, part in split_ticks(records):
            self.per_source[source] += len(part)
            self.records_in += len(part)
            if tick is not None and source in self._merge_rank:
                self._merge_in(source, tick, part)
            else:
                self._write_batch(part)
        # The chunk closes (and goes to the kernel) every CHUNK_MAX_AGE_S: what a kill -9 can lose,
        # against one index entry in memory per chunk (see the module docstring)
        self._candump.flush()
        self.close_chunk_if_old()
        self.busy_s += time.perf_counter() - t0
        self.cpu_s += time.thread_time() - c0

    # Lockstep: the processes' batches reach the recorder in no fixed order across processes (the
    # ticks travel on the barrier, the batches on Zenoh), so they wait here and are written tick by
    # tick, each tick's in the order of ``lockstep_processes``: the same file whatever the arrival
    # order. A process sends each tick's records once, in tick order (several ticks to a batch), so
    # once every process has sent records of tick k or later, all records up to k are in. One that
    # goes quiet would hold the rest back: beyond MERGE_WINDOW_TICKS waiting, the oldest tick is
    # written anyway (counted).
    MERGE_WINDOW_TICKS = 200

    def _merge_in(self, source: str, tick: int, records: list) -> None:
        heapq.heappush(self._merge_heap, (tick, self._merge_rank[source], self._merge_seq, records))
        self._merge_seq += 1
        if tick > self._merge_latest.get(source, -1):
            self._merge_latest[source] = tick
        self._merge_max = max(self._merge_max, tick)
        # the tick every process has passed (-1 while one has sent nothing; only they are in _merge_latest)
        latest = self._merge_latest
        safe = min(latest.values()) if len(latest) == len(self._merge_rank) else -1
        heap = self._merge_heap
        while heap and (heap[0][0] <= safe or self._merge_max - heap[0][0] > self.MERGE_WINDOW_TICKS):
            if heap[0][0] > safe:
                self.batches_merged_early += 1
            self._write_batch(heapq.heappop(heap)[3])

    def _merge_flush(self) -> None:
        while self._merge_heap:
            self._write_batch(heapq.heappop(self._merge_heap)[3])

    def _write_batch(self, records: list) -> None:
        fox = self._fox
        write, candump = self._write, self._candump_frame
        # only the topics the converter reads go to it (the others make no Foxglove message)
        in_full, converted = (fox.CARRIED_IN_FULL, fox.CONVERTED) if fox is not None else ((), ())
        for topic, t_ns, data in records:
            # a record its Foxglove message carries in full (a LiDAR scan) is written once, as that
            # message; one that cannot be converted is written as it came, so nothing is lost
            if topic not in in_full:
                write(topic, t_ns, data)
            if topic.startswith("/can/"):
                candump(t_ns, data)
            if topic in converted:
                try:
                    derived = fox.convert(topic, t_ns, data)
                except Exception as exc:  # noqa: BLE001 - whatever a bad record makes the converter raise
                    self._unconvertible(topic, exc)
                    if topic in in_full:
                        write(topic, t_ns, data)
                    continue
                for ftopic, ft_ns, fdata in derived:
                    write(ftopic, ft_ns, fdata)
        if fox is not None:
            self._derive(fox.flush, "/world/actors")

    def _progress(self) -> None:
        os.pwrite(self._progress_fd, PROGRESS.pack(self.records_written), 0)

    def close_chunk_if_old(self) -> None:
        """Between batches: the open chunk goes to the file once it is ``CHUNK_MAX_AGE_S`` old."""
        now = time.monotonic()
        if now - self._last_close >= CHUNK_MAX_AGE_S:
            self._w.flush()
            self._last_close = now
            self._progress()

    def _candump_frame(self, t_ns: int, data: bytes) -> None:
        """One ``candump -L`` line (python-can's CanutilsLogWriter format), its timestamp the
        wall-clock start plus the simulated time, in whole microseconds from integers (exact).
        A record without a readable frame id and data is counted (the summary says so), not logged."""
        head = _CAN_RECORD_HEAD.match(data)
        # the usual record: its line's id part made once per id (and kept), its time once per tick
        ident = None
        if head is not None:
            ident, data_hex = self._candump_ids.get(head[1]), head[2].decode("ascii")
        if ident is None:
            try:
                if head is not None:
                    frame_id = int(head[1])
                else:
                    frame = json.loads(data)
                    frame_id, data_hex = int(frame["frame_id"]), frame["data_hex"]
                    if not (isinstance(data_hex, str) and _CAN_DATA_HEX.fullmatch(data_hex)):
                        raise ValueError(f"data_hex {data_hex!r} is not 0 to 8 bytes of hex")
                if not 0 <= frame_id <= 0x1FFFFFFF:
                    raise ValueError(f"frame_id {frame_id} is no CAN identifier")
            except (ValueError, KeyError, TypeError, OverflowError) as exc:
                self.candump_unreadable += 1
                if self.candump_unreadable == 1:
                    log.warning("a CAN record not in can.log (counted from now on): %s: %.80r", exc, data)
                return
            ident = f"{self._can_channel} {frame_id:03X}#"
            if head is not None and len(self._candump_ids) < _CANDUMP_IDS_MAX:
                self._candump_ids[head[1]] = ident
        if t_ns != self._candump_t[0]:
            sec, usec = divmod((self.wall_t0_ns + t_ns) // 1000, 1_000_000)
            self._candump_t = (t_ns, f"({sec}.{usec:06d}) ")
        self._candump.write(f"{self._candump_t[1]}{ident}{data_hex.upper()} R\n")

    def report(self) -> dict:
        """What the recorder tells the supervisor (the summary's ``recorder``)."""
        fox = Counter({t: n for t, n in self.per_topic.items() if t.startswith("/foxglove/")})
        return {"per_topic": dict(self.per_topic), "per_source": dict(self.per_source),
                "bad_batches": self.bad_batches, "candump_unreadable": self.candump_unreadable,
                "wall_t0_ns": self.wall_t0_ns,
                "records_in": self.records_in, "records_written": self.records_written,
                "queue_peak_batches": self.queue_peak_batches, "memory_trims": self.memory_trims,
                "batches_merged_early": self.batches_merged_early,
                "busy_s": round(self.busy_s, 6), "cpu_s": round(self.cpu_s, 6),
                "cpu_us_per_record_in": round(1e6 * self.cpu_s / self.records_in, 2) if self.records_in else None,
                "foxglove": {"enabled": self._fox is not None, "written": dict(fox),
                             "unconvertible": dict(self.foxglove_unconvertible)}}

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._merge_flush()   # the ticks still waiting for a process that ended
            self._w.finish()
            self._f.close()
            if self._chunk_index_spool is not None:
                self._chunk_index_spool.close()
            self._candump.close()
            os.close(self._progress_fd)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rig-recorder")
    ap.add_argument("--config", required=True, type=Path)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s recorder %(levelname)s %(message)s")
    cfg = RunConfig.read(args.config)
    return profiled("recorder", lambda: _record(cfg))


def _record(cfg: RunConfig) -> int:
    if cfg.time_mode != "lockstep":
        # the logger's batches wait in its queue; the plant's, ECU's and world's deadlines do not
        os.nice(REALTIME_NICE)
    stop = {"now": False}
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    cp = ControlPlane(open_session("client", cfg.zenoh_endpoint, cfg.allow_network, cfg.zenoh_auth_file or None), cfg.run_id)
    recs = cp.subscribe_queue("rec", "*")
    cmds = cp.subscribe_queue("cmd")
    wall_t0_ns = cfg.wall_t0_ns
    if not wall_t0_ns:
        wall_t0_ns = time.time_ns()
        log.warning("config.json has no wall_t0_ns: the recording's wall-clock start is the recorder's own")
    fox = None
    try:
        from recorder.foxglove import FoxgloveScene
        fox = FoxgloveScene(cfg.scenario, cfg.options.get("vve"), wall_t0_ns)
    except Exception as exc:  # the recording goes on with the rig's own channels
        log.warning("no Foxglove channels in this recording: %s: %s", type(exc).__name__, exc)
    rec = McapRecorder(Path(cfg.run_dir), cfg.can.channel, wall_t0_ns=wall_t0_ns, foxglove=fox,
                       lockstep_processes=cfg.lockstep_processes)
    freeze_long_lived()   # the writer, schemas and Foxglove scene live for the run (runtime.gc_pauses)
    expected: dict[str, int] | None = None
    finish_deadline = None
    missing: dict[str, int] = {}
    trim = _malloc_trim()
    last_trim = time.monotonic()
    try:
        cp.put_json({"state": "ready", "pid": os.getpid()}, "health", "recorder")
        last_health = time.monotonic()
        while True:
            try:
                key, payload = recs.get(timeout=0.05)
                rec.add_batch(key_source(key), payload)
            except queue.Empty:
                rec.close_chunk_if_old()   # a pause: what came is on the disk within CHUNK_MAX_AGE_S
            depth = recs.qsize()
            if depth > rec.queue_peak_batches:
                rec.queue_peak_batches = depth
            if trim is not None and depth < TRIM_BELOW_BATCHES and time.monotonic() - last_trim >= TRIM_EVERY_S:
                trim(0)   # what a drained backlog freed goes back to the kernel (see the module docstring)
                rec.memory_trims += 1
                last_trim = time.monotonic()
            while True:
                try:
                    _k, c = cmds.get_nowait()
                except queue.Empty:
                    break
                cmd = json.loads(c)
                if cmd.get("op") == "finish":
                    expected = {k: int(v) for k, v in cmd.get("expected_records", {}).items()}
                    finish_deadline = time.monotonic() + FINISH_TIMEOUT_S
            if time.monotonic() - last_health > 0.25 and expected is None:
                cp.put_json({"state": "ready" if not stop["now"] else "stopping", "pid": os.getpid()},
                            "health", "recorder")
                last_health = time.monotonic()
            if expected is not None:
                missing = {s: n - rec.per_source[s] for s, n in expected.items() if rec.per_source[s] < n}
                if not missing or time.monotonic() > finish_deadline:
                    break
            elif stop["now"] or os.getppid() == 1:
                # Stopped without a finish (the supervisor died or was interrupted): keep what came.
                while True:
                    try:
                        key, payload = recs.get_nowait()
                    except queue.Empty:
                        break
                    rec.add_batch(key_source(key), payload)
                break
    finally:
        rec.close()
        if missing:
            log.error("records missing at close (process: count): %s", missing)
        cp.put_json({**rec.report(), "missing": missing, "nice": os.nice(0)}, "report", "recorder")
        time.sleep(0.05)
        cp.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
