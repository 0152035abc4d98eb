"""The low level: the ECU's controllers on the plant model, and the safety filter's skip rule."""
from __future__ import annotations

import numpy as np
import pytest

from ecu.interfaces import Decision, Route
from ecu.learning.lane_change import LANE_CHANGE_SAFETY_PARAMS
from ecu.learning.low_level import Actors, LowLevel

ROUTE = Route(np.array([[-100.0, 0.0], [2000.0, 0.0]]), 20.0)


def _cars(xs, ys, vs) -> Actors:
    n = len(xs)
    return Actors(xs, ys, np.zeros(n), vs, np.zeros(n), np.full(n, 4.5), np.full(n, 1.8), ("vehicle",) * n)


def _drive(low: LowLevel, actors: Actors, lanes: list[tuple[int, float]], seconds: float):
    """Run ``seconds`` of frames; ``lanes``: (from frame, lane offset) switches. Returns the trace."""
    trace = []
    offset = 0.0
    for k in range(int(round(seconds * 100))):
        for start, off in lanes:
            if k == start:
                offset = off
        r = low.tick(ROUTE, Decision(20.0, offset), actors)
        actors.move(0.01)
        trace.append((low.vehicle.x[0].copy(), r.accel_mps2, r.steer_rad, r.intervened, r.filter_called))
    return trace


@pytest.mark.parametrize("safety_params", [None, LANE_CHANGE_SAFETY_PARAMS])
def test_skipping_the_filter_where_it_passes_through_changes_nothing(safety_params):
    """Overtaking with rear-end braking and lane changes next to cars: the run with the skip rule
    is the run with the filter called on every frame, frame for frame."""
    def scenario():
        return _cars([60.0, 140.0, 150.0], [0.0, 4.0, 0.0], [12.0, 13.0, 12.5])
    switches = [(0, 0.0), (300, 4.0), (700, 0.0), (1100, 4.0)]
    fast = LowLevel(safety=True, safety_params=safety_params)
    slow = LowLevel(safety=True, safety_params=safety_params, skip_pass_through=False)
    for low in (fast, slow):
        low.reset(0.0, 0.0, 0.0, 20.0)
    a = _drive(fast, scenario(), switches, 16.0)
    b = _drive(slow, scenario(), switches, 16.0)
    skipped = sum(not f[4] for f in a)
    assert skipped > 300                          # the rule does skip
    assert sum(f[3] for f in a) > 50              # and the filter did intervene
    for (xa, aa, sa, ia, _), (xb, ab, sb, ib, _) in zip(a, b):
        assert aa == ab and sa == sb and ia == ib
        np.testing.assert_array_equal(xa, xb)


def test_without_the_safety_layer_no_filter_runs():
    low = LowLevel(safety=False, safety_params={"margin_m": 9.0})  # params ignored when off
    low.reset(0.0, 0.0, 0.0, 20.0)
    trace = _drive(low, _cars([30.0], [0.0], [12.0]), [(0, 0.0)], 1.0)
    assert not any(f[4] for f in trace)


def test_ego_state_is_built_as_the_ecu_builds_it():
    low = LowLevel(safety=False)
    low.reset(1.0, 2.0, 0.3, 10.0)
    ego = low.ego()
    assert (ego.x_m, ego.y_m, ego.yaw_rad, ego.speed_mps) == pytest.approx((1.0, 2.0, 0.3, 10.0))
    vx, vy = low.velocity_xy()
    assert (vx, vy) == pytest.approx((10.0 * np.cos(0.3), 10.0 * np.sin(0.3)))


def test_collision_uses_the_footprints():
    low = LowLevel(safety=False)
    low.reset(0.0, 0.0, 0.0, 0.0)
    # ego 4.8 m long: its front is at 2.4 m; a car whose rear is at 2.45 m does not touch it
    assert low.collision(_cars([2.45 + 2.25], [0.0], [0.0])) == -1
    assert low.collision(_cars([2.35 + 2.25], [0.0], [0.0])) == 0
    assert low.collision(_cars([0.0], [1.9], [0.0])) == -1   # side by side, 0.05 m apart
