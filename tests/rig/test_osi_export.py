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
from rig.runner import rig_command


def _read_all(path) -> tuple[dict[str, list], list]:
    """{channel: [message]} of an OSI trace, read with the OSI utilities' reader, and its metadata."""
    r = MultiTraceReader()
    assert r.open(path)
    out: dict[str, list] = {}
    try:
        while r.has_next():
            res = r.read_message()
            assert res is not None, res
            out.setdefault(res.channel_name, []).append(res.message)
        return out, r.get_file_metadata()
    finally:
        r.close()


def _read(path):
    got, meta = _read_all(path)
    assert set(got) <= {"ground_truth", "sensor_view", "sensor_data"}
    return got["ground_truth"], meta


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


def _stamp(m) -> int:
    return m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos


def _sensor_outputs_come_back(run, tmp_path, topic):
    """Each SensorData, turned back into the map by OSI's own frame rules (the vehicle origin is the
    ego's box centre plus its bbcenter_to_rear, the sensor the mounting position from there), gives
    the object list the ECU got; each SensorView holds that tick's ground truth and the same mount."""
    out = tmp_path / f"{run.out.name}.mcap"
    p = subprocess.run([*rig_command(), "osi", str(run.out), "--out", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0 and "SensorView and SensorData" in p.stdout, p.stderr
    got, _ = _read_all(out)
    gts = {_stamp(g): g for g in got["ground_truth"]}
    recs, _ = recover_messages(run.out / "run.mcap")
    lists: dict[int, list] = {}
    if topic == "/ecu/perception":
        for tp, t, d in recs:
            if tp == topic:
                lists.setdefault(t, json.loads(d)["objects"])
    else:   # the first list of each time, its parts joined in order
        parts: dict[int, dict] = {}
        for tp, t, d in recs:
            if tp == topic:
                m = json.loads(d)
                first = parts.setdefault(t, {"list_id": m["list_id"], "parts": {}})
                if m["list_id"] == first["list_id"]:
                    first["parts"][m["part"]] = m["objects"]
        lists = {t: [o for i in sorted(v["parts"]) for o in v["parts"][i]] for t, v in parts.items()}
    assert len(got["sensor_data"]) == len(got["sensor_view"]) == len([t for t in lists if t in gts]) > 50
    checked = 0
    for sv, sd in zip(got["sensor_view"], got["sensor_data"]):
        t = _stamp(sd)
        assert _stamp(sv) == t and sv.global_ground_truth == gts[t] and sv.mounting_position == sd.mounting_position
        ego = gts[t].moving_object[0]
        yaw = ego.base.orientation.yaw
        c, s = math.cos(yaw), math.sin(yaw)
        r = ego.vehicle_attributes.bbcenter_to_rear
        ox, oy = ego.base.position.x + c * r.x - s * r.y, ego.base.position.y + s * r.x + c * r.y
        m = sd.mounting_position
        sx, sy = ox + c * m.position.x - s * m.position.y, oy + s * m.position.x + c * m.position.y
        syaw = yaw + m.orientation.yaw
        cs, ss = math.cos(syaw), math.sin(syaw)
        assert (sd.host_vehicle_location.position.x, sd.host_vehicle_location.position.y) == \
            (ego.base.position.x, ego.base.position.y)
        want = lists[t]
        assert len(sd.moving_object) == len(want)
        for d, o in zip(sd.moving_object, want):
            b = d.base
            assert d.header.tracking_id.value == o["object_id"]
            assert sx + cs * b.position.x - ss * b.position.y == pytest.approx(o["x_m"], abs=1e-9)
            assert sy + ss * b.position.x + cs * b.position.y == pytest.approx(o["y_m"], abs=1e-9)
            assert cs * b.velocity.x - ss * b.velocity.y == pytest.approx(o["vx_mps"], abs=1e-9)
            assert math.cos(b.orientation.yaw + syaw - o["yaw_rad"]) == pytest.approx(1.0)
            assert b.dimension.length == pytest.approx(o["length_m"]) and d.candidate[0].probability == 1.0
            checked += 1
    return got, checked


def test_the_object_sensors_view_and_output_as_osi_come_back_as_the_object_list(fars145_safe, tmp_path):
    got, checked = _sensor_outputs_come_back(fars145_safe, tmp_path, "/udp/ObjectList")
    assert checked > 100
    ids = {h.value for sd in got["sensor_data"] for d in sd.moving_object for h in d.header.ground_truth_id}
    assert ids == {1}   # fars145's bicyclist, the actor behind every detection
    assert got["sensor_data"][0].mounting_position.position.z == 0.0


def test_the_lidars_tracks_as_osi_come_back_as_the_ecus_object_list(rig, tmp_path):
    run = rig.up(tmp_path / "lidar", "--scenario", "fars145", "--sensor", "lidar")
    assert run.returncode == 0, run.stdout[-2000:]
    got, checked = _sensor_outputs_come_back(run, tmp_path, "/ecu/perception")
    assert checked > 50 and got["sensor_data"][0].mounting_position.position.z == 1.9
    assert not any(d.header.ground_truth_id for sd in got["sensor_data"] for d in sd.moving_object)
