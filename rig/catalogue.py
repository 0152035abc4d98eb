"""``rig catalogue``: every catalogue scenario with the safety layer off and on, and the table.

A scenario belongs to the catalogue when its file says ``catalogue = true`` in ``[scenario]``.
Each is run twice as a real ``rig up`` (lockstep, its own processes and links), once with
``--no-safety`` and once as the file says, in parallel on the cores. The finding checked for each:
without the safety layer the run ends in a collision or comes closer than the pass distance to a
VRU; with it the run passes (no collision, every VRU at least that far away, the other pass
criteria met). Writes ``results.json`` and ``table.md``; exit 0 if the finding holds for every
scenario, 1 if not, 2 if a run ended in a rig error.
"""
from __future__ import annotations

import json
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from rig.sweep import _progress, _rig_command


@dataclass
class CatalogueOptions:
    out: Path
    scenarios: list[str] | None = None  # None: every file with catalogue = true
    jobs: int = 0
    progress: bool = True


def catalogue_scenarios() -> list[str]:
    from runtime.scenario import SCENARIO_DIR, load_scenario
    names = []
    for path in sorted(SCENARIO_DIR.glob("*.toml")):
        if load_scenario(str(path)).catalogue:
            names.append(path.stem)
    return names


def run_one(out: Path, scenario: str, safety: bool) -> dict:
    import subprocess
    run_dir = out / f"{scenario}_{'safety' if safety else 'no_safety'}"
    cmd = [*_rig_command(), "up", "--scenario", scenario, "--out", str(run_dir), "--quiet",
           *([] if safety else ["--no-safety"])]
    t0 = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    row = {"scenario": scenario, "safety": safety, "exit_code": p.returncode, "run_dir": str(run_dir),
           "wall_s": round(time.monotonic() - t0, 1)}
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        row.update(verdict="error", reason=(p.stderr.strip().splitlines() or ["no summary.json"])[-1])
        return row
    row.update(verdict=s["verdict"], reason=s["reason"], collision=s["collision"],
               min_distance_m=s["min_distance_m"],
               first_intervention_t_s=(s.get("ecu") or {}).get("first_intervention_t_s"), sim_time_s=s["sim_time_s"])
    return row


def finding(rows: list[dict], min_distance_m: float = 2.0) -> dict[str, tuple[bool, str]]:
    """Per scenario: (holds, why)."""
    out = {}
    for name in dict.fromkeys(r["scenario"] for r in rows):
        off = next(r for r in rows if r["scenario"] == name and not r["safety"])
        on = next(r for r in rows if r["scenario"] == name and r["safety"])
        threat = off["verdict"] != "error" and (off.get("collision") or (off.get("min_distance_m") is not None
                                                                         and off["min_distance_m"] < min_distance_m))
        safe = on["verdict"] == "pass"
        why = []
        if not threat:
            why.append("without the safety layer it is no threat" if off["verdict"] != "error"
                       else f"the run without it failed: {off.get('reason')}")
        if not safe:
            why.append(f"with the safety layer: {on['verdict']}: {on.get('reason')}")
        out[name] = (threat and safe, "; ".join(why) or "holds")
    return out


def _fmt(r: dict) -> str:
    if r["verdict"] == "error":
        return "rig error"
    d = r.get("min_distance_m")
    dist = "-" if d is None else f"{d:.2f} m"
    return f"collision, {dist}" if r.get("collision") else f"{r['verdict']}, {dist}"


def write_table(rows: list[dict], found: dict, out: Path) -> str:
    lines = ["| scenario | safety layer off | safety layer on | finding |", "|---|---|---|---|"]
    for name, (ok, why) in found.items():
        off = next(r for r in rows if r["scenario"] == name and not r["safety"])
        on = next(r for r in rows if r["scenario"] == name and r["safety"])
        lines.append(f"| {name} | {_fmt(off)} | {_fmt(on)} | {'holds' if ok else 'DOES NOT hold: ' + why} |")
    text = "\n".join(lines) + "\n"
    (out / "table.md").write_text(text)
    (out / "results.json").write_text(json.dumps(rows, indent=2))
    return text


def catalogue(opts: CatalogueOptions) -> int:
    names = opts.scenarios or catalogue_scenarios()
    from runtime.scenario import load_scenario
    for n in names:
        load_scenario(n)  # a broken file fails here, with its own error
    opts.out.mkdir(parents=True, exist_ok=True)
    jobs = opts.jobs or max(1, os.cpu_count() or 1)
    grid = [(n, safety) for n in names for safety in (False, True)]
    print(f"catalogue: {len(names)} scenarios x safety off/on = {len(grid)} runs, {jobs} in parallel -> {opts.out}",
          file=sys.stderr)
    rows: list[dict] = []
    lock = threading.Lock()
    t0 = time.monotonic()
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(run_one, opts.out, n, s) for n, s in grid]
        for fut in as_completed(futures):
            with lock:
                rows.append(fut.result())
                if opts.progress:
                    _progress(len(rows), len(grid), sum(r["verdict"] == "error" for r in rows), t0)
    order = {(n, s): i for i, (n, s) in enumerate(grid)}
    rows.sort(key=lambda r: order[(r["scenario"], r["safety"])])
    found = finding(rows)
    print(write_table(rows, found, opts.out))
    print(f"wrote table.md and results.json in {opts.out} ({time.monotonic() - t0:.0f} s)")
    if any(r["verdict"] == "error" for r in rows):
        for r in rows:
            if r["verdict"] == "error":
                print(f"{r['run_dir']}: rig error: {r.get('reason')}", file=sys.stderr)
        return 2
    return 0 if all(ok for ok, _ in found.values()) else 1
