"""Running ``rig up`` as a user runs it, for ``rig sweep``, ``rig catalogue`` and the tests.

* :func:`rig_command` is the command line of ``rig`` (the installed command, else
  ``python -m rig.cli``); :func:`up_command` that of one ``rig up --out OUT ARGS``.
* :func:`run_up` runs one ``rig up`` into its run folder and returns a :class:`Run` (exit code,
  output, wall time); :func:`start_up` starts one in the background.
* :func:`result_row` reads a run's ``summary.json`` into a result row: the row's own leading
  columns, ``exit_code``, ``run_dir``, ``wall_s``, then the columns the caller picks from the
  summary, or ``verdict = "error"`` and a ``reason`` when the run did not start or left no
  readable summary.
* :func:`run_all` runs a list of :class:`PlannedRun` on N workers, prints the progress line, and
  returns the rows in the list's order.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from runtime import child_process
from runtime.fork_server import ForkServer
from runtime.fork_start import fork_refusal
from runtime.output_dir import OutputError, check_output_dir


class OptionError(ValueError):
    """An option of ``rig sweep`` or ``rig catalogue`` that cannot be used; the message names it."""


RIG_MODULE = "rig.cli"   # what a fork server runs for ``rig``: its main(argv)


def rig_command() -> list[str]:
    """The ``rig`` command: the installed script, else this interpreter running ``rig.cli``."""
    exe = shutil.which("rig")
    return [exe] if exe else [sys.executable, "-m", "rig.cli"]


def up_command(out: Path, *args: str) -> list[str]:
    """``rig up --out OUT ARGS...``."""
    return [*rig_command(), "up", "--out", str(out), *args]


@dataclass
class Run:
    """One finished (or failed to start) ``rig up``. ``returncode`` is None if it did not start."""
    returncode: int | None
    out: Path
    stdout: str
    stderr: str
    wall_s: float = 0.0

    @property
    def summary(self) -> dict:
        """The run's ``summary.json`` (raises if it is missing or not JSON)."""
        return json.loads((self.out / "summary.json").read_text())


def run_up(out: Path, *args: str, timeout_s: float | None = None, save_stdout: bool = False,
           die_with_parent: bool = False, server: ForkServer | None = None) -> Run:
    """Run ``rig up --out OUT ARGS...`` to its end (stdin closed, output captured).

    A command that cannot be started gives a :class:`Run` with ``returncode`` None and the reason
    in ``stderr``; a run that outlasts ``timeout_s`` raises ``subprocess.TimeoutExpired``. With
    ``save_stdout`` the output is also kept as ``OUT/rig_up.stdout.txt`` (if the folder exists).
    With ``die_with_parent`` the ``rig up`` is ended (SIGTERM) if the thread that started it dies.
    With ``server`` (:func:`fork_server`) the ``rig up`` is forked from it instead of exec'd (it
    dies with the server, which dies with this process); should the server be gone, it is exec'd.
    """
    t0 = time.monotonic()
    if server is not None:
        try:
            code, stdout, stderr = server.run(RIG_MODULE, ["up", "--out", str(out), *args], timeout_s=timeout_s)
            return _finished(Run(code, out, stdout, stderr, time.monotonic() - t0), save_stdout)
        except OSError:
            pass   # the server is gone: exec as without one
    try:
        p = subprocess.run(up_command(out, *args), capture_output=True, text=True, timeout=timeout_s,
                           stdin=subprocess.DEVNULL, preexec_fn=child_process.die_with_parent if die_with_parent else None)
    except OSError as exc:
        return Run(None, out, "", f"rig up did not start: {exc}", round(time.monotonic() - t0, 3))
    return _finished(Run(p.returncode, out, p.stdout, p.stderr, time.monotonic() - t0), save_stdout)


def _finished(run: Run, save_stdout: bool) -> Run:
    out = run.out
    if save_stdout and out.exists():
        (out / "rig_up.stdout.txt").write_text(run.stdout)
    return run


def fork_server() -> tuple[ForkServer | None, str | None]:
    """A fork server (runtime.fork_server) with ``rig up`` and its processes' modules imported, for
    the runs of a campaign; or (None, why not): then each run is exec'd."""
    from rig.process_table import CAN_BUS_MODULE, PROCESSES, VVE_LIVE_PROCESSES, VVE_REPLAY_PROCESSES
    refusal = fork_refusal(preloading=True)
    if refusal is not None:
        return None, refusal
    modules = dict.fromkeys([RIG_MODULE, "rig.supervisor", CAN_BUS_MODULE,
                             *(p.module for p in (*PROCESSES, *VVE_REPLAY_PROCESSES, *VVE_LIVE_PROCESSES))])
    return ForkServer.start(list(modules))


def start_up(out: Path, *args: str) -> subprocess.Popen:
    """``rig up --out OUT ARGS...`` in the background (stdout and stderr piped, stdin closed)."""
    return subprocess.Popen(up_command(out, *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL)


def _failure(run: Run, problem: str) -> str:
    last = (run.stderr.strip().splitlines() or [""])[-1]
    if run.returncode is None:
        return last or "rig up did not start"
    return f"{problem} (rig up exited with code {run.returncode})" + (f": {last}" if last else "")


def result_row(run: Run, key: dict, columns: Callable[[dict], dict], wall_digits: int = 2) -> dict:
    """``key``'s columns, ``exit_code``, ``run_dir``, ``wall_s`` (rounded to ``wall_digits``), then
    ``columns(summary)``; or ``verdict = "error"`` and a ``reason`` when ``rig up`` did not start or
    its ``summary.json`` is missing, unreadable or lacks a column's key."""
    row = {**key, "exit_code": run.returncode, "run_dir": str(run.out), "wall_s": round(run.wall_s, wall_digits)}
    try:
        s = run.summary
    except OSError:
        row.update(verdict="error", reason=_failure(run, "no summary.json"))
        return row
    except ValueError as exc:
        row.update(verdict="error", reason=_failure(run, f"summary.json is not JSON ({exc})"))
        return row
    try:
        row.update(columns(s))
    except (KeyError, TypeError, AttributeError) as exc:
        row.update(verdict="error", reason=_failure(run, f"summary.json lacks {exc}"))
    return row


@dataclass(frozen=True)
class PlannedRun:
    """One ``rig up`` of a list: its run folder, its arguments, and its row's leading columns."""
    out: Path
    args: tuple[str, ...]
    key: dict = field(default_factory=dict)


def default_jobs(jobs: int = 0) -> int:
    """``jobs``, or the number of cores when it is 0."""
    return jobs or max(1, os.cpu_count() or 1)


def print_progress(done: int, total: int, errors: int, t0: float) -> None:
    """``[#####.....] 3/8 runs, 0 errors,    42 s`` on stderr (one line redrawn on a terminal)."""
    width = 30
    fill = int(width * done / max(1, total))
    line = (f"[{'#' * fill}{'.' * (width - fill)}] {done}/{total} runs, {errors} errors, "
            f"{time.monotonic() - t0:5.0f} s")
    if sys.stderr.isatty():
        print("\r" + line, end="" if done < total else "\n", file=sys.stderr, flush=True)
    else:
        print(line, file=sys.stderr, flush=True)


def run_all(plan: Iterable[PlannedRun], columns: Callable[[dict], dict], *, jobs: int = 0,
            progress: bool = True, wall_digits: int = 2, save_stdout: bool = False,
            t0: float | None = None) -> list[dict]:
    """Every run of ``plan`` on ``jobs`` workers (0: one per core), each read by :func:`result_row`;
    the progress line after each run (``progress``), timed from ``t0`` (default: now). Rows come
    back in the order of ``plan``."""
    plan = list(plan)
    t0 = time.monotonic() if t0 is None else t0
    rows: list[dict | None] = [None] * len(plan)
    done = errors = 0

    server, _why_not = fork_server() if len(plan) > 1 else (None, None)   # each run exec'd without one

    def one(planned: PlannedRun) -> dict:
        run = run_up(planned.out, *planned.args, save_stdout=save_stdout, server=server)
        return result_row(run, planned.key, columns, wall_digits)

    with ThreadPoolExecutor(max_workers=default_jobs(jobs)) as pool, (server or contextlib.nullcontext()):
        futures = {pool.submit(one, p): i for i, p in enumerate(plan)}
        for fut in as_completed(futures):   # in this thread, one at a time
            row = rows[futures[fut]] = fut.result()
            done += 1
            errors += row["verdict"] == "error"
            if progress:
                print_progress(done, len(plan), errors, t0)
    return [r for r in rows if r is not None]


def check_scenario(name: str, option: str, laterals: Iterable[str] = ()) -> None:
    """What ``rig up --scenario NAME [--lateral L]`` checks before it starts any process, checked
    now: the file exists and loads (``runtime.scenario.load_scenario``), and every controller it
    names, and each of ``laterals``, is registered (``ecu.controllers.known_controllers``).
    :class:`OptionError` names ``option`` (``--lateral`` for a bad lateral controller)."""
    from ecu.controllers import SLOTS, known_controllers
    from runtime.errors import ScenarioError
    from runtime.scenario import load_scenario
    laterals = list(laterals)
    try:
        scenario = load_scenario(name)
    except ScenarioError as exc:
        if exc.key == "scenario":   # no such file: the problem lists the known names
            no_such, _, known = exc.problem.partition("; known: ")
            raise OptionError(f"{option}: {no_such}" + (f" (known: {known})" if known else "")) from None
        raise OptionError(f"{option}: {exc}") from None
    known = known_controllers("lateral")
    for lateral in laterals:
        if lateral not in known:
            raise OptionError(f"--lateral: unknown controller {lateral!r} (known: {', '.join(known)})")
    for slot in SLOTS:
        if slot == "lateral" and laterals:
            continue
        ctrl = getattr(scenario.ecu, slot)
        if ctrl not in known_controllers(slot):   # the words of rig up's own check
            bad = ScenarioError(scenario.path, f"ecu.{slot}",
                                f"unknown controller {ctrl!r}; known: {known_controllers(slot)}")
            raise OptionError(f"{option}: {bad}")


def check_jobs(jobs: int) -> None:
    if jobs < 0:
        raise OptionError(f"--jobs: {jobs} is not a number of runs in parallel (0: one per core)")


def check_out(out: Path, kind: str, replace: bool = False) -> None:
    """``--out`` is new or empty, or (``replace``) an earlier ``kind`` ("sweep", "catalogue")."""
    try:
        check_output_dir(out, kind, replace)
    except OutputError as exc:
        raise OptionError(str(exc)) from None
