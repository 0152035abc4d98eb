"""How well the ECU's prediction baselines foresee the VRUs: ADE / FDE at 1, 2 and 3 s against the
world's ground truth, over the catalogue's scenarios (lockstep, the ideal object list).

    python benchmarks/vru_prediction.py [--runs DIR] [--out DIR] [--jobs N]

With ``--runs`` it reads run folders already made (each with a run.mcap: a catalogue's
``runs/<scenario>-on`` folders, say); otherwise it runs every catalogue scenario with the safety
layer on into ``--out`` (default: a temporary folder) first. For every VRU record of every object
list (``/udp/ObjectList``, 20 Hz, what the ECU is told) and each horizon h whose end lies in the
run, both predictors (``ecu.prediction``: constant velocity, CTRV with the turn rate estimated
from the object's reports so far) give the positions every 0.1 s up to h; the ground truth is the
world's actor state (``/world/actors``, 100 Hz) at those times. ADE(h): the mean displacement over
those points, FDE(h): at h, both averaged over the samples. Samples of VRUs standing still at
the report (speed below 0.5 m/s) are counted apart: either predictor keeps them where they are.
Prints one table per predictor and horizon, overall and per scenario.
"""
from __future__ import annotations

import argparse
import bisect
import json
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ecu.prediction import TurnRateEstimator, predict_ctrv, predict_cv
from recorder.recovery import recover_messages

HORIZONS_S = (1.0, 2.0, 3.0)
STEP_S = 0.1
VRU_KINDS = ("pedestrian", "bicyclist")
MOVING_MPS = 0.5


def _truth(recs) -> dict[int, tuple[list[float], np.ndarray]]:
    """Per actor id: sorted times [s] and (n, 2) positions while active."""
    out: dict[int, tuple[list[float], list]] = {}
    for topic, t_ns, data in recs:
        if topic != "/world/actors":
            continue
        for a in json.loads(data).get("actors", []):
            if a.get("active", True):
                ts, ps = out.setdefault(int(a["actor_id"]), ([], []))
                ts.append(t_ns / 1e9)
                ps.append((a["x_m"], a["y_m"]))
    return {k: (ts, np.array(ps)) for k, (ts, ps) in out.items()}


def _at(truth: tuple[list[float], np.ndarray], t_s: float) -> np.ndarray | None:
    ts, ps = truth
    i = bisect.bisect_left(ts, t_s - 1e-6)
    if i >= len(ts) or abs(ts[i] - t_s) > 0.006:
        return None
    return ps[i]


def run_errors(run_dir: Path) -> dict:
    """{(predictor, h, moving): [(ade, fde), ...]} for one run."""
    recs, _ = recover_messages(run_dir / "run.mcap")
    truth = _truth(recs)
    est = TurnRateEstimator()
    errors: dict = {}
    for topic, t_ns, data in recs:
        if topic != "/udp/ObjectList":
            continue
        t0 = t_ns / 1e9
        msg = json.loads(data)
        for o in msg.get("objects", []):
            if o["kind"] not in VRU_KINDS or o["object_id"] not in truth:
                continue
            w = est.update(o["object_id"], t0, o["vx_mps"], o["vy_mps"])
            moving = np.hypot(o["vx_mps"], o["vy_mps"]) >= MOVING_MPS
            for h in HORIZONS_S:
                steps = [STEP_S * k for k in range(1, int(round(h / STEP_S)) + 1)]
                gt = [_at(truth[o["object_id"]], t0 + s) for s in steps]
                if any(g is None for g in gt):
                    continue
                gt = np.array(gt)
                for name, pred in (("constant velocity", lambda s: predict_cv(o["x_m"], o["y_m"], o["vx_mps"],
                                                                            o["vy_mps"], s)),
                                   ("CTRV", lambda s: predict_ctrv(o["x_m"], o["y_m"], o["vx_mps"], o["vy_mps"], w,
                                                                   s))):
                    p = np.array([pred(s) for s in steps])
                    d = np.linalg.norm(p - gt, axis=1)
                    errors.setdefault((name, h, bool(moving)), []).append((float(d.mean()), float(d[-1])))
    return errors


def _table(errors: dict, title: str) -> str:
    lines = [title, f"{'predictor':<18} {'h [s]':>5} {'moving: n':>10} {'ADE [m]':>8} {'FDE [m]':>8} "
                    f"{'standing: n':>12} {'ADE [m]':>8} {'FDE [m]':>8}"]
    for name in ("constant velocity", "CTRV"):
        for h in HORIZONS_S:
            row = f"{name:<18} {h:>5.0f}"
            for moving in (True, False):
                e = np.array(errors.get((name, h, moving), []), float).reshape(-1, 2)
                row += f" {len(e):>{10 if moving else 12}d}" + (
                    f" {e[:, 0].mean():>8.3f} {e[:, 1].mean():>8.3f}" if len(e) else f" {'-':>8} {'-':>8}")
            lines.append(row)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=Path, help="folder of run folders (each with run.mcap) to read")
    ap.add_argument("--out", type=Path, help="where to run the catalogue's scenarios (default: a temporary folder)")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args(argv)
    if a.runs is not None:
        folders = sorted(p.parent for p in a.runs.glob("*/run.mcap"))
        if not folders:
            print(f"{a.runs}: no run folders with a run.mcap", file=sys.stderr)
            return 2
    else:
        from rig.catalogue import catalogue_scenarios
        from rig.runner import run_up
        out = a.out or Path(tempfile.mkdtemp(prefix="vru_prediction_"))
        names = catalogue_scenarios()
        print(f"running {len(names)} catalogue scenarios (lockstep, safety layer on) into {out}", file=sys.stderr)

        def one(name: str) -> Path:
            run = run_up(out / name, "--scenario", name, "--quiet")
            print(f"  {name}: exit {run.returncode}, {run.wall_s:.1f} s", file=sys.stderr)
            return out / name
        with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
            folders = [f for f in pool.map(one, names) if (f / "run.mcap").is_file()]
    total: dict = {}
    per_run = {}
    for f in folders:
        e = run_errors(f)
        per_run[f.name] = e
        for k, v in e.items():
            total.setdefault(k, []).extend(v)
    print(_table(total, f"all {len(folders)} runs"))
    for name, e in per_run.items():
        if e:
            print()
            print(_table(e, name))
    return 0


if __name__ == "__main__":
    sys.exit(main())
