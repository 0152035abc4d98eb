"""Soak: one real-time run of the rig for an hour (or ``--minutes``), each process's memory sampled.

    python benchmarks/soak.py [--minutes 60] [--vrus 40] [--out DIR] [--sample-s 10] [--warmup-min 5]

The run is the soak scenario this script writes (``soak.toml`` in the output folder): ``--vrus``
(40) pedestrians and bicyclists pacing up and down both sides of a 2.3 km road for the whole run
(100, load100's count, is more than the world steps in real time on a loaded 2-core machine), while the ego crawls along it at 0.5 m/s, so that the sensor always has a few VRUs in
range and every link carries its full rate for the whole hour. It runs as a user runs it
(``rig up --realtime``); every ``--sample-s`` the script reads each rig process's resident memory
(VmRSS, /proc) and writes ``memory.csv``.

At the end it prints and writes (``soak.json``) per process: RSS after the warm-up and at the end,
growth in %, the least-squares slope after the warm-up (MB per hour), and PASS when growth stays
within 5 %; and for the run: the verdict, what was lost on each link (sent - received), the
E2E errors, deadline misses and safe-state or stale episodes that the run counted (on a quiet
machine each is a false fault: nothing was injected).
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import random
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULE_NAMES = {"plant.main": "plant", "ecu.main": "ecu", "virtual_env.main": "world", "recorder.main": "recorder",
                "transport.socketcand_server": "canbus"}
GROWTH_LIMIT_PCT = 5.0
ROAD_M = (-100.0, 2200.0)


def soak_scenario(minutes: float, vrus: int = 40, seed: int = 100) -> str:
    """The soak scenario's TOML: ``vrus`` pedestrians and bicyclists (one in five on a bicycle)
    beside a 2.3 km road, each walking its side of the road up and down for the whole run, the
    ego crawling at 0.5 m/s."""
    duration = minutes * 60.0
    rng = random.Random(seed)
    lines = ["# written by benchmarks/soak.py", "[scenario]", 'name = "soak"',
             f'title = "Soak: {vrus} VRUs beside a 2.3 km road for {minutes:g} min"',
             'description = "Many actors in and out of the sensor range for a long real-time run."', f"seed = {seed}",
             "[map]", f'lanes = [{{ id = "north", centerline = [[1.75, {ROAD_M[0]}], [1.75, {ROAD_M[1] + 100}]], '
             'width_m = 3.5 }]', "[ego]", "start = { x_m = 1.75, y_m = -50.0, yaw_rad = 1.5707963 }",
             "start_speed_mps = 0.5", f"route = [[1.75, {ROAD_M[0]}], [1.75, {ROAD_M[1] + 100}]]", "speed_mps = 0.5",
             "[sensor]", "range_m = 60.0", "fov_deg = 120.0", "rate_hz = 20.0",
             "[end]", f"duration_s = {duration}", f"ego_route_progress_m = {ROAD_M[1] + 1000}",
             "[pass]", "min_distance_m = 2.0", "ego_must_finish = false"]
    for i in range(1, vrus + 1):
        bike = i % 5 == 1
        speed = 4.0 if bike else round(rng.uniform(0.8, 1.6), 2)
        side = rng.choice((-1, 1))
        x = round(side * rng.uniform(5.0, 11.0), 2)
        start = round(rng.uniform(*ROAD_M), 1)
        legs = int(speed * duration / (ROAD_M[1] - ROAD_M[0])) + 2   # up and down until the run ends
        ends = [ROAD_M[1], ROAD_M[0]] if rng.random() < 0.5 else [ROAD_M[0], ROAD_M[1]]
        path = [(x, start)] + [(x, ends[k % 2]) for k in range(legs)]
        lines += ["[[actors]]", f"id = {i}", f'kind = "{"bicyclist" if bike else "pedestrian"}"',
                  "path = [" + ", ".join(f"[{px}, {py}]" for px, py in path) + "]",
                  f"start_speed_mps = {speed:.2f}", f"speed_mps = {speed:.2f}", 'trigger = { kind = "time", value = 0.0 }']
    return "\n".join(lines) + "\n"


def rig_pids(run_dir: Path, supervisor_pid: int) -> dict[str, int]:
    """The rig's processes of this run, by name (the supervisor, and each ``python -m MODULE``)."""
    found = {"supervisor": supervisor_pid}
    needle = str(run_dir.resolve())
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if needle not in cmd:
            continue
        m = re.search(r"-m (\S+)", cmd)
        if m and m.group(1) in MODULE_NAMES:
            found[MODULE_NAMES[m.group(1)]] = int(pid)
    return found


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def slope_per_hour(ts: list[float], ys: list[float]) -> float:
    n = len(ts)
    if n < 2:
        return 0.0
    mt, my = sum(ts) / n, sum(ys) / n
    den = sum((t - mt) ** 2 for t in ts)
    return 0.0 if den == 0 else sum((t - mt) * (y - my) for t, y in zip(ts, ys)) / den * 3600.0


def analyse(samples: list[dict], warmup_s: float) -> dict:
    out = {}
    for name in sorted({k for s in samples for k in s if k != "t_s"}):
        pts = [(s["t_s"], s[name]) for s in samples if s.get(name) is not None]
        after = [(t, y) for t, y in pts if t >= warmup_s]
        if len(after) < 2:
            out[name] = {"samples": len(pts), "verdict": "too short"}
            continue
        # the first and the last 3 samples, against a stray spike at either end (the recorder's RSS
        # swings by a chunk's buffer, about 4 MB, between chunk closes and memory trims)
        base = sum(y for _, y in after[:3]) / len(after[:3])
        end = sum(y for _, y in after[-3:]) / len(after[-3:])
        growth = 100.0 * (end - base) / base
        out[name] = {"samples": len(pts), "rss_after_warmup_mb": round(base, 1), "rss_end_mb": round(end, 1),
                     "rss_max_mb": round(max(y for _, y in after), 1), "growth_pct": round(growth, 2),
                     "slope_mb_per_h": round(slope_per_hour([t for t, _ in after], [y for _, y in after]), 2),
                     "verdict": "PASS" if growth <= GROWTH_LIMIT_PCT else "FAIL"}
    return out


def run_faults(summary: dict) -> dict:
    """What the run lost and counted as faults (none was injected)."""
    lost = {f"{kind} {msg}": c["sent"] - c["received"] for kind, msgs in summary.get("links", {}).items()
            for msg, c in msgs.items() if isinstance(c.get("received"), int) and c["sent"] != c["received"]}
    wd = summary.get("watchdogs", {})
    return {"verdict": summary.get("verdict"), "reason": summary.get("reason"), "lost": lost,
            "e2e": summary.get("e2e"), "deadline_misses": summary.get("deadline_misses"),
            "safe_state_frames": {n: (w or {}).get("safe_state_frames") for n, w in wd.items()},
            "recorder_queue_peak_batches": (summary.get("recorder") or {}).get("queue_peak_batches"),
            "sim_time_s": summary.get("sim_time_s"), "realtime_factor": summary.get("realtime_factor")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=None, help="folder (default: a new one under /tmp)")
    ap.add_argument("--sample-s", type=float, default=10.0)
    ap.add_argument("--warmup-min", type=float, default=5.0)
    ap.add_argument("--vrus", type=int, default=40)
    args = ap.parse_args()
    out = args.out or Path(f"/tmp/rig_soak_{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    scenario = out / "soak.toml"
    scenario.write_text(soak_scenario(args.minutes, args.vrus))
    run_dir = out / "run"
    exe = shutil.which("rig")
    cmd = ([exe] if exe else [sys.executable, "-m", "rig.cli"]) + [
        "up", "--scenario", str(scenario), "--realtime", "--out", str(run_dir), "--replace", "--quiet"]
    print(f"soak: {args.minutes:g} min in real time; samples every {args.sample_s:g} s into {out / 'memory.csv'}",
          flush=True)
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, stdout=open(out / "rig_up.stdout.txt", "w"), stderr=open(out / "rig_up.stderr.txt", "w"),
                         stdin=subprocess.DEVNULL, cwd=ROOT)
    samples: list[dict] = []
    next_print = 0.0
    with open(out / "memory.csv", "w", newline="") as f:
        writer = None
        while p.poll() is None:
            t = time.monotonic() - t0
            row = {"t_s": round(t, 1), **{n: rss_mb(pid) for n, pid in rig_pids(run_dir, p.pid).items()}}
            samples.append(row)
            if writer is None and len(row) > 5:
                writer = csv.DictWriter(f, fieldnames=list(row), extrasaction="ignore")
                writer.writeheader()
            if writer is not None:
                writer.writerow(row)
                f.flush()
            if t >= next_print:
                mem = ", ".join(f"{k} {v:.0f} MB" for k, v in row.items() if k != "t_s" and v is not None)
                print(f"soak: t={t / 60:5.1f} min  {mem}", flush=True)
                next_print = t + 300.0
            time.sleep(args.sample_s)
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    result = {"minutes": args.minutes, "exit_code": p.returncode, "wall_s": round(time.monotonic() - t0, 1),
              "memory": analyse(samples, args.warmup_min * 60.0), "run": run_faults(summary)}
    (out / "soak.json").write_text(json.dumps(result, indent=2))
    print(f"soak: rig up exited {p.returncode} after {result['wall_s'] / 60:.1f} min; verdict {result['run']['verdict']}")
    print(f"{'process':<11} {'RSS after warm-up':>17} {'RSS end':>9} {'growth':>8} {'slope':>12}  limit {GROWTH_LIMIT_PCT:g} %")
    for name, m in result["memory"].items():
        if "growth_pct" in m:
            print(f"{name:<11} {m['rss_after_warmup_mb']:>14.1f} MB {m['rss_end_mb']:>6.1f} MB {m['growth_pct']:>7.2f} % "
                  f"{m['slope_mb_per_h']:>7.2f} MB/h  {m['verdict']}")
    r = result["run"]
    print(f"lost: {r['lost'] or 'nothing'}; deadline misses {r['deadline_misses']}; safe-state frames "
          f"{r['safe_state_frames']}; E2E {r['e2e']}; the recorder's queue peaked at "
          f"{r['recorder_queue_peak_batches']} batches")
    ok = p.returncode in (0, 1) and all(m.get("verdict") == "PASS" for m in result["memory"].values())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
