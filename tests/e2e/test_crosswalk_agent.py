"""The shipped DDQN crosswalk agent in the ECU's decision slot, inside the real rig: with the
pedestrians on the crosswalk it decides to stop and the ego stands short of it (never on it while
occupied); with them off it the ego keeps going and passes. Every command goes through the CBF-QP."""
from __future__ import annotations

import json

import pytest

from ecu.controllers.ddqn_decision import POLICY_DIR
from recorder.recovery import recover_messages

pytestmark = pytest.mark.e2e


def _decisions(out):
    recs, _ = recover_messages(out / "run.mcap")
    tele = [(t_ns / 1e9, json.loads(d)) for topic, t_ns, d in recs if topic == "/telemetry/ecu"]
    return [(t_s, r) for t_s, r in tele if "decision_stop" in r]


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
    print(f"\n[ddqn] crosswalk_agent: {s['verdict']}, first stop decision at t={first_stop:.2f} s, stop on "
          f"{100 * stops / len(decided):.0f} % of the frames, min distance {s['min_distance_m']:.2f} m")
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
