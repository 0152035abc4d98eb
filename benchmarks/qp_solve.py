"""Solve time per control step of the ECU's safety QP: the filter's in-place OSQP against cvxpy.

    python benchmarks/qp_solve.py [--steps 1000] [--obstacles 1,5,10,20] [--json OUT]
                                  [--max-objects N] [--cvxpy-solvers OSQP,CLARABEL] [--seed 0]

For each obstacle count N the benchmark records a closed-loop sequence of control steps in which
the QP of ``HocbfSafetyFilter`` (``ecu/controllers/hocbf_filter.py``) is actually solved, then
replays it to every solver, one solver at a time:

* Sequence. Episodes of 2.5 s at 100 Hz: the ego starts at 10-15 m/s on a straight route, driven by
  the rig's nominal controllers (``pure_pursuit`` + ``speed_pi``), through the filter, on a
  kinematic single-track plant (speed >= 0). N VRUs (seeded): a bicyclist crossing the ego's path
  timed to meet it, pedestrians crossing 20-45 m ahead, pedestrians walking along the kerbs. Only
  steps in which the filter solved the QP (debug ``qp_status`` 1 or 2, neither the pass-through
  path nor the fallback) enter the sequence, until it holds ``--steps`` of them; consecutive steps
  move the state by one control period, so warm starts see what they see in the ECU.
* OSQP (the filter's own solver). The sequence is replayed through a fresh filter after a warm-up
  on its first steps and a ``reset()``. Per step: ``debug["solve_time_us"]``, the filter's own
  wall time of the in-place ``update(Px, q, Ax, l, u)`` + warm start + ``solve()`` (column
  "OSQP"), and ``time.perf_counter_ns`` around the whole ``update()`` call (object selection,
  barrier rows, assembly, solve, checks; column "update"). The replay counts the steps whose QP it
  solved again (``qp_status`` 1 or 2); only those enter the statistics of every column.
* cvxpy, the same QP: the rows G u >= b from ``barrier_rows``, the bounds from ``input_bounds`` and
  the cost from ``cost``, in the filter's variable z = S u (``cost`` gives S), the rows written as
  the filter writes them (G S^-1, scaled to unit norm), so every solver sees the same numbers and
  the same conditioning. (a) "rebuild": ``cp.Variable`` and ``cp.Problem`` built every step and
  solved, as most CBF code does; (b) "param": a DPP problem with ``cp.Parameter`` for q, the rows
  (padded with zero rows to the filter's row count, as the filter pads) and the bounds, built once
  and re-solved (cvxpy then only updates the solver's data and warm starts: cvxpy's best case).
  Each runs with OSQP at the filter's settings (eps, max_iter, polishing; OSQP is also what cvxpy
  picks for this QP by default) and, if listed, with Clarabel (interior point). The time of a
  cvxpy step is the parameter assignment or the problem construction plus ``solve()``; building
  the rows is excluded (the filter's "OSQP" column excludes it too, the "update" column includes
  it).
* Agreement. Every solution, u = clip(z / S, bounds) as the filter saturates it, is compared with
  the filter's command (debug ``accel_mps2``, ``yaw_rate_cmd_radps``) and with the exact solution
  (:func:`exact_qp_solution`: in z the cost is isotropic, so the QP is the Euclidean projection of
  the unconstrained minimiser onto a convex polygon, found by enumerating every vertex and every
  edge foot point). Differences are reported in z (m/s^2-like units: z_0 = a) and per input.
* OSQP diagnostics (why the times are what they are). The same QPs are solved by OSQP instances
  set up as the filter sets up its own (same pattern, settings, warm starting), which expose
  OSQP's ``info``: ADMM iterations, steps that end at ``max_iter``, polish failures, the wall and
  thread CPU time (CPU time leaves out the time this process was not running, which on a shared
  machine is most of a wall-time p99), and the iterations at steps whose solution is a vertex of
  two nearly parallel rows. Variants: rows sized to the N objects present instead of the padded
  ``max_objects``, polishing off, ``max_iter`` 4000.

Timing: ``time.perf_counter_ns`` and ``time.thread_time_ns`` (the filter's own ``solve_time_us``
uses ``time.perf_counter``), ``gc`` disabled during the timed passes, a warm-up before each.
Reports median and p99 in microseconds and the ratio of the medians cvxpy / OSQP, and checks two
targets (reported, not asserted: this is a shared machine): p99 < 100 us for <= 5 obstacles and
>= 20x faster than each cvxpy-OSQP variant at the median, for OSQP (on the filter's wall time, and
on the CPU time of the diagnostics' replica of its set-up) and for the filter's exact solver
(``solver = "exact"``, the default; timed compiled, ``exact_backend = "c"``, as the ECU runs it,
and in its numpy form for comparison; the compiled call covers the row scaling, the bounds, the
projection and the saturation, the numpy column the projection alone). The filter is built with
``max_objects = max(N, 10)`` (10 is the default the ECU runs with, so the QP has its deployed,
padded row count ``2 + max_objects * 9``); ``--max-objects`` sets another value (never below N).
Progress goes to stderr. The problems (the recorded sequence, the QP of a step, its exact solution
and the cvxpy formulations) are in ``benchmarks/qp_cases.py``.
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import cvxpy as cp  # noqa: E402
import osqp  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from benchmarks.qp_cases import (DT_S, NEAR_PARALLEL_DEG, SOLVED, CvxpyParam, CvxpyRebuild, QpData,  # noqa: E402
                                 Step, exact_qp_solution, near_parallel_vertex, qp_data, record_sequence)
from ecu.controllers.hocbf_filter import HocbfParams, HocbfSafetyFilter  # noqa: E402

MAX_ITER_REACHED = 7
OSQP_TARGET_P99_US = 100.0
SPEEDUP_TARGET = 20.0


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- the solvers

def _stats_us(ns: np.ndarray) -> dict:
    a = np.asarray(ns, dtype=float) / 1e3
    if len(a) == 0:
        return {"median_us": math.nan, "p99_us": math.nan, "max_us": math.nan}
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "max_us": float(np.max(a))}


def _timing(wall_ns: np.ndarray, cpu_ns: np.ndarray) -> dict:
    out = _stats_us(wall_ns)
    cpu = _stats_us(cpu_ns)
    out.update(cpu_median_us=cpu["median_us"], cpu_p99_us=cpu["p99_us"])
    return out


def time_filter(params: HocbfParams, seq: Sequence[Step], warmup: int) -> dict:
    """Replay ``seq`` through a fresh filter; per step the OSQP wall time (the filter's
    ``solve_time_us``), wall and CPU time of the whole ``update()``, the command u = [a, w]
    (n, 2), the status (OSQP ``status_val``, -9 for a fallback) and the binding rows."""
    filt = HocbfSafetyFilter(params)
    for s in seq[:warmup]:
        filt.update(s.ego, s.nominal, s.objects)
    filt.reset()
    n = len(seq)
    wall_ns, cpu_ns, solve_ns = np.zeros(n), np.zeros(n), np.zeros(n)
    u = np.zeros((n, 2))
    status = np.zeros(n, dtype=int)
    n_active = np.zeros(n, dtype=int)
    clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
    gc.disable()
    try:
        for i, s in enumerate(seq):
            c0 = cpu_clock()
            t0 = clock()
            _, dbg = filt.update(s.ego, s.nominal, s.objects)
            wall_ns[i] = clock() - t0
            cpu_ns[i] = cpu_clock() - c0
            solve_ns[i] = dbg["solve_time_us"] * 1e3
            status[i] = -9 if dbg["fallback"] else int(dbg["qp_status"])
            u[i] = dbg["accel_mps2"], dbg["yaw_rate_cmd_radps"]
            n_active[i] = int(dbg["n_active"])
    finally:
        gc.enable()
    return {"wall_ns": wall_ns, "cpu_ns": cpu_ns, "solve_ns": solve_ns, "u": u, "status": status,
            "n_active": n_active, "n_rows": filt.n_rows}


def time_cvxpy(solve: Callable[[QpData], tuple[np.ndarray, str]], data: Sequence[QpData], warmup: int,
               label: str) -> dict:
    """Time ``solve`` over ``data`` (after ``warmup`` untimed solves); wall and CPU ns per step,
    z solutions (n, 2) and whether cvxpy reported the step optimal (n,)."""
    n = len(data)
    wall_ns, cpu_ns = np.zeros(n), np.zeros(n)
    z = np.zeros((n, 2))
    optimal = np.zeros(n, dtype=bool)
    clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
    report_every = max(1, n // 4)
    with warnings.catch_warnings():
        # cvxpy warns "Solution may be inaccurate"; such steps are counted as not optimal instead
        warnings.simplefilter("ignore", UserWarning)
        for d in data[:warmup]:
            solve(d)
        gc.disable()
        try:
            for i, d in enumerate(data):
                c0 = cpu_clock()
                t0 = clock()
                z[i], status = solve(d)
                wall_ns[i] = clock() - t0
                cpu_ns[i] = cpu_clock() - c0
                optimal[i] = status == cp.OPTIMAL
                if (i + 1) % report_every == 0 and i + 1 < n:
                    _progress(f"    {label}: {i + 1}/{n}")
        finally:
            gc.enable()
    return {"wall_ns": wall_ns, "cpu_ns": cpu_ns, "z": z, "optimal": optimal}


class OsqpReplica:
    """An OSQP problem set up as ``HocbfSafetyFilter._setup_qp`` sets up the filter's (P 2x2
    diagonal, A = [I_2; G] with a dense (k_max + 2) x 2 pattern, unused rows zero with l = -inf,
    warm starting from the previous solution), with ``settings`` for the variants; unlike the
    filter it returns OSQP's ``info``."""

    def __init__(self, k_max: int, settings: dict) -> None:
        self.k_max = k_max
        m = k_max + 2
        rows = np.arange(2, m)
        P = sp.csc_matrix((np.ones(2), np.array([0, 1]), np.array([0, 1, 2])), shape=(2, 2))
        A = sp.csc_matrix((np.ones(2 * (k_max + 1)), np.concatenate(([0], rows, [1], rows)),
                           np.array([0, k_max + 1, 2 * (k_max + 1)])), shape=(m, 2))
        self.prob = osqp.OSQP()
        self.prob.setup(P, np.zeros(2), A, np.full(m, -np.inf), np.full(m, np.inf), verbose=False,
                        warm_starting=True, **settings)
        self._Ax = np.zeros(2 * (k_max + 1))
        self._l = np.full(m, -np.inf)
        self._u = np.full(m, np.inf)

    def solve(self, d: QpData) -> tuple[np.ndarray, object, int, int]:
        """Solution z (2,), OSQP info, wall ns and CPU ns of update + solve."""
        k, k_max = len(d.b), self.k_max
        if k > k_max:
            raise ValueError(f"{k} rows > k_max {k_max}")
        Ax, l, u = self._Ax, self._l, self._u
        Ax[:] = 0.0
        Ax[0] = Ax[k_max + 1] = 1.0
        Ax[1:k + 1], Ax[k_max + 2:k_max + 2 + k] = d.G[:, 0], d.G[:, 1]
        l[:] = -np.inf
        l[:2], u[:2] = d.z_lo, d.z_hi
        l[2:2 + k] = d.b
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        self.prob.update(Px=d.Px, q=d.q, Ax=Ax, l=l, u=u)
        res = self.prob.solve(raise_error=False)
        wall = time.perf_counter_ns() - t0
        cpu = time.thread_time_ns() - c0
        return np.asarray(res.x, dtype=float), res.info, wall, cpu


def _osqp_settings(p: HocbfParams) -> dict:
    """The filter's OSQP settings (``HocbfSafetyFilter._setup_qp``)."""
    return {"eps_abs": p.eps_abs, "eps_rel": p.eps_rel, "max_iter": p.max_iter, "polishing": True}


def osqp_diagnostics(data: Sequence[QpData], exact: Sequence[np.ndarray | None], params: HocbfParams,
                     n_obstacles: int, warmup: int) -> dict:
    """OSQP's own figures for the filter's set-up and three variants (module docstring)."""
    base = _osqp_settings(params)
    k_filter = params.max_objects * params.ego_circles * params.max_object_circles
    k_tight = n_obstacles * params.ego_circles * params.max_object_circles
    variants = {"filter": (k_filter, base)}
    if k_tight < k_filter:
        variants["rows_for_n_objects"] = (k_tight, base)
    variants["no_polishing"] = (k_filter, {**base, "polishing": False})
    variants["max_iter_4000"] = (k_filter, {**base, "max_iter": 4000})
    degenerate = np.array([z is not None and near_parallel_vertex(d, z) for d, z in zip(data, exact)])
    out = {}
    for name, (k_max, settings) in variants.items():
        rep = OsqpReplica(k_max, settings)
        for d in data[:warmup]:
            rep.solve(d)
        rep.prob.warm_start(x=np.zeros(2), y=np.zeros(k_max + 2))
        n = len(data)
        wall, cpu, iters = np.zeros(n), np.zeros(n), np.zeros(n, dtype=int)
        status, polish, err = np.zeros(n, dtype=int), np.zeros(n, dtype=int), np.full(n, np.nan)
        gc.disable()
        try:
            for i, (d, z_ref) in enumerate(zip(data, exact)):
                z, info, wall[i], cpu[i] = rep.solve(d)
                iters[i], status[i], polish[i] = info.iter, info.status_val, info.status_polish
                if z_ref is not None and status[i] in SOLVED:
                    err[i] = float(np.linalg.norm(z - z_ref))
        finally:
            gc.enable()
        fig = _timing(wall, cpu)
        fig.update(rows=k_max + 2,
                   iter_median=float(np.median(iters)), iter_p90=float(np.percentile(iters, 90)),
                   iter_p99=float(np.percentile(iters, 99)), iter_max=int(iters.max()),
                   solved_inaccurate_steps=int(np.count_nonzero(status == 2)),
                   max_iter_steps=int(np.count_nonzero(status == MAX_ITER_REACHED)),
                   not_solved_steps=int(np.count_nonzero(~np.isin(status, SOLVED))),
                   polish_failed_steps=int(np.count_nonzero(polish < 0)) if settings["polishing"] else 0,
                   max_err_exact_z=float(np.nanmax(err)) if np.isfinite(err).any() else math.nan)
        if name == "filter":
            fig.update(near_parallel_vertex_steps=int(np.count_nonzero(degenerate)),
                       iter_median_near_parallel_vertex=float(np.median(iters[degenerate]))
                       if degenerate.any() else math.nan,
                       iter_median_other=float(np.median(iters[~degenerate])) if (~degenerate).any() else math.nan,
                       share_of_iter_above_p90_at_near_parallel_vertex=float(np.mean(
                           degenerate[iters > np.percentile(iters, 90)])) if np.any(iters > np.percentile(iters, 90))
                       else math.nan)
        out[name] = fig
    return out


# ----------------------------------------------------------------------------- the benchmark

def _diffs(u: np.ndarray, u_ref: np.ndarray, scale: np.ndarray, mask: np.ndarray) -> dict:
    """Largest differences of commands u (n, 2) to u_ref over ``mask``: in z = S u and per input."""
    d = (u - u_ref)[mask]
    dz = np.linalg.norm(d * scale[mask], axis=1)
    if len(dz) == 0 or not np.isfinite(dz).any():
        return {"z": math.nan, "accel_mps2": math.nan, "yaw_rate_radps": math.nan}
    return {"z": float(np.nanmax(dz)), "accel_mps2": float(np.nanmax(np.abs(d[:, 0]))),
            "yaw_rate_radps": float(np.nanmax(np.abs(d[:, 1])))}


def run_benchmark(steps: int = 1000, obstacles: Sequence[int] = (1, 5, 10, 20), max_objects: int | None = None,
                  cvxpy_solvers: Sequence[str] = ("OSQP", "CLARABEL"), seed: int = 0,
                  warmup: int | None = None) -> dict:
    """Run the benchmark (see the module docstring); returns the figures as a JSON-able dict with
    one entry per obstacle count under ``"results"``."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    solvers = _check_solvers(cvxpy_solvers)
    warm = warmup if warmup is not None else min(100, max(1, steps // 10))
    out = {"steps": steps, "dt_s": DT_S, "seed": seed, "cvxpy_version": cp.__version__,
           "osqp_version": osqp.__version__, "cvxpy_solvers": solvers, "results": []}
    for n_obs in obstacles:
        if n_obs < 1:
            raise ValueError(f"obstacle counts must be >= 1, got {n_obs}")
        mo = max(n_obs, HocbfParams().max_objects) if max_objects is None else max(n_obs, max_objects)
        out["results"].append(_run_obstacle_count(n_obs, mo, steps, solvers, seed, warm))
    return out


def _check_solvers(cvxpy_solvers: Sequence[str]) -> list[str]:
    """The cvxpy solver names, upper case; each must be installed and OSQP among them."""
    solvers = [s.upper() for s in cvxpy_solvers]
    for s in solvers:
        if s not in cp.installed_solvers():
            raise ValueError(f"cvxpy solver {s!r} is not installed; installed: {cp.installed_solvers()}")
    if "OSQP" not in solvers:
        raise ValueError("cvxpy_solvers must include OSQP (the ratios are taken against it)")
    return solvers


def _run_obstacle_count(n_obs: int, mo: int, steps: int, solvers: Sequence[str], seed: int, warm: int) -> dict:
    """One entry of ``"results"``: record the sequence for ``n_obs`` obstacles (filter
    ``max_objects`` ``mo``), time the filter, its exact solver and every cvxpy variant, compare
    the solutions and check the targets."""
    params = HocbfParams(max_objects=mo)
    t_start = time.perf_counter()
    _progress(f"{n_obs} obstacles (max_objects {mo}): recording {steps} QP steps ...")
    seq, counts = record_sequence(n_obs, steps, params, seed=seed + n_obs)
    _progress(f"  {counts['episodes']} episodes; timing the filter ...")
    filt = time_filter(replace(params, solver="osqp"), seq, warm)
    _progress("  timing the filter's exact solver (compiled, and its numpy form) ...")
    ex = time_filter(replace(params, solver="exact", exact_backend="c"), seq, warm)
    ex_np = time_filter(replace(params, solver="exact", exact_backend="numpy"), seq, warm)
    builder = HocbfSafetyFilter(replace(params, solver="osqp"))
    data = [qp_data(builder, s) for s in seq]
    exact = [exact_qp_solution(d) for d in data]
    scale = np.array([d.scale for d in data])
    u_exact = np.array([np.full(2, np.nan) if z is None else np.clip(z / d.scale, d.u_lo, d.u_hi)
                        for z, d in zip(exact, data)])
    solved = np.isin(filt["status"], SOLVED)
    accurate = filt["status"] == 1
    entry = {"obstacles": n_obs, "max_objects": mo, "rows": filt["n_rows"],
             "rows_in_use_max": int(max(len(d.b) for d in data)),
             "n_active_median": float(np.median(filt["n_active"])),
             "steps": len(seq), "qp_solved_steps": int(np.count_nonzero(solved)),
             "solved_inaccurate_steps": int(np.count_nonzero(filt["status"] == 2)),
             "exact_infeasible_steps": int(sum(z is None for z in exact)),
             "recording": counts,
             "osqp": _stats_us(filt["solve_ns"][solved]),
             "filter_update": _timing(filt["wall_ns"][solved], filt["cpu_ns"][solved]),
             "filter_vs_exact": _diffs(filt["u"], u_exact, scale, accurate),
             "filter_vs_exact_inaccurate_steps": _diffs(filt["u"], u_exact, scale, filt["status"] == 2),
             "cvxpy": {}}
    for solver in solvers:
        entry["cvxpy"].update(_time_cvxpy_solver(solver, params, data, filt, u_exact, scale, warm,
                                                 entry["osqp"]["median_us"]))
    _progress("  OSQP diagnostics ...")
    entry["osqp_diagnostics"] = osqp_diagnostics(data, exact, params, n_obs, warm)
    entry.update(_exact_figures(ex, ex_np, u_exact, scale))
    entry["exact_ratio_median"] = {v: entry["cvxpy"][f"{v}_osqp"]["median_us"] / entry["exact"]["median_us"]
                                   for v in ("rebuild", "param")}
    entry["targets"] = _targets(entry, n_obs)
    entry["wall_time_s"] = time.perf_counter() - t_start
    _progress(f"  done in {entry['wall_time_s']:.1f} s")
    return entry


def _time_cvxpy_solver(solver: str, params: HocbfParams, data: Sequence[QpData], filt: dict, u_exact: np.ndarray,
                       scale: np.ndarray, warm: int, osqp_median_us: float) -> dict:
    """The figures of the two cvxpy variants ("rebuild", "param") with ``solver``, keyed
    ``{variant}_{solver}``; ratios against the filter's OSQP median ``osqp_median_us``."""
    solved = np.isin(filt["status"], SOLVED)
    accurate = filt["status"] == 1
    opts = _osqp_settings(params) if solver == "OSQP" else {}
    variants = {"rebuild": CvxpyRebuild(solver, opts),
                "param": CvxpyParam(data[0].Px, filt["n_rows"] - 2, solver, opts)}
    figures = {}
    for name, variant in variants.items():
        label = f"cvxpy-{name} {solver}"
        _progress(f"  timing {label} ...")
        res = time_cvxpy(variant.solve, data, min(warm, 20) if name == "rebuild" else warm, label)
        u_c = np.array([np.clip(z / d.scale, d.u_lo, d.u_hi) for z, d in zip(res["z"], data)])
        fig = _timing(res["wall_ns"][solved], res["cpu_ns"][solved])
        fig.update(not_optimal_steps=int(np.count_nonzero(~res["optimal"])),
                   ratio_median=fig["median_us"] / osqp_median_us,
                   max_diff_to_filter=_diffs(u_c, filt["u"], scale, accurate & res["optimal"]),
                   max_diff_to_exact=_diffs(u_c, u_exact, scale, res["optimal"]))
        figures[f"{name}_{solver.lower()}"] = fig
    return figures


def _exact_figures(ex: dict, ex_np: dict, u_exact: np.ndarray, scale: np.ndarray) -> dict:
    """Times and agreement of the filter's exact solver, compiled (``ex``) and numpy (``ex_np``)."""
    ex_solved = ex["status"] == 1
    np_solved = ex_np["status"] == 1
    return {"exact": _stats_us(ex["solve_ns"][ex_solved]),
            "exact_update": _timing(ex["wall_ns"][ex_solved], ex["cpu_ns"][ex_solved]),
            "exact_solved_steps": int(np.count_nonzero(ex_solved)),
            "exact_vs_exact": _diffs(ex["u"], u_exact, scale, ex_solved),
            "exact_numpy": _stats_us(ex_np["solve_ns"][np_solved]),
            "exact_numpy_update": _timing(ex_np["wall_ns"][np_solved], ex_np["cpu_ns"][np_solved]),
            "exact_numpy_solved_steps": int(np.count_nonzero(np_solved)),
            "exact_numpy_vs_exact": _diffs(ex_np["u"], u_exact, scale, np_solved)}


def _targets(entry: dict, n_obs: int) -> dict:
    """The targets of the module docstring, met or not (None where they do not apply)."""
    osqp_ratios = [entry["cvxpy"][f"{v}_osqp"]["ratio_median"] for v in ("rebuild", "param")]
    cpu_p99 = entry["osqp_diagnostics"]["filter"]["cpu_p99_us"]
    return {
        "osqp_p99_under_100us": bool(entry["osqp"]["p99_us"] < OSQP_TARGET_P99_US) if n_obs <= 5 else None,
        # the same on thread CPU time (the replica of the filter's set-up): without preemption
        "osqp_cpu_p99_under_100us": bool(cpu_p99 < OSQP_TARGET_P99_US) if n_obs <= 5 else None,
        "osqp_20x_faster_than_cvxpy_median": bool(min(osqp_ratios) >= SPEEDUP_TARGET),
        "exact_p99_under_100us": bool(entry["exact"]["p99_us"] < OSQP_TARGET_P99_US) if n_obs <= 5 else None,
        "exact_20x_faster_than_cvxpy_median": bool(min(entry["exact_ratio_median"].values()) >= SPEEDUP_TARGET)}


def format_table(out: dict) -> str:
    """The figures of :func:`run_benchmark` as text tables (times in microseconds, median / p99)."""
    def mp(f: dict) -> str:
        return f"{f['median_us']:6.0f} /{f['p99_us']:6.0f}"

    def mpc(f: dict) -> str:
        return f"{f['cpu_median_us']:6.0f} /{f['cpu_p99_us']:6.0f}"

    lines = [f"HOCBF safety QP, {out['steps']} control steps per row (cvxpy {out['cvxpy_version']}, "
             f"OSQP {out['osqp_version']}); wall time in us, median / p99, over the steps the filter solved",
             f"{'obst':>4} {'rows':>4} {'solved':>9} | {'OSQP (filter)':>13} | {'filter update':>13} | "
             f"{'cvxpy-rebuild':>13} | {'cvxpy-param':>13} | {'rebuild/OSQP':>12} {'param/OSQP':>10}"]
    for e in out["results"]:
        rb, pa = e["cvxpy"]["rebuild_osqp"], e["cvxpy"]["param_osqp"]
        lines.append(f"{e['obstacles']:>4} {e['rows']:>4} {e['qp_solved_steps']:>4}/{e['steps']:<4} | "
                     f"{mp(e['osqp'])} | {mp(e['filter_update'])} | {mp(rb)} | {mp(pa)} | "
                     f"{rb['ratio_median']:11.1f}x {pa['ratio_median']:9.1f}x")
    lines += ["", "the filter's exact solver (solver = \"exact\", the rig's default), compiled (qp2d.c, one call: "
              "row scaling, bounds, projection, saturation) and in numpy (qp2d.py, the projection alone): "
              "wall time in us, median / p99",
              f"{'obst':>4} {'solved':>9} | {'exact (C)':>13} | {'filter update':>13} | {'rebuild/exact':>13} "
              f"{'param/exact':>11} | {'|dz| to exact':>13} | {'exact (numpy)':>13} | {'filter update':>13}"]
    for e in out["results"]:
        r = e["exact_ratio_median"]
        lines.append(f"{e['obstacles']:>4} {e['exact_solved_steps']:>4}/{e['steps']:<4} | {mp(e['exact'])} | "
                     f"{mp(e['exact_update'])} | {r['rebuild']:12.1f}x {r['param']:10.1f}x | "
                     f"{e['exact_vs_exact']['z']:13.1e} | {mp(e['exact_numpy'])} | {mp(e['exact_numpy_update'])}")
    lines += ["", "every cvxpy variant (wall and thread-CPU time in us, median / p99) and its largest difference "
              "in z = S u (m/s^2-like) to the filter's command and to the exact solution"]
    lines.append(f"{'obst':>4} {'variant':<17} {'wall':>13} {'cpu':>13} {'ratio':>7} {'|dz| filter':>11} "
                 f"{'|dz| exact':>10} {'not opt':>7}")
    for e in out["results"]:
        for name, f in e["cvxpy"].items():
            lines.append(f"{e['obstacles']:>4} {name:<17} {mp(f)} {mpc(f)} {f['ratio_median']:6.1f}x "
                         f"{f['max_diff_to_filter']['z']:11.1e} {f['max_diff_to_exact']['z']:10.1e} "
                         f"{f['not_optimal_steps']:>7}")
        fe, fi = e["filter_vs_exact"], e["filter_vs_exact_inaccurate_steps"]
        lines.append(f"{e['obstacles']:>4} {'filter (OSQP)':<17} update cpu {mpc(e['filter_update'])}; |dz| to exact "
                     f"{fe['z']:.1e} (status 1), {fi['z']:.1e} over its {e['solved_inaccurate_steps']} "
                     "'solved inaccurate' steps")
    lines += ["", "OSQP diagnostics (OSQP set up as the filter sets it up, and variants): time in us; "
              "ADMM iterations median / p90 / p99 / max"]
    lines.append(f"{'obst':>4} {'variant':<19} {'rows':>4} {'wall':>13} {'cpu':>13} {'iterations':>19} "
                 f"{'max_iter':>8} {'inacc':>5} {'pol.fail':>8} {'|dz| exact':>10}")
    for e in out["results"]:
        for name, f in e["osqp_diagnostics"].items():
            lines.append(f"{e['obstacles']:>4} {name:<19} {f['rows']:>4} {mp(f)} {mpc(f)} "
                         f"{f['iter_median']:4.0f} /{f['iter_p90']:4.0f} /{f['iter_p99']:4.0f} /{f['iter_max']:5d} "
                         f"{f['max_iter_steps']:>8} {f['solved_inaccurate_steps']:>5} {f['polish_failed_steps']:>8} "
                         f"{f['max_err_exact_z']:10.1e}")
        f = e["osqp_diagnostics"]["filter"]
        lines.append(f"{'':>4} solution at a vertex of two rows within {NEAR_PARALLEL_DEG:.0f} deg of (anti)parallel: "
                     f"{f['near_parallel_vertex_steps']} steps, median {f['iter_median_near_parallel_vertex']:.0f} "
                     f"iterations (others {f['iter_median_other']:.0f}); "
                     f"{100 * f['share_of_iter_above_p90_at_near_parallel_vertex']:.0f} % of the steps above the "
                     "iteration p90")
    lines += ["", "targets (reported, not asserted):"]
    def verdict(flag):
        return "n/a (> 5 obstacles)" if flag is None else ("met" if flag else "MISSED")

    for e in out["results"]:
        t = e["targets"]
        lines.append(f"  {e['obstacles']:>2} obstacles: OSQP p99 < {OSQP_TARGET_P99_US:.0f} us: wall "
                     f"{verdict(t['osqp_p99_under_100us'])} ({e['osqp']['p99_us']:.0f} us), CPU "
                     f"{verdict(t['osqp_cpu_p99_under_100us'])} "
                     f"({e['osqp_diagnostics']['filter']['cpu_p99_us']:.0f} us); >= {SPEEDUP_TARGET:.0f}x faster "
                     f"than both cvxpy-OSQP variants at the median: "
                     f"{'met' if t['osqp_20x_faster_than_cvxpy_median'] else 'MISSED'}")
        lines.append(f"  {e['obstacles']:>2} obstacles: exact solver p99 < {OSQP_TARGET_P99_US:.0f} us: "
                     f"{verdict(t['exact_p99_under_100us'])} ({e['exact']['p99_us']:.0f} us); >= "
                     f"{SPEEDUP_TARGET:.0f}x faster than both cvxpy-OSQP variants at the median: "
                     f"{'met' if t['exact_20x_faster_than_cvxpy_median'] else 'MISSED'}")
    return "\n".join(lines)


def _json_safe(value):
    """``value`` with NaN and infinities replaced by None (strict JSON)."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from exc
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=1000, help="QP-solved control steps per obstacle count")
    ap.add_argument("--obstacles", type=_int_list, default=[1, 5, 10, 20], help="comma-separated counts")
    ap.add_argument("--json", type=Path, default=None, help="write the figures to this file")
    ap.add_argument("--max-objects", type=int, default=None,
                    help="filter max_objects (default max(N, 10), the deployed padding)")
    ap.add_argument("--cvxpy-solvers", default="OSQP,CLARABEL", help="comma-separated, must include OSQP")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.steps < 1:
        ap.error("--steps must be >= 1")
    if args.max_objects is not None and args.max_objects < 1:
        ap.error("--max-objects must be >= 1")
    try:
        out = run_benchmark(args.steps, args.obstacles, args.max_objects,
                            [s for s in args.cvxpy_solvers.split(",") if s.strip()], args.seed)
    except ValueError as exc:
        ap.error(str(exc))
    print(format_table(out))
    if args.json is not None:
        args.json.write_text(json.dumps(_json_safe(out), indent=2, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
