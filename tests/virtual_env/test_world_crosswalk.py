"""The world watches the map's crosswalks: occupied time, the ego stopping short of an occupied
crosswalk, and the ego on it while a pedestrian is on it (event and summary)."""
from __future__ import annotations

import math

from runtime.scenario import load_scenario
from virtual_env.world import EgoPose, World

NORTH = math.pi / 2


def _run(world: World, ys_speeds, t0_s: float = 0.0):
    events = []
    for k, (y, v) in enumerate(ys_speeds):
        world.set_ego(EgoPose(1.75, y, NORTH, v))
        events += world.step(k + 1, t0_s + 0.01 * (k + 1)).events
    return events


def test_stopping_short_of_the_occupied_crosswalk_is_seen_and_is_not_entering():
    world = World(load_scenario("crosswalk"))
    events = _run(world, [(50.0, 0.0)] * 300)  # the front at 52.4 m, the near edge at 58.5 m
    (cw,) = world.summary()["crosswalks"]
    assert cw["stopped_before"] and not cw["entered_while_occupied"] and cw["occupied_s"] > 2.5
    assert not [e for e in events if e[0] == "entered_occupied_crosswalk"]


def test_the_ego_on_the_occupied_crosswalk_is_an_event_and_in_the_summary():
    world = World(load_scenario("crosswalk"))
    ys = [(40.0 + 0.1 * k, 10.0) for k in range(300)]  # driving through at 10 m/s, no stop
    events = _run(world, ys)
    (cw,) = world.summary()["crosswalks"]
    assert cw["entered_while_occupied"] and not cw["stopped_before"]
    entered = [e for e in events if e[0] == "entered_occupied_crosswalk"]
    assert len(entered) == 1 and entered[0][1]["crosswalk"] == 0
    # the front (centre + 2.4 m) reaches the near edge (58.5 m) at centre y = 56.1 m, k = 161
    assert entered[0][1]["t_s"] == cw["entered_occupied_t_s"] and 1.55 <= cw["entered_occupied_t_s"] <= 1.65


def test_a_clear_crosswalk_is_never_occupied():
    world = World(load_scenario("crosswalk_agent_clear"))
    _run(world, [(40.0 + 0.15 * k, 15.0) for k in range(300)])
    (cw,) = world.summary()["crosswalks"]
    assert cw["occupied_s"] == 0.0 and not cw["entered_while_occupied"] and not cw["stopped_before"]
