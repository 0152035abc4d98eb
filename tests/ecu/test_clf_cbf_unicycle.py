"""CLF-CBF-QP unicycle path follower with elliptical barriers (ecu.controllers.clf_cbf_unicycle).

The barrier value is checked against a dense brute force written here from the ellipse geometry,
its sign against an overlap test of sampled boundaries, its gradients and the CBF / CLF rows
against finite differences (of h and V along the exact unicycle flow), the QP solution against
Clarabel on the controller's own QP matrices, and the closed loop of seed fig. 4.9 with an
overlap test of the two ellipses that does not use the module's barrier.
"""
from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest

from ecu.controllers.clf_cbf_unicycle import (ClfCbfUnicycleController, ClfCbfUnicycleParams, fig_4_9_scenario,
                                              simulate_unicycle)
from ecu.controllers.ellipse_barrier import EllipseObstacle, ellipse_around_rectangle, ellipse_barrier
from ecu.controllers.unicycle_model import CircularPath, StraightPath, UnicycleCommand, unicycle_step
from ecu.interfaces import EgoState
from ellipse_geometry_reference import boundary, implicit   # tests/ecu/, beside this file

P0 = ClfCbfUnicycleParams()
EGO_AXES = (P0.ego_semi_major_m, P0.ego_semi_minor_m)


# ----------------------------------------------------------------------------- independent geometry

def brute_force_h(pose, ego_axes, o, margin, n=400_000):
    pts = boundary(pose[0], pose[1], pose[2], ego_axes[0], ego_axes[1], n)
    return float(np.min(implicit(pts, o.x_m, o.y_m, o.yaw_rad, o.semi_major_m + margin, o.semi_minor_m + margin))) - 1.0


def ellipses_overlap(e1, e2, n=720):
    """Two ellipses (cx, cy, yaw, a, b) overlap if a boundary point of one lies inside the other
    (this also covers containment of one in the other)."""
    p1, p2 = boundary(*e1, n), boundary(*e2, n)
    return bool(np.any(implicit(p1, *e2) <= 1.0) or np.any(implicit(p2, *e1) <= 1.0))


def _obstacle(rng, near=True):
    d = rng.uniform(2.0, 6.0) if near else rng.uniform(8.0, 30.0)
    ang = rng.uniform(-np.pi, np.pi)
    return EllipseObstacle(0.0, d * math.cos(ang), d * math.sin(ang), rng.uniform(-np.pi, np.pi),
                           rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-1, 1),
                           rng.uniform(0.5, 3.0), rng.uniform(0.2, 1.0))


# ----------------------------------------------------------------------------- params

def test_params_are_checked():
    assert ClfCbfUnicycleParams.from_dict(None) == ClfCbfUnicycleParams()
    with pytest.raises(ValueError, match="unknown parameter"):
        ClfCbfUnicycleParams.from_dict({"gamma": 1.0})
    with pytest.raises(ValueError):
        ClfCbfUnicycleParams(cbf_rate_1ps=-1.0)
    with pytest.raises(ValueError):
        ClfCbfUnicycleParams(speed_min_mps=3.0, speed_max_mps=2.0)
    with pytest.raises(ValueError):
        ClfCbfUnicycleParams(ego_semi_major_m=1.0, ego_semi_minor_m=2.0)
    with pytest.raises(ValueError):
        ClfCbfUnicycleParams(max_obstacles=2.5)
    a, b = ellipse_around_rectangle(4.8, 1.9)
    # the rectangle's corner lies on the ellipse
    assert (2.4 / a) ** 2 + (0.95 / b) ** 2 == pytest.approx(1.0)


# ----------------------------------------------------------------------------- barrier

def test_numeric_ellipse_minimum_matches_dense_brute_force():
    rng = np.random.default_rng(1)
    for i in range(60):
        pose = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi))
        axes = (rng.uniform(1.0, 3.5), rng.uniform(0.3, 1.0))
        o = _obstacle(rng, near=i % 4 != 0)
        margin = rng.uniform(0.0, 0.5)
        bar = ellipse_barrier(pose, axes, o, margin)
        ref = brute_force_h(pose, axes, o, margin)
        # the dense sample (step 1.6e-5 rad) is within ~1e-9 (1 + f) of the true minimum, above it
        assert bar.h <= ref + 1e-12 * (2.0 + abs(ref))
        assert bar.h == pytest.approx(ref, abs=1e-8 * (2.0 + abs(ref))), i


def test_barrier_sign_matches_independent_overlap_test():
    rng = np.random.default_rng(2)
    n_overlap = 0
    for _ in range(200):
        pose = (0.0, 0.0, rng.uniform(-np.pi, np.pi))
        o = _obstacle(rng)
        ego_e = (pose[0], pose[1], pose[2], *EGO_AXES)
        obs_e = (o.x_m, o.y_m, o.yaw_rad, o.semi_major_m, o.semi_minor_m)
        if implicit(np.array([[o.x_m, o.y_m]]), *ego_e)[0] <= 1.0:
            continue  # obstacle centre inside the ego ellipse: h is not meant to detect containment
        h = ellipse_barrier(pose, EGO_AXES, o).h
        if abs(h) < 1e-3:
            continue  # grazing: the sampled overlap test cannot decide
        overlap = ellipses_overlap(ego_e, obs_e)
        n_overlap += overlap
        assert (h < 0.0) == overlap
    assert 20 < n_overlap < 180  # both kinds of configuration were tested


def test_barrier_gradients_match_finite_differences():
    rng = np.random.default_rng(3)
    eps = 1e-6
    for i in range(40):
        pose = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)])
        o = _obstacle(rng, near=i % 2 == 0)
        bar = ellipse_barrier(pose, EGO_AXES, o, 0.3)

        def h(p, t=0.0):
            return ellipse_barrier(p, EGO_AXES, o.predicted(t), 0.3).h

        fd = []
        for j in range(3):
            dp = np.zeros(3)
            dp[j] = eps
            fd.append((h(pose + dp) - h(pose - dp)) / (2 * eps))
        fd_t = (h(pose, eps) - h(pose, -eps)) / (2 * eps)
        grad = [bar.dh_dp[0], bar.dh_dp[1], bar.dh_dtheta]
        scale = 1.0 + abs(bar.h)
        assert np.allclose(grad, fd, rtol=1e-5, atol=1e-5 * scale), (i, grad, fd)
        assert bar.dh_dt == pytest.approx(fd_t, rel=1e-5, abs=1e-5 * scale), i


def _ego(x, y, th, t=0.0):
    return EgoState(t, x, y, th, 0.0)


def test_cbf_and_clf_rows_are_the_derivatives_along_the_unicycle_flow():
    """Row . u (+ dh/dt) equals the rate of h (and of V) along the exact flow under u."""
    ctrl = ClfCbfUnicycleController()
    path = CircularPath((0.0, 30.0), 30.0, -0.5 * math.pi, True)
    rng = np.random.default_rng(4)
    dt = 1e-6
    for _ in range(20):
        x = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-0.5, 0.5)])
        s = rng.uniform(0.0, 5.0)
        o = _obstacle(rng)
        u = np.array([rng.uniform(0, 8), rng.uniform(-1, 1), rng.uniform(0, 8)])
        rows = ctrl.qp_rows(_ego(*x), path, s, [o])
        x1 = unicycle_step(x, UnicycleCommand(u[0], u[1]), dt)
        x0 = unicycle_step(x, UnicycleCommand(u[0], u[1]), -dt)
        rows1 = ctrl.qp_rows(_ego(*x1, t=dt), path, s + u[2] * dt, [o.predicted(dt)])
        rows0 = ctrl.qp_rows(_ego(*x0, t=-dt), path, s - u[2] * dt, [o.predicted(-dt)])
        h_rate = (rows1.barriers[0].h - rows0.barriers[0].h) / (2 * dt)
        assert rows.cbf[0] @ u[:2] + rows.barriers[0].dh_dt == pytest.approx(h_rate, rel=1e-5, abs=1e-5)
        v_rate = (rows1.clf_value_m2 - rows0.clf_value_m2) / (2 * dt)
        assert rows.clf[:3] @ u == pytest.approx(v_rate, rel=1e-5, abs=1e-6)
        assert rows.clf[3] == pytest.approx(-rows.tracking_error_m)
        assert rows.clf_upper == pytest.approx(-P0.clf_rate_1ps * rows.clf_value_m2)
        assert rows.cbf_lower[0] == pytest.approx(-P0.cbf_rate_1ps * rows.barriers[0].h - rows.barriers[0].dh_dt)


# ----------------------------------------------------------------------------- QP

def _clarabel(ctrl, rows, u_ref):
    q, A, lo, hi = ctrl.qp_matrices(rows, u_ref)
    xi = cp.Variable(4)
    fl, fh = np.isfinite(lo), np.isfinite(hi)
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(xi, np.diag(ctrl.cost_diagonal())) + q @ xi),
                      [A[fl] @ xi >= lo[fl], A[fh] @ xi <= hi[fh]])
    prob.solve(solver="CLARABEL")
    return prob.status, xi.value


def test_qp_solution_matches_clarabel_on_the_same_matrices():
    """The OSQP solve with the fixed pattern updated in place equals an independent solve of the
    dense QP (tolerance 1e-3 m/s, rad/s: ADMM stops at eps 1e-6 on residuals, and 1e-3 m/s moves
    the unicycle 1e-5 m in a 10 ms step)."""
    ctrl = ClfCbfUnicycleController()
    path = StraightPath()
    rng = np.random.default_rng(5)
    n_active = 0
    for k in range(40):
        ego = _ego(rng.uniform(-1, 1), rng.uniform(-1.5, 1.5), rng.uniform(-0.4, 0.4), t=0.01 * k)
        obstacles = [EllipseObstacle(ego.t_s, rng.uniform(8, 14), rng.uniform(-4, 4), rng.uniform(-3, 3),
                                     rng.uniform(-2, 0), rng.uniform(-1, 1), 0.0, 1.5, 0.8) for _ in range(3)]
        s_before = ctrl.path_s_m
        cmd, dbg = ctrl.update(ego, path, obstacles, 0.01)
        s = dbg["path_s_m"]
        assert s_before is None or s == s_before
        rows = ctrl.qp_rows(ego, path, s, ctrl.select_obstacles(ego, obstacles))
        status, xi = _clarabel(ctrl, rows, ctrl.reference_input(path, s))
        if dbg["fallback"]:
            assert status != cp.OPTIMAL
            continue
        assert status == cp.OPTIMAL
        assert np.allclose([cmd.speed_mps, cmd.yaw_rate_radps, dbg["path_speed_mps"]], xi[:3], atol=1e-3), k
        assert dbg["slack"] == pytest.approx(xi[3], abs=1e-3)
        n_active += dbg["n_active_cbf"] > 0
        assert ctrl.path_s_m == pytest.approx(s + dbg["path_speed_mps"] * 0.01)
        assert all(isinstance(v, float) for v in dbg.values())
    assert n_active >= 5  # the barriers did shape some of these solutions


def test_infeasible_qp_stops_and_is_flagged():
    ctrl = ClfCbfUnicycleController()
    path = StraightPath()
    ctrl.update(_ego(0.0, 0.0, 0.0), path, [], 0.01)
    s = ctrl.path_s_m
    # a car-sized ellipse 7 m ahead coming head-on at 8 m/s: only reversing would satisfy the CBF
    head_on = EllipseObstacle(0.01, 7.0, 0.0, math.pi, -8.0, 0.0, 0.0, 2.0, 1.0)
    cmd, dbg = ctrl.update(_ego(0.05, 0.0, 0.0, t=0.01), path, [head_on], 0.01)
    assert dbg["fallback"] == 1.0 and dbg["qp_status"] not in (1.0, 2.0)
    assert (cmd.speed_mps, cmd.yaw_rate_radps) == (0.0, 0.0) and dbg["path_speed_mps"] == 0.0
    assert ctrl.path_s_m == s  # the path parameter holds
    # it recovers as soon as the QP is feasible again
    cmd, dbg = ctrl.update(_ego(0.05, 0.0, 0.0, t=0.02), path, [], 0.01)
    assert dbg["fallback"] == 0.0 and cmd.speed_mps > 4.0
    # the infeasibility comes from the input bounds: where reversing at 7 m/s is allowed, the
    # same case is feasible and the vehicle backs off
    rev = ClfCbfUnicycleController({"speed_min_mps": -8.0})
    rev.update(_ego(0.0, 0.0, 0.0), path, [], 0.01)
    cmd, dbg = rev.update(_ego(0.05, 0.0, 0.0, t=0.01), path, [head_on], 0.01)
    assert dbg["fallback"] == 0.0 and -8.0 <= cmd.speed_mps < -6.0


def test_bad_inputs_are_handled():
    ctrl = ClfCbfUnicycleController()
    cmd, dbg = ctrl.update(_ego(math.nan, 0.0, 0.0), StraightPath(), [], 0.01)
    assert dbg["fallback"] == 1.0 and dbg["qp_status"] == -1.0 and cmd == UnicycleCommand(0.0, 0.0)
    bad = EllipseObstacle(0.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # zero semi-axis
    assert ctrl.update(_ego(0.0, 0.0, 0.0), StraightPath(), [bad], 0.01)[1]["qp_status"] == -1.0
    with pytest.raises(ValueError):
        ctrl.update(_ego(0.0, 0.0, 0.0), StraightPath(), [], 0.0)


def test_saturation_after_the_solve():
    """Far behind the reference point the CLF asks for more speed than allowed: with the bounds
    in the QP the solution respects them; in the seed's form the clip after the solve cuts it."""
    path = StraightPath()
    for in_qp in (True, False):
        ctrl = ClfCbfUnicycleController({"speed_max_mps": 5.5, "path_speed_max_mps": 5.5,
                                         "input_bounds_in_qp": in_qp, "weight_slack": 1e4})
        ctrl.update(_ego(0.0, 0.0, 0.0), path, [], 0.01)  # s = 1 m: the look-ahead point
        # the vehicle 7 m behind its reference point (as after a long wait)
        cmd, dbg = ctrl.update(_ego(-7.0, 0.0, 0.0, t=0.01), path, [], 0.01)
        assert dbg["fallback"] == 0.0 and cmd.speed_mps == pytest.approx(5.5, abs=1e-4)
        assert dbg["saturated"] == (0.0 if in_qp else 1.0)


# ----------------------------------------------------------------------------- closed loop

@pytest.mark.parametrize("path", [StraightPath((0.0, 0.0), 0.0), CircularPath((0.0, 30.0), 30.0, -0.5 * math.pi)])
def test_converges_onto_the_path_from_an_offset_start(path):
    res = simulate_unicycle(ClfCbfUnicycleController(), path, lambda t: [], (-1.0, 2.0, 0.4), 15.0)
    assert res.fallback.sum() == 0
    assert res.tracking_error_m[0] > 1.5 and res.tracking_error_m[-1] < 0.01
    # the CG: on a straight path onto it, on the circle l^2 / (2R) = 0.017 m inside
    assert res.cross_track_m[-1] < 0.02
    assert np.all(res.command[:, 0] <= P0.speed_max_mps) and np.all(np.abs(res.command[:, 1]) <= 1.0)


def _overlaps(res, margin=0.0):
    """Per step: do the ego ellipse and any obstacle ellipse (inflated by margin) overlap?"""
    out = []
    for x, obs in zip(res.state, res.obstacles):
        ego_e = (x[0], x[1], x[2], *EGO_AXES)
        out.append(any(math.hypot(o.x_m - x[0], o.y_m - x[1]) < 8.0 and
                       ellipses_overlap(ego_e, (o.x_m, o.y_m, o.yaw_rad, o.semi_major_m + margin,
                                                o.semi_minor_m + margin)) for o in obs))
    return np.array(out)


@pytest.mark.parametrize("kind", ["straight", "circle"])
def test_fig_4_9_collides_without_barriers_and_never_with_them(kind):
    sc = fig_4_9_scenario(kind)
    free = simulate_unicycle(ClfCbfUnicycleController({"barriers_enabled": False}), sc.path, sc.obstacles_at,
                             sc.x0, sc.t_end_s)
    assert _overlaps(free).any()
    assert free.cross_track_m.max() < 0.05  # it just follows the path into the obstacle

    res = simulate_unicycle(ClfCbfUnicycleController(), sc.path, sc.obstacles_at, sc.x0, sc.t_end_s)
    assert res.fallback.sum() == 0
    assert not _overlaps(res).any()
    assert not _overlaps(res, margin=P0.margin_m - 0.01).any()  # and stays clear of the margin
    assert res.min_h.min() > 0.0
    # the barrier did the avoiding: its row was binding and the unicycle slowed down (and swerved
    # a little: the CLF holds it near the path)
    assert max(d["n_active_cbf"] for d in res.debug) >= 1 and res.command[:, 0].min() < 2.0
    assert 0.05 < res.cross_track_m.max() < 0.5
    # and kept tracking once the obstacle had passed
    after = res.t_s > sc.t_end_s - 3.0
    assert res.tracking_error_m[after].max() < 0.1 and res.cross_track_m[-1] < 0.1
    assert res.path_s_m[-1] > 70.0


@pytest.mark.parametrize("kind,lateness_s", [("straight", -1.5), ("straight", 0.5), ("straight", 1.5),
                                             ("circle", -1.0), ("circle", 1.0), ("circle", 1.5)])
def test_fig_4_9_other_arrival_times_stay_clear(kind, lateness_s):
    sc = fig_4_9_scenario(kind, lateness_s=lateness_s)
    res = simulate_unicycle(ClfCbfUnicycleController(), sc.path, sc.obstacles_at, sc.x0, sc.t_end_s)
    assert res.fallback.sum() == 0 and not _overlaps(res).any() and res.min_h.min() > 0.0


def test_known_limit_a_late_obstacle_closing_in_from_behind_makes_the_qp_infeasible():
    """Documented limit: 3 s late the obstacle would cross well behind a unicycle that kept going
    (no overlap without the barriers); with them it slows down, the obstacle closes in on its side,
    the QP becomes infeasible and the stopped unicycle is hit."""
    sc = fig_4_9_scenario("straight", lateness_s=3.0)
    free = simulate_unicycle(ClfCbfUnicycleController({"barriers_enabled": False}), sc.path, sc.obstacles_at,
                             sc.x0, sc.t_end_s)
    assert not _overlaps(free).any()
    res = simulate_unicycle(ClfCbfUnicycleController(), sc.path, sc.obstacles_at, sc.x0, sc.t_end_s)
    assert res.fallback.sum() > 0 and _overlaps(res).any()
