"""Reading back a run's recording, also one the recorder never finished (a ``kill -9``).

``recorder.progress`` holds the number of records handed to the MCAP writer so far (little-endian
uint64 at offset 0, rewritten after every batch). It survives a kill -9 in the page cache, so
after a crash the records a stream reader recovers can be compared with what had been written.
"""
from __future__ import annotations

import struct
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

PROGRESS_FILE = "recorder.progress"
PROGRESS = struct.Struct("<Q")
TIME_METADATA = "vve_rig.time"   # MCAP metadata record: {"wall_t0_ns": ...} (log_time = it + publish_time)


def records_written(run_dir: Path) -> int | None:
    """How many records the recorder had handed to the MCAP writer (``recorder.progress``), or
    None when the file is missing or damaged."""
    try:
        data = (Path(run_dir) / PROGRESS_FILE).read_bytes()
    except OSError:
        return None
    return PROGRESS.unpack(data)[0] if len(data) == PROGRESS.size else None


def recovery_report(run_dir: Path) -> dict:
    """What a stream reader gets back from an unfinished ``run.mcap``, against what was written:
    {"complete", "written", "recovered", "recovered_pct"} (``written`` None if unknown)."""
    path = Path(run_dir) / "run.mcap"
    if not path.exists():   # the recorder never started (the run failed before it)
        return {"complete": False, "written": records_written(run_dir), "recovered": 0, "recovered_pct": None,
                "missing": True}
    recovered, complete = recover_messages(path)
    written = records_written(run_dir)
    pct = round(100.0 * len(recovered) / written, 2) if written else None
    return {"complete": complete, "written": written, "recovered": len(recovered), "recovered_pct": pct}


def recover_messages(path: Path) -> tuple[list[tuple[str, int, bytes]], bool]:
    """Every message a possibly unfinished ``run.mcap`` holds, read without seeking.

    Returns ([(topic, t_ns, data)], complete), ``t_ns`` the simulated time (the message's
    ``publish_time``; ``log_time`` is the wall-clock start plus it, and in recordings made before
    the wall-clock start was kept both are the simulated time). ``complete`` is False when the file
    ends early (a recorder that was killed), in which case everything up to the last whole chunk
    is returned. The Foxglove channels' messages (``/foxglove/*``) are protobuf, all others JSON.
    """
    channels: dict[int, str] = {}
    out: list[tuple[str, int, bytes]] = []
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    out.append((channels.get(rec.channel_id, "?"), rec.publish_time, rec.data))
        except (McapError, EOFError, ValueError, struct.error):
            return out, False
    return out, True


def wall_t0_ns(path: Path) -> int | None:
    """The wall-clock start of a recording (ns since the epoch; ``log_time - publish_time`` of every
    message), from its ``vve_rig.time`` metadata record; None when it has none (an older file)."""
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Metadata) and rec.name == TIME_METADATA:
                    return int(rec.metadata["wall_t0_ns"])
                if isinstance(rec, Message):
                    break   # the recorder writes it before any message
        except (McapError, EOFError, ValueError, struct.error, KeyError):
            return None
    return None
