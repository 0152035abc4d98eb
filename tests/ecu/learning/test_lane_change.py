"""Lane-change task: rewards on hand-made situations, and the CBF layer beneath the decisions."""
from __future__ import annotations

import numpy as np
import pytest

from ecu.learning.lane_change import IDLE, LEFT, RIGHT, LaneChangeEnv
from ecu.learning.low_level import Actors


def _cars(xs, lanes, vs, width_m=4.0) -> Actors:
    n = len(xs)
    return Actors(xs, [lane * width_m for lane in lanes], np.zeros(n), vs, np.zeros(n), np.full(n, 4.5),
                  np.full(n, 1.8), ("vehicle",) * n)


def _env(**kw) -> LaneChangeEnv:
    env = LaneChangeEnv(**kw)
    env.reset(seed=0)
    return env


def _run(env: LaneChangeEnv, actions, seconds: float):
    total, info = 0.0, None
    for k in range(int(round(seconds * 5))):
        a = actions[k] if k < len(actions) else IDLE
        _, r, term, trunc, info = env.step(a)
        total += r
        if term or trunc:
            return total, info, term, trunc
    return total, info, False, False


def test_progress_reward_is_c_times_dx():
    env = _env()
    env.set_situation(1, Actors.empty())
    x0 = env.low.ego().x_m
    _, r, _, _, info = env.step(IDLE)
    assert r == pytest.approx(0.05 * (env.low.ego().x_m - x0), abs=1e-12)
    assert r == pytest.approx(0.05 * 4.0, abs=0.01)  # 4 m per step at 20 m/s


def test_a_lane_change_costs_half_a_point_and_an_impossible_one_is_idle():
    rewards = {}
    for action in (IDLE, LEFT, RIGHT):
        env = _env(n_lanes=3)
        env.set_situation(2, Actors.empty())  # the leftmost lane
        _, rewards[action], _, _, info = env.step(action)
        rewards[action, "info"] = info
    assert rewards[LEFT] == rewards[IDLE]                          # beyond the road: ignored
    assert rewards[LEFT, "info"]["lane_changes"] == 0
    assert rewards[RIGHT] - rewards[IDLE] == pytest.approx(-0.5, abs=0.01)
    assert rewards[RIGHT, "info"]["target_lane"] == 1 and rewards[RIGHT, "info"]["lane_changes"] == 1


def test_the_lane_change_reaches_the_next_lane():
    env = _env(n_lanes=2)
    env.set_situation(0, Actors.empty())
    _run(env, [LEFT], 4.0)
    assert env.low.ego().y_m == pytest.approx(4.0, abs=0.15)


def test_goal_gives_fifty_and_ends_the_episode():
    env = _env(goal_distance_m=600.0)
    env.set_situation(0, Actors.empty(), ego_x_m=597.0)
    x0 = env.low.ego().x_m
    _, r, term, trunc, info = env.step(IDLE)
    assert term and not trunc and info["success"] and info["goal_reached"] and not info["collision"]
    assert r == pytest.approx(50.0 + 0.05 * (env.low.ego().x_m - x0), abs=1e-9)


def test_collision_gives_minus_hundred_and_ends_the_episode():
    env = _env(safety=False)
    env.set_situation(0, _cars([30.0], [0], [5.0]))
    total, info, term, trunc = _run(env, [], 10.0)
    assert term and info["collision"] and not info["success"] and info["min_distance_m"] == 0.0
    assert total < -95.0  # -100 plus the progress of the few steps before


def test_time_limit_truncates():
    env = _env(time_limit_s=1.0)
    env.set_situation(0, Actors.empty())
    _, info, term, trunc = _run(env, [], 2.0)
    assert trunc and not term and info["time_limit"] and not info["success"]


@pytest.mark.parametrize("situation,actions", [
    ("rear_end", []),                   # idle behind a slower car in the ego's lane
    ("cut_into_car_alongside", [LEFT]),  # a lane change into a car that is beside the ego
])
def test_the_cbf_layer_prevents_the_collision_that_happens_without_it(situation, actions):
    cars = {"rear_end": _cars([40.0], [0], [12.0]), "cut_into_car_alongside": _cars([2.0], [1], [19.0])}
    outcome = {}
    for safety in (False, True):
        env = _env(n_lanes=2, safety=safety, gap_check=False)  # the CBF layer alone (the gap check would refuse)
        env.set_situation(0, cars[situation].copy())
        _, info, term, _ = _run(env, actions, 12.0)
        outcome[safety] = info
    assert outcome[False]["collision"]
    assert not outcome[True]["collision"] and outcome[True]["cbf_interventions"] > 0
    assert outcome[True]["min_distance_m"] > 0.3


def test_overtaking_past_the_adjacent_lane_is_not_braked_much():
    """With the task's filter settings a car in the next lane does not stop the overtaking."""
    env = _env(n_lanes=2)
    env.set_situation(1, _cars([40.0], [0], [14.0]))
    _, info, _, _ = _run(env, [], 8.0)
    assert info["speed_mps"] > 18.0 and not info["collision"]


def test_random_episodes_have_obstacles_in_every_group_but_a_free_lane():
    env = LaneChangeEnv(n_lanes=3)
    for seed in range(20):
        env.reset(seed=seed)
        a = env.actors
        assert len(a) >= 1
        assert np.all(a.vx_mps < env.config.ego_speed_mps)
        for x in a.x_m:  # cars side by side never fill all three lanes
            beside = np.abs(a.x_m - x) <= 2 * env.config.group_x_jitter_m
            assert len(set(a.y_m[beside])) <= 2


def test_bad_settings():
    with pytest.raises(ValueError):
        LaneChangeEnv(n_lanes=1)
    with pytest.raises(ValueError):
        LaneChangeEnv(obstacle_speed_max_mps=25.0)
    with pytest.raises(ValueError, match="invalid action"):
        _env().step(3)


def test_a_second_change_during_a_change_is_relative_to_the_lane_the_ego_is_in():
    """Left twice at once from lane 0 of three: the second "left" comes while the ego is still
    nearer lane 0, so it targets lane 1 again (no double change, no second penalty); once the ego
    is in lane 1 a "left" goes on to lane 2 (as highway-env's lane index)."""
    env = _env(n_lanes=3)
    env.set_situation(0, Actors.empty())
    _, r1, _, _, info = env.step(LEFT)
    assert info["target_lane"] == 1 and info["lane_changes"] == 1
    _, r2, _, _, info = env.step(LEFT)
    assert info["target_lane"] == 1 and info["lane_changes"] == 1   # the ego is still nearer lane 0
    assert r2 == pytest.approx(0.05 * 4.0, abs=0.02)                 # no lane-change penalty
    for _ in range(15):
        _, _, _, _, info = env.step(IDLE)
    assert env.low.ego().y_m == pytest.approx(4.0, abs=0.15)
    _, _, _, _, info = env.step(LEFT)
    assert info["target_lane"] == 2 and info["lane_changes"] == 2
    from ecu.controllers.ddqn_decision import next_target_lane
    assert [next_target_lane(1, y, a, 3, 4.0) for y, a in ((5.0, LEFT), (5.0, RIGHT), (9.0, LEFT), (-1.0, RIGHT),
                                                            (3.0, IDLE))] == [2, 0, 1, 1, 1]


def test_a_change_into_a_lane_without_a_free_gap_is_not_made():
    """A slower car in the next lane 3 m behind the ego: "left" is not carried out (no change,
    no penalty); 30 m behind it is; with gap_check=False it always is."""
    def car(dx):
        return Actors([dx], [4.0], [0.0], [12.0], [0.0], [4.5], [1.8], ("vehicle",))

    for dx, gap_check, changed in ((-3.0, True, False), (-30.0, True, True), (-3.0, False, True),
                                   (10.0, True, False), (25.0, True, True)):
        env = _env(n_lanes=2, gap_check=gap_check)
        env.set_situation(0, car(dx))
        _, r, _, _, info = env.step(LEFT)
        assert (info["target_lane"] == 1) == changed, (dx, gap_check)
        assert (info["lane_changes"] == 1) == changed
    from ecu.controllers.ddqn_decision import gap_is_free
    # 4.65 m of half lengths + 2 m + 1 s x 8 m/s closing speed = 14.65 m for a slower car ahead
    assert not gap_is_free(0.0, 20.0, 4.0, 4.0, [14.6], [4.0], [12.0])
    assert gap_is_free(0.0, 20.0, 4.0, 4.0, [14.7], [4.0], [12.0])
    assert gap_is_free(0.0, 20.0, 4.0, 4.0, [0.0], [8.0], [12.0])   # two lanes over: not in the way
