"""The safety-QP benchmark (benchmarks/qp_solve.py): its exact reference solution, and a short run
whose output has the documented structure and whose solvers agree with each other.

No timing is asserted (shared, noisy machine). Agreement tolerance: 1e-3 in the filter's variable
z = S u, which is ``HocbfParams.feasibility_tol``, the violation of a unit-norm row the filter
itself accepts; since every row is unit norm in z, a difference of d in z moves each row's value
by at most d, so solutions closer than that are the same solution to the filter. Polished OSQP
solutions agree to about 1e-9 and Clarabel's to about 1e-6, far inside it. Where OSQP's polish
fails (1-2 steps in 1000 in the full benchmark), ADMM at eps 1e-4 leaves up to ~5e-2: the
benchmark reports that; the short, seeded sequences here have no such step.
"""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from ecu.controllers.hocbf_filter import HocbfParams, HocbfSafetyFilter

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "qp_solve.py"
TOL_Z = HocbfParams().feasibility_tol


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("qp_solve_bench", BENCH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _qp(bench, z0, G, b, lo=(-10.0, -10.0), hi=(10.0, 10.0)):
    """QP data with cost |z - z0|^2 (Px = 2, q = -2 z0), scale 1."""
    z0 = np.asarray(z0, float)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return bench.QpData(np.full(2, 2.0), -2.0 * z0, np.asarray(G, float).reshape(-1, 2), np.asarray(b, float),
                        lo, hi, np.ones(2), lo, hi)


def test_exact_solution_reference_values(bench):
    # inside the polygon: z0 itself
    assert np.allclose(bench.exact_qp_solution(_qp(bench, [1.0, 2.0], [[1.0, 0.0]], [0.0])), [1.0, 2.0])
    # one violated half-plane x + y >= 2 from the origin: the foot point (1, 1)
    s = 1 / math.sqrt(2)
    assert np.allclose(bench.exact_qp_solution(_qp(bench, [0.0, 0.0], [[s, s]], [2 * s])), [1.0, 1.0])
    # wedge x >= 1, y >= 3: the vertex
    assert np.allclose(bench.exact_qp_solution(_qp(bench, [0.0, 0.0], [[1, 0], [0, 1]], [1.0, 3.0])), [1.0, 3.0])
    # a row and an input bound: x >= 1 with y <= -2 from (0, 0)
    z = bench.exact_qp_solution(_qp(bench, [0.0, 0.0], [[1, 0]], [1.0], hi=(10.0, -2.0)))
    assert np.allclose(z, [1.0, -2.0])
    # x >= 1 and -x >= 0: empty
    assert bench.exact_qp_solution(_qp(bench, [0.0, 0.0], [[1, 0], [-1, 0]], [1.0, 0.0])) is None


def test_exact_solution_is_the_projection_on_random_polygons(bench):
    """Against a dense grid search of the same problem (independent of the enumeration): the exact
    point is feasible, no feasible grid point is closer to z0, and the best one is nearly as close."""
    rng = np.random.default_rng(3)
    gx, gy = np.meshgrid(np.linspace(-3, 3, 601), np.linspace(-3, 3, 601))
    grid = np.column_stack((gx.ravel(), gy.ravel()))
    for _ in range(5):
        ang = rng.uniform(0, 2 * np.pi, 4)
        G = np.column_stack((np.cos(ang), np.sin(ang)))
        b = rng.uniform(-1.5, -0.2, 4)  # the origin is inside, the polygon not empty
        z0 = rng.uniform(-3, 3, 2)
        d = _qp(bench, z0, G, b, lo=(-3.0, -3.0), hi=(3.0, 3.0))
        z = bench.exact_qp_solution(d)
        feasible = grid[np.all(grid @ G.T >= b, axis=1)]
        best = np.sqrt(np.min(np.sum((feasible - z0) ** 2, axis=1)))
        assert np.all(G @ z >= b - 1e-9)
        dist = np.linalg.norm(z - z0)
        assert dist <= best + 1e-12 and best - dist < 0.01 * math.sqrt(2)  # grid spacing 0.01


def test_recorded_steps_all_need_the_qp(bench):
    params = HocbfParams(max_objects=10)
    seq, counts = bench.record_sequence(5, 30, params, seed=4)
    assert len(seq) == 30 and counts["episodes"] >= 1
    filt = HocbfSafetyFilter(params)
    statuses = [filt.update(s.ego, s.nominal, s.objects)[1]["qp_status"] for s in seq]
    assert sum(st in (1.0, 2.0) for st in statuses) >= 27  # not the pass-through path (status 0)
    speeds = [s.ego.speed_mps for s in seq]
    assert max(speeds) >= 10.0 and len(seq[0].objects) == 5
    # the state moves between consecutive steps (realistic warm starts)
    assert all(b.ego.t_s > a.ego.t_s or b.ego.t_s == 0.0 for a, b in zip(seq, seq[1:]))


def test_short_run_structure_and_agreement(bench, tmp_path, capsys):
    out_file = tmp_path / "qp.json"
    assert bench.main(["--steps", "15", "--obstacles", "1,5", "--json", str(out_file)]) == 0
    table = capsys.readouterr().out
    out = json.loads(out_file.read_text())
    assert out["steps"] == 15 and out["cvxpy_solvers"] == ["OSQP", "CLARABEL"]
    assert [e["obstacles"] for e in out["results"]] == [1, 5]
    for e in out["results"]:
        n = e["obstacles"]
        assert e["max_objects"] == 10 and e["rows"] == 2 + 10 * 9
        assert e["steps"] == 15 and e["qp_solved_steps"] >= 13
        assert 0 < e["rows_in_use_max"] <= 9 * n
        for key in ("osqp", "filter_update"):
            assert 0.0 < e[key]["median_us"] <= e[key]["p99_us"] <= e[key]["max_us"]
        # the whole update() call includes the OSQP solve
        assert e["filter_update"]["median_us"] > e["osqp"]["median_us"]
        assert set(e["cvxpy"]) == {"rebuild_osqp", "param_osqp", "rebuild_clarabel", "param_clarabel"}
        for name, f in e["cvxpy"].items():
            assert f["median_us"] > 0.0 and f["ratio_median"] == pytest.approx(f["median_us"] / e["osqp"]["median_us"])
            assert f["not_optimal_steps"] <= 1, name
            assert f["max_diff_to_filter"]["z"] <= TOL_Z, name
            assert f["max_diff_to_exact"]["z"] <= TOL_Z, name
        assert e["filter_vs_exact"]["z"] <= TOL_Z
        diag = e["osqp_diagnostics"]
        assert set(diag) == {"filter", "rows_for_n_objects", "no_polishing", "max_iter_4000"}
        assert diag["filter"]["rows"] == e["rows"] and diag["rows_for_n_objects"]["rows"] == 2 + 9 * n
        assert diag["filter"]["iter_median"] >= 1 and diag["filter"]["max_err_exact_z"] <= TOL_Z
        assert set(e["targets"]) == {"osqp_p99_under_100us", "osqp_cpu_p99_under_100us",
                                     "osqp_20x_faster_than_cvxpy_median", "exact_p99_under_100us",
                                     "exact_20x_faster_than_cvxpy_median"}
        # the exact solver: the same commands as the exact reference, on every step it solved
        assert e["exact_solved_steps"] >= e["qp_solved_steps"] - 1 and e["exact_vs_exact"]["z"] <= 1e-6
        assert e["exact"]["median_us"] > 0.0
        assert isinstance(e["targets"]["osqp_p99_under_100us"], bool)
        assert isinstance(e["targets"]["osqp_cpu_p99_under_100us"], bool)
        assert f"\n   {n}   92 " in table  # one row per obstacle count in the main table
    assert "targets (reported, not asserted)" in table


def test_bad_arguments_are_rejected(bench):
    with pytest.raises(SystemExit):
        bench.main(["--obstacles", "0,5"])
    with pytest.raises(ValueError):
        bench.run_benchmark(steps=5, obstacles=(1,), cvxpy_solvers=("CLARABEL",))
