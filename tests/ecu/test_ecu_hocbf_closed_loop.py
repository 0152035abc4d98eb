"""Closed-loop kinematic simulations of the ECU chain (pure pursuit + speed PI + HOCBF-QP filter).

The plant is a kinematic single-track model at the CG (not the filter's unicycle) with a steering
rate limit and a first-order acceleration lag, speed >= 0; the footprint distance is the exact
distance between the two rectangles, computed here independently of the filter's circle covers.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pytest

from ecu.controllers import make_controller
from ecu.interfaces import EgoState, MotionCommand, Route, TrackedObject

DT = 0.01
EGO_L, EGO_W, WHEELBASE, LR = 4.8, 1.9, 4.0, 2.0


def rect_corners(x, y, yaw, length, width):
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[length / 2, width / 2], [-length / 2, width / 2], [-length / 2, -width / 2],
                      [length / 2, -width / 2]])
    return np.array([x, y]) + local @ np.array([[c, s], [-s, c]])


def _points_to_segments(pts, poly):
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a  # (4, 2)
    ap = pts[:, None, :] - a[None, :, :]  # (P, 4, 2)
    t = np.clip(np.einsum("pij,ij->pi", ap, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return float(np.min(np.linalg.norm(pts[:, None, :] - closest, axis=-1)))


def rect_distance(A, B):
    """Exact distance between two convex quadrilaterals (0 when they overlap)."""
    for poly in (A, B):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.column_stack((-edges[:, 1], edges[:, 0]))
        pa, pb = A @ normals.T, B @ normals.T
        if np.any((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))):
            return min(_points_to_segments(A, B), _points_to_segments(B, A))
    return 0.0


def test_rect_distance_reference_values():
    a = rect_corners(0, 0, 0, 4.8, 1.9)
    assert rect_distance(a, rect_corners(5.4, 0, 0, 1.0, 1.0)) == pytest.approx(2.5)
    assert rect_distance(a, rect_corners(0, 3.95, math.pi / 2, 2.0, 1.0)) == pytest.approx(2.0)
    assert rect_distance(a, rect_corners(2.4 + 3.0, 0.95 + 4.0, 0.0, 0.0001, 0.0001)) == pytest.approx(5.0, abs=1e-3)
    assert rect_distance(a, rect_corners(2.0, 0.5, 0.3, 1.0, 1.0)) == 0.0
    # a diamond whose corner points at the ego's front edge
    assert rect_distance(a, rect_corners(2.4 + 1.0 + math.sqrt(0.5), 0, math.pi / 4, 1.0, 1.0)) == pytest.approx(1.0)


@dataclass
class Result:
    min_distance_m: float
    first_intervention: tuple | None  # (t_s, centre distance to the nearest object)
    n_intervened: int
    n_fallback: int
    accel_min: float
    accel_max: float
    final_x: float
    final_speed: float
    max_abs_y: float
    solve_us: list


def simulate(objects_at, v0, t_end, safety="hocbf_qp", target_speed=None, accel_lag_s=0.1):
    """Drive along the x axis (route y = 0) with the registered controllers; objects_at(t) -> list."""
    lat = make_controller("lateral", "pure_pursuit", None)
    lon = make_controller("longitudinal", "speed_pi", None)
    filt = make_controller("safety", safety, None)
    route = Route(np.array([[-50.0, 0.0], [1000.0, 0.0]]), target_speed or v0)
    x = y = psi = 0.0
    v, delta, a_act = v0, 0.0, 0.0
    res = Result(math.inf, None, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, [])
    for k in range(int(round(t_end / DT))):
        t = k * DT
        objs = objects_at(t)
        ego = EgoState(t, x, y, psi, v, v * math.tan(delta) / WHEELBASE, a_act, delta)
        steer, _ = lat.update(ego, route)
        accel, _ = lon.update(ego, route.speed_mps, DT)
        nominal = MotionCommand(accel, steer)
        cmd, dbg = filt.update(ego, nominal, objs)
        if dbg["intervened"]:
            res.n_intervened += 1
            if res.first_intervention is None:
                res.first_intervention = (t, min(math.hypot(o.x_m - x, o.y_m - y) for o in objs))
        else:
            assert cmd is nominal
        res.n_fallback += int(dbg.get("fallback", 0.0))
        if dbg.get("solve_time_us", 0.0) > 0.0:
            res.solve_us.append(dbg["solve_time_us"])
        res.accel_min = min(res.accel_min, cmd.accel_mps2)
        res.accel_max = max(res.accel_max, cmd.accel_mps2)
        # plant: kinematic single-track at the CG, steering rate limit 1 rad/s, acceleration lag
        delta += float(np.clip(cmd.steer_rad - delta, -1.0 * DT, 1.0 * DT))
        a_act += (cmd.accel_mps2 - a_act) * DT / accel_lag_s
        beta = math.atan(LR / WHEELBASE * math.tan(delta))
        x += v * math.cos(psi + beta) * DT
        y += v * math.sin(psi + beta) * DT
        psi += v * math.cos(beta) * math.tan(delta) / WHEELBASE * DT
        v = max(0.0, v + a_act * DT)
        ego_box = rect_corners(x, y, psi, EGO_L, EGO_W)
        for o in objects_at(t + DT):
            if math.hypot(o.x_m - x, o.y_m - y) < 12.0:
                d = rect_distance(ego_box, rect_corners(o.x_m, o.y_m, o.yaw_rad, o.length_m, o.width_m))
                res.min_distance_m = min(res.min_distance_m, d)
        res.max_abs_y = max(res.max_abs_y, abs(y))
    res.final_x, res.final_speed = x, v
    return res


def crossing_bicyclist(side, x_cross=50.0, lateness_s=0.0, v_ego=10.0, v_bike=5.0):
    """Bicyclist (1.8 m x 0.6 m) crossing the ego's path at right angles at x_cross, from the right
    (side=-1) or the left (side=+1), reaching the ego's path when the ego's CG would (lateness 0)."""
    t_cross = x_cross / v_ego + lateness_s
    y0 = side * v_bike * t_cross
    vy = -side * v_bike
    bike = TrackedObject(7, "bicyclist", 0.0, x_cross, y0, math.atan2(vy, 0.0), 0.0, vy, 1.8, 0.6)
    return lambda t: [bike.predicted(t)]


@pytest.mark.parametrize("side", [-1, 1])
def test_crossing_bicyclist_collides_without_the_filter_and_is_kept_2m_away_with_it(side):
    objects_at = crossing_bicyclist(side)
    unfiltered = simulate(objects_at, 10.0, 10.0, safety="none")
    assert unfiltered.min_distance_m == 0.0
    res = simulate(objects_at, 10.0, 10.0)
    assert res.min_distance_m >= 2.0, res
    assert res.n_fallback == 0
    assert -8.0 <= res.accel_min and res.accel_max <= 3.0
    assert res.accel_min > -6.0  # braking well inside the limit, not a last-moment stop
    # it brakes when the bicyclist is near and closing, not as soon as it is seen
    assert res.first_intervention is not None and res.first_intervention[1] < 40.0
    assert res.max_abs_y < 0.5  # it brakes; it does not swerve out of the lane
    assert res.final_speed > 5.0  # and drives on once the bicyclist has crossed


@pytest.mark.xfail(strict=True, reason="known limit of the braking-only HOCBF (see hocbf_filter docstring): a "
                   "bicyclist arriving ~2 s after the ego would have passed gets the ego stopped in its way")
def test_bicyclist_arriving_after_the_ego_has_passed_is_not_turned_into_a_conflict():
    objects_at = crossing_bicyclist(-1, lateness_s=2.0)
    assert simulate(objects_at, 10.0, 12.0, safety="none").min_distance_m > 5.0  # a clear pass unfiltered
    assert simulate(objects_at, 10.0, 12.0).min_distance_m >= 2.0


def test_distant_diverging_bicyclist_causes_no_braking():
    # 60 m ahead, 10 m to the left, riding away from the road
    bike = TrackedObject(3, "bicyclist", 0.0, 60.0, 10.0, math.pi / 2, 0.0, 5.0, 1.8, 0.6)
    res = simulate(lambda t: [bike.predicted(t)], 10.0, 8.0)
    assert res.n_intervened == 0


@pytest.mark.parametrize("v0", [10.0, 15.0])
def test_pedestrian_standing_in_the_lane_ego_stops_at_least_2m_before_it(v0):
    ped = TrackedObject(9, "pedestrian", 0.0, 60.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5)
    objects_at = lambda t: [ped]  # noqa: E731
    assert simulate(objects_at, v0, 8.0, safety="none").min_distance_m == 0.0
    res = simulate(objects_at, v0, 14.0)
    assert res.final_speed < 0.05
    assert res.min_distance_m >= 2.0
    assert res.final_x + EGO_L / 2 < ped.x_m - ped.length_m / 2 - 2.0
    assert res.n_fallback == 0 and res.accel_min >= -8.0


def test_objects_moving_away_or_parallel_in_the_next_lane_cause_no_intervention():
    cases = {
        # vehicle ahead in the ego lane, faster than the ego
        "leader_moving_away": lambda t: [TrackedObject(1, "vehicle", t, 15.0 + 15.0 * t, 0.0, 0.0, 15.0, 0.0,
                                                       4.5, 1.8)],
        # bicyclist riding alongside at the ego's speed, 4.5 m to the left (centre to centre)
        "parallel_bicyclist": lambda t: [TrackedObject(2, "bicyclist", t, 6.0 + 10.0 * t, 4.5, 0.0, 10.0, 0.0,
                                                       1.8, 0.6)],
        # slower bicyclist overtaken with 7 m between centres: the squared-distance HOCBF with
        # a1 = a2 = k passes without braking when Y^2 >= D^2 + 2 u^2 / k^2 (u: closing speed 5 m/s)
        "overtaken_bicyclist": lambda t: [TrackedObject(3, "bicyclist", t, 40.0 + 5.0 * t, -7.0, 0.0, 5.0, 0.0,
                                                        1.8, 0.6)],
        # pedestrian behind the ego walking the other way
        "pedestrian_behind": lambda t: [TrackedObject(4, "pedestrian", t, -8.0 - 1.5 * t, 1.0, math.pi, -1.5, 0.0,
                                                      0.5, 0.5)],
    }
    for name, objects_at in cases.items():
        res = simulate(objects_at, 10.0, 10.0)
        assert res.n_intervened == 0, name
        assert res.min_distance_m >= 2.0, name


def _timing_instance(n_objects, rng):
    """Pedestrians 24-55 m ahead walking about: the QP is active and (mostly) feasible at 10 m/s."""
    return [TrackedObject(i, "pedestrian", 0.0, 24.0 + 3.0 * i + rng.uniform(0, 2), rng.uniform(-3, 3), 0.0,
                          rng.uniform(-1.5, 0), rng.uniform(-1, 1), 0.6, 0.6) for i in range(n_objects)]


def test_print_solve_times(capsys):
    rng = np.random.default_rng(11)
    lines = []
    for n in (1, 5, 10):
        filt = make_controller("safety", "hocbf_qp", None)
        solved_us, fallback_us, total_us = [], [], []
        objs = _timing_instance(n, rng)
        for k in range(600):
            if k % 50 == 0:
                objs = _timing_instance(n, rng)
            ego = EgoState(0.01 * k, 0.02 * (k % 50), 0.0, 0.0, 10.0)
            t0 = time.perf_counter()
            _, dbg = filt.update(ego, MotionCommand(0.5, 0.0), objs)
            total_us.append((time.perf_counter() - t0) * 1e6)
            if dbg["solve_time_us"] > 0:
                (fallback_us if dbg["fallback"] else solved_us).append(dbg["solve_time_us"])
        assert len(solved_us) > 400  # the instances do exercise the QP
        solver = filt.params.solver + (f" ({filt.exact_backend})" if filt.params.solver == "exact" else "")
        line = (f"HOCBF-QP {n:2d} objects ({filt.n_rows} rows): {solver} solve median "
                f"{np.median(solved_us):.0f} us, p99 {np.percentile(solved_us, 99):.0f} us "
                f"({len(solved_us)} solved); whole update median {np.median(total_us):.0f} us, "
                f"p99 {np.percentile(total_us, 99):.0f} us")
        if fallback_us:
            line += f"; {len(fallback_us)} infeasible/failed: median {np.median(fallback_us):.0f} us"
        lines.append(line)
    with capsys.disabled():
        print("\n" + "\n".join(lines))
