"""Pure pursuit route following: closed loop on a kinematic single-track model, geometry, search."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ecu.controllers.route_following import PurePursuitController, PurePursuitParams
from ecu.controllers.speed_control import SpeedPIController
from ecu.interfaces import EgoState, Route

DT = 0.01
WHEELBASE, LR = 4.0, 2.0


def _arc(centre, radius, a0, a1, step_m=0.5):
    n = max(2, int(abs(a1 - a0) * radius / step_m))
    a = np.linspace(a0, a1, n)
    return np.column_stack((centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)))


def curved_route():
    """Straight 30 m, left 90 deg arc R = 30 m, straight 20 m, right 90 deg arc R = 40 m, straight 40 m."""
    pts = [np.column_stack((np.linspace(0, 30, 61), np.zeros(61)))]
    pts.append(_arc((30, 30), 30, -math.pi / 2, 0.0))  # ends at (60, 30) heading +y
    pts.append(np.column_stack((np.full(41, 60.0), np.linspace(30, 50, 41))))
    pts.append(_arc((100, 50), 40, math.pi, math.pi / 2))  # ends at (100, 90) heading +x
    pts.append(np.column_stack((np.linspace(100, 140, 81), np.full(81, 90.0))))
    return np.vstack(pts)


def distance_to_polyline(p, wp):
    a, b = wp[:-1], wp[1:]
    keep = np.any(b != a, axis=1)
    a, b = a[keep], b[keep]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


def drive(route, x0, y0, psi0, v0, t_end, ctrl=None):
    """Kinematic single-track at the CG (steering rate limit 1 rad/s, steering lag 0.05 s) with the
    pure pursuit and speed PI controllers in the loop. Returns the trace as arrays."""
    ctrl = ctrl or PurePursuitController(None)
    lon = SpeedPIController(None)
    x, y, psi, v, delta, delta_cmd_f = x0, y0, psi0, v0, 0.0, 0.0
    trace = {k: [] for k in ("t", "x", "y", "v", "cte", "heading_error", "lookahead", "steer", "past_end")}
    for k in range(int(round(t_end / DT))):
        ego = EgoState(k * DT, x, y, psi, v, v * math.tan(delta) / WHEELBASE, 0.0, delta)
        steer, dbg = ctrl.update(ego, route)
        accel, _ = lon.update(ego, route.speed_mps, DT)
        for key, val in (("t", k * DT), ("x", x), ("y", y), ("v", v), ("cte", dbg["cross_track_error_m"]),
                         ("heading_error", dbg["heading_error_rad"]), ("lookahead", dbg["lookahead_m"]),
                         ("steer", steer), ("past_end", dbg["past_end"])):
            trace[key].append(val)
        delta_cmd_f += (steer - delta_cmd_f) * DT / 0.05
        delta += float(np.clip(delta_cmd_f - delta, -DT, DT))
        beta = math.atan(LR / WHEELBASE * math.tan(delta))
        x += v * math.cos(psi + beta) * DT
        y += v * math.sin(psi + beta) * DT
        psi += v * math.cos(beta) * math.tan(delta) / WHEELBASE * DT
        v = max(0.0, v + accel * DT)
    return {k: np.array(val) for k, val in trace.items()}


@pytest.mark.parametrize("speed", [5.0, 10.0])
def test_follows_a_curved_route_with_small_cross_track_error(speed):
    wp = curved_route()
    route = Route(wp, speed)
    tr = drive(route, 0.0, 0.0, 0.0, speed, t_end=(wp.shape[0] * 0.5 + 30.0) / speed)
    # the controller's own error agrees with an independent distance to the polyline
    pos = np.column_stack((tr["x"], tr["y"]))
    indep = np.array([distance_to_polyline(p, wp) for p in pos[::25]])
    on_route = tr["past_end"][::25] == 0.0
    assert np.allclose(np.abs(tr["cte"][::25])[on_route], indep[on_route], atol=1e-6)
    # curvature steps (no clothoids) at up to 3.3 m/s^2 lateral acceleration
    assert np.max(np.abs(tr["cte"])) < 0.35
    assert np.sqrt(np.mean(tr["cte"] ** 2)) < 0.12
    assert np.max(np.abs(tr["heading_error"])) < 0.1
    assert np.max(np.abs(tr["steer"])) <= 0.7
    # past the end the route's last segment is extended: straight on along y = 90
    assert tr["past_end"][-1] == 1.0
    assert tr["x"][-1] > 140.0 + 0.8 * 25.0 and abs(tr["y"][-1] - 90.0) < 0.05
    assert np.allclose(tr["lookahead"][-100:], np.clip(0.7 * tr["v"][-100:], 4.0, 30.0))


def test_converges_from_a_lateral_offset_and_signs_are_left_positive():
    route = Route(np.array([[0.0, 0.0], [200.0, 0.0]]), 8.0)
    tr = drive(route, 0.0, 1.5, 0.0, 8.0, t_end=12.0)  # starts 1.5 m left of the route
    assert tr["cte"][0] == pytest.approx(1.5)
    assert tr["steer"][0] < 0.0  # steers right, back to the route
    assert abs(tr["cte"][-1]) < 0.02
    assert np.min(tr["cte"]) > -0.3  # no large overshoot to the other side
    ctrl = PurePursuitController(None)
    _, dbg = ctrl.update(EgoState(0.0, 10.0, -2.0, 0.2, 5.0), route)
    assert dbg["cross_track_error_m"] == pytest.approx(-2.0)
    assert dbg["heading_error_rad"] == pytest.approx(0.2)


def test_steady_state_on_a_circle_matches_the_kinematic_offset():
    # on a circle of radius R pure pursuit puts the rear axle on the route: the CG runs lr^2/(2R) outside
    R = 25.0
    a = np.linspace(-math.pi / 2, 1.5 * math.pi, 800)
    route = Route(np.column_stack((R * np.cos(a), R * np.sin(a) + R)), 6.0)
    tr = drive(route, 0.0, 0.0, 0.0, 6.0, t_end=20.0)
    r_cg = np.hypot(tr["x"][-300:], tr["y"][-300:] - R)
    assert np.mean(r_cg) - R == pytest.approx(math.hypot(R, LR) - R, abs=0.02)


def test_windowed_search_keeps_to_the_current_leg_and_reset_searches_everything():
    # a hairpin: out along y = 0, back along y = 3 m
    out = np.column_stack((np.linspace(0, 100, 201), np.zeros(201)))
    back = np.column_stack((np.linspace(100, 0, 201), np.full(201, 3.0)))
    route = Route(np.vstack((out, back)), 5.0)
    ctrl = PurePursuitController(PurePursuitParams(search_window_m=25.0))
    _, dbg = ctrl.update(EgoState(0.0, 20.0, 0.0, 0.0, 5.0), route)
    assert dbg["path_s_m"] == pytest.approx(20.0)
    # drifted 1.8 m towards the return leg: the return leg is nearer, but it is not in the window
    _, dbg = ctrl.update(EgoState(0.01, 20.1, 1.8, 0.0, 5.0), route)
    assert dbg["path_s_m"] == pytest.approx(20.1)
    assert dbg["cross_track_error_m"] == pytest.approx(1.8)
    ctrl.reset()  # a full search finds the nearest point of the whole route
    _, dbg = ctrl.update(EgoState(0.02, 20.1, 1.8, 0.0, 5.0), route)
    assert dbg["path_s_m"] > 150.0
    # a new Route object also triggers a full search
    route2 = Route(route.waypoints_m[::-1].copy(), 5.0)
    _, dbg = ctrl.update(EgoState(0.03, 20.1, 0.2, 0.0, 5.0), route2)
    assert dbg["path_s_m"] > 150.0


def test_search_cost_does_not_grow_with_route_length(monkeypatch):
    """After the first call, each call projects onto the segments of one search window, however long
    the route: counted (the segments handed to the projection), not timed; the time is printed."""
    import time

    from ecu.controllers import route_following

    searched: list[int] = []
    project = route_following._Polyline.project

    def counting(self, x, y, i0, i1):
        searched.append(i1 - i0)
        return project(self, x, y, i0, i1)

    monkeypatch.setattr(route_following._Polyline, "project", counting)

    def segments_per_call(n_points):
        wp = np.column_stack((np.linspace(0, 0.5 * (n_points - 1), n_points), np.zeros(n_points)))
        route = Route(wp, 10.0)
        ctrl = PurePursuitController(None)
        searched.clear()
        ctrl.update(EgoState(0.0, 0.0, 0.0, 0.0, 10.0), route)  # full search once
        assert searched == [n_points - 1]
        searched.clear()
        t0 = time.perf_counter()
        for k in range(300):
            ctrl.update(EgoState(k * DT, 0.1 * k, 0.1, 0.0, 10.0), route)
        per_call_us = (time.perf_counter() - t0) / 300 * 1e6
        assert len(searched) == 300
        return max(searched), per_call_us

    (small, small_us), (large, large_us) = segments_per_call(1_000), segments_per_call(400_000)
    print(f"\n[route] per call: {small_us:.0f} us on 1,000 points, {large_us:.0f} us on 400,000 (printed, not asserted)")
    window = PurePursuitParams().search_window_m / 0.5   # segments of 0.5 m in the search window
    assert small == large <= window + 2, (small, large)


def test_route_before_the_start_extends_the_first_segment_and_duplicates_are_ignored():
    route = Route(np.array([[0.0, 0.0], [0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [20.0, 0.0]]), 5.0)
    ctrl = PurePursuitController(None)
    steer, dbg = ctrl.update(EgoState(0.0, -8.0, 0.5, 0.0, 5.0), route)
    assert dbg["path_s_m"] == pytest.approx(-8.0)
    assert dbg["cross_track_error_m"] == pytest.approx(0.5)
    assert steer < 0.0
    with pytest.raises(ValueError, match="distinct"):
        ctrl.update(EgoState(0.0, 0.0, 0.0, 0.0, 5.0), Route(np.zeros((3, 2)), 5.0))


def test_invalid_ego_state_gives_zero_steer_and_keeps_the_index():
    route = Route(np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]]), 5.0)
    ctrl = PurePursuitController(None)
    ctrl.update(EgoState(0.0, 60.0, 0.0, 0.0, 5.0), route)
    steer, dbg = ctrl.update(EgoState(0.01, float("nan"), 0.0, 0.0, 5.0), route)
    assert steer == 0.0 and dbg["valid"] == 0.0 and dbg["path_s_m"] == pytest.approx(60.0)


def test_params_are_checked():
    with pytest.raises(ValueError, match="lookahead_max_m"):
        PurePursuitParams(lookahead_min_m=10.0, lookahead_max_m=5.0)
    with pytest.raises(ValueError, match="unknown"):
        PurePursuitController({"look_ahead": 3.0})
