"""``rig osi``: a run's ground truth as ASAM OSI, read back with the ASAM OSI utilities' own trace
reader and the OSI 3.8 bindings, equals the run's recorded world state (issue 17, item 5)."""
from __future__ import annotations

import json
import math
import subprocess

import pytest
from osi3.osi_object_pb2 import MovingObject, StationaryObject
from osi_utilities.tracefile.readers.multi import MultiTraceReader

from recorder.recovery import recover_messages


def _read(path):
    r = MultiTraceReader()
    assert r.open(path)
    out = []
    try:
        while r.has_next():
            res = r.read_message()
            assert res is not None and res.channel_name == "ground_truth", res
            out.append(res.message)
        return out, r.get_file_metadata()
    finally:
        r.close()


def test_the_osi_ground_truth_of_a_run_is_its_recorded_world_state(fars145_safe, rig, tmp_path):
    out = tmp_path / "gt.mcap"
    p = subprocess.run([*rig.command(), "osi", str(fars145_safe.out), "--out", str(out)], capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    gts, meta = _read(out)
    recs, _ = recover_messages(fars145_safe.out / "run.mcap")
    world = {t: json.loads(d) for topic, t, d in recs if topic == "/world/actors"}
    plant = {t: json.loads(d) for topic, t, d in recs if topic == "/telemetry/plant"}
    assert len(gts) == len(world) > 1000 and "osi3.GroundTruth" in p.stdout
    assert meta[0]["name"] == "net.asam.osi.trace" and meta[0]["data"]["max_osi_version"] == "3.8.0"
    ego_len = json.loads((fars145_safe.out / "config.json").read_text())["scenario"]["ego"]["length_m"]
    for gt in gts:
        t_ns = gt.timestamp.seconds * 1_000_000_000 + gt.timestamp.nanos
        assert gt.host_vehicle_id.value == 0 and gt.version.version_major == 3
        ego, *others = gt.moving_object
        e = plant[t_ns]
        assert (ego.id.value, ego.base.position.x, ego.base.position.y, ego.base.orientation.yaw) == \
            (0, e["x_m"], e["y_m"], e["yaw_rad"])
        assert ego.base.dimension.length == ego_len
        assert math.hypot(ego.base.velocity.x, ego.base.velocity.y) == pytest.approx(math.hypot(e["vx_mps"], e["vy_mps"]))
        active = [a for a in world[t_ns]["actors"] if a.get("active", True)]
        assert len(others) == len(active)
        for mo, a in zip(others, active):
            assert (mo.id.value, mo.base.position.x, mo.base.position.y, mo.base.orientation.yaw,
                    mo.base.dimension.length, mo.base.dimension.width) == \
                (a["actor_id"], a["x_m"], a["y_m"], a["yaw_rad"], a["length_m"], a["width_m"])
            assert math.hypot(mo.base.velocity.x, mo.base.velocity.y) == pytest.approx(a["speed_mps"])
            assert mo.type == MovingObject.TYPE_VEHICLE and \
                mo.vehicle_classification.type == MovingObject.VehicleClassification.TYPE_BICYCLE   # fars145's


def test_occluders_become_stationary_objects(rig, tmp_path):
    run = rig.up(tmp_path / "van", "--scenario", "crosswalk_parked_van")
    p = subprocess.run([*rig.command(), "osi", str(run.out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    gts, _ = _read(run.out / "osi_groundtruth.mcap")
    (van,) = gts[0].stationary_object
    assert van.classification.type == StationaryObject.Classification.TYPE_OTHER
    corners = sorted((round(van.base.position.x + v.x, 6), round(van.base.position.y + v.y, 6))
                     for v in van.base.base_polygon)
    assert corners == [(3.5, 50.0), (3.5, 56.0), (5.7, 50.0), (5.7, 56.0)]
    assert any(m.type == MovingObject.TYPE_PEDESTRIAN for gt in gts for m in gt.moving_object)


def test_what_is_not_a_run_is_refused(rig, tmp_path):
    p = subprocess.run([*rig.command(), "osi", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "no run.mcap in this folder" in p.stderr and "Traceback" not in p.stderr
