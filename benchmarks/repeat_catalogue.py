"""Repeatability: the catalogue N times in lockstep, and every table and recording compared.

    python benchmarks/repeat_catalogue.py --n 20 [--out DIR] [--against EARLIER_CATALOGUE_DIR] [--minutes M]
                                          [--scenarios S1,S2]

Runs ``rig catalogue --out DIR/run_<i>`` N times (``--against`` counts an earlier catalogue folder,
such as CI's, as the first), then checks that every repeat equals the first:

* ``table.md`` byte for byte, and ``results.json`` apart from wall-clock columns;
* every run's ``run.mcap``: per channel, the same messages in the same order, each with the same
  simulated time (``publish_time``) and the same data, apart from the fields that measure the
  machine (named ``*_time_us``: the controllers' solve and update times, ``WALL_CLOCK_SUFFIX``) and the wall-clock stamps inside Foxglove's messages (decoded
  with the schema stored in the file, their ``timestamp`` fields left out); a message's
  ``log_time`` is wall-clock by design.

``--minutes`` stops starting new repeats after that long (said so in the result). Prints per repeat
its wall time and what differed; exit 0 when every repeat is identical, 1 when one is not.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from mcap.reader import make_reader

# Fields that measure the machine, not the run: the ECU's telemetry names its controllers' wall-clock
# durations *_time_us (safety_solve_time_us, safety_update_time_us, ...); a new controller that
# follows the convention needs no entry here (report_hoclf_hocbf_qp's update time once failed CI's repeat)
WALL_CLOCK_SUFFIX = "_time_us"
WALL_CLOCK_COLUMNS = {"wall_s", "run_dir", "realtime_factor"}


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items()
                if not k.endswith(WALL_CLOCK_SUFFIX) and k not in WALL_CLOCK_COLUMNS}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _protobuf_decoder(schema):
    """A function from a message's bytes to its fields as a dict, from the schema in the file."""
    from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    return lambda data: json_format.MessageToDict(cls.FromString(data))


def _without_stamps(obj):
    if isinstance(obj, dict):
        return {k: _without_stamps(v) for k, v in obj.items() if k != "timestamp"}
    if isinstance(obj, list):
        return [_without_stamps(v) for v in obj]
    return obj


def recording_digest(path: Path) -> dict[str, tuple[int, str]]:
    """Per channel: (messages, a digest of their simulated times and data without wall-clock fields)."""
    out: dict[str, list] = {}
    decoders: dict[int, object] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            h = out.setdefault(channel.topic, [0, hashlib.sha256()])
            data = message.data
            if channel.message_encoding == "json":
                try:
                    data = json.dumps(_strip(json.loads(data)), sort_keys=True).encode()
                except ValueError:
                    pass
            elif channel.message_encoding == "protobuf" and schema is not None:
                if schema.id not in decoders:
                    decoders[schema.id] = _protobuf_decoder(schema)
                data = json.dumps(_without_stamps(decoders[schema.id](data)), sort_keys=True).encode()
            h[0] += 1
            h[1].update(message.publish_time.to_bytes(8, "little", signed=True) + data)
    return {t: (n, h.hexdigest()) for t, (n, h) in out.items()}


def catalogue_digest(folder: Path) -> dict:
    results = json.loads((folder / "results.json").read_text())
    return {"table.md": (folder / "table.md").read_text(), "results.json": _strip(results),
            "recordings": {str(p.parent.relative_to(folder)): recording_digest(p)
                           for p in sorted(folder.rglob("run.mcap"))}}


def differences(first: dict, other: dict) -> list[str]:
    diffs = []
    if first["table.md"] != other["table.md"]:
        diffs.append("table.md differs")
    if first["results.json"] != other["results.json"]:
        diffs.append("results.json differs (beyond wall-clock columns)")
    for run in sorted(set(first["recordings"]) | set(other["recordings"])):
        a, b = first["recordings"].get(run), other["recordings"].get(run)
        if a is None or b is None:
            diffs.append(f"{run}: recording missing in one")
            continue
        for topic in sorted(set(a) | set(b)):
            if a.get(topic) != b.get(topic):
                na, nb = (a.get(topic) or (0,))[0], (b.get(topic) or (0,))[0]
                diffs.append(f"{run} {topic}: {na} vs {nb} messages" + ("" if na != nb else ", different content"))
    return diffs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=2, help="catalogue runs in all (default 2)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--against", type=Path, default=None, help="an earlier catalogue folder, counted as the first run")
    ap.add_argument("--minutes", type=float, default=None, help="start no repeat after this long")
    ap.add_argument("--scenarios", default=None, metavar="S1,S2", help="only these (rig catalogue --scenarios)")
    args = ap.parse_args()
    out = args.out or Path(f"/tmp/rig_repeat_{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    exe = shutil.which("rig")
    rig = [exe] if exe else [sys.executable, "-m", "rig.cli"]
    folders = [args.against] if args.against else []
    t_start = time.monotonic()
    result = {"n_asked": args.n, "repeats": []}
    while len(folders) < args.n:
        if args.minutes is not None and time.monotonic() - t_start > args.minutes * 60:
            result["stopped_early"] = f"after {args.minutes:g} min: {len(folders)} of {args.n} runs"
            break
        folder = out / f"run_{len(folders)}"
        t0 = time.monotonic()
        only = ["--scenarios", args.scenarios] if args.scenarios else []
        p = subprocess.run([*rig, "catalogue", "--out", str(folder), "--replace", "--quiet", *only],
                           capture_output=True, text=True)
        print(f"repeat: catalogue {len(folders)} exited {p.returncode} in {time.monotonic() - t0:.0f} s", flush=True)
        if p.returncode == 2:
            print(p.stderr[-2000:], file=sys.stderr)
            return 2
        folders.append(folder)
    first = catalogue_digest(folders[0])
    same = True
    for i, folder in enumerate(folders[1:], start=1):
        diffs = differences(first, catalogue_digest(folder))
        same &= not diffs
        result["repeats"].append({"folder": str(folder), "identical": not diffs, "differences": diffs})
        print(f"repeat {i} against {folders[0]}: " + ("identical" if not diffs else "; ".join(diffs[:10])), flush=True)
    runs = len(first["recordings"])
    channels = sum(len(r) for r in first["recordings"].values())
    result.update(runs_compared=len(folders), recordings_per_catalogue=runs, channels_per_catalogue=channels,
                  identical=same, wall_s=round(time.monotonic() - t_start, 1))
    (out / "repeat.json").write_text(json.dumps(result, indent=2))
    print(f"repeat: {len(folders)} catalogues, {runs} recordings and {channels} channels each: "
          + ("all identical" if same else "NOT identical") + (f" ({result['stopped_early']})" if "stopped_early" in result else ""))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
