"""The shipped DDQN crosswalk agent in the ECU's decision slot, inside the real rig: with the
pedestrians on the crosswalk it decides to stop and the ego stands short of it (never on it while
occupied); with them off it the ego keeps going and passes. Every command goes through the CBF-QP.
With the desired braking profile (crosswalk_agent_profile) the stop follows the profile to a
standstill at its stop point. Each run's summary counts the report's TTZ classes per pedestrian."""
from __future__ import annotations

import json

import pytest

from ecu.controllers.ddqn_decision import POLICY_DIR
from recorder.recovery import recover_messages
from runtime.scenario import SCENARIO_DIR, load_scenario
from virtual_env.metrics import TTZ_CLASSES

pytestmark = pytest.mark.e2e


def _decisions(out):
    recs, _ = recover_messages(out / "run.mcap")
    tele = [(t_ns / 1e9, json.loads(d)) for topic, t_ns, d in recs if topic == "/telemetry/ecu"]
    return [(t_s, r) for t_s, r in tele if "decision_stop" in r]


def _ttz_classes(summary) -> dict:
    """Each VRU's TTZ class counts (summary.json), checked to be whole: every tick in one class."""
    out = {}
    for vid, m in summary["vru"].items():
        c = m["ttz_class_ticks"]
        assert list(c) == list(TTZ_CLASSES) and sum(c.values()) == m["ticks"] > 0, (vid, c, m["ticks"])
        out[vid] = c
    return out


def test_crosswalk_agent_stops_before_the_occupied_crosswalk(tmp_path, rig):
    assert (POLICY_DIR / "crosswalk" / "policy.npz").is_file()
    run = rig.up(tmp_path / "busy", "--scenario", "crosswalk_agent")
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    s = run.summary
    assert s["verdict"] == "pass" and not s["collision"], s["reason"]
    (cw,) = s["crosswalks"]
    assert cw["occupied_s"] > 15.0 and cw["stopped_before"] and not cw["entered_while_occupied"]
    decided = _decisions(run.out)
    first_stop = next(t_s for t_s, r in decided if r["decision_stop"] == 1.0) - decided[0][0]
    stops = sum(r["decision_stop"] for _, r in decided)
    classes = _ttz_classes(s)
    print(f"\n[ddqn] crosswalk_agent: {s['verdict']}, first stop decision at t={first_stop:.2f} s, stop on "
          f"{100 * stops / len(decided):.0f} % of the frames, min distance {s['min_distance_m']:.2f} m, "
          f"TTZ classes {classes}")
    assert first_stop < 3.0  # the agent, not the filter, brings the ego to a stop from afar


def test_crosswalk_agent_keeps_going_when_the_crosswalk_is_clear(tmp_path, rig):
    run = rig.up(tmp_path / "clear", "--scenario", "crosswalk_agent_clear")
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    s = run.summary
    assert s["verdict"] == "pass" and s["ego_finished"], s["reason"]
    decided = _decisions(run.out)
    stops = sum(r["decision_stop"] for _, r in decided)
    print(f"\n[ddqn] crosswalk_agent_clear: {s['verdict']} in {s['sim_time_s']:.1f} s, stop on {stops:.0f} frames")
    assert s["sim_time_s"] < 12.0  # 150 m at about the comfortable 15 m/s, not crawling


PROFILE_SPEED_TOLERANCE_MPS = 0.5   # as tests/ecu/test_braking_profile.py: the lag at the profile's knee


def test_crosswalk_agent_with_the_braking_profile_stands_at_its_stop_point(tmp_path, rig):
    # crosswalk_agent_profile cut to 10 s: the ego stands at about 9 s
    sc = load_scenario("crosswalk_agent_profile")
    text = (SCENARIO_DIR / "crosswalk_agent_profile.toml").read_text()
    assert "duration_s = 20.0" in text
    short = tmp_path / "crosswalk_agent_profile.toml"
    short.write_text(text.replace("duration_s = 20.0", "duration_s = 10.0", 1))
    run = rig.up(tmp_path / "profile", "--scenario", str(short))
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    s = run.summary
    assert s["verdict"] == "pass" and not s["collision"], s["reason"]
    (cw,) = s["crosswalks"]
    assert cw["stopped_before"] and not cw["entered_while_occupied"]
    dp = sc.ecu.params["decision"]
    (crosswalk,) = sc.map.crosswalks
    near_y = crosswalk.start_m[1] - 0.5 * crosswalk.width_m       # the ego drives north, the crosswalk lies across
    stop_y = near_y - dp["stop_margin_m"]
    recs, _ = recover_messages(run.out / "run.mcap")
    plant = [json.loads(d) for topic, _, d in recs if topic == "/telemetry/plant"]
    ecu = [json.loads(d) for topic, _, d in recs if topic == "/telemetry/ecu"]
    front = [p["y_m"] + 0.5 * sc.ego.length_m for p in plant]
    assert max(front) < near_y                                    # never on the crosswalk
    k = next(i for i, p in enumerate(plant) if p["speed_mps"] <= 0.1)
    t_stand = plant[k]["t_s"]
    assert abs(front[k] - stop_y) < 0.3, (front[k], stop_y)      # stands at the profile's stop point
    followed = [r for r in ecu if "stop_profile_speed_mps" in r]
    assert len(followed) > 500                                    # the profile was followed, frame by frame
    moving = [r for r in followed if r["speed_mps"] > 0.1]
    gap = max(abs(r["speed_mps"] - r["stop_profile_speed_mps"]) for r in moving)
    assert gap < PROFILE_SPEED_TOLERANCE_MPS
    assert not any(r["safety_intervened"] for r in followed)      # the decision's stop, not the filter's
    decel = max(-p["ax_mps2"] for p in plant[:k + 1])
    profile_decel = max(-r["stop_profile_accel_mps2"] for r in followed)
    assert profile_decel >= dp["stop_decel_mps2"] and decel < profile_decel + 0.5
    classes = _ttz_classes(s)
    assert all(c["red"] == 0 for c in classes.values()), classes   # never "very urgent" with either pedestrian
    print(f"\n[ddqn] crosswalk_agent_profile (10 s): {s['verdict']}, stands at t={t_stand:.2f} s with its front "
          f"{near_y - front[k]:.2f} m before the crosswalk (stop point {dp['stop_margin_m']} m), speed within "
          f"{gap:.2f} m/s of the profile, max decel {decel:.2f} m/s^2 (profile {profile_decel:.2f}), "
          f"TTZ classes {classes}")


def test_an_unknown_braking_profile_is_a_scenario_error(tmp_path, rig):
    bad = tmp_path / "bad_profile.toml"
    bad.write_text((SCENARIO_DIR / "crosswalk_agent_profile.toml").read_text()
                   .replace('stop_profile = "constant_decel"', 'stop_profile = "cosine"', 1))
    run = rig.up(tmp_path / "out", "--scenario", str(bad))
    assert run.returncode == 2
    assert ("ecu.params.decision: DdqnCrosswalkParams.stop_profile must be one of ['none', 'constant_decel'], "
            "got 'cosine'") in run.stderr, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
