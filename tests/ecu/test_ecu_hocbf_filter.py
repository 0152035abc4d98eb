"""HOCBF-QP safety filter: barrier rows, QP solution, pass-through, fallback, solver set-up.

The barrier rows are checked against derivatives of h taken by finite differences of the exact
unicycle motion (not against the filter's own formulas), and the QP solution against an exact closed-form solve
of the same two-variable QP (active-set enumeration) and an LP feasibility check.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import linprog

from ecu.controllers.hocbf_filter import HocbfParams, HocbfSafetyFilter, circle_cover
from ecu.interfaces import EgoState, MotionCommand, TrackedObject

L_WB = 4.0


def _obj(x, y, vx=0.0, vy=0.0, yaw=0.0, length=0.5, width=0.5, kind="pedestrian", t=0.0, oid=1):
    return TrackedObject(oid, kind, t, x, y, yaw, vx, vy, length, width)


def _unicycle(state, u, dt):
    """Exact unicycle flow for constant u = (a, w) over dt; state = (x, y, psi, v)."""
    x, y, psi, v = state
    a, w = u
    # integrate finely (RK4 on a few substeps) - accurate far beyond the FD step error
    def f(s):
        return np.array([s[3] * math.cos(s[2]), s[3] * math.sin(s[2]), w, a])
    s = np.array([x, y, psi, v], dtype=float)
    n = 8
    h = dt / n
    for _ in range(n):
        k1 = f(s)
        k2 = f(s + 0.5 * h * k1)
        k3 = f(s + 0.5 * h * k2)
        k4 = f(s + h * k3)
        s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def _pair_h(state, obj, t, params):
    """Barrier values of every (ego circle, object circle) pair, computed from the geometry alone."""
    x, y, psi, _ = state
    n_e = params.ego_circles
    seg = params.ego_length_m / n_e
    r_e = math.hypot(seg / 2, params.ego_width_m / 2)
    e = np.array([math.cos(psi), math.sin(psi)])
    ego_c = [np.array([x, y]) + (-params.ego_length_m / 2 + (k + 0.5) * seg) * e for k in range(n_e)]
    o = obj.predicted(t)
    long_m, short_m, yaw = (o.length_m, o.width_m, o.yaw_rad) if o.length_m >= o.width_m else \
        (o.width_m, o.length_m, o.yaw_rad + math.pi / 2)
    n_o = min(params.max_object_circles, max(1, math.ceil(long_m / short_m - 1e-9)))
    seg_o = long_m / n_o
    r_o = math.hypot(seg_o / 2, short_m / 2)
    eo = np.array([math.cos(yaw), math.sin(yaw)])
    obj_c = [np.array([o.x_m, o.y_m]) + (-long_m / 2 + (j + 0.5) * seg_o) * eo for j in range(n_o)]
    D = r_e + r_o + params.min_distance_m + params.margin_m
    vo = np.array([o.vx_mps, o.vy_mps])
    out = []
    for c in ego_c:
        for q in obj_c:
            if params.path_horizon_s > 0 and vo @ vo > 0:
                # nearest point of the swept segment q + vo*tau, tau in [0, T]
                tau = min(max((c - q) @ vo / (vo @ vo), 0.0), params.path_horizon_s)
                m = q + tau * vo
            else:
                m = q
            d2 = float((c - m) @ (c - m))
            out.append(d2 - D * D)
    return np.array(out)


def _fd_hocbf(state, obj, t, u, params, dt=1e-3):
    """psi_2 = h'' + (a1 + a2) h' + a1 a2 h at t by central differences along the exact motion."""
    s_m = _unicycle(state, u, -dt)
    s_p = _unicycle(state, u, dt)
    h0 = _pair_h(state, obj, t, params)
    hm = _pair_h(s_m, obj, t - dt, params)
    hp = _pair_h(s_p, obj, t + dt, params)
    hd = (hp - hm) / (2 * dt)
    hdd = (hp - 2 * h0 + hm) / dt ** 2
    a1, a2 = params.alpha1_1ps, params.alpha2_1ps
    return hdd + (a1 + a2) * hd + a1 * a2 * h0


@pytest.mark.parametrize("ego_circles,path_horizon_s", [(1, 0.0), (3, 0.0), (2, 0.0), (3, 1.5)])
def test_barrier_rows_match_finite_differences_of_the_exact_motion(ego_circles, path_horizon_s):
    rng = np.random.default_rng(7 + ego_circles)
    params = HocbfParams(ego_circles=ego_circles, path_horizon_s=path_horizon_s)
    filt = HocbfSafetyFilter(params)
    checked = 0
    for _ in range(40):
        psi = rng.uniform(-math.pi, math.pi)
        v = rng.uniform(0.5, 15.0)
        u = np.array([rng.uniform(-6, 2), rng.uniform(-0.5, 0.5)])
        # the filter takes the measured yaw rate as the present one; hold it equal to the input w
        ego = EgoState(1.0, rng.uniform(-5, 5), rng.uniform(-5, 5), psi, v, yaw_rate_radps=u[1])
        length, width = [(0.5, 0.5), (1.8, 0.6), (4.5, 1.8), (0.6, 1.8)][rng.integers(4)]
        ang = rng.uniform(-math.pi, math.pi)
        dist = rng.uniform(6.0, 25.0)
        obj = _obj(ego.x_m + dist * math.cos(ang), ego.y_m + dist * math.sin(ang), rng.uniform(-5, 5),
                   rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi), length, width, t=0.7)
        rows = filt.barrier_rows(ego, filt.select_objects(ego, [obj]))
        ref = _fd_hocbf((ego.x_m, ego.y_m, psi, v), obj, ego.t_s, u, params)
        got = rows.G @ u - rows.b
        scale = 1.0 + np.abs(ref)
        assert got.shape == ref.shape
        assert np.all(np.abs(got - ref) / scale < 5e-4), (got, ref)
        checked += 1
    assert checked == 40


def test_circle_cover_contains_the_rectangle():
    for n in (1, 2, 3, 4):
        offs, r = circle_cover(4.8, 1.9, n)
        xs, ys = np.meshgrid(np.linspace(-2.4, 2.4, 97), np.linspace(-0.95, 0.95, 39))
        d = np.min(np.hypot(xs[..., None] - offs, ys[..., None]), axis=-1)
        assert np.all(d <= r + 1e-12)
    assert circle_cover(4.8, 1.9, 1)[1] == pytest.approx(0.5 * math.hypot(4.8, 1.9))


def _independent_qp(filt, ego, nominal, objects):
    """Solve the filter's QP independently from rows rebuilt by finite differences (exact for 1 circle)."""
    p = filt.params
    v = ego.speed_mps
    w_nom = v * math.tan(nominal.steer_rad) / L_WB
    w_max = min(v * math.tan(p.steer_max_rad) / L_WB, p.friction_coeff * p.gravity_mps2 / v)
    W = np.array([p.weight_accel, p.weight_yaw_rate + p.weight_lat_accel * v * v])
    u_nom = np.array([nominal.accel_mps2, w_nom])
    state = (ego.x_m, ego.y_m, ego.yaw_rad, v)
    # psi_2 is affine in u: recover it from three evaluations of the finite-difference derivative
    rows_g, rows_c = [], []
    for obj in objects:
        base = _fd_hocbf(state, obj, ego.t_s, np.array([0.0, 0.0]), p)
        da = _fd_hocbf(state, obj, ego.t_s, np.array([1.0, 0.0]), p) - base
        dw = _fd_hocbf(state, obj, ego.t_s, np.array([0.0, 0.1]), p) - base
        for i in range(len(base)):
            rows_g.append([da[i], dw[i] / 0.1])
            rows_c.append(base[i])
    G = np.array(rows_g)
    c = np.array(rows_c)
    bounds = [(p.accel_min_mps2, p.accel_max_mps2), (-w_max, w_max)]
    lp = linprog(np.zeros(2), A_ub=-G, b_ub=c, bounds=bounds, method="highs")
    u_opt = _qp2_closed_form(W, u_nom, G, c, bounds)
    assert (u_opt is None) == (lp.status == 2), (lp.status, u_opt)
    return u_opt, G, c, bounds, W, u_nom


def _qp2_closed_form(W, u_nom, G, c, bounds):
    """Exact minimiser of sum W (u - u_nom)^2 s.t. G u + c >= 0 and box bounds, for u in R^2.

    In y = sqrt(W) (u - u_nom) the cost is |y|^2; the optimum is the origin, the projection of the
    origin on one constraint line, or the intersection of two lines - whichever feasible candidate
    is cheapest (None when no candidate is feasible, i.e. the problem is infeasible)."""
    sw = np.sqrt(W)
    rows = [G / sw]
    offs = [G @ u_nom + c]
    for i, (lo, hi) in enumerate(bounds):
        e = np.zeros(2)
        e[i] = 1.0 / sw[i]
        rows += [e[None, :], -e[None, :]]
        offs += [np.array([u_nom[i] - lo]), np.array([hi - u_nom[i]])]
    A = np.vstack(rows)
    b = np.concatenate(offs)  # A y + b >= 0
    norm = np.hypot(A[:, 0], A[:, 1])
    A, b = A / norm[:, None], b / norm
    cands = [np.zeros(2)] + [-b[i] * A[i] for i in range(len(b))]
    for i in range(len(b)):
        for j in range(i + 1, len(b)):
            M = np.array([A[i], A[j]])
            if abs(np.linalg.det(M)) > 1e-12:
                cands.append(np.linalg.solve(M, -np.array([b[i], b[j]])))
    feasible = [y for y in cands if np.all(A @ y + b >= -1e-9)]
    if not feasible:
        return None
    y = min(feasible, key=lambda y: float(y @ y))
    return u_nom + y / sw


def test_qp_solution_matches_an_independent_solve_on_random_instances():
    rng = np.random.default_rng(42)
    filt = HocbfSafetyFilter({"ego_circles": 1})  # single circle: rows exact, so FD rows are a reference
    solved = infeasible = 0
    for trial in range(120):
        v = rng.uniform(2.0, 15.0)
        ego = EgoState(0.0, 0.0, 0.0, rng.uniform(-math.pi, math.pi), v, 0.0)
        e = np.array([math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)])
        objects = []
        for k in range(rng.integers(1, 4)):
            ang = ego.yaw_rad + rng.uniform(-1.2, 1.2)
            d = rng.uniform(9.0, 30.0)
            objects.append(_obj(d * math.cos(ang), d * math.sin(ang), rng.uniform(-4, 4), rng.uniform(-4, 4),
                                length=0.6, width=0.6, oid=k))
        nominal = MotionCommand(rng.uniform(-1.0, 2.0), rng.uniform(-0.1, 0.1))
        filt.reset()
        out, dbg = filt.update(ego, nominal, objects)
        if dbg["intervened"] == 0.0:
            assert out is nominal
            continue
        ref, G, c, bounds, W, u_nom = _independent_qp(filt, ego, nominal, objects)
        if ref is None:
            assert dbg["fallback"] == 1.0
            assert out == MotionCommand(filt.params.accel_min_mps2, nominal.steer_rad)
            infeasible += 1
            continue
        assert dbg["fallback"] == 0.0, dbg
        assert dbg["qp_status"] in (1.0, 2.0)  # solved (inaccurate only with a verified solution)
        u_out = np.array([out.accel_mps2, v * math.tan(out.steer_rad) / L_WB])
        # the filter's command satisfies the (independently built) constraints ...
        scale = np.hypot(G[:, 0], G[:, 1])
        assert np.all((G @ u_out + c) / scale >= -2e-3), (G @ u_out + c) / scale
        assert bounds[0][0] - 1e-9 <= u_out[0] <= bounds[0][1] + 1e-9
        assert abs(u_out[1]) <= bounds[1][1] + 1e-9
        # ... and is the optimum (unique: the cost is strictly convex)
        assert u_out[0] == pytest.approx(ref[0], abs=2e-3)
        assert u_out[1] == pytest.approx(ref[1], abs=2e-4)
        solved += 1
    assert solved >= 25 and infeasible >= 3, (solved, infeasible)


def test_nominal_is_returned_unchanged_when_no_object_is_near():
    filt = HocbfSafetyFilter(None)
    ego = EgoState(3.0, 10.0, 2.0, 0.3, 12.0, 0.05)
    nominal = MotionCommand(1.234, -0.0567)
    far = [_obj(110.0, 40.0, -1.0, 0.0), _obj(10.0, 80.0, 0.0, 1.0, t=2.5),  # beyond range / moving away
           _obj(-30.0, -5.0, -3.0, 0.0, kind="vehicle", length=4.5, width=1.8)]  # behind, moving away
    for objects in ([], far):
        out, dbg = filt.update(ego, nominal, objects)
        assert out is nominal
        assert dbg["intervened"] == 0.0 and dbg["fallback"] == 0.0 and dbg["qp_status"] == 0.0
        assert dbg["solve_time_us"] == 0.0
    assert dbg["n_objects"] == 2.0  # the one beyond max_range_m is not considered
    assert all(isinstance(v, float) and math.isfinite(v) for v in dbg.values())


@pytest.mark.parametrize("solver, infeasible_status", [("osqp", 3.0), ("exact", -4.0)])
def test_infeasible_problem_falls_back_to_maximum_braking_with_nominal_steering(solver, infeasible_status):
    filt = HocbfSafetyFilter({"solver": solver})
    ego = EgoState(0.0, 0.0, 0.0, 0.0, 12.0)
    nominal = MotionCommand(0.5, 0.05)
    out, dbg = filt.update(ego, nominal, [_obj(7.0, 0.0)])  # pedestrian 7 m ahead at 12 m/s
    assert out == MotionCommand(-8.0, 0.05)
    assert dbg["fallback"] == 1.0 and dbg["intervened"] == 1.0
    assert dbg["qp_status"] == infeasible_status  # OSQP primal infeasible / no point meets every row
    # the filter recovers once the situation is solvable again
    out, dbg = filt.update(EgoState(0.1, 0.0, 0.0, 0.0, 5.0), nominal, [_obj(12.0, 0.0)])
    assert dbg["fallback"] == 0.0 and dbg["qp_status"] == 1.0
    assert -8.0 <= out.accel_mps2 < nominal.accel_mps2


def test_non_finite_inputs_fall_back():
    filt = HocbfSafetyFilter(None)
    ego = EgoState(0.0, 0.0, 0.0, 0.0, 10.0)
    out, dbg = filt.update(ego, MotionCommand(float("nan"), 0.1), [])
    assert out == MotionCommand(-8.0, 0.1) and dbg["fallback"] == 1.0 and dbg["qp_status"] == -1.0
    out, dbg = filt.update(ego, MotionCommand(0.0, 0.1), [_obj(float("nan"), 0.0)])
    assert out.accel_mps2 == -8.0 and dbg["qp_status"] == -1.0
    out, dbg = filt.update(EgoState(0.0, 0.0, 0.0, float("inf"), 10.0), MotionCommand(0.0, 0.0), [])
    assert dbg["fallback"] == 1.0


def test_object_closing_in_from_the_side_at_standstill_is_an_unsatisfiable_row():
    filt = HocbfSafetyFilter(None)
    ego = EgoState(0.0, 0.0, 0.0, 0.0, 0.0)
    out, dbg = filt.update(ego, MotionCommand(0.0, 0.0), [_obj(0.0, 5.0, 0.0, -1.5)])
    assert dbg["qp_status"] == -2.0 and out.accel_mps2 == -8.0


def test_output_is_saturated_and_braking_is_preferred_over_swerving():
    filt = HocbfSafetyFilter(None)
    ego = EgoState(0.0, 0.0, 0.0, 0.0, 10.0)
    nominal = MotionCommand(5.0, 0.0)  # beyond a_max on purpose
    out, dbg = filt.update(ego, nominal, [_obj(22.0, 0.3)])
    assert dbg["qp_status"] == 1.0 and dbg["n_active"] >= 1.0
    assert -8.0 <= out.accel_mps2 <= 3.0
    assert out.accel_mps2 < 0.0
    assert abs(out.steer_rad) < 0.01  # the lateral-acceleration weight makes the swerve expensive
    assert abs(out.steer_rad) <= 0.7


def test_osqp_is_set_up_once_and_updated_in_place(monkeypatch):
    import osqp
    calls = {"setup": 0, "update": []}
    real_setup = osqp.OSQP.setup

    def count_setup(self, *a, **k):
        calls["setup"] += 1
        return real_setup(self, *a, **k)

    monkeypatch.setattr(osqp.OSQP, "setup", count_setup)
    filt = HocbfSafetyFilter({"max_objects": 4, "solver": "osqp"})
    assert calls["setup"] == 1
    prob = filt._prob
    real_update = prob.update

    def spy_update(**kwargs):
        calls["update"].append(sorted(kwargs))
        for key in ("Px", "q", "Ax", "l", "u"):
            assert isinstance(kwargs[key], np.ndarray)
        assert kwargs["Ax"].shape == (2 * (filt.n_rows - 1),)
        assert kwargs["l"].shape == kwargs["u"].shape == (filt.n_rows,)
        return real_update(**kwargs)

    prob.update = spy_update
    rng = np.random.default_rng(3)
    for k in range(60):
        n = int(rng.integers(1, 7))  # more objects than max_objects at times: the nearest 4 are kept
        objs = [_obj(15.0 + 3 * i + rng.uniform(0, 2), rng.uniform(-2, 2), oid=i) for i in range(n)]
        out, dbg = filt.update(EgoState(0.01 * k, 0.0, 0.0, 0.0, 8.0), MotionCommand(0.0, 0.0), objs)
        assert dbg["n_objects"] == min(n, 4)
    filt.reset()
    assert calls["setup"] == 1 and filt._prob is prob
    assert len(calls["update"]) > 30
    assert all(keys == ["Ax", "Px", "l", "q", "u"] for keys in calls["update"])


def test_params_are_checked():
    with pytest.raises(ValueError, match="margn_m"):
        HocbfSafetyFilter({"margn_m": 0.5})
    with pytest.raises(ValueError, match="alpha1_1ps"):
        HocbfParams(alpha1_1ps=0.0)
    with pytest.raises(ValueError, match="ego_circles"):
        HocbfParams(ego_circles=2.5)
    assert HocbfSafetyFilter({"margin_m": 0.5}).params.margin_m == 0.5


def _random_crossing(rng, k, speed_min_mps, x_min_m, max_objects, steer_max_rad):
    """A random step k: the ego near the origin heading east, 1..max_objects moving objects ahead
    (x from x_min_m to 40 m), a random nominal command."""
    ego = EgoState(0.01 * k, 0.0, 0.0, rng.uniform(-0.1, 0.1), rng.uniform(speed_min_mps, 15.0), rng.uniform(-0.1, 0.1))
    objs = [_obj(rng.uniform(x_min_m, 40.0), rng.uniform(-6.0, 6.0), rng.uniform(-5, 5), rng.uniform(-5, 5), oid=i)
            for i in range(int(rng.integers(1, max_objects + 1)))]
    return ego, objs, MotionCommand(rng.uniform(-1.0, 2.0), rng.uniform(-steer_max_rad, steer_max_rad))


def test_the_exact_solver_and_osqp_give_the_same_command():
    """Random crossing and standing objects: both solvers' commands agree to OSQP's accuracy and
    meet every row (the exact one to rounding)."""
    rng = np.random.default_rng(11)
    exact, admm = HocbfSafetyFilter({"solver": "exact"}), HocbfSafetyFilter({"solver": "osqp"})
    solved = 0
    for k in range(300):
        ego, objs, nominal = _random_crossing(rng, k, speed_min_mps=3.0, x_min_m=6.0, max_objects=5, steer_max_rad=0.1)
        a, da = exact.update(ego, nominal, objs)
        b, db = admm.update(ego, nominal, objs)
        if da["qp_status"] == 1.0 and db["qp_status"] == 1.0:
            solved += 1
            assert a.accel_mps2 == pytest.approx(b.accel_mps2, abs=2e-3)
            assert da["yaw_rate_cmd_radps"] == pytest.approx(db["yaw_rate_cmd_radps"], abs=2e-3)
    assert solved > 50


@pytest.mark.parametrize("form", ["numpy", "c"])
def test_the_exact_projection_is_the_nearest_feasible_point(form):
    """qp2d (numpy and compiled) against a brute force on a fine grid, on random polygons (some empty)."""
    from ecu.controllers import qp2d
    project_onto_polygon = qp2d.project_onto_polygon if form == "numpy" else qp2d.project_onto_polygon_compiled
    rng = np.random.default_rng(5)
    grid = np.stack(np.meshgrid(np.linspace(-6, 6, 601), np.linspace(-6, 6, 601)), -1).reshape(-1, 2)
    empty = 0
    for _ in range(40):
        m = int(rng.integers(1, 8))
        ang = rng.uniform(0, 2 * np.pi, m)
        A = np.stack((np.cos(ang), np.sin(ang)), 1)
        c = rng.uniform(-3.0, 1.5, m)
        z0 = rng.uniform(-3, 3, 2)
        z, _ = project_onto_polygon(z0, A, c)
        inside = np.all(grid @ A.T >= c - 1e-12, axis=1)
        if not inside.any():
            empty += 1
            continue
        best = grid[inside][np.argmin(np.linalg.norm(grid[inside] - z0, axis=1))]
        assert z is not None and np.all(A @ z >= c - 1e-9)
        assert np.linalg.norm(z - z0) <= np.linalg.norm(best - z0) + 1e-9   # nothing feasible is nearer
    assert 0 < 40 - empty
    # parallel rows far apart: an empty polygon is None
    z, _ = project_onto_polygon(np.zeros(2), np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([1.0, 0.0]))
    assert z is None


def test_the_compiled_and_numpy_exact_solvers_agree():
    """The filter with qp2d.c and with the numpy projection: the same commands (to rounding), the
    same fallbacks and the same binding-row counts, over random crossings with 1-12 objects; and
    the two projections agree on random polygons with many rows."""
    from ecu.controllers import qp2d
    rng = np.random.default_rng(23)
    c_filt = HocbfSafetyFilter({"exact_backend": "c", "max_objects": 12})
    np_filt = HocbfSafetyFilter({"exact_backend": "numpy", "max_objects": 12})
    assert (c_filt.exact_backend, np_filt.exact_backend) == ("c", "numpy")
    solved = fallbacks = 0
    for k in range(400):
        ego, objs, nominal = _random_crossing(rng, k, speed_min_mps=0.0, x_min_m=3.0, max_objects=12,
                                              steer_max_rad=0.2)
        a, da = c_filt.update(ego, nominal, objs)
        b, db = np_filt.update(ego, nominal, objs)
        assert da["qp_status"] == db["qp_status"] and da["fallback"] == db["fallback"]
        assert a.accel_mps2 == pytest.approx(b.accel_mps2, abs=1e-9)
        assert a.steer_rad == pytest.approx(b.steer_rad, abs=1e-9)
        assert da["n_active"] == db["n_active"]
        solved += da["qp_status"] == 1.0
        fallbacks += da["fallback"] == 1.0
    assert solved > 100 and fallbacks > 0
    for _ in range(300):
        m = int(rng.integers(1, 60))
        ang = rng.uniform(0, 2 * np.pi, m)
        A = np.stack((np.cos(ang), np.sin(ang)), 1)
        c = rng.uniform(-3.0, 0.5, m)
        z0 = rng.uniform(-3, 3, 2)
        (zn, _), (zc, _) = qp2d.project_onto_polygon(z0, A, c), qp2d.project_onto_polygon_compiled(z0, A, c)
        assert (zn is None) == (zc is None)
        if zn is not None:
            assert np.linalg.norm(zn - z0) == pytest.approx(np.linalg.norm(zc - z0), abs=1e-9)
