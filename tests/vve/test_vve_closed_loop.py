"""VVE closed loop (the plant plays the car; an RTK receiver model streams its motion as NMEA) and
recorded pedestrians (--vru-trace) on fars145 and the crosswalk."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from recorder.recovery import recover_messages
from runtime.scenario import ActorSpec, Trigger
from virtual_env.actors import Polyline, RecordedActor

pytestmark = pytest.mark.e2e
DATA = Path(__file__).resolve().parents[1] / "gnss" / "data"
WALK = DATA / "gnss_imu_walk_0827_gnss_1730.ubx"
CAR_DRIVE = DATA / "rtklib-py_demo5_b34f_f.pos"


def _gnss_vs_truth_m(run_dir: Path) -> np.ndarray:
    """Distance between the world's GNSS-placed ego at each fix and the plant's true pose then."""
    recs, _ = recover_messages(run_dir / "run.mcap")
    plant = {t: json.loads(d) for topic, t, d in recs if topic == "/telemetry/plant"}
    fixes = [json.loads(d) for topic, _, d in recs if topic == "/world/gnss_fix"]
    t0 = 12 * 3600.0  # rig.vve.CLOSED_LOOP_UTC_START_S
    out = []
    for f in fixes:
        p = plant.get(int(round((f["t_fix_utc_s"] - t0) * 1e9)))
        if p is not None:
            out.append(np.hypot(f["x_m"] - p["x_m"], f["y_m"] - p["y_m"]))
    return np.array(out)


def test_closed_loop_fars145_passes_and_the_gnss_pose_is_a_few_cm_from_the_truth(tmp_path, rig):
    run = rig.up(tmp_path / "cl", "--scenario", "fars145", "--vve", "--closed-loop")
    assert run.returncode == 0, run.stderr[-2000:]
    s = run.summary
    assert s["verdict"] == "pass" and s["min_distance_m"] >= 2.0
    g = s["links"]["gnss"]
    assert g["GnssToEcu"]["sent"] == g["GnssToEcu"]["received"] == g["GnssToWorld"]["received"]
    assert abs(g["GnssToEcu"]["sent"] - 10 * s["sim_time_s"]) <= 2  # 10 Hz
    err = _gnss_vs_truth_m(run.out)
    print(f"\n[vve] closed loop: {len(err)} fixes, GNSS ego vs plant: median {np.median(err) * 100:.1f} cm, "
          f"max {err.max() * 100:.1f} cm; min distance {s['min_distance_m']:.2f} m")
    assert len(err) > 100 and 0.0 < np.median(err) < 0.05 and err.max() < 0.15


def test_closed_loop_without_the_safety_layer_still_collides(tmp_path, rig):
    run = rig.up(tmp_path / "cl", "--scenario", "fars145", "--vve", "--closed-loop", "--no-safety")
    assert run.returncode == 1 and run.summary["collision"]


@pytest.mark.parametrize("scenario, at", [("fars145", "-1,35"), ("crosswalk", "-2,45")])
def test_a_recorded_pedestrian_in_closed_loop_is_avoided(tmp_path, rig, scenario, at):
    run = rig.up(tmp_path / scenario, "--scenario", scenario, "--vve", "--closed-loop",
                 "--vru-trace", f"{WALK}@{at}")
    assert run.returncode == 0, run.stderr[-2000:]
    s = run.summary
    ped = max(s["vru"], key=int)
    assert s["vru"][ped]["kind"] == "pedestrian" and s["vru"][ped]["min_distance_m"] >= 2.0
    assert s["verdict"] == "pass"
    print(f"\n[vve] {scenario} closed loop with the recorded pedestrian: "
          f"{s['vru'][ped]['min_distance_m']:.2f} m from it, min distance overall {s['min_distance_m']:.2f} m")
    if scenario == "crosswalk":  # never drives onto the crossing (its near edge at y = 58.5 m)
        recs, _ = recover_messages(run.out / "run.mcap")
        front = max(json.loads(d)["ego_y_m"] + 2.4 for t, _, d in recs if t == "/telemetry/world")
        assert front < 58.5


def test_a_vru_trace_recorded_in_the_same_area_goes_through_the_runs_own_transform(tmp_path, rig):
    """The walk was recorded about 1 km from where the car drive's replayed segment starts: with
    no landing point it is placed by the same transform as the car."""
    from virtual_env.frame_transform import transform_from_options
    from virtual_env.trace_segment import load_trace
    run = rig.up(tmp_path / "same", "--scenario", "fars145", "--vve", "--trace", str(CAR_DRIVE),
                 "--vru-trace", str(WALK))
    assert run.returncode == 0, run.stderr[-2000:]
    vve = json.loads((run.out / "config.json").read_text())["options"]["vve"]
    ped = vve["vru_traces"][0]
    assert ped["landing_point_m"] is None
    fixes, _ = load_trace(WALK)
    first_moving = next(i for i, f in enumerate(fixes) if f.speed_mps >= 0.5) - 1
    f = fixes[first_moving]
    x, y, _ = transform_from_options(vve).to_virtual(f.lat_deg, f.lon_deg, f.height_m, 0.0)
    assert ped["first_point_m"] == pytest.approx([x, y], abs=1e-6)


def test_a_vru_trace_from_another_place_needs_a_landing_point(tmp_path, rig):
    run = rig.up(tmp_path / "far", "--scenario", "fars145", "--vve", "--closed-loop", "--vru-trace", str(WALK))
    assert run.returncode == 2 and "not the same lot" in run.stderr and "Traceback" not in run.stderr


def test_a_recorded_actor_is_where_its_recording_was():
    t = (0.0, 0.25, 0.5, 1.0, 1.5)
    pts = ((0.0, 0.0), (0.3, 0.0), (0.6, 0.1), (0.6, 0.1), (1.0, 0.5))
    spec = ActorSpec(7, "pedestrian", pts, 1.0, 0.6, 0.6, Trigger("time", 0.0), path_times_s=t)
    a = RecordedActor(spec, Polyline(((0.5, -10.0), (0.5, 10.0))))
    assert a.check_trigger(0.0, 0.0, -50.0, 10.0)
    poses = []
    for _ in range(150):
        a.step(0.01)
        poses.append((round(a.tau_s, 2), *a.pose()))
    at = {p[0]: p[1:] for p in poses}
    for ti, (x, y) in zip(t[1:], pts[1:]):
        assert at[ti][:2] == pytest.approx((x, y), abs=1e-9)
    assert at[0.75][2] == pytest.approx(np.arctan2(0.1, 0.3))  # standing still: heading held
    with pytest.raises(ValueError, match="path_times_s"):
        RecordedActor(ActorSpec(8, "pedestrian", pts, 1.0, 0.6, 0.6, Trigger("time", 0.0),
                                path_times_s=(0.0, 1.0, 0.5, 2.0, 3.0)), Polyline(((0, 0), (1, 0))))


def test_the_reports_vve_test_follows_the_planned_lane_change_past_the_bicyclist(tmp_path, rig):
    """Figs. 5.16-5.17 (vve_bicyclist_lane_change): pure pursuit, in VVE closed loop, follows the
    planned single lane change past a bicyclist standing in the ego's lane; the virtual ego's yaw
    (from the RTK fixes) changes only between about 17 and 21 s."""
    from rig.reproduce.criteria import heading_change_in_window
    from rig.report import load_vve, load_run
    run = rig.up(tmp_path / "vl", "--scenario", "vve_bicyclist_lane_change", "--vve", "--closed-loop")
    assert run.returncode == 0, run.stderr[-2000:]
    s = run.summary
    assert s["verdict"] == "pass" and not s["collision"] and s["min_distance_m"] >= 2.0 and s["ego_finished"]
    assert s["safety_controller"] == "none" and abs(s["lateral"]["max_abs_error_m"]) <= 0.5
    ego = load_vve(load_run(run.out)).ego
    chk = heading_change_in_window(ego.t_s, ego.yaw_rad, (15.0, 23.0), median_s=1.0)
    print(f"\n[vve] report's lane change: {chk.value}; max lateral error {s['lateral']['max_abs_error_m']:.3f} m")
    assert chk.ok, chk.why
