"""The report's CLF-CBF-QP for the unicycle (ecu.controllers.report_clf_cbf_unicycle, sec. 4.2.2.3).

Checked against what does not use the module's numerics: the barrier value against a dense
sample of the boundary angle rho, its sign against an overlap test of sampled boundaries, its
gradient against finite differences, the CLF and CBF rows against the rates of V and h along the
exact unicycle flow, the exact QP against cvxpy/Clarabel on a few hundred random states, and the
closed loop of fig. 4.9 (B-spline path, an obstacle circling across it) with the overlap test at
every step. All deterministic (fixed seeds), no mocks.
"""
from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest

from ecu.controllers.ellipse_barrier import EllipseObstacle
from ecu.controllers.report_clf_cbf_unicycle import (FIG_4_9_WAYPOINTS_M, BSplinePath, ReportClfCbfUnicycleController,
                                                     ReportClfCbfUnicycleParams, ReportQp, barrier_on_boundary,
                                                     ellipse_barrier, report_fig_4_9_scenario, simulate_report_unicycle,
                                                     solve_qp_exact)
from ecu.controllers.unicycle_model import UnicycleCommand, unicycle_step
from ecu.interfaces import EgoState
from ellipse_geometry_reference import boundary, implicit   # tests/ecu/, beside this file

P0 = ReportClfCbfUnicycleParams()
EGO_AXES = (P0.ego_semi_major_m, P0.ego_semi_minor_m)
PATH = BSplinePath(FIG_4_9_WAYPOINTS_M)


# ----------------------------------------------------------------------------- independent geometry

def ellipses_overlap(e1, e2, n=720):
    """A boundary point of either ellipse (cx, cy, yaw, a, b) inside the other (covers containment)."""
    return bool(np.any(implicit(boundary(*e1, n), *e2) <= 1.0) or np.any(implicit(boundary(*e2, n), *e1) <= 1.0))


def dense_h(pose, axes, o, n=400_000):
    """min over rho of eq. 4.22 at eq. 4.23's boundary point, by brute force."""
    pts = boundary(o.x_m, o.y_m, o.yaw_rad, o.semi_major_m, o.semi_minor_m, n)
    return 0.5 * float(np.min(implicit(pts, pose[0], pose[1], pose[2], *axes))) - 0.5


def random_obstacle(rng, near=True, t=0.0, at=(0.0, 0.0)):
    d = rng.uniform(2.0, 7.0) if near else rng.uniform(8.0, 30.0)
    ang = rng.uniform(-np.pi, np.pi)
    a = rng.uniform(0.4, 3.0)
    return EllipseObstacle(t, at[0] + d * math.cos(ang), at[1] + d * math.sin(ang), rng.uniform(-np.pi, np.pi),
                           rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-1, 1), a, rng.uniform(0.2, 1.0) * a)


def ego(x, y, th, t=0.0):
    return EgoState(t, x, y, th, 0.0)


def random_ego_near_path(rng, t=0.0):
    g = rng.uniform(0.0, PATH.gamma_end_m - 5.0)
    p = PATH.point(g)
    return ego(p[0] + rng.uniform(-3, 3), p[1] + rng.uniform(-3, 3), PATH.heading(g) + rng.uniform(-1, 1), t), g


# ----------------------------------------------------------------------------- params and path

def test_params_are_checked():
    assert ReportClfCbfUnicycleParams.from_dict(None) == ReportClfCbfUnicycleParams()
    with pytest.raises(ValueError, match="unknown parameter"):
        ReportClfCbfUnicycleParams.from_dict({"gamma": 1.0})
    for bad in ({"slack_weight": 0.0}, {"cbf_rate_1ps": -1.0}, {"speed_min_mps": 3.0, "speed_max_mps": 2.0},
                {"ego_semi_major_m": 1.0, "ego_semi_minor_m": 2.0}, {"offset_m": float("nan")}):
        with pytest.raises(ValueError):
            ReportClfCbfUnicycleParams(**bad)


def test_bspline_path_goes_through_the_waypoints_with_its_derivatives():
    wp = np.array(FIG_4_9_WAYPOINTS_M)
    assert np.allclose([PATH.point(g) for g in PATH.knots_gamma_m], wp, atol=1e-9)
    lo, hi = PATH.speed_range()
    assert 0.99 < lo <= hi < 1.01      # gamma is the chord length: about the arc length
    rng = np.random.default_rng(0)
    h = 1e-5
    dense = np.linspace(0.0, PATH.gamma_end_m, 200_001)      # 0.6 mm apart
    xy = PATH.spline(dense)
    for g in rng.uniform(1.0, PATH.gamma_end_m - 1.0, 50):
        fd = (PATH.point(g + h) - PATH.point(g - h)) / (2 * h)
        assert np.allclose(PATH.derivative(g), fd, atol=1e-8)
        fd2 = (PATH.derivative(g + h) - PATH.derivative(g - h)) / (2 * h)
        assert np.allclose(PATH.second_derivative(g), fd2, atol=1e-7)
        assert np.allclose(PATH.point(g), PATH.spline(g), atol=1e-12)     # the piecewise form is scipy's spline
        # projection against a dense search
        q = PATH.point(g) + rng.uniform(-2, 2, 2)
        best = float(np.min(np.linalg.norm(xy - q, axis=1)))
        # the dense sample is above the true distance, by at most (0.6 mm)^2 / (8 distance)
        assert best - 1e-6 / max(best, 1e-3) <= PATH.distance(q) <= best + 1e-12
    assert np.allclose(PATH.point(-5.0), wp[0]) and np.allclose(PATH.point(1e3), wp[-1])   # held at the ends
    with pytest.raises(ValueError):
        BSplinePath([(0, 0), (1, 0), (1, 0), (2, 0)])


# ----------------------------------------------------------------------------- barrier

def test_barrier_value_matches_a_dense_sample_of_rho():
    rng = np.random.default_rng(1)
    worst = 0.0
    for i in range(100):
        pose = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi))
        a = rng.uniform(1.0, 3.5)
        axes = (a, rng.uniform(0.3, 1.0) * a)
        o = random_obstacle(rng, near=i % 4 != 0)
        bar = ellipse_barrier(pose, axes, o)
        ref = dense_h(pose, axes, o)
        # the dense sample (step 1.6e-5 rad) lies above the true minimum by at most ~1e-9 (1 + |h|)
        assert bar.h <= ref + 1e-12 * (1.0 + abs(ref)), i
        worst = max(worst, (ref - bar.h) / (1.0 + abs(ref)))
        assert barrier_on_boundary(bar.rho_rad, pose, axes, o) == pytest.approx(bar.h, abs=1e-12 * (1 + abs(bar.h)))
    assert worst < 1e-8


def test_barrier_sign_matches_an_independent_overlap_test():
    rng = np.random.default_rng(2)
    n_overlap = n_tested = 0
    for _ in range(200):
        pose = (0.0, 0.0, rng.uniform(-np.pi, np.pi))
        o = random_obstacle(rng)
        ego_e = (pose[0], pose[1], pose[2], *EGO_AXES)
        obs_e = (o.x_m, o.y_m, o.yaw_rad, o.semi_major_m, o.semi_minor_m)
        if implicit(np.array([[pose[0], pose[1]]]), *obs_e)[0] <= 1.0:
            continue  # ego centre inside the obstacle: the ego may lie wholly inside it (h > 0 there)
        h = ellipse_barrier(pose, EGO_AXES, o).h
        if abs(h) < 1e-3:
            continue  # grazing: the sampled test cannot decide
        overlap = ellipses_overlap(ego_e, obs_e)
        n_overlap += overlap
        n_tested += 1
        assert (h < 0.0) == overlap
    assert 20 < n_overlap < n_tested - 20      # both kinds were tested


def test_barrier_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    eps = 1e-6
    for i in range(40):
        pose = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)])
        o = random_obstacle(rng, near=i % 2 == 0)
        bar = ellipse_barrier(pose, EGO_AXES, o)

        def h(p, oo=o):
            return ellipse_barrier(p, EGO_AXES, oo).h

        def moved(dx=0.0, dy=0.0, dpsi=0.0):
            return EllipseObstacle(0.0, o.x_m + dx, o.y_m + dy, o.yaw_rad + dpsi, o.vx_mps, o.vy_mps,
                                   o.yaw_rate_radps, o.semi_major_m, o.semi_minor_m)

        fd = [(h(pose + d) - h(pose - d)) / (2 * eps) for d in np.eye(3) * eps]
        fd_j = [(h(pose, moved(*d)) - h(pose, moved(*-d))) / (2 * eps) for d in np.eye(3) * eps]
        fd_t = (h(pose, o.predicted(eps)) - h(pose, o.predicted(-eps))) / (2 * eps)
        scale = 1.0 + abs(bar.h)
        assert np.allclose([*bar.dh_dc, bar.dh_dtheta], fd, rtol=1e-5, atol=1e-6 * scale), (i, bar, fd)
        assert np.allclose([*bar.dh_dcj, bar.dh_dpsij], fd_j, rtol=1e-5, atol=1e-6 * scale), (i, bar, fd_j)
        assert bar.h_rate_obstacle == pytest.approx(fd_t, rel=1e-5, abs=1e-6 * scale), i


def test_clf_and_cbf_rows_are_the_rates_of_v_and_h_along_the_flow():
    """Eq. 4.21's and 4.25's left-hand sides (without the alpha / beta terms) are dV/dt and dh/dt
    along the exact unicycle flow under u, the obstacle moving and gamma advancing at gamma'."""
    ctrl = ReportClfCbfUnicycleController()
    rng = np.random.default_rng(4)
    dt = 1e-6
    for _ in range(25):
        e0, g = random_ego_near_path(rng)
        x = np.array([e0.x_m, e0.y_m, e0.yaw_rad])
        o = random_obstacle(rng, at=(x[0], x[1]))
        u = np.array([rng.uniform(0, 8), rng.uniform(-1, 1)])
        qp = ctrl.qp(e0, PATH, g, [o])
        rates = []
        for sign in (1.0, -1.0):
            xs = unicycle_step(x, UnicycleCommand(*u), sign * dt)
            qs = ctrl.qp(ego(*xs, t=sign * dt), PATH, g + sign * qp.path_rate_mps * dt, [o.predicted(sign * dt)])
            rates.append((qs.clf_value_m2, qs.barriers[0].h))
        v_rate = (rates[0][0] - rates[1][0]) / (2 * dt)
        h_rate = (rates[0][1] - rates[1][1]) / (2 * dt)
        # row 0: [e'G, -1] x <= e' dp_d/dgamma gamma' - alpha V
        assert qp.A[0, :2] @ u - (qp.b[0] + P0.clf_rate_1ps * qp.clf_value_m2) == pytest.approx(v_rate, rel=1e-5,
                                                                                                 abs=1e-6)
        assert qp.A[0, 2] == -1.0
        # row 1: -a . u <= rate_j + beta h
        assert -qp.A[1, :2] @ u + (qp.b[1] - P0.cbf_rate_1ps * qp.barriers[0].h) == pytest.approx(h_rate, rel=1e-5,
                                                                                                   abs=1e-6)


# ----------------------------------------------------------------------------- QP

def clarabel(p_diag, A, b):
    """The same QP by cvxpy: Clarabel (interior point) at tight tolerances on the rows scaled to unit
    norm, else on the rows as they are (a few near-degenerate cases make Clarabel stop on one of
    the two forms), else HiGHS (active set). (status, x, solved by Clarabel at tight tolerance)."""
    x = cp.Variable(len(p_diag))
    nr = np.linalg.norm(A, axis=1)
    cost = cp.Minimize(0.5 * cp.sum(cp.multiply(p_diag, cp.square(x))))
    tight = dict(tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, tol_ktratio=1e-10)
    for rows, rhs in ((A / nr[:, None], b / nr), (A, b)):
        prob = cp.Problem(cost, [rows @ x <= rhs])
        try:
            prob.solve(solver="CLARABEL", **tight)
            return prob.status, x.value, True
        except cp.error.SolverError:
            pass
    prob.solve(solver="HIGHS")
    return prob.status, x.value, False


def test_exact_qp_matches_clarabel_on_random_states():
    ctrl = ReportClfCbfUnicycleController()
    rng = np.random.default_rng(5)
    worst, sizes, n_loose, n_infeasible = 0.0, [0, 0, 0, 0], 0, 0
    for k in range(300):
        e0, g = random_ego_near_path(rng)
        obstacles = [random_obstacle(rng, at=(e0.x_m, e0.y_m)) for _ in range(int(rng.integers(0, 4)))]
        qp = ctrl.qp(e0, PATH, g, obstacles)
        x, status, sigma, active = ctrl.solve(qp)
        ref_status, ref, tight = clarabel(qp.p_diag, qp.A, qp.b)
        if ref_status != "optimal":
            assert ref_status == "infeasible" and status == 2.0 and sigma > 0.0, (k, ref_status, status)
            n_infeasible += 1
            continue
        assert status == 1.0 and sigma == 0.0, k
        err = float(np.max(np.abs(x - ref)) / (1.0 + np.max(np.abs(ref))))
        assert err < 1e-6, (k, x, ref)
        worst = max(worst, err)
        n_loose += not tight
        sizes[len(active)] += 1
        assert np.all(qp.A @ x <= qp.b + 1e-8 * (1.0 + np.abs(qp.b)))
    print(f"max relative error {worst:.2e}, active-set sizes {sizes}, HiGHS {n_loose}, infeasible {n_infeasible}")
    assert worst < 1e-8            # measured: 3e-11
    assert n_loose <= 5 and 1 <= n_infeasible <= 30     # measured: 2 and 13 of 300
    assert sizes[0] > 10 and sizes[1] > 50 and sizes[2] > 20 and sizes[3] >= 1   # every active-set size was met


def test_contradicting_barrier_rows_give_the_least_violating_input_and_update_never_raises():
    ctrl = ReportClfCbfUnicycleController()
    # CLF row as on a path, and two CBF rows that no input meets: v >= 3 and v <= 1 (as a <= b rows)
    qp = ReportQp(np.array([2.0, 2.0, 2.0 * P0.slack_weight]),
                  np.array([[-0.5, 0.1, -1.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), np.array([-2.5, -3.0, 1.0]),
                  (), np.zeros(2), 5.0)
    assert not solve_qp_exact(qp.p_diag, qp.A, qp.b).feasible
    x, status, sigma, _ = ctrl.solve(qp)
    assert status == 2.0 and sigma == pytest.approx(1.0, abs=1e-6) and x[0] == pytest.approx(2.0, abs=1e-6)
    # against Clarabel on the relaxed problem
    A = np.zeros((4, 4))
    A[:3, :3], A[1:3, 3], A[3, 3] = qp.A, -1.0, -1.0
    st, ref, _ = clarabel(np.append(qp.p_diag, 2.0 * P0.infeasible_relax_weight), A, np.append(qp.b, 0.0))
    assert st == "optimal" and np.allclose(np.append(x, sigma), ref, atol=1e-6)
    # a non-finite input is a stop, flagged
    c = ReportClfCbfUnicycleController()
    bad = EllipseObstacle(0.0, float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0)
    cmd, dbg = c.update(ego(0.0, 0.0, 0.0), PATH, [bad], 0.01)
    assert (cmd.speed_mps, cmd.yaw_rate_radps) == (0.0, 0.0) and dbg["fallback"] == 1.0 and dbg["qp_status"] == -1.0
    assert all(isinstance(v, float) and math.isfinite(v) for v in dbg.values())


def test_saturation_is_applied_after_the_unbounded_qp():
    """20 m behind the start of the path the CLF row asks for about 20 m/s: the QP's v is that (no
    bounds in the QP, same as Clarabel without bounds), the command is clipped to 10 m/s."""
    path = BSplinePath([(float(x), 0.0) for x in range(0, 50, 10)])
    ctrl = ReportClfCbfUnicycleController()
    e0 = ego(-20.0, 0.0, 0.0)
    cmd, dbg = ctrl.update(e0, path, [], 0.01)
    qp = ctrl.qp(e0, path, 0.0, [])
    _, ref, _ = clarabel(qp.p_diag, qp.A, qp.b)
    assert dbg["qp_speed_mps"] == pytest.approx(ref[0], rel=1e-7) and dbg["qp_speed_mps"] > 15.0
    assert cmd.speed_mps == P0.speed_max_mps and dbg["speed_mps"] == P0.speed_max_mps and dbg["saturated"] == 1.0
    # and the yaw rate: the path's start 10 m to the left
    c2 = ReportClfCbfUnicycleController()
    cmd2, dbg2 = c2.update(ego(0.0, -10.0, 0.0), path, [], 0.01)
    assert abs(dbg2["qp_yaw_rate_radps"]) > P0.yaw_rate_max_radps
    assert cmd2.yaw_rate_radps == math.copysign(P0.yaw_rate_max_radps, dbg2["qp_yaw_rate_radps"])


# ----------------------------------------------------------------------------- closed loop

def heading_error_deg(sim):
    return np.degrees(np.abs(np.angle(np.exp(1j * (sim.state[:, 2] - sim.path_heading_rad)))))


def test_closed_loop_converges_onto_the_bspline_without_obstacles():
    sc = report_fig_4_9_scenario(obstacle=False, t_end_s=20.0)
    sim = simulate_report_unicycle(ReportClfCbfUnicycleController(), sc.path, sc.obstacles_at, (0.0, -2.0, 0.3),
                                   sc.t_end_s)
    t = sim.t_s
    assert sim.cross_track_m[0] == pytest.approx(2.0, abs=1e-6)
    late = t >= 5.0
    assert sim.cross_track_m[late].max() < 0.02          # the centre on the B-spline (measured 9 mm)
    assert heading_error_deg(sim)[late].max() < 1.0
    # the steady lag of the report's plain slack: L = (2 gamma' / (alpha q))^(1/3) along the path
    lag = (2.0 * sim.debug[-1]["path_rate_mps"] / (P0.clf_rate_1ps * P0.slack_weight)) ** (1.0 / 3.0)
    assert sim.tracking_error_m[-1] == pytest.approx(lag, rel=0.02)
    assert sim.command[late, 0] == pytest.approx(P0.path_speed_mps, abs=0.1)
    assert sim.fallback.sum() == 0 and all(d["saturated"] == 0.0 for d, tt in zip(sim.debug, t) if tt > 2.0)


@pytest.fixture(scope="module")
def fig_4_9():
    sc = report_fig_4_9_scenario()
    return sc, simulate_report_unicycle(ReportClfCbfUnicycleController(), sc.path, sc.obstacles_at, sc.x0, sc.t_end_s)


def test_fig_4_9_never_overlaps_and_deviates_round_the_obstacle_and_back(fig_4_9):
    sc, sim = fig_4_9
    t = sim.t_s
    o_axes = (sim.obstacles[0][0].semi_major_m, sim.obstacles[0][0].semi_minor_m)
    assert sim.min_h.min() > 0.0                              # measured 0.81
    for k in range(len(t)):                                   # the overlap test, independent of h
        o = sim.obstacles[k][0]
        assert not ellipses_overlap((*sim.state[k], *EGO_AXES), (o.x_m, o.y_m, o.yaw_rad, *o_axes), n=360), t[k]
    assert sim.fallback.sum() == 0
    assert all(d["cbf_violated_after_saturation"] == 0.0 for d in sim.debug)
    near = np.array([math.hypot(obs[0].x_m - x[0], obs[0].y_m - x[1]) < 10.0
                     for x, obs in zip(sim.state, sim.obstacles)])
    k = int(np.argmax(sim.cross_track_m))
    assert sim.cross_track_m[k] > 1.0 and near[k]            # deviates (measured 2.04 m) while the obstacle is close
    assert sim.cross_track_m[~near & (t < 5.0)].max() < 0.05  # on the path before it
    assert sim.cross_track_m[t >= t[-1] - 2.0].max() < 0.05   # and back on it by the end (measured 1.4 cm)
    # the vehicle goes round the outside of the curve (the obstacle's circle is inside it)
    g = sc.path.project(sim.state[k, :2])
    n = np.array([-sc.path.derivative(g)[1], sc.path.derivative(g)[0]])
    assert (sim.state[k, :2] - sc.path.point(g)) @ n > 0.0
    # the applied command is the QP's, saturated after it
    clipped = np.column_stack((np.clip(sim.qp_command[:, 0], P0.speed_min_mps, P0.speed_max_mps),
                               np.clip(sim.qp_command[:, 1], -P0.yaw_rate_max_radps, P0.yaw_rate_max_radps)))
    assert np.array_equal(sim.command, clipped)


def test_fig_4_10_heading_stays_smooth(fig_4_9):
    _, sim = fig_4_9
    t = sim.t_s
    dev = heading_error_deg(sim)
    assert dev.max() < 30.0                                   # measured 16.8 deg
    k = int(np.argmax(dev))
    o = sim.obstacles[k][0]
    assert math.hypot(o.x_m - sim.state[k, 0], o.y_m - sim.state[k, 1]) < 10.0   # "in the middle phase"
    assert dev[t >= t[-1] - 2.0].max() < 2.0
    w = sim.command[:, 1]
    assert np.abs(w).max() <= P0.yaw_rate_max_radps
    # no chattering (a saturated QP flips w between +-1 from one step to the next): measured at most
    # 0.095 rad/s per 10 ms, where the barrier row lets go at 14 s
    assert np.abs(np.diff(w)).max() < 0.15
    turns = np.flatnonzero(np.diff(np.sign(w[np.abs(w) > 0.05])) != 0)
    assert len(turns) <= 6                                    # minor oscillations only (measured 4)


def test_fig_4_9_obstacle_blocks_the_path_without_the_barriers():
    sc = report_fig_4_9_scenario(t_end_s=14.0)
    sim = simulate_report_unicycle(ReportClfCbfUnicycleController({"barriers_enabled": False}), sc.path,
                                   sc.obstacles_at, sc.x0, sc.t_end_s)
    assert sim.min_h.min() < 0.0      # the path itself runs into the obstacle
    assert sim.cross_track_m.max() < 0.05
