"""Lockstep real-time factor and real-time deadline misses of `rig up`, measured by running it.

    python benchmarks/rig_timing.py [--scenario fars145] [--lockstep-runs 3] [--realtime-runs 2]
                                    [--barriers udp,zenoh] [--rate-scales 1,10]

Prints, per run, the real-time factor (simulated / wall time of the run phase) and the time
outside it (start-up and shutdown) and, in real time, each process's deadline misses, miss rate
and lateness (median, p99, max). With two barriers (``rig up --lockstep-barrier``) the lockstep
runs alternate between them, so that the machine's load falls on both alike, and the ratio of
their median real-time factors is printed. The processes' own CPU time per frame in ``step()``
(each process's report) gives the compute limit the run is measured against, from the same runs.
Each real-time run has a bare 100 Hz loop (the same
clock code, no work) beside it, and the rig's miss rate is printed against the loop's.
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def rig_up(out: Path, *args: str) -> dict:
    exe = shutil.which("rig")
    cmd = ([exe] if exe else [sys.executable, "-m", "rig.cli"]) + ["up", "--out", str(out), "--quiet", *args]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode == 2:
        raise SystemExit(f"rig error:\n{p.stderr}")
    return json.loads((out / "summary.json").read_text())


BARE_LOOP_MAX_S = 120.0


def bare_loop(max_s: float) -> int:
    """A 100 Hz loop on runtime.clock.Ratekeeper doing nothing, until a line on stdin (or
    ``max_s``); prints its clock statistics as JSON."""
    import select
    from runtime.clock import Ratekeeper
    rk = Ratekeeper(100.0)
    end = time.monotonic() + max_s
    while time.monotonic() < end:
        rk.wait()
        if select.select([sys.stdin], [], [], 0)[0]:
            break
    print(json.dumps(rk.stats.summary()))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="fars145")
    ap.add_argument("--lockstep-runs", type=int, default=3)
    ap.add_argument("--realtime-runs", type=int, default=2)
    ap.add_argument("--barriers", default="udp", help="lockstep barriers to compare, comma-separated (udp, zenoh)")
    ap.add_argument("--rate-scales", default="1", help="real-time runs at these --rate-scale values (e.g. 1,10)")
    ap.add_argument("--bare-loop", type=float, default=None, metavar="S", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.bare_loop is not None:
        return bare_loop(args.bare_loop)
    args.rate_scales = [int(v) for v in args.rate_scales.split(",") if v]
    barriers = [b for b in args.barriers.split(",") if b]
    tmp = Path(tempfile.mkdtemp(prefix="rig_timing_"))
    rtf: dict[str, list[float]] = {b: [] for b in barriers}
    outside: dict[str, list[float]] = {b: [] for b in barriers}
    step_us: dict[str, list[dict]] = {b: [] for b in barriers}
    for i in range(args.lockstep_runs):
        for b in barriers:
            s = rig_up(tmp / f"lockstep_{b}{i}", "--scenario", args.scenario, "--lockstep-barrier", b)
            rtf[b].append(s["realtime_factor"])
            outside[b].append(s["total_wall_time_s"] - s["run_wall_time_s"])
            step_us[b].append({p: c.get("step_cpu_time_us") for p, c in s["clocks"].items()})
            print(f"lockstep run {i} ({b} barrier): verdict {s['verdict']}, simulated {s['sim_time_s']:.2f} s in "
                  f"{s['run_wall_time_s']:.2f} s, real-time factor {s['realtime_factor']:.2f}; start-up and "
                  f"shutdown {outside[b][-1]:.2f} s", flush=True)
    for b in barriers:
        if rtf[b]:
            print(f"lockstep real-time factor ({b} barrier): median {statistics.median(rtf[b]):.2f} "
                  f"(min {min(rtf[b]):.2f}, max {max(rtf[b]):.2f}); outside the run phase: median "
                  f"{statistics.median(outside[b]):.2f} s")
    for b in barriers:
        runs = [r for r in step_us[b] if r and all(v is not None for v in r.values())]
        if not runs or not rtf[b]:
            continue
        per = {p: statistics.median(r[p] for r in runs) for p in runs[0]}
        total_ms = sum(per.values()) / 1000
        limit = 10.0 / total_ms
        print(f"the processes' own work per 10 ms frame ({b} barrier; CPU in step(), the sends it makes "
              f"included, medians over runs): " + ", ".join(f"{p} {v:.0f} us" for p, v in sorted(per.items()))
              + f"; {total_ms:.2f} ms in all: a one-core limit of {limit:.1f}x real time (two cores, the "
              f"processes side by side: {10.0 / (max(per.values()) / 1000):.1f}x); the lockstep run reaches "
              f"{statistics.median(rtf[b]) / limit:.2f} of the one-core limit")
    if len(barriers) == 2 and all(rtf[b] for b in barriers):
        a, z = barriers
        print(f"ratio of median real-time factors, {a} / {z}: "
              f"{statistics.median(rtf[a]) / statistics.median(rtf[z]):.2f}")
    for scale in args.rate_scales:
        frames = misses = 0
        bare_frames = bare_misses = 0
        for i in range(args.realtime_runs):
            # a bare 100 Hz loop beside the run, on the same clock code, for as long as the run goes:
            # what the machine itself allows a process that does nothing
            bare = subprocess.Popen([sys.executable, __file__, "--bare-loop", str(BARE_LOOP_MAX_S)],
                                    stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True)
            s = rig_up(tmp / f"realtime{scale}_{i}", "--scenario", args.scenario, "--realtime",
                       "--rate-scale", str(scale))
            out, _ = bare.communicate("stop\n", timeout=60)
            b = json.loads(out)
            print(f"realtime run {i} at --rate-scale {scale}: verdict {s['verdict']}, "
                  f"real-time factor {s['realtime_factor']:.3f}")
            for proc, c in sorted(s["clocks"].items()):
                frames += c["frames"] + c["deadline_misses"]
                misses += c["deadline_misses"]
                print(f"  {proc:<6} frames {c['frames']:>5}  deadline misses {c['deadline_misses']:>3} "
                      f"({100 * c['deadline_miss_rate']:.2f} %)  lateness median {c['lateness_median_ms']:.2f} ms, "
                      f"p99 {c['lateness_p99_ms']:.2f} ms, max {c['lateness_max_ms']:.2f} ms")
            bare_frames += b["frames"] + b["deadline_misses"]
            bare_misses += b["deadline_misses"]
            print(f"  {'bare':<6} frames {b['frames']:>5}  deadline misses {b['deadline_misses']:>3} "
                  f"({100 * b['deadline_miss_rate']:.2f} %)  lateness median {b['lateness_median_ms']:.2f} ms, "
                  f"p99 {b['lateness_p99_ms']:.2f} ms, max {b['lateness_max_ms']:.2f} ms  (a 100 Hz loop beside it)")
        if frames and bare_frames:
            rate, bare_rate = misses / frames, bare_misses / bare_frames
            ratio = f"{rate / bare_rate:.2f}x the bare loop's" if bare_rate else "the bare loop missed none"
            print(f"realtime deadline-miss rate at --rate-scale {scale}: rig {misses}/{frames} = {100 * rate:.3f} % "
                  f"per process, bare loop {bare_misses}/{bare_frames} = {100 * bare_rate:.3f} % ({ratio})")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
