"""The recorder process (the lab's data logger): every record of the run into one ``run.mcap``.

Records arrive over Zenoh in batches from every process (``rig/<run>/rec/<proc>``): each CAN frame
and UDP datagram a process sent, in decoded form, plus telemetry and events. They go into MCAP
channels with JSON Schemas that Foxglove opens, and the CAN frames also into a candump ``can.log``.
Chunks are small (at most 4 KiB, uncompressed) and every batch closes its chunk and goes to the
kernel at once, so a recorder killed mid-run leaves a file from which a non-seeking reader
recovers every record of every batch it had finished (``recover_messages``); ``recorder.progress``
holds that count, and the summary compares the two after a crash.

At the end the supervisor sends ``finish`` with the number of records each process says it
published; the recorder drains until it holds all of them (or a timeout says how many are
missing), closes the file and reports its counts.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import sys
import time
from collections import Counter
from pathlib import Path

import can
from mcap.writer import CompressionType, Writer

from recorder.channels import schema_for
from recorder.recovery import PROGRESS, PROGRESS_FILE
from runtime.control_plane import ControlPlane, decode_records, key_source, open_session
from runtime.run_config import RunConfig

log = logging.getLogger("recorder")

CHUNK_BYTES = 4 * 1024
FINISH_TIMEOUT_S = 10.0


class McapRecorder:
    """Writes records into run.mcap and CAN frames into can.log; pure file I/O, no Zenoh."""

    def __init__(self, run_dir: Path, can_channel: str = "vcan0") -> None:
        self._f = open(run_dir / "run.mcap", "wb")
        self._w = Writer(self._f, chunk_size=CHUNK_BYTES, compression=CompressionType.NONE)
        self._w.start(profile="", library="vve-rig recorder")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: Counter = Counter()
        self.per_topic: Counter = Counter()
        self.per_source: Counter = Counter()
        self.bad_batches = 0
        self._candump = can.CanutilsLogWriter(run_dir / "can.log", channel=can_channel)
        self.records_written = 0
        self._progress_fd = os.open(run_dir / PROGRESS_FILE, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.pwrite(self._progress_fd, PROGRESS.pack(0), 0)
        self._closed = False

    def _channel(self, topic: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            sname, schema = schema_for(topic)
            sid = self._schemas.get(sname)
            if sid is None:
                sid = self._w.register_schema(sname, "jsonschema", json.dumps(schema).encode())
                self._schemas[sname] = sid
            ch = self._w.register_channel(topic, "json", sid)
            self._channels[topic] = ch
        return ch

    def add_batch(self, source: str, batch: bytes) -> None:
        try:
            records = list(decode_records(batch))
        except (ValueError, UnicodeDecodeError) as exc:
            self.bad_batches += 1
            log.warning("dropped a malformed record batch from %s: %s", source, exc)
            return
        for topic, t_ns, data in records:
            ch = self._channel(topic)
            self._w.add_message(ch, log_time=t_ns, data=data, publish_time=t_ns, sequence=self._seq[topic])
            self._seq[topic] += 1
            self.per_topic[topic] += 1
            if topic.startswith("/can/"):
                self._candump_frame(t_ns, data)
        self.per_source[source] += len(records)
        self.records_written += len(records)
        # Each batch closes its chunk and goes to the kernel now, so a kill -9 loses nothing that
        # was counted as written (a batch is one process's records of one tick).
        self._w.flush()
        self._candump.file.flush()
        os.pwrite(self._progress_fd, PROGRESS.pack(self.records_written), 0)

    def _candump_frame(self, t_ns: int, data: bytes) -> None:
        frame = json.loads(data)
        self._candump.on_message_received(can.Message(
            timestamp=t_ns / 1e9, arbitration_id=frame["frame_id"], is_extended_id=False,
            data=bytes.fromhex(frame["data_hex"])))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._w.finish()
            self._f.close()
            self._candump.stop()
            os.close(self._progress_fd)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rig-recorder")
    ap.add_argument("--config", required=True, type=Path)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s recorder %(levelname)s %(message)s")
    cfg = RunConfig.read(args.config)
    stop = {"now": False}
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    cp = ControlPlane(open_session("client", cfg.zenoh_endpoint, cfg.allow_network, cfg.zenoh_auth_file or None), cfg.run_id)
    recs = cp.subscribe_queue("rec", "*")
    cmds = cp.subscribe_queue("cmd")
    rec = McapRecorder(Path(cfg.run_dir), cfg.can.channel)
    expected: dict[str, int] | None = None
    finish_deadline = None
    missing: dict[str, int] = {}
    try:
        cp.put_json({"state": "ready", "pid": os.getpid()}, "health", "recorder")
        last_health = time.monotonic()
        while True:
            try:
                key, payload = recs.get(timeout=0.05)
                rec.add_batch(key_source(key), payload)
            except queue.Empty:
                pass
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
        cp.put_json({"per_topic": dict(rec.per_topic), "per_source": dict(rec.per_source),
                     "missing": missing, "bad_batches": rec.bad_batches}, "report", "recorder")
        time.sleep(0.05)
        cp.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
