"""Lockstep real-time factor, start-up, catalogue wall time and real-time deadline misses of
`rig up`, measured by running it.

    python benchmarks/rig_timing.py [--scenario fars145] [--lockstep-runs 3] [--realtime-runs 2]
                                    [--barriers udp,zenoh] [--rate-scales 1,10]
                                    [--baseline SRC] [--catalogue [ROUNDS]]

Prints, per run, the real-time factor (simulated / wall time of the run phase), the start-up
(from the start of the `rig up` process, the interpreter's own start included, to lockstep tick
0: ``startup_wall_time_s``) and the time outside the run phase; in real time, each process's
deadline misses, miss rate and lateness (median, p99, max). With two barriers (``rig up
--lockstep-barrier``) the lockstep runs alternate between them, so that the machine's load falls on
both alike, and the ratio of their median real-time factors is printed. The processes' own CPU time
per frame in ``step()`` (each process's report) gives the compute limit the run is measured
against, from the same runs. Each real-time run has a bare 100 Hz loop (the same clock code, no
work) beside it, and the rig's miss rate is printed against the loop's.

``--baseline SRC``: another source tree of the rig (``git worktree add /tmp/base COMMIT``) whose
lockstep runs (and catalogue, with ``--catalogue``) alternate with this tree's, run the same way
(``python -m rig.cli`` with that tree first on the path), and the ratios are printed.
``--catalogue [ROUNDS]``: times ``rig catalogue`` (26 runs) per tree, one after the other (the
baseline first), ROUNDS times (default 1), and prints the median ratio and each round's.
The machine's load average is printed beside each part: these machines are shared.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _rig_cmd(src: Path) -> tuple[list[str], dict]:
    """``python -m rig.cli`` from the source tree ``src`` (not a console-script shim: pyenv's
    adds 0.1 s of its own to every start)."""
    env = dict(os.environ, PYTHONPATH=str(src) + (os.pathsep + os.environ["PYTHONPATH"]
                                                  if os.environ.get("PYTHONPATH") else ""))
    return [sys.executable, "-m", "rig.cli"], env


def rig_up(out: Path, *args: str, src: Path = HERE) -> dict:
    """One `rig up`; its summary, with ``first_tick_seen_s``: from starting the command to reading
    its progress line of t = 0 (printed once tick 0 is acknowledged), the same for any tree."""
    cmd, env = _rig_cmd(src)
    t0 = time.monotonic()
    p = subprocess.Popen(cmd + ["up", "--out", str(out), *args], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True, env=env, cwd=src)
    first = None
    err = []
    for line in p.stderr:
        if first is None and line.startswith("t=") and line[2:].lstrip().startswith("0.00 s"):
            first = time.monotonic() - t0
        err.append(line)
    p.wait()
    if not (out / "summary.json").exists():
        raise SystemExit(f"rig error ({src}):\n{''.join(err[-30:])}")
    return {**json.loads((out / "summary.json").read_text()), "first_tick_seen_s": first}


def rig_catalogue(out: Path, src: Path) -> float:
    cmd, env = _rig_cmd(src)
    t0 = time.monotonic()
    p = subprocess.run(cmd + ["catalogue", "--out", str(out), "--quiet"], capture_output=True, text=True,
                       env=env, cwd=src)
    wall = time.monotonic() - t0
    if p.returncode not in (0, 1):
        raise SystemExit(f"rig catalogue ({src}) failed:\n{p.stderr[-2000:]}")
    return wall


def load() -> str:
    return "load " + "/".join(f"{v:.1f}" for v in os.getloadavg())


BARE_LOOP_MAX_S = 120.0


def bare_loop(max_s: float, rt_priority: int) -> int:
    """A 100 Hz loop on runtime.clock.Ratekeeper doing nothing, until a line on stdin (or
    ``max_s``), at the rig's scheduling (``rig up --rt-priority``: the same policy as the rig's
    loops, so that like is compared with like); prints its clock statistics as JSON."""
    import select
    from runtime.clock import Ratekeeper
    from runtime.realtime_priority import raise_to_realtime
    scheduling = raise_to_realtime(rt_priority, "the bare loop")
    rk = Ratekeeper(100.0)
    end = time.monotonic() + max_s
    while time.monotonic() < end:
        rk.wait()
        if select.select([sys.stdin], [], [], 0)[0]:
            break
    print(json.dumps({**rk.stats.summary(), "scheduling": scheduling}))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="fars145")
    ap.add_argument("--lockstep-runs", type=int, default=3)
    ap.add_argument("--realtime-runs", type=int, default=2)
    ap.add_argument("--barriers", default="udp", help="lockstep barriers to compare, comma-separated (udp, zenoh)")
    ap.add_argument("--rate-scales", default="1", help="real-time runs at these --rate-scale values (e.g. 1,10)")
    ap.add_argument("--baseline", metavar="SRC", help="another source tree of the rig to compare with, run alternately")
    ap.add_argument("--catalogue", type=int, nargs="?", const=1, default=0, metavar="ROUNDS",
                    help="also time `rig catalogue` (per tree, one after the other, ROUNDS times; default 1)")
    ap.add_argument("--rt-priority", type=int, default=None, metavar="P",
                    help="real-time runs: `rig up --rt-priority P` (default: rig up's own), the bare loop alike")
    ap.add_argument("--bare-loop", type=float, default=None, metavar="S", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.rt_priority is None:
        from runtime.realtime_priority import DEFAULT_PRIORITY
        args.rt_priority = DEFAULT_PRIORITY
    if args.bare_loop is not None:
        return bare_loop(args.bare_loop, args.rt_priority)
    args.rate_scales = [int(v) for v in args.rate_scales.split(",") if v]
    barriers = [b for b in args.barriers.split(",") if b]
    trees = {"this tree": HERE}
    if args.baseline:
        trees["baseline"] = Path(args.baseline).resolve()
        if not (trees["baseline"] / "rig" / "cli.py").is_file():
            raise SystemExit(f"--baseline {args.baseline}: not a source tree of the rig (no rig/cli.py)")
    variants = [(t, b) for b in barriers for t in trees]
    tmp = Path(tempfile.mkdtemp(prefix="rig_timing_"))
    rtf: dict[tuple, list[float]] = {v: [] for v in variants}
    outside: dict[tuple, list[float]] = {v: [] for v in variants}
    startup: dict[tuple, list[float]] = {v: [] for v in variants}
    step_us: dict[tuple, list[dict]] = {v: [] for v in variants}
    run_cpu: dict[tuple, list[dict]] = {v: [] for v in variants}
    if args.lockstep_runs:
        print(f"lockstep runs of {args.scenario}, {load()}", flush=True)
    for i in range(args.lockstep_runs):
        for v in variants:
            tree, b = v
            s = rig_up(tmp / f"lockstep_{b}{i}_{tree.replace(' ', '_')}", "--scenario", args.scenario,
                       "--lockstep-barrier", b, src=trees[tree])
            rtf[v].append(s["realtime_factor"])
            outside[v].append(s["total_wall_time_s"] - s["run_wall_time_s"])
            if s["first_tick_seen_s"] is not None:
                startup[v].append(s["first_tick_seen_s"])
            step_us[v].append({p: c.get("step_cpu_time_us") for p, c in s["clocks"].items()})
            if s.get("run_cpu_per_frame_ms"):
                run_cpu[v].append(s["run_cpu_per_frame_ms"])
            own = s.get("startup_wall_time_s")
            print(f"lockstep run {i} ({tree}, {b} barrier): verdict {s['verdict']}, simulated {s['sim_time_s']:.2f} s "
                  f"in {s['run_wall_time_s']:.2f} s, real-time factor {s['realtime_factor']:.2f}; start-up "
                  f"{s['first_tick_seen_s'] or float('nan'):.2f} s to the progress line of t = 0"
                  + (f" ({own:.2f} s to tick 0, the summary's own)" if own is not None else "")
                  + f"; outside the run phase {outside[v][-1]:.2f} s", flush=True)
    if args.lockstep_runs:
        print(f"({load()})")
    for v in variants:
        if rtf[v]:
            print(f"{v[0]}, {v[1]} barrier: lockstep real-time factor median {statistics.median(rtf[v]):.2f} "
                  f"(min {min(rtf[v]):.2f}, max {max(rtf[v]):.2f}); start-up median "
                  f"{statistics.median(startup[v] or [float('nan')]):.2f} s (min {min(startup[v] or [float('nan')]):.2f}); outside the run phase "
                  f"median {statistics.median(outside[v]):.2f} s")
    for v in variants:
        runs = [r for r in step_us[v] if r and all(x is not None for x in r.values())]
        if not runs or not rtf[v]:
            continue
        per = {p: statistics.median(r[p] for r in runs) for p in runs[0]}
        total_ms = sum(per.values()) / 1000
        limit = 10.0 / total_ms
        print(f"{v[0]}, {v[1]} barrier: the processes' own work per 10 ms frame (CPU in step(), the sends it "
              f"makes included, medians over runs): " + ", ".join(f"{p} {x:.0f} us" for p, x in sorted(per.items()))
              + f"; {total_ms:.2f} ms in all: a one-core limit of {limit:.1f}x real time (two cores, the "
              f"processes side by side: {10.0 / (max(per.values()) / 1000):.1f}x); the lockstep run reaches "
              f"{statistics.median(rtf[v]) / limit:.2f} of the one-core limit")
    for v in variants:
        if run_cpu[v]:
            per = {p: statistics.median(r.get(p, 0.0) for r in run_cpu[v]) for p in run_cpu[v][0]}
            total = sum(per.values())
            print(f"{v[0]}, {v[1]} barrier: CPU per 10 ms frame in the run phase, every process and all its threads "
                  f"(summary run_cpu_per_frame_ms, medians): " + ", ".join(f"{p} {x:.2f} ms" for p, x in
                                                                         sorted(per.items(), key=lambda i: -i[1]))
                  + f"; {total:.2f} ms in all: {os.cpu_count()} cores allow at most "
                  f"{10.0 * (os.cpu_count() or 1) / total:.1f}x real time")
    if len(barriers) == 2:
        for tree in trees:
            a, z = (tree, barriers[0]), (tree, barriers[1])
            if rtf[a] and rtf[z]:
                print(f"{tree}: ratio of median real-time factors, {barriers[0]} / {barriers[1]}: "
                      f"{statistics.median(rtf[a]) / statistics.median(rtf[z]):.2f}")
    if args.baseline and args.lockstep_runs:
        for b in barriers:
            a, z = ("this tree", b), ("baseline", b)
            print(f"this tree / baseline ({b} barrier): real-time factor {statistics.median(rtf[a]) / statistics.median(rtf[z]):.2f}x, "
                  f"start-up {statistics.median(startup[a]) / statistics.median(startup[z]):.2f}x, outside the run "
                  f"phase {statistics.median(outside[a]) / statistics.median(outside[z]):.2f}x")
            # CPU time is what a loaded machine disturbs least: the trees' cost, whatever the wall clock did
            if run_cpu[a] and run_cpu[z]:
                cpu = [statistics.median(sum(r.values()) for r in run_cpu[v]) for v in (a, z)]
                print(f"this tree / baseline ({b} barrier): CPU per frame in the run phase, all processes, "
                      f"{cpu[0]:.2f} ms against {cpu[1]:.2f} ms: {cpu[0] / cpu[1]:.2f}x")
    if args.catalogue:
        walls: dict[str, list[float]] = {tree: [] for tree in trees}
        for r in range(args.catalogue):
            for tree, src in reversed(list(trees.items())):   # the baseline first: a warm cache favours the later
                print(f"rig catalogue ({tree}, round {r + 1}), {load()}", flush=True)
                walls[tree].append(rig_catalogue(tmp / f"catalogue_{tree.replace(' ', '_')}_{r}", src))
                print(f"rig catalogue ({tree}, round {r + 1}): {walls[tree][-1]:.1f} s wall ({load()})", flush=True)
        for tree, w in walls.items():
            print(f"rig catalogue ({tree}): median {statistics.median(w):.1f} s wall over {len(w)} round(s) "
                  f"({', '.join(f'{x:.1f}' for x in w)})")
        if "baseline" in walls:
            ratios = [a / b for a, b in zip(walls["this tree"], walls["baseline"])]
            print(f"rig catalogue wall time, this tree / baseline: median {statistics.median(ratios):.2f} "
                  f"(rounds: {', '.join(f'{x:.2f}' for x in ratios)})")
    for scale in args.rate_scales:
        frames = misses = 0
        bare_frames = bare_misses = 0
        for i in range(args.realtime_runs):
            # a bare 100 Hz loop beside the run, on the same clock code, for as long as the run goes:
            # what the machine itself allows a process that does nothing
            bare = subprocess.Popen([sys.executable, __file__, "--bare-loop", str(BARE_LOOP_MAX_S),
                                     "--rt-priority", str(args.rt_priority)],
                                    stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True)
            s = rig_up(tmp / f"realtime{scale}_{i}", "--scenario", args.scenario, "--realtime",
                       "--rate-scale", str(scale), "--rt-priority", str(args.rt_priority), "--quiet")
            out, _ = bare.communicate("stop\n", timeout=60)
            b = json.loads(out)
            print(f"realtime run {i} at --rate-scale {scale}: verdict {s['verdict']}, "
                  f"real-time factor {s['realtime_factor']:.3f}; scheduling: "
                  + ", ".join(f"{n} {w}" for n, w in sorted((s.get("scheduling") or {}).items()))
                  + f"; the bare loop {b.get('scheduling', 'normal')}")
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
            ratio = (f"{rate / bare_rate:.2f}x the bare loop's" if bare_rate else
                     "neither missed" if not misses else "the bare loop missed none")
            print(f"realtime deadline-miss rate at --rate-scale {scale}: rig {misses}/{frames} = {100 * rate:.3f} % "
                  f"per process, bare loop {bare_misses}/{bare_frames} = {100 * bare_rate:.3f} % ({ratio})")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
