"""``rig reproduce``: run what makes each asked-for figure, check it, draw it, write the one table.

Order of work: the options are checked before anything runs (an unknown figure names the known
ones); the rows are chosen (``--fast``: the rows marked fast, the others listed as not run); the
sources they need are planned once each (two figures from one run share it); lockstep runs, the
sweep, in-process work and artefacts go to ``jobs`` workers (the sweep itself one run at a time, so
that no more than ``jobs`` rig processes sets run at once), then the real-time runs one by one on
an otherwise idle machine; then every row is checked, its picture written, and ``table.md`` and
``results.json`` written. Exit code 0 when every row that ran agrees, 1 when one that ran does not,
2 when the rig failed (a run that ended in a rig error, a check or a picture that could not be made).
"""
from __future__ import annotations

import json
import shutil
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from rig.runner import OptionError, check_jobs, default_jobs
from runtime.output_dir import OutputError, tracked_files

from .context import Context
from .figures import FIGURE_IDS, ROWS, SOURCES, Row, normalise_figure_id
from .sources import Result, SweepRun, Training, UpRun, execute

EXIT_AGREE, EXIT_DISAGREE, EXIT_ERROR = 0, 1, 2
MARKERS = ("results.json", "table.md")   # what marks a folder as an earlier reproduction


@dataclass
class ReproduceOptions:
    out: Path
    figures: list[str] = field(default_factory=list)   # [] = every figure
    fast: bool = False
    retrain: bool = False
    jobs: int = 0
    replace: bool = False
    progress: bool = True


@dataclass
class RowResult:
    row: Row
    agrees: str = "not run"      # yes / no / not run
    why: str = ""
    rig: str = ""
    source: str = ""
    numbers: dict = field(default_factory=dict)
    picture: str | None = None
    wall_s: float = 0.0
    error: bool = False          # a rig error (exit 2)

    def as_dict(self) -> dict:
        r = self.row
        return {"figure": r.figure, "row": r.label, "what": r.what, "report": r.report, "criterion": r.criterion,
                "rig": self.rig, "source": self.source, "agrees": self.agrees, "why": self.why,
                "picture": self.picture, "sources": list(r.needs), "wall_s": round(self.wall_s, 1),
                "numbers": _jsonable(self.numbers)}


def _jsonable(x):
    import math
    import numpy as np
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


# --------------------------------------------------------------------------------------- options

def check_out(out: Path, replace: bool) -> None:
    """``--out`` is new or empty, or (``--replace``) an earlier reproduction; never over tracked files."""
    tracked = tracked_files(out)
    if tracked:
        raise OptionError(f"--out {out}: would overwrite files tracked by git: {', '.join(tracked[:3])}; "
                          "choose another folder")
    if not out.exists():
        return
    if not out.is_dir():
        raise OptionError(f"--out {out}: exists and is not a folder")
    contents = sorted(p.name for p in out.iterdir())
    if not contents:
        return
    if not all((out / m).exists() for m in MARKERS):
        shown = ", ".join(contents[:4]) + (", ..." if len(contents) > 4 else "")
        raise OptionError(f"--out {out}: the folder is not empty and is not an earlier reproduction ({shown}); "
                          "choose a new or empty folder")
    if not replace:
        raise OptionError(f"--out {out}: holds an earlier reproduction; add --replace to remove it and write the "
                          "new one, or choose another folder")


def check_options(opts: ReproduceOptions) -> list[str]:
    """The figure ids asked for (every one when none), the folder and the jobs, checked before any run."""
    asked = []
    for text in opts.figures:
        fid = normalise_figure_id(text)
        if fid not in FIGURE_IDS:
            raise OptionError(f"unknown figure {text!r}; known figures: {', '.join(FIGURE_IDS)}")
        if fid not in asked:
            asked.append(fid)
    check_jobs(opts.jobs)
    check_out(Path(opts.out), opts.replace)
    return asked or list(FIGURE_IDS)


def _make_out(out: Path, replace: bool) -> None:
    if out.is_dir() and replace:
        for child in out.iterdir():
            shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()
    (out / "figures").mkdir(parents=True, exist_ok=True)


# ------------------------------------------------------------------------------------------ plan

def choose(figures: list[str], fast: bool, retrain: bool) -> tuple[list[Row], dict[int, str]]:
    """The rows of ``figures``; and for each row that will not run (by index into the list), why."""
    rows = [r for r in ROWS if r.figure in figures]
    skip: dict[int, str] = {}
    for i, r in enumerate(rows):
        needs = r.needed(retrain)
        if r.not_run and not (retrain and r.retrain_needs):
            skip[i] = r.not_run
        elif fast and not r.fast:
            skip[i] = "not run (--fast)"
        else:
            why = next((w for w in (SOURCES[k].available() for k in needs) if w), None)
            if why:
                skip[i] = why
    return rows, skip


def plan(rows: list[Row], skip: dict[int, str], retrain: bool) -> list[str]:
    """The source keys to run, each once (a row's ``optional`` sources are used only when another
    row needs them)."""
    keys: list[str] = []
    for i, r in enumerate(rows):
        if i not in skip:
            keys += [k for k in r.needed(retrain) if k not in keys]
    return keys


# ------------------------------------------------------------------------------------------- run

class _Progress:
    def __init__(self, on: bool) -> None:
        self.on = on
        self.lock = threading.Lock()
        self.t0 = time.monotonic()

    def say(self, text: str) -> None:
        if self.on:
            with self.lock:
                print(f"[{time.monotonic() - self.t0:6.0f} s] {text}", file=sys.stderr, flush=True)


def _figures_of(key: str, rows: list[Row], retrain: bool) -> str:
    figs = list(dict.fromkeys(r.figure for r in rows if key in r.needed(retrain) or key in r.optional))
    return "fig. " + ", ".join(figs) if figs else ""


def run_sources(keys: list[str], out: Path, jobs: int, rows: list[Row], retrain: bool, say) -> dict[str, Result]:
    """Every source once: the pool first (longest first), then the real-time runs one at a time."""
    results: dict[str, Result] = {}
    srcs = [SOURCES[k] for k in keys]
    order = (Training, SweepRun, UpRun)   # the longest first
    rank = lambda s: next((i for i, kind in enumerate(order) if isinstance(s, kind)), len(order))
    pooled = sorted((s for s in srcs if not s.realtime), key=rank)
    serial = [s for s in srcs if s.realtime]

    def one(src) -> Result:
        if isinstance(src, SweepRun) and "--jobs" not in src.args:   # its runs one at a time: <= jobs rig runs at once
            src = SweepRun(src.key, src.scenario, (*src.args, "--jobs", "1"))
        say(f"start {src.key}: {src.describe()} ({_figures_of(src.key, rows, retrain)})")
        res = execute(src, out)
        res.source = SOURCES[src.key]
        state = f"ERROR: {res.error}" if res.error else \
            (f"exit {res.returncode}" if res.returncode is not None else "ok")
        say(f"done  {src.key} in {res.wall_s:.0f} s ({state})")
        return res

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(one, s): s.key for s in pooled}
        for fut in as_completed(futures):
            results[futures[fut]] = fut.result()
    for s in serial:
        results[s.key] = one(s)
    return results


def evaluate(rows: list[Row], skip: dict[int, str], ctx: Context, say) -> list[RowResult]:
    out: list[RowResult] = []
    for i, row in enumerate(rows):
        rr = RowResult(row)
        needs = row.needed(ctx.retrain)
        rr.wall_s = sum(ctx.results[k].wall_s for k in needs if k in ctx.results)
        if i in skip:
            rr.why = skip[i]
        elif bad := [k for k in needs if not ctx.has(k)]:
            rr.why = "; ".join(f"rig error in {k}: {ctx.results[k].error}" for k in bad)
            rr.error = True
        else:
            try:
                o = row.check(ctx)
                rr.rig, rr.source, rr.numbers = o.rig, o.source, o.check.numbers
                rr.agrees = "yes" if o.check.ok else "no"
                if not o.check.ok:
                    rr.why = o.check.why + (f". {row.context}" if row.context else "")
            except Exception as exc:   # a check that cannot read what its run left: the rig's error
                rr.why = f"could not check: {type(exc).__name__}: {exc}"
                rr.error = True
            if row.picture is not None and not rr.error:
                try:
                    rr.picture = _picture(row, ctx)
                except Exception as exc:
                    rr.why += ("; " if rr.why else "") + f"no picture: {type(exc).__name__}: {exc}"
                    rr.error = True
        say(f"fig. {row.label:<22} {rr.agrees:<8} ({rr.wall_s:.0f} s of runs: {', '.join(needs) or '-'})"
            + (f": {rr.why}" if rr.agrees != "yes" and rr.why else ""))
        out.append(rr)
    return out


def _picture(row: Row, ctx: Context) -> str:
    dest = ctx.out / "figures" / row.picture_name
    made = Path(row.picture(ctx, row))
    if made.resolve() != dest.resolve():
        shutil.copyfile(made, dest)
    return str(dest.relative_to(ctx.out))


# ------------------------------------------------------------------------------------------ write

def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def table_markdown(results: list[RowResult], out: Path | None = None) -> str:
    """The table; paths under ``out`` are written DIR/... (results.json keeps them whole)."""
    short = (lambda t: t.replace(str(out), "DIR")) if out is not None else (lambda t: t)
    lines = ["| figure | what is compared | report (section) | criterion | rig (measured in this run or read) | "
             "agrees | why |", "|---|---|---|---|---|---|---|"]
    for rr in results:
        rig = short(f"{rr.rig} ({rr.source})") if rr.rig else "-"
        lines.append("| " + " | ".join(_cell(c) for c in (rr.row.label, rr.row.what, rr.row.report, rr.row.criterion,
                                                          rig, rr.agrees, rr.why if rr.agrees != "yes" else ""))
                     + " |")
    return "\n".join(lines) + "\n"


def _counts(results: list[RowResult]) -> dict[str, int]:
    return {k: sum(r.agrees == k for r in results) for k in ("yes", "no", "not run")}


def write(results: list[RowResult], ctx: Context, opts: ReproduceOptions, code: int, wall_s: float,
          started: str) -> str:
    c = _counts(results)
    head = ["# rig reproduce: the report's figures against the rig", "",
            f"{started}; {'--fast; ' if opts.fast else ''}{'--retrain; ' if opts.retrain else ''}"
            f"{len(results)} rows: {c['yes']} agree, {c['no']} do not, {c['not run']} not run; "
            f"{wall_s:.0f} s; exit code {code}.", ""]
    no = [r.row.label for r in results if r.agrees == "no"]
    if no:
        head += [f"Rows that ran and do not agree: {', '.join(no)}.", ""]
    errors = [r.row.label for r in results if r.error]
    if errors:
        head += [f"Rows that could not be made (rig error): {', '.join(errors)}.", ""]
    head.append(f"DIR is {ctx.out}.")
    head.append("")
    text = "\n".join(head) + table_markdown(results, ctx.out)
    (ctx.out / "table.md").write_text(text)
    doc = {"tool": "rig reproduce", "started": started, "out": str(ctx.out), "figures": opts.figures or "all",
           "fast": opts.fast, "retrain": opts.retrain, "wall_s": round(wall_s, 1), "exit_code": code, "counts": c,
           "sources": {k: {"kind": r.source.kind, "command": r.extra.get("command", r.source.describe()),
                           "wall_s": round(r.wall_s, 1), "returncode": r.returncode, "error": r.error,
                           "folder": None if r.out is None else str(r.out)} for k, r in ctx.results.items()},
           "rows": [r.as_dict() for r in results]}
    (ctx.out / "results.json").write_text(json.dumps(_jsonable(doc), indent=2) + "\n")
    return text


def reproduce(opts: ReproduceOptions) -> int:
    try:
        figures = check_options(opts)
    except (OptionError, OutputError) as exc:
        print(f"rig reproduce: {exc}", file=sys.stderr)
        return EXIT_ERROR
    out = Path(opts.out).resolve()
    t0 = time.monotonic()
    started = f"{datetime.now():%Y-%m-%d %H:%M:%S}"
    rows, skip = choose(figures, opts.fast, opts.retrain)
    keys = plan(rows, skip, opts.retrain)
    jobs = default_jobs(opts.jobs)
    _make_out(out, opts.replace)
    progress = _Progress(opts.progress)
    print(f"reproduce: {len(set(r.figure for r in rows))} figures, {len(rows)} rows ({len(rows) - len(skip)} to run); "
          f"{len(keys)} sources, {jobs} at a time -> {out}", file=sys.stderr)
    results = run_sources(keys, out, jobs, rows, opts.retrain, progress.say)
    ctx = Context(out, results, retrain=opts.retrain)
    checked = evaluate(rows, skip, ctx, progress.say)
    error = any(r.error for r in checked) or any(not r.ok for r in results.values())
    code = EXIT_ERROR if error else EXIT_DISAGREE if any(r.agrees == "no" for r in checked) else EXIT_AGREE
    text = write(checked, ctx, opts, code, time.monotonic() - t0, started)
    print(text)
    print(f"wrote table.md, results.json and figures/ in {out} ({time.monotonic() - t0:.0f} s)")
    for k, r in results.items():
        if not r.ok:
            print(f"rig reproduce: {k}: {r.error}", file=sys.stderr)
    return code
