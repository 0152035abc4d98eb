"""The shipped DDQN lane-change agents in the ECU's decision slot, inside the real rig (highway2
with the two-lane agent, highway3 with the three-lane one): each decides at 5 Hz, every decision
filtered by the CBF-QP, and the run passes (no collision, the 600 m within 45 s)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ecu.controllers import make_controller
from ecu.controllers.ddqn_decision import POLICY_DIR
from ecu.interfaces import EgoState, Route, TrackedObject
from recorder.recovery import recover_messages

pytestmark = pytest.mark.e2e


def test_the_decision_slot_builds_the_training_tasks_observation():
    """A hand-made situation: the ego in lane 1 at 20 m/s, a car 30 m ahead in lane 1 at 13 m/s."""
    import gymnasium as gym
    import ecu.learning  # noqa: F401 - registers the tasks
    dec = make_controller("decision", "ddqn_lane_change", None)
    route = Route(np.array([[0.0, 0.0], [2000.0, 0.0]]), 20.0)
    ego = EgoState(0.0, 60.0, 4.0, 0.0, 20.0)
    car = TrackedObject(1, "vehicle", 0.0, 90.0, 4.0, 0.0, 13.0, 0.0, 4.5, 1.8)
    obs = dec.observation(ego, [car], route)
    assert obs.shape == (5, 5) and obs.dtype == np.float32
    assert obs[0].tolist() == pytest.approx([1.0, 0.9, 4.0 / 12.0, 20.0 / 30.0, 0.0], abs=1e-6)
    assert obs[1].tolist() == pytest.approx([1.0, 0.3, 0.0, -7.0 / 30.0, 0.0], abs=1e-6)
    assert not obs[2:].any()
    env = gym.make("vve-rig/LaneChange3-v0")
    assert env.observation_space.contains(obs)
    d, dbg = dec.update(ego, [car], route)
    assert d.lane_offset_m in (0.0, 4.0, 8.0) and d.target_speed_mps == 20.0
    assert dbg["target_lane"] in (0.0, 1.0, 2.0)


@pytest.mark.parametrize("scenario, policy", [("highway2", "lane2"), ("highway3", "lane3")])
def test_highway_passes_with_the_shipped_agent_in_the_ecu(tmp_path, rig, scenario, policy):
    assert (POLICY_DIR / policy / "policy.npz").is_file()
    run = rig.up(tmp_path / scenario, "--scenario", scenario)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    s = run.summary
    assert s["verdict"] == "pass" and not s["collision"] and s["ego_finished"]
    recs, _ = recover_messages(run.out / "run.mcap")
    tele = [json.loads(d) for t, _, d in recs if t == "/telemetry/ecu"]
    decided = [r for r in tele if "decision_target_lane" in r]
    lanes = {r["decision_target_lane"] for r in decided}
    changes = max(r["decision_lane_changes"] for r in decided)
    print(f"\n[ddqn] {scenario}: pass in {s['sim_time_s']:.1f} s, {changes:.0f} lane changes, lanes used "
          f"{sorted(lanes)}, {s['ecu']['safety_interventions']} filtered frames")
    # the agent decides in the loop (it changes lanes) with the filter under it
    assert len(decided) > 2000 and changes >= 1


def test_the_reports_three_lane_case_goes_two_lanes_down_and_two_back_up(tmp_path, rig):
    """Fig. 4.24's manoeuvre (highway3_report): from the upper lane, two consecutive changes down to
    the lower lane past one group, then two back up past the next, collision-free to the 600 m."""
    from rig.reproduce.criteria import lane_sequence, out_and_back
    run = rig.up(tmp_path / "h3r", "--scenario", "highway3_report")
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    s = run.summary
    assert s["verdict"] == "pass" and not s["collision"] and s["ego_finished"]
    recs, _ = recover_messages(run.out / "run.mcap")
    tele = [(t_ns / 1e9, json.loads(d)) for topic, t_ns, d in recs if topic == "/telemetry/ecu"]
    t = np.array([tt for tt, r in tele if "decision_lane_offset_m" in r])
    off = np.array([r["decision_lane_offset_m"] for _, r in tele if "decision_lane_offset_m" in r])
    lanes = [lane for _, lane in lane_sequence(t, off, 4.0)]
    print(f"\n[ddqn] highway3_report: lanes {lanes}, {s['sim_time_s']:.1f} s")
    assert lanes[0] == 2 and out_and_back(lanes, 2), lanes
