"""HOCLF-HOCBF-QP on the plant's single-track model: design model, Lie derivatives, QP, fallback, closed loop.

The design model is checked against the plant's compiled right-hand side, the CasADi Lie derivatives
against finite differences of h along trajectories of the design model and of the plant itself
(h computed here from the geometry, not by the controller), the QP solution against the barrier
rows recomputed here and against an exact solve by active-set enumeration, and the closed loop on the plant's
own CasADi model (``plant.vehicle_model.step``, the equations the FMU is built from) with the
world's exact footprint distance (``virtual_env.geometry``).
"""
from __future__ import annotations

import math
import shutil
import time

import casadi as ca
import numpy as np
import pytest

from ecu.actuation import accel_to_torques
from ecu.controllers import make_controller
from ecu.controllers.hoclf_design_model import SingleTrackDesignModel, relative_degree
from ecu.controllers.hoclf_hocbf_qp import HoclfHocbfParams, HoclfHocbfQp
from ecu.interfaces import EgoState, MotionCommand, Route, TrackedObject
from plant import vehicle_model as vm
from plant.vehicle_params import VehicleParams
from virtual_env.geometry import Footprint, footprint_distance_m

DT = 0.01
VEH = VehicleParams()
PV = vm.param_vector(VEH)
EGO_L, EGO_W = 4.8, 1.9


@pytest.fixture(scope="module")
def model() -> SingleTrackDesignModel:
    return SingleTrackDesignModel(VEH)


@pytest.fixture(scope="module")
def ctrl() -> HoclfHocbfQp:
    return HoclfHocbfQp()


def _obj(x, y, vx=0.0, vy=0.0, yaw=0.0, length=0.5, width=0.5, kind="pedestrian", t=0.0, oid=1):
    return TrackedObject(oid, kind, t, x, y, yaw, vx, vy, length, width)


def _ego(x=0.0, y=0.0, yaw=0.0, v=10.0, r=0.0, steer=0.0, t=0.0):
    return EgoState(t, x, y, yaw, v, r, 0.0, steer)


def _x9(x6, delta):
    """Plant state with the wheels rolling freely at the design state x6 and steering angle delta."""
    X, Y, psi, vx, vy, r = x6
    vxw_f = vx * math.cos(delta) + (vy + VEH.lf_m * r) * math.sin(delta)
    return np.array([X, Y, psi, vx, vy, r, vxw_f / VEH.wheel_radius_m, vx / VEH.wheel_radius_m, delta])


def _random_states(rng, n):
    """(x6, delta) near steady turns (the linear and the saturating tyre range), off by up to 30 %."""
    out = []
    for _ in range(n):
        vx, delta = rng.uniform(2.0, 15.0), rng.uniform(-0.1, 0.1)
        r = vx * math.tan(delta) / VEH.wheelbase_m * rng.uniform(0.7, 1.3)
        vy = r * (VEH.lr_m - VEH.mass_kg * vx ** 2 / (2 * VEH.cornering_stiffness_front_Npr)) * rng.uniform(0.7, 1.3)
        x6 = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi), vx, vy, r])
        out.append((x6, delta + rng.uniform(-0.01, 0.01)))
    return out


# --- design model -------------------------------------------------------------------------------

def test_design_model_is_the_plant_rhs_with_free_rolling_wheels(model):
    """Rows X..r of the plant's compiled rhs at free-rolling wheels and zero torques, plus the input
    acceleration and the drag the actuation compensates, are the design model's F."""
    rng = np.random.default_rng(1)
    for x6, delta in _random_states(rng, 20):
        a = rng.uniform(-6, 2)
        plant = np.asarray(vm.rhs(_x9(x6, delta), [delta, 0.0, 0.0], PV)).ravel()[:6]
        drag = 0.5 * VEH.air_density_kgpm3 * VEH.drag_area_m2 * x6[3] * abs(x6[3]) / VEH.mass_kg
        design = np.asarray(model.F(x6, [a, delta])).ravel()
        expected = plant + np.array([0, 0, 0, a + drag, 0, 0])
        np.testing.assert_allclose(design, expected, rtol=1e-12, atol=1e-9)


def test_control_affine_form_is_exact_in_accel_and_first_order_in_steering(model):
    rng = np.random.default_rng(2)
    for x6, dm in _random_states(rng, 10):
        f, g = (np.asarray(v) for v in model.fg(x6, dm))
        f = f.ravel()
        for a in (-5.0, 0.0, 2.0):
            np.testing.assert_allclose(f + g @ [a, dm], np.asarray(model.F(x6, [a, dm])).ravel(), atol=1e-9)
        # the error of the expansion in delta vanishes faster than dd (it is O(dd^2); the Dugoff
        # tyre's onset of saturation at |tan a| = mu Fz / (2 C_a) is only C^1, so no clean ratio)
        rel = []
        for dd in (0.02, 0.01, 0.005, 0.0025):
            exact = np.asarray(model.F(x6, [0.0, dm + dd])).ravel()
            rel.append(np.max(np.abs(f + g @ [0.0, dm + dd] - exact)) / dd)
        assert all(r1 < 0.8 * r0 for r0, r1 in zip(rel, rel[1:])), rel


def test_relative_degrees_are_found_symbolically(model):
    x, dm = ca.SX.sym("x", 6), ca.SX.sym("dm")
    f, g = model.fg(x, dm)
    assert relative_degree(x[3], x, f, g) == 1  # speed: a acts directly
    assert relative_degree(x[0], x, f, g) == 2  # position
    assert relative_degree(x[2], x, f, g) == 2  # heading: delta acts on r'
    assert relative_degree(x[5], x, f, g) == 1  # yaw rate (the CLF)


def test_state_estimate_is_the_quasi_steady_side_slip(model):
    rng = np.random.default_rng(6)
    near_straight = [(rng.uniform(0.5, 15.0), rng.uniform(-1e-4, 1e-4), rng.uniform(-1e-3, 1e-3)) for _ in range(30)]
    for speed, r, dm in ((10.0, 0.1, 0.04), (15.0, -0.05, -0.015), (3.0, 0.2, 0.3), (0.0, 0.0, 0.0),
                         (10.0, 0.0, 0.0), (3.7476, -3.57e-5, -2e-4), *near_straight):
        vx, vy = np.asarray(model.estimate(speed, r, dm)).ravel()
        assert math.hypot(vx, vy) == pytest.approx(speed, abs=1e-9)
        vy_dot = np.asarray(model.F([0, 0, 0, vx, vy, r], [0.0, dm])).ravel()[4]
        assert abs(vy_dot) < 1e-4  # m/s^2
        if abs(r) < 1e-3 and abs(dm) < 1e-2 and speed >= 1.0:
            # linear tyres, C_f = C_r = C, l_f = l_r: v_y' = 0 at v_y = v delta / 2 - m v^2 r / (2 C)
            c = VEH.cornering_stiffness_front_Npr
            assert vy == pytest.approx(speed * dm / 2 - VEH.mass_kg * speed ** 2 * r / (2 * c), rel=0.02, abs=1e-7)
    # the neutral-steer table 3.2 vehicle in a steady turn: v_y = r (l_r - m v^2 / (2 C)) (linear tyres)
    vx, vy = np.asarray(model.estimate(10.0, 0.1, 4.0 * 0.1 / 10.0)).ravel()
    assert vy == pytest.approx(0.1 * (2.0 - 3000.0 * 100.0 / 6e5), rel=0.02)


def test_reference_yaw_rate_is_the_steady_state_of_the_model(model):
    for vx, delta in ((5.0, 0.3), (10.0, 0.05), (15.0, -0.02), (0.0, 0.2)):
        vy, r = np.asarray(model.steady_yaw_rate(vx, delta)).ravel()
        xdot = np.asarray(model.F([0, 0, 0, vx, vy, r], [0.0, delta])).ravel()
        assert abs(xdot[4]) < 1e-6 and abs(xdot[5]) < 1e-6
        # neutral steer (K_us = 0): the kinematic yaw rate in the linear tyre range
        assert VEH.understeer_gradient_rads2pm == 0.0
        assert r == pytest.approx(vx * math.tan(delta) / VEH.wheelbase_m, rel=0.03, abs=1e-9)


# --- Lie derivatives against finite differences ---------------------------------------------------

def _h(x6, q, D, s):
    c = x6[:2] + s * np.array([math.cos(x6[2]), math.sin(x6[2])])
    return float(np.dot(c - q, c - q) - D * D)


def _rk4(fun, z, dt, n=4):
    h = dt / n
    for _ in range(n):
        k1 = fun(z)
        k2 = fun(z + 0.5 * h * k1)
        k3 = fun(z + 0.5 * h * k2)
        k4 = fun(z + h * k3)
        z = z + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return z


def _central(h_of_t, tau):
    """h'(0), h''(0) by central differences with one Richardson step (error O(tau^4))."""
    def at(t):
        hs = [h_of_t(-t), h_of_t(0.0), h_of_t(t)]
        return np.array([(hs[2] - hs[0]) / (2 * t), (hs[2] - 2 * hs[1] + hs[0]) / t ** 2])
    return tuple((4.0 * at(tau / 2) - at(tau)) / 3.0)


def _fd_h_derivatives(model, x6, q, v_o, D, s, u, tau=1e-3):
    """h'(0), h''(0) along the design model's exact (nonlinear) flow for constant u."""
    def fun(z):
        return np.concatenate((np.asarray(model.F(z[:6], u)).ravel(), v_o))
    z0 = np.concatenate((x6, q))

    def h_of_t(t):
        z = _rk4(fun, z0, t) if t else z0
        return _h(z[:6], z[6:], D, s)
    return _central(h_of_t, tau)


def test_lie_derivatives_match_finite_differences_of_the_design_model(model):
    rng = np.random.default_rng(3)
    for x6, dm in _random_states(rng, 12):
        q = x6[:2] + rng.uniform(-15, 15, 2)
        v_o = rng.uniform(-5, 5, 2)
        D, s = rng.uniform(2, 5), rng.choice([-1.6, 0.0, 1.6])
        h, lf_h, lf2_h, lg_lf_h = (np.asarray(v).ravel() for v in model.barrier(x6, dm, q, v_o, D, s))
        assert h[0] == pytest.approx(_h(x6, q, D, s), rel=1e-12, abs=1e-9)
        for a in (-4.0, 0.0, 1.5):
            u = np.array([a, dm])  # where the control-affine form is exact
            d1, d2 = _fd_h_derivatives(model, x6, q, v_o, D, s, u)
            assert lf_h[0] == pytest.approx(d1, rel=1e-5, abs=1e-5)  # L_g h = 0: h' has no input
            assert lf2_h[0] + lg_lf_h @ u == pytest.approx(d2, rel=1e-4, abs=2e-3)
        # each input column of L_g L_f h: the change of h'' per unit input (central difference)
        for i, eps in ((0, 0.5), (1, 1e-3)):
            du = np.zeros(2)
            du[i] = eps
            up = _fd_h_derivatives(model, x6, q, v_o, D, s, np.array([0.0, dm]) + du)[1]
            dn = _fd_h_derivatives(model, x6, q, v_o, D, s, np.array([0.0, dm]) - du)[1]
            assert lg_lf_h[i] == pytest.approx((up - dn) / (2 * eps), rel=2e-3, abs=2e-2)


def test_lie_derivatives_match_finite_differences_of_the_plant(model):
    """h', h'' along the plant's own RK4 flow (wheels rolling freely, no torque, steering held) at
    t = 0 equal L_f h and L_f^2 h + L_g L_f h u with u = [the plant's net acceleration, delta]."""
    rng = np.random.default_rng(4)
    tau = 1e-3
    for x6, delta in _random_states(rng, 8):
        q = x6[:2] + rng.uniform(-12, 12, 2)
        v_o = rng.uniform(-4, 4, 2)
        D, s = 3.5, rng.choice([-1.6, 0.0, 1.6])
        x9 = _x9(x6, delta)
        drag = 0.5 * VEH.air_density_kgpm3 * VEH.drag_area_m2 * x6[3] * abs(x6[3]) / VEH.mass_kg
        u3 = [delta, 0.0, 0.0]

        def h_of_t(t):
            xt = np.asarray(vm.substep(x9, u3, PV, t)).ravel() if t else x9
            return _h(xt[:6], q + v_o * t, D, s)
        d1, d2 = _central(h_of_t, tau)
        h, lf_h, lf2_h, lg_lf_h = (np.asarray(v).ravel() for v in model.barrier(x6, delta, q, v_o, D, s))
        assert lf_h[0] == pytest.approx(d1, rel=1e-5, abs=1e-4)
        assert lf2_h[0] + lg_lf_h @ [-drag, delta] == pytest.approx(d2, rel=1e-3, abs=2e-2)


def test_clf_lie_derivatives_match_finite_differences(model):
    rng = np.random.default_rng(5)
    sigma = 0.05
    for x6, dm in _random_states(rng, 8):
        r_ref = rng.uniform(-0.2, 0.2)
        V, lf_V, lg_V = (np.asarray(v).ravel() for v in model.clf(x6, dm, r_ref, sigma))
        assert V[0] == pytest.approx(((x6[5] - r_ref) / sigma) ** 2)
        for a in (-3.0, 1.0):
            u = np.array([a, dm])
            tau = 1e-4
            vals = [((_rk4(lambda z: np.asarray(model.F(z, u)).ravel(), x6, t)[5] - r_ref) / sigma) ** 2
                    for t in (-tau, tau)]
            assert lf_V[0] + lg_V @ u == pytest.approx((vals[1] - vals[0]) / (2 * tau), rel=1e-4, abs=1e-4)
        assert lg_V[0] == 0.0 and (lg_V[1] != 0.0 or x6[5] == r_ref)


# --- the QP ------------------------------------------------------------------------------------

def _rows_here(ctrl, ego, objects, u):
    """psi_2 of every circle pair at input u, from this file's own circle covers and the pair Function."""
    p = ctrl.params
    seg = p.ego_length_m / p.ego_circles
    r_e = math.hypot(seg / 2, p.ego_width_m / 2)
    vx, vy = np.asarray(ctrl.model.estimate(ego.speed_mps, ego.yaw_rate_radps, ego.steer_angle_rad)).ravel()
    x6 = np.array([ego.x_m, ego.y_m, ego.yaw_rad, vx, vy, ego.yaw_rate_radps])
    out = []
    for o in objects:
        long_m, short_m, yaw = (o.length_m, o.width_m, o.yaw_rad) if o.length_m >= o.width_m else \
            (o.width_m, o.length_m, o.yaw_rad + math.pi / 2)
        n_o = min(p.max_object_circles, max(1, math.ceil(long_m / short_m - 1e-9)))
        r_o = math.hypot(long_m / n_o / 2, short_m / 2)
        for k in range(p.ego_circles):
            s = -p.ego_length_m / 2 + (k + 0.5) * seg
            for j in range(n_o):
                off = -long_m / 2 + (j + 0.5) * long_m / n_o
                q = np.array([o.x_m + off * math.cos(yaw), o.y_m + off * math.sin(yaw)])
                D = r_e + r_o + p.min_distance_m + p.margin_m
                h, lf, lf2, lglf = (np.asarray(v).ravel() for v in
                                    ctrl.model.barrier(x6, ego.steer_angle_rad, q, [o.vx_mps, o.vy_mps], D, s))
                a1, a2 = p.alpha1_1ps, p.alpha2_1ps
                out.append(lf2[0] + lglf @ u + (a1 + a2) * lf[0] + a1 * a2 * h[0])
    return np.array(out)


CASES = {
    "pedestrian_ahead": (_ego(v=10.0), [_obj(22.0, 0.3)]),
    "bicyclist_crossing": (_ego(v=10.0, steer=0.01), [_obj(25.0, -8.0, vy=5.0, yaw=math.pi / 2, length=1.8,
                                                           width=0.6, kind="bicyclist")]),
    "two_objects_in_a_curve": (_ego(v=8.0, yaw=0.2, r=0.1, steer=0.05),
                               [_obj(18.0, 4.0), _obj(15.0, 2.0, vx=-1.0, length=1.8, width=0.6)]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_qp_solution_respects_every_barrier_row_and_is_the_optimum(ctrl, case):
    ego, objects = CASES[case]
    ctrl.reset()
    nominal = MotionCommand(1.0, ego.steer_angle_rad)
    cmd, dbg = ctrl.update(ego, nominal, objects)
    assert dbg["intervened"] == 1.0 and dbg["fallback"] == 0.0 and dbg["qp_status"] in (1.0, 2.0)
    assert _rows_here(ctrl, ego, objects, np.array([nominal.accel_mps2, nominal.steer_rad])).min() < 0.0
    psi2 = _rows_here(ctrl, ego, objects, np.array([cmd.accel_mps2, cmd.steer_rad]))
    assert len(psi2) == dbg["n_constraints"]
    scale = np.hypot(*ctrl.barrier_rows(len(psi2), len(objects)).G.T)
    assert np.all(psi2 >= -1e-3 * scale), psi2
    assert dbg["min_psi2_cmd"] == pytest.approx(psi2.min(), abs=1e-6)
    assert dbg["n_active"] >= 1
    # the same QP solved exactly here, by enumerating active sets, in y = sqrt(W) [a, delta, s]
    rows = ctrl.barrier_rows(len(psi2), len(objects))
    V, lf_V, lg_V = ctrl.clf_terms()
    p = ctrl.params
    sw = ctrl.scaling(dbg["lat_accel_per_steer_mps2"]) * math.sqrt(p.weight_accel)
    lo, hi = ctrl.input_bounds()
    A = np.vstack([np.eye(3), -np.eye(3)[:2], np.append(rows.G, np.zeros((len(rows.b), 1)), axis=1),
                   np.append(-lg_V, 1.0)[None, :]]) / sw  # A y >= c
    c = np.concatenate([lo, -hi[:2], rows.b, [lf_V + p.clf_rate_1ps * V]])
    y_ref = _qp_by_active_sets(A, c, np.array([nominal.accel_mps2, nominal.steer_rad, 0.0]) * sw)
    z_ref = y_ref / sw
    assert cmd.accel_mps2 == pytest.approx(z_ref[0], abs=5e-3)
    assert cmd.steer_rad == pytest.approx(z_ref[1], abs=5e-4)
    assert dbg["clf_slack"] == pytest.approx(z_ref[2], abs=5e-3)


def _qp_by_active_sets(A, c, y0):
    """argmin |y - y0|^2 s.t. A y >= c (3 variables): the best feasible point among the
    projections of y0 onto every set of at most 3 constraints held with equality."""
    from itertools import combinations
    norm = np.linalg.norm(A, axis=1)
    A, c = A / norm[:, None], c / norm
    best, best_cost = None, math.inf
    for n_act in range(4):
        for S in combinations(range(len(c)), n_act):
            S = list(S)
            y = y0.copy()
            if S:
                As = A[S]
                if np.linalg.matrix_rank(As) < n_act:
                    continue
                y = y0 + As.T @ np.linalg.solve(As @ As.T, c[S] - As @ y0)
            if np.all(A @ y >= c - 1e-9) and np.sum((y - y0) ** 2) < best_cost:
                best, best_cost = y, np.sum((y - y0) ** 2)
    assert best is not None
    return best


def test_nominal_is_passed_through_without_objects_or_when_safe(ctrl):
    ctrl.reset()
    nominal = MotionCommand(0.4, 0.02)
    for objects in ([], [_obj(-15.0, 1.0, vx=-1.5)], [_obj(60.0, 10.0, vy=5.0, yaw=math.pi / 2)],
                    [_obj(30.0, 0.0, vx=15.0, length=4.5, width=1.8, kind="vehicle")]):
        cmd, dbg = ctrl.update(_ego(steer=0.02), nominal, objects)
        assert cmd is nominal
        assert dbg["intervened"] == 0.0 and dbg["fallback"] == 0.0 and dbg["qp_status"] == 0.0
        assert dbg["solve_time_us"] == 0.0
        assert all(isinstance(v, float) and math.isfinite(v) for v in dbg.values())


def test_single_row_beyond_the_bounds_falls_back_to_max_braking_with_steering_held():
    ctrl = HoclfHocbfQp()
    ego = _ego(v=15.0, steer=0.05)
    cmd, dbg = ctrl.update(ego, MotionCommand(0.5, 0.0), [_obj(10.0, 0.0)])
    assert (cmd.accel_mps2, cmd.steer_rad) == (ctrl.params.accel_min_mps2, 0.05)
    assert dbg["fallback"] == 1.0 and dbg["intervened"] == 1.0 and dbg["qp_status"] == -2.0
    assert dbg["n_fallbacks"] == 1.0
    cmd, dbg = ctrl.update(ego, MotionCommand(0.5, 0.0), [_obj(10.0, 0.0)])
    assert dbg["n_fallbacks"] == 2.0 and ctrl.n_fallbacks == 2
    ctrl.reset()
    assert ctrl.n_fallbacks == 0


def test_jointly_infeasible_rows_make_osqp_fail_and_fall_back():
    """A pedestrian ahead asks for hard braking, a car closing from behind for acceleration: each
    row alone can be met within the bounds, both together cannot."""
    ctrl = HoclfHocbfQp()
    ego = _ego(v=10.0, steer=-0.03)
    objects = [_obj(17.0, 0.0), _obj(-16.0, 0.0, vx=16.0, length=4.5, width=1.8, kind="vehicle", oid=2)]
    cmd, dbg = ctrl.update(ego, MotionCommand(0.0, 0.0), objects)
    rows = ctrl.barrier_rows(int(dbg["n_constraints"]), 2)
    lo, hi = ctrl.input_bounds()
    best = np.maximum(rows.G * lo[:2], rows.G * hi[:2]).sum(axis=1)
    assert np.all(best >= rows.b)  # no single row is out of reach
    assert dbg["fallback"] == 1.0 and dbg["qp_status"] in (3.0, 4.0, 7.0)
    assert (cmd.accel_mps2, cmd.steer_rad) == (ctrl.params.accel_min_mps2, -0.03)
    # next tick, the pedestrian alone: solved again, warm start from the nominal
    cmd, dbg = ctrl.update(ego, MotionCommand(0.0, 0.0), objects[:1])
    assert dbg["fallback"] == 0.0 and dbg["qp_status"] == 1.0 and dbg["n_fallbacks"] == 1.0


def test_non_finite_input_falls_back():
    ctrl = HoclfHocbfQp()
    cmd, dbg = ctrl.update(_ego(v=float("nan")), MotionCommand(0.0, 0.1), [])
    assert dbg["fallback"] == 1.0 and dbg["qp_status"] == -1.0 and cmd.accel_mps2 == ctrl.params.accel_min_mps2
    cmd, dbg = ctrl.update(_ego(), MotionCommand(0.0, 0.1), [_obj(20.0, float("inf"))])
    assert dbg["fallback"] == 1.0 and dbg["qp_status"] == -1.0
    assert all(isinstance(v, float) and math.isfinite(v) for v in dbg.values())


def test_params_registry_and_solver_structure():
    c = make_controller("safety", "hoclf_hocbf_qp", {"alpha1_1ps": 2.0})
    assert isinstance(c, HoclfHocbfQp) and c.params.alpha1_1ps == 2.0
    assert c.n_rows == 4 + 3 * 10 * 3 and c.steer_max_rad == VEH.steer_max_rad == 0.7
    with pytest.raises(ValueError, match="unknown parameter"):
        HoclfHocbfParams.from_dict({"alpha_1": 1.0})
    with pytest.raises(ValueError):
        HoclfHocbfParams(accel_min_mps2=1.0)
    with pytest.raises(ValueError, match="no_such_field"):
        HoclfHocbfParams(vehicle={"no_such_field": 1.0})
    with pytest.raises(ValueError):
        HoclfHocbfParams(vehicle={"mass_kg": -1.0})
    heavy = HoclfHocbfQp({"vehicle": {"mass_kg": 6000.0}})
    assert heavy.vehicle.mass_kg == 6000.0
    # the QP pattern never changes: A keeps its nnz after updates
    c.update(_ego(), MotionCommand(1.0, 0.0), [_obj(22.0, 0.0)])
    assert len(c._Ax) == 2 * (c.n_pairs + 2) + 2


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_codegen_gives_the_same_result_as_the_sx_virtual_machine(tmp_path, monkeypatch):
    monkeypatch.setenv("VVE_RIG_CACHE", str(tmp_path))
    vmc, gen = HoclfHocbfQp(), HoclfHocbfQp({"codegen": True})
    assert list(tmp_path.rglob("*.so"))
    ego, objects = CASES["two_objects_in_a_curve"]
    a, da = vmc.update(ego, MotionCommand(1.0, 0.05), objects)
    b, db = gen.update(ego, MotionCommand(1.0, 0.05), objects)
    for r1, r2 in zip(vmc._tick.res, gen._tick.res):
        np.testing.assert_allclose(r1, r2, rtol=1e-12, atol=1e-9)
    assert a.accel_mps2 == pytest.approx(b.accel_mps2, abs=1e-9)


# --- closed loop on the plant's model ----------------------------------------------------------

def simulate(objects_at, v0, t_end, safety="hoclf_hocbf_qp", list_period_s=0.05, params=None):
    """Pure pursuit + speed PI + the safety slot on the plant's CasADi model (the FMU's equations),
    along the x axis. The object list comes at 20 Hz like the rig's sensor and is moved on to the
    ECU's time (``predicted``), the ego state is what the ECU builds from CAN."""
    lat = make_controller("lateral", "pure_pursuit", None)
    lon = make_controller("longitudinal", "speed_pi", None)
    filt = make_controller("safety", safety, params)
    route = Route(np.array([[-50.0, 0.0], [1000.0, 0.0]]), v0)
    x = vm.initial_state_vector(0.0, 0.0, 0.0, v0)
    res = {"min_distance_m": math.inf, "n_intervened": 0, "n_fallback": 0, "accel_min": 0.0, "first": None,
           "max_abs_y": 0.0, "solve_us": [], "update_us": []}
    listed, t_list = [], -math.inf
    for k in range(int(round(t_end / DT))):
        t = k * DT
        y = dict(zip(vm.OUTPUT_NAMES, np.asarray(vm.outputs(x, np.zeros(3), PV)).ravel()))
        if t - t_list >= list_period_s - 1e-9:
            t_list, listed = t, objects_at(t)
        objs = [o.predicted(t) for o in listed]
        ego = EgoState(t, y["x_m"], y["y_m"], y["yaw_rad"], math.copysign(math.hypot(y["vx_mps"], y["vy_mps"]),
                       y["vx_mps"]), y["yaw_rate_radps"], y["ax_mps2"], y["steer_angle_rad"])
        nominal = MotionCommand(lon.update(ego, route.speed_mps, DT)[0], lat.update(ego, route)[0])
        cmd, dbg = filt.update(ego, nominal, objs)
        if dbg["intervened"]:
            res["n_intervened"] += 1
            if res["first"] is None:
                res["first"] = (t, min(math.hypot(o.x_m - ego.x_m, o.y_m - ego.y_m) for o in objs))
        else:
            assert cmd is nominal
        res["n_fallback"] += int(dbg["fallback"])
        if dbg.get("solve_time_us", 0.0) > 0.0:
            res["solve_us"].append(dbg["solve_time_us"])
        res["update_us"].append(dbg.get("update_time_us", 0.0))
        res["accel_min"] = min(res["accel_min"], cmd.accel_mps2)
        drive, brake = accel_to_torques(cmd.accel_mps2, ego.speed_mps)
        x = np.asarray(vm.step(x, [cmd.steer_rad, drive, brake], PV)).ravel()
        ego_box = Footprint(x[0], x[1], x[2], EGO_L, EGO_W)
        for o in objects_at(t + DT):
            d = footprint_distance_m(ego_box, Footprint(o.x_m, o.y_m, o.yaw_rad, o.length_m, o.width_m))
            res["min_distance_m"] = min(res["min_distance_m"], d)
        res["max_abs_y"] = max(res["max_abs_y"], abs(x[1]))
    res["final_x"], res["final_speed"] = float(x[0]), float(math.hypot(x[3], x[4]))
    return res


def crossing_bicyclist(side, x_cross=50.0, v_ego=10.0, v_bike=5.0, lateness_s=0.0):
    """Bicyclist (1.8 m x 0.6 m) crossing the ego's path at right angles at x_cross from the right
    (side=-1) or the left (+1), reaching it when the ego's CG would (lateness 0)."""
    t_cross = x_cross / v_ego + lateness_s
    vy = -side * v_bike
    bike = TrackedObject(7, "bicyclist", 0.0, x_cross, side * v_bike * t_cross, math.atan2(vy, 0.0), 0.0, vy,
                         1.8, 0.6)
    return lambda t: [bike.predicted(t)]


@pytest.mark.parametrize("side", [-1, 1])
def test_crossing_bicyclist_collides_without_and_is_kept_2m_away_with_it(side):
    objects_at = crossing_bicyclist(side)
    assert simulate(objects_at, 10.0, 8.0, safety="none")["min_distance_m"] == 0.0
    res = simulate(objects_at, 10.0, 10.0)
    assert res["min_distance_m"] >= 2.0, res["min_distance_m"]
    assert res["n_fallback"] == 0
    assert -5.0 < res["accel_min"]  # braking well inside the limit (peak 4.2 m/s^2), not a last-moment stop
    assert res["first"] is not None and res["first"][1] < 40.0  # brakes when the bicyclist is near
    assert res["max_abs_y"] < 0.3  # it brakes; it does not swerve out of the lane
    assert res["final_speed"] > 5.0  # and drives on once the bicyclist has crossed


@pytest.mark.xfail(strict=True, reason="known limit (module docstring): braking-only distance-rate barrier; a "
                   "bicyclist arriving ~2.25 s after the ego would have passed gets the ego stopped in its path")
def test_bicyclist_arriving_after_the_ego_has_passed_is_not_turned_into_a_conflict():
    objects_at = crossing_bicyclist(-1, lateness_s=2.25)
    assert simulate(objects_at, 10.0, 12.0, safety="none")["min_distance_m"] > 5.0  # a clear pass unfiltered
    assert simulate(objects_at, 10.0, 12.0)["min_distance_m"] >= 2.0


@pytest.mark.xfail(strict=True, reason="known limit (module docstring): the HOCBF rows can hold from a state "
                   "outside the invariant set (inside the zone, closing fast)")
def test_pedestrian_already_inside_the_zone_makes_it_brake(ctrl):
    ctrl.reset()
    cmd, dbg = ctrl.update(_ego(v=15.0), MotionCommand(0.5, 0.0), [_obj(3.0, 0.0)])
    assert dbg["min_h_m2"] < 0.0 and dbg["min_psi1"] < 0.0
    assert cmd.accel_mps2 < 0.0


@pytest.mark.parametrize("v0", [5.0, 10.0])
def test_pedestrian_standing_in_the_lane_ego_stops_at_least_2m_before_it(v0):
    ped = _obj(60.0, 0.0)
    assert simulate(lambda t: [ped], v0, 13.0, safety="none")["min_distance_m"] == 0.0
    res = simulate(lambda t: [ped], v0, 16.0 if v0 < 10.0 else 12.0)
    assert res["final_speed"] < 0.05
    assert res["min_distance_m"] >= 2.0
    assert res["final_x"] + EGO_L / 2 < ped.x_m - ped.length_m / 2 - 2.0
    assert res["n_fallback"] == 0 and res["accel_min"] >= -8.0


def test_objects_moving_away_or_behind_cause_no_intervention():
    cases = {
        "leader_moving_away": lambda t: [TrackedObject(1, "vehicle", t, 15.0 + 15.0 * t, 0.0, 0.0, 15.0, 0.0,
                                                       4.5, 1.8)],
        "pedestrian_behind": lambda t: [TrackedObject(4, "pedestrian", t, -8.0 - 1.5 * t, 1.0, math.pi, -1.5, 0.0,
                                                      0.5, 0.5)],
        "diverging_bicyclist": lambda t: [TrackedObject(3, "bicyclist", t, 60.0, 10.0 + 5.0 * t, math.pi / 2, 0.0, 5.0,
                                                        1.8, 0.6)],
    }
    for name, objects_at in cases.items():
        res = simulate(objects_at, 10.0, 6.0)
        assert res["n_intervened"] == 0, name


def _timing_instance(n_objects, rng):
    return [_obj(24.0 + 3.0 * i + rng.uniform(0, 2), rng.uniform(-3, 3), rng.uniform(-1.5, 0), rng.uniform(-1, 1),
                 oid=i, length=0.6, width=0.6) for i in range(n_objects)]


def test_print_solve_times(capsys):
    rng = np.random.default_rng(11)
    lines = []
    for n in (1, 5, 10):
        ctrl = HoclfHocbfQp()
        solved, evals, total = [], [], []
        objs = _timing_instance(n, rng)
        for k in range(400):
            if k % 50 == 0:
                objs = _timing_instance(n, rng)
            ego = _ego(x=0.02 * (k % 50), v=10.0, t=0.01 * k)
            t0 = time.perf_counter()
            _, dbg = ctrl.update(ego, MotionCommand(0.5, 0.0), objs)
            total.append((time.perf_counter() - t0) * 1e6)
            evals.append(dbg["eval_time_us"])
            if dbg["solve_time_us"] > 0 and not dbg["fallback"]:
                solved.append(dbg["solve_time_us"])
        assert len(solved) > 200
        lines.append(f"HOCLF-HOCBF-QP {n:2d} objects ({ctrl.n_rows} rows): "
                     f"CasADi eval median {np.median(evals):.0f} us; "
                     f"OSQP update+solve median {np.median(solved):.0f} us, p99 {np.percentile(solved, 99):.0f} us; "
                     f"whole update median {np.median(total):.0f} us, p99 {np.percentile(total, 99):.0f} us")
    with capsys.disabled():
        print("\n" + "\n".join(lines))
