"""Crosswalk emergency brake: the info flags and rewards on hand-made episodes."""
from __future__ import annotations

import numpy as np
import pytest

from ecu.learning.crosswalk import GO, STOP, CrosswalkBrakeEnv

# the scenario file's walks: kerb to kerb over the crosswalk at y = 59.4 m and 60.6 m
BUSY = [((-5.0, 59.4), (5.0, 59.4), 1.4, 0.0), ((5.0, 60.6), (-5.0, 60.6), 1.2, 0.0)]
CLEAR = [((20.0, 59.4), (30.0, 59.4), 1.4, 0.0), ((30.0, 60.6), (20.0, 60.6), 1.2, 0.0)]


def _episode(busy: bool, policy, safety: bool = False, **kw):
    env = CrosswalkBrakeEnv(safety=safety, **kw)
    env.reset(seed=0)
    obs = env.set_situation(busy, BUSY if busy else CLEAR)
    total, infos = 0.0, []
    while True:
        obs, r, term, trunc, info = env.step(policy(obs, len(infos)))
        total += r
        infos.append(info)
        if term or trunc:
            return total, infos, term, trunc


def always(action):
    return lambda obs, k: action


def test_the_scenario_geometry():
    env = CrosswalkBrakeEnv()
    env.reset(seed=0)
    env.set_situation(True, BUSY)
    assert (env.s_near, env.s_far) == pytest.approx((150.0 + 58.5, 150.0 + 61.5))
    assert env._s_front() == pytest.approx(150.0 - 20.0 + 2.4)
    assert all(env.on_crosswalk())
    env.set_situation(False, CLEAR)
    assert not any(env.on_crosswalk())


def test_busy_and_braking_stops_before_the_crosswalk():
    total, infos, term, trunc = _episode(True, always(STOP))
    last = infos[-1]
    assert trunc and not term
    assert last["success"] and last["crosswalk_occupied"] and last["stopped_before_crosswalk"]
    assert last["pedestrians_on_crosswalk"] and not last["entered_while_occupied"] and not last["collision"]
    assert last["distance_to_crosswalk_m"] > 0.0 and last["speed_mps"] == pytest.approx(0.0, abs=0.1)
    # each metre driven towards the occupied crosswalk cost 0.5 (about 50 m of braking); the stop
    # earns 50, once, though the ego stands for several more seconds
    assert total == pytest.approx(50.0 - 0.5 * 50.0, abs=3.0)


def test_busy_and_driving_on_enters_the_occupied_crosswalk():
    total, infos, term, trunc = _episode(True, always(GO))
    last = infos[-1]
    assert term and not last["success"] and last["crosswalk_occupied"]
    assert last["entered_while_occupied"] or last["collision"]
    assert not last["stopped_before_crosswalk"]
    assert total <= -100.0


def test_busy_braking_too_late_fails():
    # go until 30 m before the crosswalk, then brake: 50 m of braking do not fit
    total, infos, term, _ = _episode(True, lambda obs, k: GO if obs[0, 1] * 100.0 > 30.0 else STOP)
    assert term and infos[-1]["entered_while_occupied"] and not infos[-1]["success"]


def test_clear_and_driving_on_passes_at_no_cost():
    total, infos, term, trunc = _episode(False, always(GO))
    last = infos[-1]
    assert term and last["success"] and last["passed_crosswalk"]
    assert not last["crosswalk_occupied"] and not last["pedestrians_on_crosswalk"]
    assert not last["stopped_before_crosswalk"] and not last["entered_while_occupied"]
    assert total == pytest.approx(50.0, abs=0.05)  # 0 per step at the comfortable speed, +50 at the end
    assert last["cbf_interventions"] == 0


def test_clear_and_braking_is_not_a_success():
    total, infos, term, trunc = _episode(False, always(STOP))
    assert trunc and not infos[-1]["success"] and infos[-1]["stopped_before_crosswalk"]
    assert total < -8.0  # 0.15 per step for most of the 100 steps


def test_the_cbf_layer_keeps_the_pedestrians_unhurt_when_the_policy_drives_on():
    _, infos, _, _ = _episode(True, always(GO), safety=False)
    assert infos[-1]["entered_while_occupied"] and infos[-1]["cbf_interventions"] == 0
    _, infos, _, _ = _episode(True, always(GO), safety=True)
    assert not infos[-1]["collision"] and infos[-1]["min_distance_m"] > 1.0
    assert infos[-1]["cbf_interventions"] > 0


def test_random_episodes_are_busy_or_clear_with_the_requested_share():
    env = CrosswalkBrakeEnv()
    busy = [env.reset(seed=s)[1]["busy"] for s in range(200)]
    assert 0.4 < np.mean(busy) < 0.6
    for s in range(10):
        _, info = env.reset(seed=s)
        assert info["pedestrians_on_crosswalk"] == info["busy"]
    assert all(CrosswalkBrakeEnv(busy_probability=1.0).reset(seed=s)[1]["busy"] for s in range(5))


def test_with_the_braking_profile_a_stop_follows_it_to_the_stop_point():
    """stop_profile = "constant_decel": the ECU slot's profile (ecu.braking_profile), anchored at the
    first stop: the speed stays on v = min(v0, sqrt(2 a d)) (a = 1.5 m/s^2, or what the distance left
    needs) and the ego stands with its front 6 m before the near edge, where the step stop stands
    wherever the speed PI's step response ends."""
    from ecu.braking_profile import constant_decel_speed_mps
    env = CrosswalkBrakeEnv(safety=False, stop_profile="constant_decel")
    env.reset(seed=0)
    env.set_situation(True, BUSY)
    d0 = env.s_near - 6.0 - env._s_front()
    a = max(1.5, 15.0 ** 2 / (2.0 * d0))            # the profile's deceleration (the stop comes late for 1.5)
    worst = 0.0
    while True:
        _, _, term, trunc, info = env.step(STOP)
        d = info["distance_to_crosswalk_m"] - 6.0
        worst = max(worst, abs(info["speed_mps"] - constant_decel_speed_mps(d, 15.0, a)))
        if term or trunc:
            break
    assert info["success"] and info["stopped_before_crosswalk"]
    assert info["distance_to_crosswalk_m"] == pytest.approx(6.0, abs=0.3)
    assert worst < 1.0                                # the speed PI follows the profile within 1 m/s
    _, step_infos, _, _ = _episode(True, always(STOP))
    assert abs(step_infos[-1]["distance_to_crosswalk_m"] - 6.0) > 1.0   # the step stop ends elsewhere


def test_a_go_drops_the_profile_and_the_next_stop_anchors_a_new_one():
    env = CrosswalkBrakeEnv(safety=False, stop_profile="constant_decel")
    env.reset(seed=0)
    env.set_situation(True, BUSY)
    env.step(STOP)
    first = env._profile
    assert first is not None and first.start_speed_mps == pytest.approx(15.0, abs=0.2)
    env.step(STOP)
    assert env._profile is first                      # kept while the agent says stop
    env.step(GO)
    assert env._profile is None
    env.step(STOP)
    assert env._profile is not None and env._profile is not first


def test_bad_profile_settings():
    with pytest.raises(ValueError, match="stop_profile"):
        CrosswalkBrakeEnv(stop_profile="smooth")
    with pytest.raises(ValueError, match="stop_decel_mps2"):
        CrosswalkBrakeEnv(stop_decel_mps2=0.0)
