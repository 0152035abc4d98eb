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
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from rig.dask_executor import open_executor
from rig.runner import OptionError, PlannedRun, check_jobs, check_out, check_scenario, default_jobs, run_all
from runtime.output_dir import make_output_dir


@dataclass
class CatalogueOptions:
    out: Path
    scenarios: list[str] | None = None  # None: every file with catalogue = true
    jobs: int = 0
    progress: bool = True
    replace: bool = False               # ``out`` holds an earlier catalogue: remove it first
    executor: str | None = None         # None or "local": this machine's cores; "dask://HOST:PORT": a Dask cluster
    sensor: str | None = None           # --sensor ideal|lidar for every run (None: each scenario's own)
    occlusion: str | None = None        # --occlusion on|off for every run (None: each scenario's own)

    def up_args(self) -> tuple[str, ...]:
        """What every run's ``rig up`` is given beside its scenario."""
        return ((("--sensor", self.sensor) if self.sensor else ())
                + (("--occlusion", self.occlusion) if self.occlusion else ()))


def catalogue_scenarios() -> list[str]:
    from runtime.scenario import SCENARIO_DIR, load_scenario
    names = []
    for path in sorted(SCENARIO_DIR.glob("*.toml")):
        if load_scenario(str(path)).catalogue:
            names.append(path.stem)
    return names


def _summary_columns(s: dict) -> dict:
    """A catalogue row's columns from a run's ``summary.json``."""
    return dict(verdict=s["verdict"], reason=s["reason"], collision=s["collision"],
                min_distance_m=s["min_distance_m"],
                first_intervention_t_s=(s.get("ecu") or {}).get("first_intervention_t_s"), sim_time_s=s["sim_time_s"])


def planned_runs(out: Path, names: list[str], up_args: tuple[str, ...] = ()) -> list[PlannedRun]:
    """Each scenario without (``--no-safety``) and with the safety layer, in ``OUT/NAME_[no_]safety``."""
    return [PlannedRun(out / f"{n}_{'safety' if safety else 'no_safety'}",
                       ("--scenario", n, "--quiet", *up_args, *([] if safety else ["--no-safety"])),
                       {"scenario": n, "safety": safety})
            for n in names for safety in (False, True)]


def check_options(opts: CatalogueOptions) -> list[str]:
    """The scenarios to run, each file checked as ``rig up`` checks it, and the other options, before
    any run starts. :class:`~rig.runner.OptionError` names the option."""
    if opts.scenarios:
        for i, n in enumerate(opts.scenarios):
            if n in opts.scenarios[:i]:
                raise OptionError(f"--scenarios: {n!r} is given twice")
            check_scenario(n, "--scenarios")
        names = list(opts.scenarios)
    else:
        names = catalogue_scenarios()
        for n in names:
            check_scenario(n, "catalogue scenario")
    check_jobs(opts.jobs)
    if opts.sensor not in (None, "ideal", "lidar"):
        raise OptionError(f"--sensor: expected ideal or lidar, got {opts.sensor!r}")
    if opts.occlusion not in (None, "on", "off"):
        raise OptionError(f"--occlusion: expected on or off, got {opts.occlusion!r}")
    check_out(opts.out, "catalogue", opts.replace)
    return names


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
    try:
        names = check_options(opts)   # before any run, and before the folder is made
        executor = open_executor(opts.executor, opts.jobs)
    except OptionError as exc:
        print(f"rig catalogue: {exc}", file=sys.stderr)
        return 2
    make_output_dir(opts.out, "catalogue", opts.replace)
    jobs = default_jobs(opts.jobs)
    plan = planned_runs(opts.out, names, opts.up_args())
    where = executor.describe() if executor else f"{jobs} in parallel"
    given = f" ({' '.join(opts.up_args())})" if opts.up_args() else ""
    print(f"catalogue: {len(names)} scenarios x safety off/on = {len(plan)} runs{given}, {where} -> {opts.out}",
          file=sys.stderr)
    t0 = time.monotonic()
    if executor:
        with executor:
            rows = executor.run_all(plan, _summary_columns, progress=opts.progress, wall_digits=1, t0=t0)
    else:
        rows = run_all(plan, _summary_columns, jobs=jobs, progress=opts.progress, wall_digits=1, t0=t0)
    found = finding(rows)
    print(write_table(rows, found, opts.out))
    print(f"wrote table.md and results.json in {opts.out} ({time.monotonic() - t0:.0f} s)")
    if any(r["verdict"] == "error" for r in rows):
        for r in rows:
            if r["verdict"] == "error":
                print(f"{r['run_dir']}: rig error: {r.get('reason')}", file=sys.stderr)
        return 2
    return 0 if all(ok for ok, _ in found.values()) else 1
