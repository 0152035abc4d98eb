"""``rig sweep``: a grid of ``rig up`` runs (delay x loss x controller x seed ...), in parallel.

Every grid point is one real ``rig up`` run (its own processes, links and recording) in a
sub-folder of the sweep's folder. The sweep writes ``results.csv`` and ``results.json`` (one row
per run), ``table.md`` (a Markdown table), and PNG plots: maximum and RMS lateral error against
delay per controller, and trajectory overlays at chosen delays. It exits non-zero if any run
ended in a rig error.
"""
from __future__ import annotations

import argparse
import csv
import itertools
import json
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from rig.dask_executor import open_executor
from rig.runner import (OptionError, PlannedRun, check_jobs, check_out, check_scenario, default_jobs,
                        run_all)
from runtime.output_dir import make_output_dir


@dataclass(frozen=True)
class GridPoint:
    index: int
    values: dict  # axis name -> value (str)

    @property
    def label(self) -> str:
        """A folder-name-safe label: delay:ecu-plant=0.3, lateral=pid -> delay-ecu-plant0.3_pid."""
        parts = [f"{k.replace(':', '-')}{v}" if k != "lateral" else v for k, v in self.values.items()]
        return re.sub(r"[^A-Za-z0-9._-]", "", "_".join(parts)) or "default"


@dataclass
class SweepOptions:
    scenario: str
    out: Path
    delays: list[str] = field(default_factory=list)       # "LINK=v1,v2,..."
    losses: list[str] = field(default_factory=list)       # "LINK=v1,v2,..."
    laterals: list[str] = field(default_factory=list)     # controller names
    seeds: list[int] = field(default_factory=list)
    extra_args: list[str] = field(default_factory=list)   # passed to every rig up
    jobs: int = 0
    overlay_delays_s: list[float] = field(default_factory=list)
    progress: bool = True
    check: str | None = None   # "delay-tolerance": check seed fig. 3.10's finding on the results
    replace: bool = False      # ``out`` holds an earlier sweep: remove it first
    executor: str | None = None   # None or "local": this machine's cores; "dask://HOST:PORT": a Dask cluster


def _axis(spec: str, option: str) -> tuple[str, list[str]]:
    """``LINK=v1,v2,...`` of ``--delay`` or ``--loss``: the link one of ``transport.impairment_options.LINKS``,
    each value one that ``rig up --delay/--loss LINK=VALUE`` takes (checked by the same parser)."""
    from transport.impairment_options import LINKS, parse_impairment_options
    if "=" not in spec:
        raise OptionError(f"--{option} {spec!r}: expected LINK=v1,v2,... (for example ecu-plant=0,0.1,0.2)")
    link, values = spec.split("=", 1)
    link = link.strip()
    if link not in LINKS:
        raise OptionError(f"--{option}: unknown link {link!r} (links: {', '.join(LINKS)})")
    vals = [v.strip() for v in values.split(",") if v.strip()]
    if not vals:
        raise OptionError(f"--{option} {spec!r}: no values")
    for v in vals:
        try:
            float(v)
        except ValueError:
            raise OptionError(f"--{option} {spec!r}: {v!r} is not a number") from None
        try:
            parse_impairment_options(**{option: [f"{link}={v}"]})   # in range, as rig up checks it
        except ValueError as exc:
            raise OptionError(str(exc)) from None
    return f"{option}:{link}", vals


def build_grid(opts: SweepOptions) -> list[GridPoint]:
    axes: list[tuple[str, list[str]]] = []
    axes += [_axis(s, "delay") for s in opts.delays]
    axes += [_axis(s, "loss") for s in opts.losses]
    for name in {a for a, _ in axes if [b for b, _ in axes].count(a) > 1}:
        option, link = name.split(":", 1)
        raise OptionError(f"--{option}: link {link} is given twice")
    if opts.laterals:
        axes.append(("lateral", list(opts.laterals)))
    if opts.seeds:
        axes.append(("seed", [str(s) for s in opts.seeds]))
    names = [a for a, _ in axes]
    combos = itertools.product(*[v for _, v in axes]) if axes else [()]
    return [GridPoint(i, dict(zip(names, c))) for i, c in enumerate(combos)]


_IMPAIRMENT_OPTIONS = ("delay", "jitter", "loss", "duplicate", "reorder", "preserve_order")


class _UpArgParser(argparse.ArgumentParser):
    def error(self, message: str):
        raise OptionError(f"--up-arg: {message}")


def _up_arg_options(extra_args: list[str]) -> argparse.Namespace:
    """The options of ``--up-arg`` that the sweep checks (the rest ``rig up`` checks itself)."""
    p = _UpArgParser(prog="rig up", add_help=False, allow_abbrev=False)
    for name in _IMPAIRMENT_OPTIONS:
        p.add_argument(f"--{name.replace('_', '-')}", action="append", default=[])
    for name in ("lateral", "scenario", "out"):
        p.add_argument(f"--{name}", default=None)
    known, _ = p.parse_known_args(extra_args)
    for name in ("scenario", "out"):
        if getattr(known, name) is not None:
            raise OptionError(f"--up-arg: --{name} is the sweep's own (give rig sweep --{name})")
    return known


def check_options(opts: SweepOptions) -> list[GridPoint]:
    """Every option and the scenario file checked before any run starts, with the functions ``rig up``
    checks them with; the grid. :class:`~rig.runner.OptionError` names the option."""
    extra = _up_arg_options(opts.extra_args)
    laterals = [extra.lateral] if extra.lateral else list(opts.laterals)  # --up-arg comes last: it wins
    check_scenario(opts.scenario, "--scenario", laterals)
    from transport.impairment_options import parse_impairment_options
    given = {name: getattr(extra, name) for name in _IMPAIRMENT_OPTIONS}
    try:
        parse_impairment_options(**given)
    except ValueError as exc:
        raise OptionError(f"--up-arg: {exc}") from None
    grid = build_grid(opts)
    if any(given.values()):
        for point in grid:   # the axes and --up-arg together, as each rig up gets them
            axes = {o: [f"{a.split(':', 1)[1]}={v}" for a, v in point.values.items() if a.startswith(o + ":")]
                    for o in ("delay", "loss")}
            try:
                parse_impairment_options(**{o: given[o] + axes.get(o, []) for o in _IMPAIRMENT_OPTIONS})
            except ValueError as exc:
                raise OptionError(f"{exc} (an axis with --up-arg)") from None
    if opts.check == "delay-tolerance":
        dax = next((k for k in (grid[0].values if grid else {}) if k.startswith("delay:")), None)
        if dax is None:
            raise OptionError("--check delay-tolerance: the sweep has no --delay axis")
        have = {(p.values.get("lateral"), float(p.values[dax])) for p in grid}
        missing = [k for k in (("pid", 0.3), ("cdob_pid", 0.3), ("cdob_pid", 0.0)) if k not in have]
        if missing:
            raise OptionError(f"--check delay-tolerance: the grid lacks runs for {missing} "
                              f"(give --delay {dax.split(':', 1)[1]}=0,...,0.3 --lateral pid,cdob_pid)")
    check_jobs(opts.jobs)
    check_out(opts.out, "sweep", opts.replace)
    return grid


def up_args(point: GridPoint) -> list[str]:
    args: list[str] = []
    for axis, value in point.values.items():
        if axis.startswith(("delay:", "loss:")):
            kind, link = axis.split(":", 1)
            args += [f"--{kind}", f"{link}={value}"]
        elif axis == "lateral":
            args += ["--lateral", value]
        elif axis == "seed":
            args += ["--seed", value]
    return args


def _summary_columns(s: dict) -> dict:
    """A sweep row's columns from a run's ``summary.json``."""
    lat = s.get("lateral") or {}
    return dict(verdict=s["verdict"], reason=s["reason"], collision=s["collision"],
                min_distance_m=s["min_distance_m"], max_lateral_error_m=lat.get("max_abs_error_m"),
                rms_lateral_error_m=lat.get("rms_error_m"), diverged=lat.get("diverged"),
                sim_time_s=s["sim_time_s"], realtime_factor=s["realtime_factor"])


def planned_runs(opts: SweepOptions, grid: list[GridPoint]) -> list[PlannedRun]:
    """One ``rig up`` per grid point, in ``OUT/runNNN_LABEL``; its row starts with the index and the axes."""
    return [PlannedRun(opts.out / f"run{p.index:03d}_{p.label}",
                       ("--scenario", opts.scenario, "--quiet", *up_args(p), *opts.extra_args),
                       {"index": p.index, **p.values}) for p in grid]


def write_results(rows: list[dict], out: Path) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    (out / "results.json").write_text(json.dumps(rows, indent=2))
    cols = [k for k in keys if k not in ("run_dir", "reason", "index")]
    fmt = lambda v: f"{v:.3f}" if isinstance(v, float) else ("" if v is None else str(v))
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in cols) + " |" for r in rows]
    (out / "table.md").write_text("\n".join(lines) + "\n")


def _delay_axis(rows: list[dict]) -> str | None:
    return next((k for k in (rows[0] if rows else {}) if k.startswith("delay:")), None)


def plot_results(rows: list[dict], out: Path, overlay_delays_s: list[float]) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    made: list[Path] = []
    dax = _delay_axis(rows)
    if dax is None:
        return made
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(str(r.get("lateral", "scenario default")), []).append(r)
    color = {c: f"C{i}" for i, c in enumerate(sorted(groups))}  # one colour per controller in every plot
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ctrl, rs in sorted(groups.items()):
        rs = sorted((r for r in rs if r.get("max_lateral_error_m") is not None), key=lambda r: float(r[dax]))
        d = [float(r[dax]) for r in rs]
        axes[0].plot(d, [r["max_lateral_error_m"] for r in rs], "o-", color=color[ctrl], label=ctrl)
        axes[1].plot(d, [r["rms_lateral_error_m"] for r in rs], "o-", color=color[ctrl], label=ctrl)
    for ax, what in zip(axes, ("maximum", "RMS")):
        ax.set_xlabel(f"delay on {dax.split(':', 1)[1]} [s]")
        ax.set_ylabel(f"{what} lateral error [m]")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    p = out / "lateral_error_vs_delay.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    made.append(p)
    for delay in overlay_delays_s:
        picked = [r for r in rows if abs(float(r[dax]) - delay) < 1e-9]
        if not picked:
            continue
        fig, ax = plt.subplots(figsize=(11, 3.5))
        for r in picked:
            xy = ego_trajectory(Path(r["run_dir"]))
            if xy:
                ctrl = str(r.get("lateral", "scenario default"))
                ax.plot([p[0] for p in xy], [p[1] for p in xy], color=color[ctrl], label=f"{ctrl} ({r['verdict']})")
        route = route_of(picked[0])
        if route:
            ax.plot([p[0] for p in route], [p[1] for p in route], "k--", lw=0.8, label="route")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"ego trajectories at {delay:g} s delay on {dax.split(':', 1)[1]}")
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        p = out / f"trajectories_delay_{delay:g}s.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        made.append(p)
    return made


def ego_trajectory(run_dir: Path) -> list[tuple[float, float]]:
    from mcap.reader import make_reader
    try:
        with open(run_dir / "run.mcap", "rb") as f:
            return [(d["ego_x_m"], d["ego_y_m"]) for d in
                    (json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/telemetry/world"]))]
    except (OSError, ValueError, KeyError):
        return []


def route_of(row: dict) -> list:
    try:
        cfg = json.loads((Path(row["run_dir"]) / "config.json").read_text())
        return cfg["scenario"]["ego"]["route_m"]
    except (OSError, ValueError, KeyError):
        return []


def check_delay_tolerance(rows: list[dict], delay_s: float = 0.3) -> tuple[bool, list[str]]:
    """The finding of seed fig. 3.10, checked on a sweep over actuation delay x {pid, cdob_pid}:
    at ``delay_s`` PID alone fails (diverges, or its maximum lateral error is at least 5 times
    CDOB+PID's) while CDOB+PID's maximum lateral error stays within twice its zero-delay value."""
    dax = _delay_axis(rows)
    if dax is None:
        return False, ["the sweep has no delay axis"]
    at = {(r.get("lateral"), float(r[dax])): r for r in rows}
    need = [("pid", delay_s), ("cdob_pid", delay_s), ("cdob_pid", 0.0)]
    missing = [k for k in need if k not in at]
    if missing:
        return False, [f"the sweep lacks runs for {missing}"]
    pid, cdob, cdob0 = (at[k] for k in need)
    if any(r["verdict"] == "error" for r in (pid, cdob, cdob0)):
        return False, ["a run needed for the check ended in a rig error"]
    lines: list[str] = []
    pid_err, cdob_err, cdob0_err = pid["max_lateral_error_m"], cdob["max_lateral_error_m"], cdob0["max_lateral_error_m"]
    pid_fails = bool(pid.get("diverged")) or pid_err >= 5 * cdob_err
    lines.append(f"PID at {delay_s:g} s: max lateral error {pid_err:.3f} m{' (diverged)' if pid.get('diverged') else ''}"
                 f" vs CDOB+PID {cdob_err:.3f} m: ratio {pid_err / cdob_err:.1f} -> "
                 f"{'fails as in fig. 3.10' if pid_fails else 'DOES NOT fail'}")
    cdob_ok = cdob_err <= 2 * cdob0_err
    lines.append(f"CDOB+PID at {delay_s:g} s: {cdob_err:.3f} m vs {cdob0_err:.3f} m at 0 s: ratio "
                 f"{cdob_err / cdob0_err:.2f} -> {'within 2x' if cdob_ok else 'NOT within 2x'}")
    return pid_fails and cdob_ok, lines


def sweep(opts: SweepOptions) -> int:
    try:
        grid = check_options(opts)   # before any run, and before the sweep's folder is made
        executor = open_executor(opts.executor, opts.jobs)   # the cluster answers before the folder is made
    except OptionError as exc:
        print(f"rig sweep: {exc}", file=sys.stderr)
        return 2
    make_output_dir(opts.out, "sweep", opts.replace)
    jobs = default_jobs(opts.jobs)
    where = executor.describe() if executor else f"{jobs} in parallel"
    print(f"sweep of {opts.scenario}: {len(grid)} runs, {where} -> {opts.out}", file=sys.stderr)
    t0 = time.monotonic()
    plan = planned_runs(opts, grid)
    if executor:
        with executor:
            rows = executor.run_all(plan, _summary_columns, progress=opts.progress, wall_digits=2, save_stdout=True,
                                    t0=t0)
    else:
        rows = run_all(plan, _summary_columns, jobs=jobs, progress=opts.progress, wall_digits=2, save_stdout=True,
                       t0=t0)
    write_results(rows, opts.out)
    plots = plot_results(rows, opts.out, opts.overlay_delays_s)
    errors = [r for r in rows if r["verdict"] == "error"]
    print((opts.out / "table.md").read_text())
    print(f"wrote results.csv, results.json, table.md{''.join(', ' + p.name for p in plots)} in {opts.out} "
          f"({time.monotonic() - t0:.0f} s)")
    for r in errors:
        print(f"run {r['index']} ({r['run_dir']}) ended in a rig error: {r.get('reason')}", file=sys.stderr)
    if errors:
        return 2
    if opts.check == "delay-tolerance":
        ok, lines = check_delay_tolerance(rows)
        (opts.out / "finding.txt").write_text("\n".join(lines) + f"\nfinding {'holds' if ok else 'DOES NOT hold'}\n")
        print("\n".join(lines))
        print(f"delay-tolerance finding: {'holds' if ok else 'DOES NOT hold'}")
        return 0 if ok else 1
    return 0
