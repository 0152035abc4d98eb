"""Whether this tree records the same as another: lockstep runs of scenarios from both trees, and
every recorded message compared, decoded. The check that a speed change changed no result.

    python benchmarks/records_equal.py --baseline SRC [--scenarios fars145,crosswalk_agent,...]

``SRC`` is another source tree of the rig (``git worktree add /tmp/base COMMIT``). Each scenario
runs once per tree (``python -m rig.cli up`` with that tree first on the path, from a neutral
folder). Every JSON channel of ``run.mcap`` is compared message by message, in log order; the
ECU telemetry's fields whose name holds ``time`` are wall-clock measurements and left out, as are
the ``/foxglove/`` channels (their stamps are the wall clock's). Exit status 1 if any scenario
differs, with the first difference per channel printed.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from mcap.reader import make_reader

HERE = Path(__file__).resolve().parents[1]
# scenarios that between them run every controller, sensor mode and world metric of the catalogue
DEFAULT_SCENARIOS = ("fars145", "fars310_parked_cars", "fig4_18_dynamic_obstacle", "fig4_17_three_obstacles",
                     "crosswalk_agent", "vve_bicyclist_lane_change", "highway3_report", "lane_change")


def run(src: Path, scenario: str, out: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(src) + (os.pathsep + os.environ["PYTHONPATH"]
                                                  if os.environ.get("PYTHONPATH") else ""))
    p = subprocess.run([sys.executable, "-m", "rig.cli", "up", "--scenario", scenario, "--out", str(out), "--quiet"],
                       env=env, cwd=tempfile.gettempdir(), capture_output=True, text=True)
    if not (out / "run.mcap").is_file():
        raise SystemExit(f"{scenario} ({src}): no run.mcap (exit {p.returncode}):\n{p.stderr[-2000:]}")


def records(path: Path) -> dict[str, list]:
    per: dict[str, list] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.topic.startswith("/foxglove/"):
                continue
            rec = json.loads(message.data)
            if channel.topic.startswith("/telemetry/ecu"):
                rec = {k: v for k, v in rec.items() if "time" not in k}
            per.setdefault(channel.topic, []).append(rec)
    return per


def differences(a: dict[str, list], b: dict[str, list]) -> list[str]:
    out = [f"channels only in one run: {sorted(set(a) ^ set(b))}"] if set(a) != set(b) else []
    for topic in sorted(set(a) & set(b)):
        x, y = a[topic], b[topic]
        if x != y:
            n = next((i for i, (p, q) in enumerate(zip(x, y)) if p != q), min(len(x), len(y)))
            out.append(f"{topic}: {len(x)} against {len(y)} messages, the first difference at message {n}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", required=True, metavar="SRC", help="another source tree of the rig")
    ap.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS), help="comma-separated scenario names")
    args = ap.parse_args()
    base = Path(args.baseline).resolve()
    if not (base / "rig" / "cli.py").is_file():
        raise SystemExit(f"--baseline {args.baseline}: not a source tree of the rig (no rig/cli.py)")
    tmp = Path(tempfile.mkdtemp(prefix="records_equal_"))
    differ = 0
    for scenario in [s for s in args.scenarios.split(",") if s]:
        run(HERE, scenario, tmp / "this" / scenario)
        run(base, scenario, tmp / "base" / scenario)
        a, b = records(tmp / "this" / scenario / "run.mcap"), records(tmp / "base" / scenario / "run.mcap")
        diff = differences(a, b)
        n = sum(len(v) for v in a.values())
        print(f"{scenario}: {'the same' if not diff else 'DIFFERENT'} ({len(a)} channels, {n} messages)", flush=True)
        for line in diff:
            print(f"  {line}")
        differ += bool(diff)
    print(f"{differ} of {len(args.scenarios.split(','))} scenarios differ; the runs are in {tmp}")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
