"""The DDQN decision slots: "ddqn_crosswalk" builds the crosswalk task's observation from the
rig's inputs (the ego state and the object list) and carries out the policy's go / stop;
"ddqn_lane_change" changes lanes only into a free gap, as the training task does."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ecu.controllers import make_controller
from ecu.controllers.ddqn_decision import STOP
from ecu.interfaces import EgoState, Route, TrackedObject
from runtime.scenario import load_scenario


def _slot_params(sc):
    cw = sc.map.crosswalks[0]
    return {"crosswalk_start_m": list(cw.start_m), "crosswalk_end_m": list(cw.end_m), "crosswalk_width_m": cw.width_m}


def test_the_slot_and_the_training_task_see_the_same_observation():
    import gymnasium as gym
    import ecu.learning  # noqa: F401 - registers the tasks
    env = gym.make("vve-rig/CrosswalkBrake-v0").unwrapped
    sc = load_scenario("crosswalk")
    dec = make_controller("decision", "ddqn_crosswalk", _slot_params(sc))
    route = Route(np.asarray(sc.ego.route_m, dtype=float), sc.ego.speed_mps)
    for seed in range(6):
        obs_env, _ = env.reset(seed=seed)
        for _ in range(seed * 3):  # some decisions in, at some speed
            obs_env, *_ = env.step(STOP if seed % 2 else 0)
        y = env.low.vehicle.y[0]
        ego = env.low.ego()
        a = env.actors
        objs = [TrackedObject(int(i + 1), "pedestrian", ego.t_s, float(a.x_m[i]), float(a.y_m[i]), float(a.yaw_rad[i]),
                              float(a.vx_mps[i]), float(a.vy_mps[i]), float(a.length_m[i]), float(a.width_m[i]))
                for i in range(len(a))]
        obs = dec.observation(EgoState(ego.t_s, float(y[0]), float(y[1]), float(y[2]), ego.speed_mps), objs, route)
        # the slot takes the velocity along the heading (no side-slip, as the ECU's CAN state has it)
        assert obs == pytest.approx(obs_env, abs=2e-3)


def test_the_slot_stops_before_an_occupied_crosswalk_and_goes_when_it_is_clear():
    sc = load_scenario("crosswalk")
    dec = make_controller("decision", "ddqn_crosswalk", _slot_params(sc))
    route = Route(np.asarray(sc.ego.route_m, dtype=float), sc.ego.speed_mps)
    ego = EgoState(0.0, 1.75, 20.0, math.pi / 2, 15.0)  # 36 m before the crosswalk at 15 m/s
    on_it = [TrackedObject(1, "pedestrian", 0.0, 1.0, 59.4, 0.0, 1.4, 0.0, 0.5, 0.5)]
    far_off = [TrackedObject(1, "pedestrian", 0.0, 25.0, 59.4, 0.0, 1.4, 0.0, 0.5, 0.5)]
    d, dbg = dec.update(ego, on_it, route)
    assert d.stop and dbg["stop"] == 1.0 and dbg["distance_to_crosswalk_m"] == pytest.approx(58.5 - 22.4)
    d, _ = dec.update(ego, far_off, route)
    assert not d.stop and d.target_speed_mps == 15.0


def test_the_slot_needs_the_crosswalk():
    with pytest.raises(ValueError, match="crosswalk_start_m is required"):
        make_controller("decision", "ddqn_crosswalk", None)
    with pytest.raises(ValueError, match=r"crosswalk_end_m must be \[x, y\]"):
        make_controller("decision", "ddqn_crosswalk", {"crosswalk_start_m": [0, 0], "crosswalk_end_m": [1]})


class _AlwaysLeft:
    obs_dim, n_actions = 25, 3

    def act(self, obs):
        return 1  # LEFT


def test_the_lane_change_slot_changes_only_into_a_free_gap():
    """The slot's gap check (the training task's): a car 3 m behind in the next lane refuses the
    agent's "left"; 40 m behind it does not."""
    dec = make_controller("decision", "ddqn_lane_change", {"n_lanes": 2, "policy": "lane2"})
    dec.policy = _AlwaysLeft()
    route = Route(np.array([[0.0, 0.0], [2000.0, 0.0]]), 20.0)
    ego = EgoState(0.0, 100.0, 0.0, 0.0, 20.0)
    for dx, lane in ((-3.0, 0.0), (-40.0, 1.0)):
        dec.reset()
        car = TrackedObject(1, "vehicle", 0.0, 100.0 + dx, 4.0, 0.0, 12.0, 0.0, 4.5, 1.8)
        d, dbg = dec.update(ego, [car], route)
        assert dbg["target_lane"] == lane and d.lane_offset_m == 4.0 * lane
    no_check = make_controller("decision", "ddqn_lane_change", {"n_lanes": 2, "policy": "lane2", "gap_check": False})
    no_check.policy = _AlwaysLeft()
    d, dbg = no_check.update(ego, [TrackedObject(1, "vehicle", 0.0, 97.0, 4.0, 0.0, 12.0, 0.0, 4.5, 1.8)], route)
    assert dbg["target_lane"] == 1.0
