"""The recorder's own cost per record: ``python -m recorder.cost RUN_DIR [--reps N] [--before FILE]``.

Replays a finished run's records through the recorder's file side (:class:`recorder.main.McapRecorder`)
in batches as the processes publish them (one per process and tick), once without and once with
the Foxglove channels, and prints the CPU time of ``add_batch`` per record it received (the thread's
CPU time, so other processes on the machine do not count) and the size of the file it writes.
``--before FILE`` replays the same batches also through the ``McapRecorder`` of another version of
``recorder/main.py`` (``git show REV:recorder/main.py > FILE``), constructed as ``McapRecorder(dir,
channel)``. Every live run also reports the same figure (``summary.json``: ``recorder.cpu_us_per_record_in``),
there with the Zenoh transport and on a machine the other processes share.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader

from recorder.foxglove import FoxgloveScene
from recorder.main import McapRecorder
from runtime.control_plane import encode_records
from runtime.run_config import RunConfig

PLANT_CAN = {"VehicleDynamics", "VehicleMotion", "WheelSpeeds", "VehiclePosition", "VehicleHeading"}


def _source(topic: str, data: bytes) -> str:
    """The process that published a record (its batch)."""
    if topic.startswith("/can/"):
        return "plant" if topic[5:] in PLANT_CAN else "ecu"
    if topic == "/udp/EgoState":
        return "ecu"
    if topic.startswith("/telemetry/"):
        return topic.split("/")[2]
    if topic.startswith("/e2e/"):
        return topic.split("/")[3]
    if topic == "/events":
        return str(json.loads(data).get("source", "world"))
    if topic.startswith("/gnss/"):
        return "gnss"
    return "world"   # /udp/ObjectList, /world/*


def batches(run_dir: Path) -> list[tuple[str, bytes]]:
    """The run's records (not the Foxglove ones, which the recorder makes) as the batches they came in."""
    out, cur, key = [], [], None
    with open(Path(run_dir) / "run.mcap", "rb") as f:
        for _s, channel, m in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic.startswith("/foxglove/"):
                continue
            k = (m.publish_time, _source(channel.topic, m.data))
            if k != key and cur:
                out.append((key[1], encode_records(cur)))
                cur = []
            key = k
            cur.append((channel.topic, m.publish_time, m.data))
    if cur:
        out.append((key[1], encode_records(cur)))
    return out


def _load_recorder_class(path: Path):
    spec = importlib.util.spec_from_file_location("recorder_before", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.McapRecorder


def replay(run_dir: Path, kind, work: Path) -> dict:
    """One replay: ``kind`` False (without the Foxglove channels), True (with them) or an older
    ``McapRecorder`` class."""
    cfg = RunConfig.read(Path(run_dir) / "config.json")
    t0 = cfg.wall_t0_ns or time.time_ns()
    out = Path(tempfile.mkdtemp(dir=work))
    if isinstance(kind, bool):
        fox = FoxgloveScene(cfg.scenario, cfg.options.get("vve"), t0) if kind else None
        rec = McapRecorder(out, cfg.can.channel, wall_t0_ns=t0, foxglove=fox)
    else:
        rec = kind(out, cfg.can.channel)
    c0 = time.thread_time()
    for source, batch in _BATCHES[run_dir]:
        rec.add_batch(source, batch)
    cpu_s = time.thread_time() - c0   # this thread's CPU time: other processes on the machine do not count
    rec.close()
    n_in = sum(rec.per_source.values())
    return {"cpu_us_per_record": 1e6 * cpu_s / n_in, "records_in": n_in,
            "records_written": sum(rec.per_topic.values()), "mcap_bytes": (out / "run.mcap").stat().st_size}


_BATCHES: dict[Path, list] = {}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m recorder.cost", description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--reps", type=int, default=5, help="replays of each kind; the median is printed")
    ap.add_argument("--before", type=Path, default=None,
                    help="another version's recorder/main.py to replay too (git show REV:recorder/main.py)")
    args = ap.parse_args(argv)
    _BATCHES[args.run_dir] = batches(args.run_dir)
    print(f"{args.run_dir}: {len(_BATCHES[args.run_dir])} batches")
    kinds = {"without the Foxglove channels": False, "with the Foxglove channels": True}
    if args.before is not None:
        kinds = {f"before ({args.before})": _load_recorder_class(args.before), **kinds}
    with tempfile.TemporaryDirectory() as work:
        got = {name: [] for name in kinds}
        for _ in range(args.reps):
            for name, kind in kinds.items():   # interleaved: a busy spell of the machine hits them all
                got[name].append(replay(args.run_dir, kind, Path(work)))
        for name, runs in got.items():
            us = [r["cpu_us_per_record"] for r in runs]
            r = runs[0]
            print(f"  {name}: {statistics.median(us):.1f} us CPU per record received (min {min(us):.1f}, "
                  f"max {max(us):.1f}); {r['records_in']} records in, {r['records_written']} written, "
                  f"run.mcap {r['mcap_bytes'] / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
