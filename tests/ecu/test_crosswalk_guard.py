"""ecu.crosswalk_guard: an occupied crosswalk ahead becomes a standing obstacle for the safety
filter, and the filter then stops the ego short of it (the training task's low level, which runs
the ECU's own controllers on the plant's model)."""
from __future__ import annotations

import math

import pytest

from ecu.crosswalk_guard import GUARD_KIND, CrosswalkGuard
from ecu.interfaces import EgoState, TrackedObject
from runtime.scenario import load_scenario

NORTH = math.pi / 2


def _guard():
    return CrosswalkGuard.from_map(load_scenario("crosswalk").map.crosswalks)  # strip y 58.5..61.5, x -5..5


def _ped(x, y):
    return TrackedObject(7, "pedestrian", 0.0, x, y, 0.0, 1.4, 0.0, 0.5, 0.5)


def test_only_an_occupied_crosswalk_ahead_is_an_obstacle():
    g = _guard()
    ego = EgoState(0.0, 1.75, 30.0, NORTH, 10.0)
    (o,) = g.objects(ego, [(1.0, 59.4)])
    assert (o.kind, o.object_id, o.vx_mps, o.vy_mps) == (GUARD_KIND, -1, 0.0, 0.0)
    assert (o.x_m, o.y_m, o.length_m, o.width_m) == pytest.approx((0.0, 60.0, 10.0, 3.0))
    assert g.objects(ego, [(8.0, 59.4)]) == []                      # the pedestrian beside it, on the kerb
    on_it = EgoState(0.0, 1.75, 57.0, NORTH, 2.0)                    # the front (59.4 m) already on the strip
    assert g.objects(on_it, [(1.0, 59.4)]) == []
    assert g.objects(EgoState(0.0, 1.75, 55.9, NORTH, 2.0), [(1.0, 59.4)])  # the front 0.2 m short of it
    objs = g.augment(ego, [_ped(1.0, 59.4), TrackedObject(3, "vehicle", 0.0, 1.0, 60.0, 0.0, 0.0, 0.0, 4.5, 1.8)])
    assert [o.kind for o in objs] == ["pedestrian", "vehicle", GUARD_KIND]
    assert g.active_frames == 3


@pytest.mark.parametrize("guard", [True, False])
def test_with_the_guard_the_filter_stops_the_ego_short_of_the_occupied_crosswalk(guard):
    """Ego at 15 m/s, the decision "go" all the way, a pedestrian walking to and fro on the far
    half of the crosswalk (out of the ego lane): the filter alone lets the ego onto the crosswalk;
    with the guard it stands short of it."""
    from ecu.learning.crosswalk import GO, CrosswalkBrakeEnv
    env = CrosswalkBrakeEnv(crosswalk_guard=guard)
    env.reset(seed=0)
    env.set_situation(True, [((-5.0, 59.4), (-1.0, 59.4), 1.2, 0.0), ((-5.0, 60.6), (-1.0, 60.6), 1.0, 1.0)])
    for _ in range(100):
        _, _, term, trunc, info = env.step(GO)
        if term or trunc:
            break
    if guard:
        assert info["stopped_before_crosswalk"] and not info["entered_while_occupied"] and not info["collision"]
        assert 0.0 < info["distance_to_crosswalk_m"] < 8.0
    else:
        assert info["entered_while_occupied"]
