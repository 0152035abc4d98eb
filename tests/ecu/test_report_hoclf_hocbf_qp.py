"""The report's HOCLF-HOCBF-QP (seed eq. 4.27-4.37 on the 5-DOF model of eq. 4.7): Lie derivatives,
QP, fallbacks, closed loop on eq. 4.7 itself and one lockstep run of the rig.

The closed-form Lie derivatives are checked against CasADi's on the same model (eq. 4.7, with the
obstacle's constant velocity as two more states), the QP's solution against cvxpy's on random
states with random pedestrians (the rows rebuilt here from those Lie derivatives), and the closed
loop on eq. 4.7 (integrated here with RK4 at 5 m/s, the speed of table 4.3) against the report's
figs. 4.15-4.19: a single lane change tracked, a standing pedestrian near the path avoided with
h >= 0 throughout and the path rejoined, two standing and one crossing pedestrian avoided.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest
from mcap.reader import make_reader

from ecu.controllers import make_controller
from ecu.controllers.report_hoclf_hocbf_qp import (ReportHoclfHocbfQp, RouteGeometry, cbf_terms, clf_terms,
                                                  coefficients, quasi_steady_beta)
from ecu.interfaces import EgoState, MotionCommand, Route, TrackedObject
from plant.vehicle_params import VehicleParams

VEH = VehicleParams()
V = 5.0  # table 4.3
DT = 0.01
R_EGO = 0.5 * math.hypot(4.8, 1.9)      # the ego's one circle round the CG
R_PED = 0.5 * math.hypot(0.5, 0.5)      # a pedestrian's one circle
R_O_PED = R_EGO + R_PED + 2.0 + 0.3     # r_o of (4.32) for a pedestrian: 5.24 m
SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def _ped(x, y, vx=0.0, vy=0.0, t=0.0, oid=1):
    return TrackedObject(oid, "pedestrian", t, x, y, 0.0, vx, vy, 0.5, 0.5)


def _ego(x=0.0, y=0.0, yaw=0.0, v=V, r=0.0, steer=0.0, t=0.0):
    return EgoState(t, x, y, yaw, v, r, 0.0, steer)


# --- the model -------------------------------------------------------------------------------------

def test_coefficients_are_eq_4_7s_with_table_4_3():
    c = coefficients(VEH, V)
    assert c.a11 == pytest.approx(-6e5 / (3000 * 5))          # -(Cf + Cr) / (m v) = -40 1/s
    assert c.a12 == pytest.approx(-1.0)                        # neutral steer: Cr lr = Cf lf
    assert c.a21 == pytest.approx(0.0)
    assert c.a22 == pytest.approx(-2.4e6 / (5113 * 5))         # -93.9 1/s
    assert c.b1 == pytest.approx(3e5 / (3000 * 5))             # 20 1/s
    assert c.b2 == pytest.approx(6e5 / 5113)                   # 117.3 1/s^2
    assert ReportHoclfHocbfQp().steer_max_rad == 0.7


def _casadi_lie(v_val, c):
    """L_f, L_f^2 and L_g L_f of h on eq. 4.7 augmented with [x_o, y_o] moving at [v_ox, v_oy]."""
    beta, r, x, y, psi, xo, yo = (ca.SX.sym(n) for n in ("beta", "r", "x", "y", "psi", "xo", "yo"))
    vox, voy, ro = ca.SX.sym("vox"), ca.SX.sym("voy"), ca.SX.sym("ro")
    X = ca.vertcat(beta, r, x, y, psi, xo, yo)
    f = ca.vertcat(c.a11 * beta + c.a12 * r, c.a21 * beta + c.a22 * r, v_val * ca.cos(beta + psi),
                   v_val * ca.sin(beta + psi), r, vox, voy)
    g = ca.vertcat(c.b1, c.b2, 0, 0, 0, 0, 0)
    h = (x - xo) ** 2 + (y - yo) ** 2 - ro ** 2
    lf = ca.jtimes(h, X, f)
    lg = ca.jtimes(h, X, g)
    lf2 = ca.jtimes(lf, X, f)
    lglf = ca.jtimes(lf, X, g)
    return ca.Function("lie", [X, vox, voy, ro], [h, lf, lf2, lglf, lg])


def test_closed_form_lie_derivatives_equal_casadis_on_eq_4_7():
    """(4.27)-(4.30) and (4.32)-(4.35) as the controller writes them = CasADi's jtimes on eq. 4.7,
    on random states, speeds, goals and (standing or moving) obstacles; L_g V = L_g h = 0."""
    rng = np.random.default_rng(47)
    worst = 0.0
    for _ in range(200):
        v = rng.uniform(1.0, 15.0)
        c = coefficients(VEH, v)
        lie = _casadi_lie(v, c)
        xi = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-1.0, 1.0), *rng.uniform(-20, 20, 2),
                       rng.uniform(-math.pi, math.pi)])
        # the CLF: the goal is a standing "obstacle" of radius 0
        goal = rng.uniform(-20, 20, 2)
        ref = [float(val) for val in lie(np.concatenate((xi, goal)), 0.0, 0.0, 0.0)]
        got = clf_terms(xi, goal, c, v)
        assert ref[4] == pytest.approx(0.0, abs=1e-12)
        for a, b in zip(got, ref[:4]):
            assert a == pytest.approx(b, rel=1e-10, abs=1e-9)
            worst = max(worst, abs(a - b) / (1.0 + abs(b)))
        # the HOCBF: three circles, moving and standing
        centres = rng.uniform(-20, 20, (3, 2))
        vels = np.vstack((rng.uniform(-3, 3, (2, 2)), np.zeros((1, 2))))
        radii = rng.uniform(1.0, 6.0, 3)
        got = cbf_terms(xi, centres, vels, radii, c, v)
        for j in range(3):
            ref = [float(val) for val in lie(np.concatenate((xi, centres[j])), vels[j, 0], vels[j, 1], radii[j])]
            assert ref[4] == pytest.approx(0.0, abs=1e-12)
            for a, b in zip((arr[j] for arr in got), ref[:4]):
                assert a == pytest.approx(b, rel=1e-10, abs=1e-9)
    print(f"\n[report hoclf] closed-form vs CasADi Lie derivatives: worst relative difference {worst:.1e}")


def test_standing_obstacle_rows_are_the_reports_4_33_to_4_35_term_by_term():
    rng = np.random.default_rng(433)
    c = coefficients(VEH, V)
    for _ in range(50):
        beta, r, x, y, psi = rng.uniform(-0.3, 0.3), rng.uniform(-1, 1), *rng.uniform(-10, 10, 2), rng.uniform(-3, 3)
        xo, yo = rng.uniform(-10, 10, 2)
        h, lf, lf2, lglf = (float(a[0]) for a in cbf_terms((beta, r, x, y, psi), np.array([[xo, yo]]),
                                                             np.zeros((1, 2)), np.array([4.0]), c, V))
        cs, sn = math.cos(beta + psi), math.sin(beta + psi)
        assert lf == pytest.approx(2 * V * cs * (x - xo) + 2 * V * sn * (y - yo))                       # (4.33)
        assert lf2 == pytest.approx(-2 * V * sn * (x - xo) * (c.a11 * beta + c.a12 * r)
                                    + 2 * V * cs * (y - yo) * (c.a11 * beta + c.a12 * r)
                                    + 2 * V ** 2 - 2 * V * sn * (x - xo) * r + 2 * V * cs * (y - yo) * r)  # (4.34)
        assert lglf == pytest.approx(-2 * V * sn * (x - xo) * c.b1 + 2 * V * cs * (y - yo) * c.b1)       # (4.35)


# --- the tracking point ----------------------------------------------------------------------------

def test_the_tracking_point_is_on_the_route_at_the_lookahead_distance():
    geom = RouteGeometry(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 5.0], [40.0, 5.0]]))
    for x, y, L in [(1.0, 1.0, 5.0), (8.0, -0.5, 5.0), (12.0, 1.5, 7.0), (30.0, 5.2, 5.0), (39.0, 5.0, 6.0)]:
        k, t, _ = geom.closest(x, y, 0, geom.n)
        gx, gy = geom.tracking_point(x, y, k, t, L)
        assert math.hypot(gx - x, gy - y) == pytest.approx(L, abs=1e-9)
        assert gx > x
    # more than L off the route: L of arc length ahead of the closest point
    k, t, off = geom.closest(2.0, -8.0, 0, geom.n)
    assert off == pytest.approx(-8.0)
    assert geom.tracking_point(2.0, -8.0, k, t, 5.0) == pytest.approx((7.0, 0.0))


# --- the QP ----------------------------------------------------------------------------------------

def _cvxpy_qp(d_ref, clf, cbf, q, d_max, p):
    """(4.37) written out for cvxpy: (delta, s) or None if infeasible."""
    V_, lf_v, lf2_v, lglf_v = clf
    h, lf_h, lf2_h, lglf_h = cbf
    d, s = cp.Variable(), cp.Variable()
    # each row divided by its norm (the same set; the CLF's and HOCBF's numbers reach 1e4 m^2/s^2)
    n_v = math.hypot(lglf_v, 1.0)
    cons = [(lf2_v + lglf_v * d + p.alpha1_1ps * lf_v + p.alpha2_1ps2 * V_ - s) / n_v <= 0, s >= 0,
            d <= d_max, d >= -d_max]
    cons += [(lf2_h[j] + lglf_h[j] * d + p.alpha3_1ps * lf_h[j] + p.alpha4_1ps2 * h[j]) / max(abs(lglf_h[j]), 1.0) >= 0
             for j in range(len(h))]
    prob = cp.Problem(cp.Minimize(cp.square(d - d_ref) + q * cp.square(s)), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, tol_ktratio=1e-10)
    if prob.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        return None
    assert prob.status == cp.OPTIMAL, prob.status
    return float(d.value), float(s.value)


@pytest.mark.parametrize("steer_ref", ["zero", "nominal"])
def test_the_qp_solution_is_cvxpys(steer_ref):
    """On 300 random ticks (ego near a route, 0-4 pedestrians ahead, some moving) the controller's
    steering and slack equal cvxpy's solution of (4.37) to 1e-6, and it is infeasible exactly when
    cvxpy says so; the cases cover an active CLF slack, binding HOCBF rows and both together."""
    rng = np.random.default_rng(437 if steer_ref == "zero" else 438)
    route = Route(np.array([[-50.0, 0.0], [0.0, 0.0], [30.0, 3.0], [80.0, 3.0]]), V)
    ctrl = ReportHoclfHocbfQp({"steer_ref": steer_ref})
    p, q = ctrl.params, ctrl.params.slack_weight
    counts = {"slack": 0, "cbf": 0, "both": 0, "infeasible": 0}
    worst = 0.0
    for _ in range(300):
        ctrl.reset()  # beta^ is then the quasi-steady slip, recomputed here
        v = rng.uniform(2.0, 10.0)
        ego = _ego(x=rng.uniform(-10, 20), y=rng.uniform(-2, 3), yaw=rng.uniform(-0.4, 0.4), v=v,
                   r=rng.uniform(-0.4, 0.4), steer=rng.uniform(-0.3, 0.3))
        objs = [_ped(ego.x_m + rng.uniform(3, 25), ego.y_m + rng.uniform(-7, 7),
                     *((rng.uniform(-2, 2, 2)) if rng.random() < 0.3 else (0.0, 0.0)), oid=i)
                for i in range(rng.integers(0, 5))]
        nominal = MotionCommand(0.3, rng.uniform(-0.5, 0.5))
        cmd, dbg = ctrl.update(ego, nominal, objs, route=route)
        c = coefficients(VEH, v)
        beta = quasi_steady_beta(c, ego.yaw_rate_radps, ego.steer_angle_rad)
        assert dbg["beta_est_rad"] == pytest.approx(beta, abs=1e-15)
        xi = (beta, ego.yaw_rate_radps, ego.x_m, ego.y_m, ego.yaw_rad)
        clf = clf_terms(xi, (dbg["goal_x_m"], dbg["goal_y_m"]), c, v)
        centres = np.array([[o.x_m, o.y_m] for o in objs]).reshape(-1, 2)
        vels = np.array([[o.vx_mps, o.vy_mps] for o in objs]).reshape(-1, 2)
        cbf = cbf_terms(xi, centres, vels, np.full(len(objs), R_O_PED), c, v)
        d_ref = nominal.steer_rad if steer_ref == "nominal" else 0.0
        ref = _cvxpy_qp(d_ref, clf, cbf, q, 0.7, p)
        if ref is None:
            counts["infeasible"] += 1
            assert dbg["infeasible"] == 1.0 and dbg["fallback"] == 1.0
            assert cmd.accel_mps2 == p.accel_min_mps2
            continue
        assert dbg["infeasible"] == 0.0 and cmd.accel_mps2 == nominal.accel_mps2
        assert cmd.steer_rad == pytest.approx(ref[0], abs=1e-6)
        assert dbg["clf_slack"] == pytest.approx(ref[1], abs=1e-6 * (1.0 + ref[1]))
        worst = max(worst, abs(cmd.steer_rad - ref[0]))
        slack, binding = ref[1] > 1e-3, dbg["n_active"] > 0
        counts["slack"] += slack
        counts["cbf"] += binding
        counts["both"] += slack and binding
        assert dbg["intervened"] == float(binding)
    print(f"\n[report hoclf] QP vs cvxpy ({steer_ref}): {counts}, worst steering difference {worst:.1e} rad")
    assert counts["slack"] >= 30 and counts["cbf"] >= 30 and counts["both"] >= 10 and counts["infeasible"] >= 5


def test_an_infeasible_qp_brakes_and_is_counted():
    """Pedestrians close on both sides ahead: no steering angle satisfies both HOCBF rows."""
    ctrl = ReportHoclfHocbfQp()
    route = Route(np.array([[0.0, 0.0], [100.0, 0.0]]), V)
    cmd, dbg = ctrl.update(_ego(), MotionCommand(0.5, 0.0), [_ped(7.0, 3.0), _ped(7.0, -3.0, oid=2)], route=route)
    assert dbg["infeasible"] == 1.0 and dbg["fallback"] == 1.0 and dbg["intervened"] == 1.0
    assert cmd.accel_mps2 == ctrl.params.accel_min_mps2 and cmd.steer_rad == pytest.approx(0.0, abs=1e-9)
    assert dbg["n_fallbacks"] == 1.0
    # one pedestrian dead ahead on the ego's axis: steering cannot change its row (L_g L_f h = 0)
    cmd, dbg = ctrl.update(_ego(t=0.01), MotionCommand(0.5, 0.0), [_ped(6.0, 0.0)], route=route)
    assert dbg["infeasible"] == 1.0 and cmd.steer_rad == 0.7  # the tie broken to the left
    assert dbg["n_fallbacks"] == 2.0


def test_without_a_route_the_nominal_is_returned_and_flagged():
    ctrl = ReportHoclfHocbfQp()
    nominal = MotionCommand(0.4, 0.1)
    cmd, dbg = ctrl.update(_ego(), nominal, [_ped(10.0, 0.0)])
    assert cmd is nominal and dbg["no_route"] == 1.0 and dbg["intervened"] == 0.0
    assert all(type(val) is float for val in dbg.values())


def test_a_non_finite_input_brakes_with_the_nominal_steering():
    ctrl = ReportHoclfHocbfQp()
    route = Route(np.array([[0.0, 0.0], [100.0, 0.0]]), V)
    cmd, dbg = ctrl.update(_ego(r=math.nan), MotionCommand(0.0, 0.1), [], route=route)
    assert dbg["fallback"] == 1.0 and cmd == MotionCommand(ctrl.params.accel_min_mps2, 0.1)
    cmd, _ = ctrl.update(_ego(), MotionCommand(0.0, math.nan), [_ped(10.0, 0.0)], route=route)
    assert cmd.steer_rad == 0.0


def test_nominal_reference_on_the_route_returns_the_nominal_steering():
    """steer_ref = "nominal": on the route, aimed at the tracking point, (4.31) holds with s = 0
    (the gains make its drift term vanish there), so u_ref itself is the solution."""
    ctrl = make_controller("safety", "report_hoclf_hocbf_qp", {"steer_ref": "nominal"})
    route = Route(np.array([[0.0, 0.0], [100.0, 0.0]]), V)
    cmd, dbg = ctrl.update(_ego(x=10.0), MotionCommand(0.2, 0.03), [], route=route)
    assert cmd.steer_rad == pytest.approx(0.03, abs=1e-12) and dbg["clf_slack"] == 0.0
    assert all(type(val) is float for val in dbg.values())


def test_params_are_checked():
    with pytest.raises(ValueError, match="steer_ref"):
        ReportHoclfHocbfQp({"steer_ref": "pure_pursuit"})
    with pytest.raises(ValueError, match="slack_weight"):
        ReportHoclfHocbfQp({"slack_weight": 0.0})
    with pytest.raises(ValueError, match="vehicle"):
        ReportHoclfHocbfQp({"vehicle": {"no_such_field": 1.0}})


# --- closed loop on eq. 4.7 ------------------------------------------------------------------------

def _rhs(xi, delta, c):
    beta, r, _, _, psi = xi
    return np.array([c.a11 * beta + c.a12 * r + c.b1 * delta, c.a21 * beta + c.a22 * r + c.b2 * delta,
                     V * math.cos(beta + psi), V * math.sin(beta + psi), r])


def _lane_change_path() -> np.ndarray:
    """Fig. 4.15's single lane change: straight, a 3.5 m cosine over 60 m, straight; every 0.5 m."""
    xs = np.arange(-20.0, 160.0, 0.5)
    ys = np.where(xs < 30.0, 0.0, np.where(xs > 90.0, 3.5, 1.75 * (1.0 - np.cos(np.pi * (xs - 30.0) / 60.0))))
    return np.column_stack((xs, ys))


def _path_error(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 2) from the path polyline (m, 2)."""
    a, leg = path[:-1], np.diff(path, axis=0)
    t = np.clip(np.einsum("nmk,mk->nm", points[:, None, :] - a[None], leg) / np.einsum("mk,mk->m", leg, leg), 0, 1)
    foot = a[None] + t[..., None] * leg[None]
    return np.min(np.linalg.norm(points[:, None, :] - foot, axis=2), axis=1)


def _closed_loop(objects_at, t_end_s=30.0, x_end_m=140.0, params=None):
    """The controller on eq. 4.7 at 5 m/s: 100 Hz, steering held over the step (it is also the
    measured angle), RK4 with 4 substeps. Objects at their true positions at each tick."""
    ctrl = ReportHoclfHocbfQp(params)
    c = coefficients(VEH, V)
    route = Route(_lane_change_path()[::10], V)  # the route as the ECU gets it: a waypoint every 5 m
    xi = np.zeros(5)
    delta = 0.0
    log = []
    for k in range(int(t_end_s / DT)):
        t = k * DT
        objs = objects_at(t)
        ego = EgoState(t, xi[2], xi[3], xi[4], V, xi[1], 0.0, delta)
        cmd, dbg = ctrl.update(ego, MotionCommand(0.0, 0.0), objs, route=route)
        assert cmd.accel_mps2 == 0.0 or dbg["fallback"]
        delta = cmd.steer_rad
        dist = [math.hypot(xi[2] - o.x_m, xi[3] - o.y_m) for o in objs]
        log.append((t, *xi, delta, dbg["beta_est_rad"], dbg["fallback"], dbg["intervened"],
                    min(dist, default=math.inf)))
        h = DT / 4
        for _ in range(4):
            k1 = _rhs(xi, delta, c)
            k2 = _rhs(xi + 0.5 * h * k1, delta, c)
            k3 = _rhs(xi + 0.5 * h * k2, delta, c)
            k4 = _rhs(xi + h * k3, delta, c)
            xi = xi + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if xi[2] > x_end_m:
            break
    cols = np.array(log)
    return {"t": cols[:, 0], "beta": cols[:, 1], "x": cols[:, 3], "y": cols[:, 4], "delta": cols[:, 6],
            "beta_est": cols[:, 7], "fallbacks": int(cols[:, 8].sum()), "interventions": int(cols[:, 9].sum()),
            "min_centre_distance": cols[:, 10]}


def test_closed_loop_tracks_a_single_lane_change():
    """Fig. 4.15: the HOCLF-QP alone (no objects) tracks the lane change. Measured: 0.019 m of
    largest distance from the path, steering within 0.02 rad, beta^ within 2e-6 rad of beta."""
    run = _closed_loop(lambda t: [])
    err = _path_error(np.column_stack((run["x"], run["y"])), _lane_change_path())
    print(f"\n[report hoclf] fig. 4.15: max path error {err.max():.4f} m, "
          f"max |delta| {np.abs(run['delta']).max():.3f} rad, "
          f"max |beta^ - beta| {np.abs(run['beta_est'] - run['beta']).max():.1e} rad")
    assert run["x"][-1] > 139.5
    assert err.max() < 0.05
    assert np.abs(run["beta_est"] - run["beta"]).max() < 1e-4
    assert run["interventions"] == 0 and run["fallbacks"] == 0


def test_closed_loop_steers_round_a_standing_pedestrian_and_returns_to_the_path():
    """Fig. 4.16: a pedestrian 0.6 m beside the lane-change path. h >= 0 at every tick (measured:
    5.35 m at the least against r_o = 5.24 m), no fallback, 4.9 m off the path at the most, and the
    path rejoined (measured 0.02 m off from 30 m past the pedestrian)."""
    ped = (50.0, 1.5)
    run = _closed_loop(lambda t: [_ped(*ped, t=t)])
    err = _path_error(np.column_stack((run["x"], run["y"])), _lane_change_path())
    after = run["x"] > ped[0] + 30.0
    print(f"\n[report hoclf] fig. 4.16: min centre distance {run['min_centre_distance'].min():.3f} m "
          f"(r_o {R_O_PED:.3f} m), max deviation {err.max():.2f} m, error from 30 m past {err[after].max():.3f} m")
    assert run["min_centre_distance"].min() >= R_O_PED
    assert run["fallbacks"] == 0 and run["interventions"] > 0
    assert err.max() > 2.0            # it did leave the path to get round
    assert err[after].max() < 0.1     # and came back


def test_closed_loop_with_two_standing_and_one_crossing_pedestrian():
    """Figs. 4.17-4.19-like: two pedestrians standing near the path and one walking across it at
    1.4 m/s from t = 18.4 s, timed to reach the path (y = 3.5 m) when the ego does; no h < 0 for
    any of them, no fallback, and the path rejoined at the end. Measured: 5.33 m at the least
    (r_o 5.24 m), 5.38 m from the crossing one, 6.2 m of largest deviation."""
    def objects_at(t):
        walk = max(t - 18.4, 0.0)
        moving = 1.4 if t >= 18.4 else 0.0
        return [_ped(35.0, -1.0, t=t), _ped(75.0, 3.0, t=t, oid=2),
                _ped(110.0, -3.0 + 1.4 * walk, vy=moving, t=t, oid=3)]
    run = _closed_loop(objects_at, t_end_s=40.0)
    err = _path_error(np.column_stack((run["x"], run["y"])), _lane_change_path())
    print(f"\n[report hoclf] three pedestrians: min centre distance {run['min_centre_distance'].min():.3f} m, "
          f"max deviation {err.max():.2f} m, final error {err[-1]:.3f} m")
    assert run["min_centre_distance"].min() >= R_O_PED
    assert run["fallbacks"] == 0
    assert run["x"][-1] > 139.5 and err[-1] < 0.1


# --- one lockstep run of the rig -------------------------------------------------------------------

@pytest.mark.e2e
def test_rig_run_fig4_17_with_the_reports_controller_passes(tmp_path, rig):
    """scenarios/fig4_17_three_obstacles.toml (5 m/s, three standing pedestrians, one on the route)
    with the safety slot set to this controller and its hocbf_qp parameters removed: the ego weaves
    round all three and reaches the goal. Measured: pass, 4.14 m at the least, no fallback, 5.9 m
    of largest lateral error, 16.2 s simulated in about 10 s."""
    text = (SCENARIOS / "fig4_17_three_obstacles.toml").read_text()
    for old, new in (('safety = "hocbf_qp"', 'safety = "report_hoclf_hocbf_qp"'),
                     ("[ecu.params.safety]\nweight_lat_accel = 0.5\n", "")):
        assert old in text, f"fig4_17_three_obstacles.toml changed: {old!r} not found"
        text = text.replace(old, new)
    scenario = tmp_path / "fig4_17_report_hoclf.toml"
    scenario.write_text(text)
    run = rig.up(tmp_path / "run", "--scenario", str(scenario), "--quiet", timeout_s=300)
    s = run.summary
    assert run.returncode == 0, run.stderr[-3000:]
    assert s["verdict"] == "pass" and s["collision"] is False and s["ego_finished"] is True
    assert s["min_distance_m"] >= 3.0
    assert s["ecu"]["fallbacks"] == 0 and s["ecu"]["safety_interventions"] > 0
    assert not s["lateral"]["diverged"]
    with open(run.out / "run.mcap", "rb") as f:  # the safety slot was this controller
        for _, _, msg in make_reader(f).iter_messages(topics=["/telemetry/ecu"]):
            assert "safety_lookahead_m" in json.loads(msg.data)
            break
    print(f"\n[report hoclf] rig fig4_17: {s['verdict']}, min distance {s['min_distance_m']:.2f} m, "
          f"max lateral error {s['lateral']['max_abs_error_m']:.2f} m, {s['sim_time_s']:.1f} s simulated")
