"""FARS 230 as the report stages it (figs. 4.20-4.21): a wrong merge into the lane of a bicyclist.
Path following alone runs into it; the report's HOCLF-HOCBF-QP steers round it, stays on the road
and comes back onto the merge path."""
from __future__ import annotations

import numpy as np

from rig.report import load_run
from runtime.scenario import load_scenario


def test_the_wrong_merge_collides_without_the_safety_layer(runs_dir, rig):
    run = rig.up(runs_dir / "fars230_merge_unsafe", "--scenario", "fars230", "--no-safety")
    assert run.returncode == 1, run.stdout + run.stderr
    assert run.summary["collision"] is True and run.summary["verdict"] == "fail"


def test_the_reports_hoclf_hocbf_qp_steers_round_the_bicyclist(runs_dir, rig):
    sc = load_scenario("fars230")
    assert sc.ecu.safety == "report_hoclf_hocbf_qp"
    run = rig.up(runs_dir / "fars230_merge_safe", "--scenario", "fars230")
    assert run.returncode == 0, run.stdout + run.stderr
    s = run.summary
    assert s["verdict"] == "pass" and s["min_distance_m"] >= 2.0 and s["ego_finished"]
    ego = load_run(run.out).ego
    x, y = np.asarray(ego.x_m), np.asarray(ego.y_m)
    half_width = sc.ego.width_m / 2
    left_edge = min(l.centerline_m[0][0] - l.width_m / 2 for l in sc.map.lanes)
    assert x.min() - half_width >= left_edge, "the ego left the road to pass"
    assert x.min() < 1.75 - 0.5, "it steered away from the merge, not braked"
    # back on the merge path: in the right lane's centre once past the bicyclist
    assert np.all(np.abs(x[y > 70.0] - 5.25) < 0.3)
