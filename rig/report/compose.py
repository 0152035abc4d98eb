"""``rig report RUN_DIR``: reads the run, writes the figures, the layout, the page and report.json."""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Callable

from .foxglove import (DOCS_LAYOUT, GNSS_FIX_TOPIC, LIDAR_TOPICS, SCENE_TOPICS, VVE_FRAME_TOPIC, check_layout,
                       foxglove_layout, write_docs_layout)
from .html_page import key_figures, render_html
from .read_run import RunView, load_run
from .recording import STOP_PROFILE_SPEED, ReportError, series_of
from .time_series import plot_signals
from .trajectories import plot_trajectories
from .vru_metrics import plot_distance, plot_time_to_zone, plot_time_to_zone_classes
from .vve_plots import plot_vve_paths, plot_vve_reaction, plot_vve_yaw
from .vve_run import VveView, load_vve, vve_figures
from runtime.output_dir import OutputError, make_output_dir


def _base_figures(view: RunView, out: Path, wrote: Callable[[Path], Path]) -> list[Path]:
    profile = series_of(view.recording, *STOP_PROFILE_SPEED)   # None unless the run followed a braking profile
    speed = view.speed + ([profile] if profile is not None else [])
    return [wrote(plot_trajectories(view, out / "trajectories.png")),
            wrote(plot_signals(view, speed, "ego speed", "speed [m/s]", out / "speed.png")),
            wrote(plot_signals(view, view.steering, "steering", "road-wheel angle [deg]", out / "steering.png",
                               scale=180.0 / math.pi)),
            wrote(plot_signals(view, view.acceleration, "longitudinal acceleration", "acceleration [m/s^2]",
                               out / "acceleration.png")),
            wrote(plot_distance(view, out / "distance.png")),
            wrote(plot_time_to_zone(view, out / "time_to_zone.png")),
            wrote(plot_time_to_zone_classes(view, out / "time_to_zone_classes.png"))]


def _vve_figures(view: RunView, vv: VveView, out: Path, wrote: Callable[[Path], Path]) -> list[Path]:
    return [wrote(plot_vve_paths(view, vv, out / "vve_paths.png")),
            wrote(plot_vve_yaw(view, vv, out / "vve_yaw.png")),
            wrote(plot_vve_reaction(view, vv, out / "vve_reaction.png"))]


def _result(view: RunView, run_dir: Path, out: Path, files: list[str], problems: list[str]) -> dict:
    """What report.json holds (without the VVE part)."""
    rec = view.recording
    return {
        "run_dir": str(run_dir), "report_dir": str(out),
        "recording": {"path": str(rec.path), "complete": rec.complete, "messages": rec.n_messages,
                      "undecodable": rec.undecodable, "t_end_s": rec.t_end_s, "channels": rec.counts},
        "key_figures": key_figures(view),
        "moments": [{"key": m.key, "t_s": m.t_s, "label": m.label} for m in view.moments],
        "vrus": {str(c.actor_id): {"kind": c.kind, "min_distance_m": c.min_distance_m,
                                   "min_distance_t_s": None if c.min_index is None else float(c.t_s[c.min_index]),
                                   "source": c.source} for c in view.vrus.values()},
        "series": {f"{what}: {s.label}": s.source for what, group in
                   (("speed", view.speed), ("steering", view.steering), ("acceleration", view.acceleration))
                   for s in group},
        "interventions_s": view.interventions,
        "layout_problems": problems,
        "warnings": view.warnings,
        "files": files,
    }


def _read(run_dir: Path, say: Callable[[str], None]) -> RunView:
    view = load_run(run_dir)
    rec = view.recording
    say(f"read {rec.path}: {rec.n_messages} messages in {len(rec.counts)} channels"
        + ("" if rec.complete else f" (recording ends early, at t = {rec.t_end_s:.2f} s)"))
    for w in view.warnings:
        say(f"note: {w}")
    return view


def report(run_dir: Path, out: Path | None = None, progress: Callable[[str], None] | None = print) -> dict:
    """Writes the report of ``run_dir`` into ``out`` (default ``run_dir/report``) and returns what
    ``report.json`` holds. Raises :class:`ReportError` when the run cannot be read or written."""
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    view = _read(run_dir, say)
    out = Path(out) if out is not None else run_dir / "report"
    try:
        # an earlier report of this run is replaced whole (no stale figure stays beside the new
        # ones); a folder with anything else in it, or tracked files, is refused
        make_output_dir(out, "report", replace=True)
    except OutputError as exc:
        raise ReportError(str(exc)) from None
    except OSError as exc:
        raise ReportError(f"{out}: cannot create the report folder: {exc.strerror or exc}") from exc

    def wrote(p: Path) -> Path:
        say(f"wrote {p}")
        return p

    try:
        pngs = _base_figures(view, out, wrote)
        vv = load_vve(view)
        vve_fx, vve_pngs = None, []
        if vv is not None:
            vve_fx = vve_figures(view, vv)
            vve_pngs = _vve_figures(view, vv, out, wrote)
        rec = view.recording
        layout = foxglove_layout([c.actor_id for c in view.plotted_vrus()],
                                 scene=all(rec.has(t) for t in SCENE_TOPICS), gnss=rec.has(GNSS_FIX_TOPIC),
                                 enu=rec.has(VVE_FRAME_TOPIC), lidar=all(rec.has(t) for t in LIDAR_TOPICS))
        problems = check_layout(layout, view.recording)
        layout_file = out / "foxglove_layout.json"
        layout_file.write_text(json.dumps(layout, indent=2) + "\n")
        wrote(layout_file)
        for prob in problems:
            say(f"note: foxglove layout: {prob}")
        page = out / "report.html"
        page.write_text(render_html(view, pngs, layout_file, problems,
                                    None if vv is None else (vve_fx, vve_pngs)), encoding="utf-8")
        wrote(page)
        files = [p.name for p in pngs + vve_pngs] + [layout_file.name, page.name, "report.json"]
        result = _result(view, run_dir, out, files, problems)
        if vve_fx is not None:
            result["vve"] = vve_fx
        (out / "report.json").write_text(json.dumps(result, indent=2) + "\n")
        wrote(out / "report.json")
    except OSError as exc:
        raise ReportError(f"{out}: cannot write the report: {exc.strerror or exc}") from exc
    say(f"report of {run_dir} in {time.perf_counter() - t0:.1f} s: open {page}")
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rig.report",
                                 description="rig report RUN_DIR, and the checked-in Foxglove layout")
    ap.add_argument("run_dir", type=Path, nargs="?", help="a run folder (as rig report RUN_DIR)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--write-docs-layout", action="store_true",
                    help=f"write the Foxglove layout for FARS 145 to {DOCS_LAYOUT}")
    args = ap.parse_args(argv)
    if args.write_docs_layout:
        print(f"wrote {write_docs_layout()}")
        if args.run_dir is None:
            return 0
    if args.run_dir is None:
        ap.error("give a run folder or --write-docs-layout")
    try:
        report(args.run_dir, args.out)
    except ReportError as exc:
        print(f"rig report: {exc}", file=sys.stderr)
        return 2
    return 0
