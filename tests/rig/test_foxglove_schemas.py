"""Foxglove's own schemas beside the rig's: the recorder's /foxglove/* channels (the scene as
foxglove.SceneUpdate, frames as foxglove.FrameTransform, VVE fixes as foxglove.LocationFix), every
message decoded with the schema stored in the file (a FileDescriptorSet, read into a fresh
descriptor pool: not the package's generated classes), and the layout's 3D and Map panels."""
from __future__ import annotations

import json
import math
import random
import re
from collections import Counter, defaultdict
from pathlib import Path

import pytest
from google.protobuf import descriptor_pool, message_factory
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.json_format import MessageToDict
from mcap.reader import make_reader

from recorder.foxglove import TOPICS, FoxgloveScene, closest_points
from recorder.main import McapRecorder
from rig.report import check_layout, foxglove_layout, read_recording
from rig.report.foxglove import GNSS_FIX_TOPIC, SCENE_TOPICS, VVE_FRAME_TOPIC, layout_topics
from runtime.control_plane import encode_records
from virtual_env.geometry import Footprint, footprint_distance_m

ROOT = Path(__file__).resolve().parents[2]
CAR_DRIVE = ROOT / "tests" / "gnss" / "data" / "rtklib-py_demo5_b34f_f.pos"
T0_NS = 1_766_000_000_000_000_000
TICK_NS = 10_000_000
SCHEMA_OF = {"/foxglove/map": "foxglove.SceneUpdate", "/foxglove/scene": "foxglove.SceneUpdate",
             "/foxglove/tf": "foxglove.FrameTransform", "/foxglove/tf_static": "foxglove.FrameTransform",
             "/foxglove/gnss_fix": "foxglove.LocationFix", "/foxglove/lidar": "foxglove.PointCloud",
             "/foxglove/perception": "foxglove.SceneUpdate"}


def decode_foxglove(path: Path) -> dict[str, list[tuple[int, int, dict]]]:
    """Every /foxglove/* message of ``path`` as (log_time, publish_time, message as a dict), each
    parsed with the schema stored in the file; fails on a message that does not parse, that holds
    fields its schema does not have, or that does not serialize back to the recorded bytes."""
    out: dict[str, list[tuple[int, int, dict]]] = defaultdict(list)
    classes = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if not channel.topic.startswith("/foxglove/"):
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json", channel.topic
                continue
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            assert schema.name == SCHEMA_OF[channel.topic], (channel.topic, schema.name)
            cls = classes.get(schema.id)
            if cls is None:
                pool = descriptor_pool.DescriptorPool()
                for fd in FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(fd)
                cls = classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            msg = cls.FromString(message.data)
            known = cls()
            known.CopyFrom(msg)
            known.DiscardUnknownFields()
            assert known.SerializeToString() == message.data, f"{channel.topic}: fields outside its schema"
            out[channel.topic].append((message.log_time, message.publish_time,
                                       MessageToDict(msg, preserving_proto_field_name=True,
                                                     always_print_fields_with_no_presence=True)))
    return out


def _entities(update: dict) -> dict[str, dict]:
    return {e["id"]: e for e in update.get("entities", [])}


def _xy(p: dict) -> tuple[float, float]:
    return p.get("x", 0.0), p.get("y", 0.0)


def _yaw(q: dict) -> float:
    return 2.0 * math.atan2(q.get("z", 0.0), q.get("w", 0.0))


def _stamp_ns(ts: str) -> int:
    """An RFC 3339 timestamp (MessageToDict's form of google.protobuf.Timestamp) in ns."""
    from google.protobuf.timestamp_pb2 import Timestamp
    t = Timestamp()
    t.FromJsonString(ts)
    return t.ToNanoseconds()


# --- unit: a small scene with known geometry ----------------------------------------------------------

SCENARIO = {
    "map": {"lanes": [{"lane_id": "north", "centerline_m": [[1.75, -50.0], [1.75, 50.0]], "width_m": 3.5}],
            "intersections": [{"center_m": [0.0, 0.0], "size_m": [7.0, 7.0]}],
            "stop_signs": [{"position_m": [-5.0, -4.5], "facing_yaw_rad": 3.14159, "lane_id": "north"}],
            "crosswalks": [{"start_m": [-4.0, 10.0], "end_m": [6.0, 10.0], "width_m": 3.0}]},
    "ego": {"route_m": [[1.75, -50.0], [1.75, 50.0]], "length_m": 4.8, "width_m": 1.9},
    "actors": [{"actor_id": 1, "kind": "pedestrian", "path_m": [[-5.0, 0.0], [10.0, 0.0]], "conflict_radius_m": 2.5}],
}
VVE = {"transform": {"datum_lat_deg": 48.0, "datum_lon_deg": 11.0, "datum_h_m": 500.0,
                     "rotation_rad": 0.5, "offset_x_m": 1.75, "offset_y_m": -20.0}}


def _ego(k: int) -> tuple[float, float, float]:
    return 1.75, -20.0 + 0.1 * k, math.pi / 2


def _ped(k: int) -> tuple[float, float, float]:
    return -5.0 + 0.01 * k, 0.0, 0.0


def _scan_record(k: int) -> dict:
    from runtime.scenario import LidarSpec
    from transport.udp_codec import PointCloud
    from virtual_env.lidar import VirtualLidar, prism_of_footprint
    from virtual_env.main import scan_record
    x, y, yaw = _ego(k)
    px, py, pyaw = _ped(k)
    scan = VirtualLidar(LidarSpec(horizontal_resolution_deg=2.0), seed=k).scan(
        Footprint(x, y, yaw, 4.8, 1.9), [prism_of_footprint(Footprint(px, py, pyaw, 0.5, 0.5), 1.75, 1)])
    return scan_record(k, k * TICK_NS, scan.sensor_pose, PointCloud.points_of(scan.points_m, scan.ring))


def _write_scene_run(run_dir: Path, ticks: int = 60, bad: bool = False, world_first: bool = False,
                     lockstep: bool = False) -> McapRecorder:
    """EgoState from the ECU each tick; the world's actors and its distances, computed from the ego
    pose sent one tick before (as the world does); VVE fixes every 10 ticks. ``bad``: also records
    the converter cannot read. ``world_first``: each tick's world batch reaches the recorder before
    the ECU's (two processes: nothing orders them). ``lockstep``: the batches carry their tick and
    the recorder merges them, as in a lockstep run."""
    rec = McapRecorder(run_dir, wall_t0_ns=T0_NS, foxglove=FoxgloveScene(SCENARIO, VVE, T0_NS),
                       lockstep_processes=("world", "ecu") if lockstep else ())
    tick = (lambda k: k) if lockstep else (lambda k: None)
    for k in range(ticks):
        t = k * TICK_NS
        x, y, yaw = _ego(k)
        ego_batch = encode_records([("/udp/EgoState", t, json.dumps(
            {"x_m": x, "y_m": y, "yaw_rad": yaw, "speed_mps": 10.0}).encode())], tick(k))
        if not world_first:
            rec.add_batch("ecu", ego_batch)
        px, py, pyaw = _ped(k)
        world = [("/world/actors", t, json.dumps({"actors": [
            {"actor_id": 1, "kind": "pedestrian", "x_m": px, "y_m": py, "yaw_rad": pyaw, "speed_mps": 1.0,
             "length_m": 0.5, "width_m": 0.5, "active": k >= 10}]}).encode())]
        if k > 0:
            ex, ey, eyaw = _ego(k - 1)
            d = footprint_distance_m(Footprint(ex, ey, eyaw, 4.8, 1.9), Footprint(px, py, pyaw, 0.5, 0.5))
            world.append(("/telemetry/world", t, json.dumps({"ego_x_m": ex, "vru1_distance_m": d}).encode()))
        if k % 10 == 0:
            world.append(("/world/gnss_fix", t, json.dumps(
                {"t_fix_utc_s": k * 0.01, "x_m": x, "y_m": y, "yaw_rad": yaw, "speed_mps": 10.0,
                 "quality": "RTK_FIXED", "lat_deg": 48.0 + 1e-6 * k, "lon_deg": 11.0, "height_m": 500.5}).encode()))
        if k % 10 == 5:   # a LiDAR scan of the pedestrian from the ego, as the world records it; the ECU's track
            world.append(("/world/lidar", t, json.dumps(_scan_record(k)).encode()))
            rec.add_batch("ecu", encode_records([("/ecu/perception", t, json.dumps({"scan_id": k, "objects": [
                {"object_id": 3, "kind": "pedestrian", "x_m": px, "y_m": py, "yaw_rad": 0.0, "vx_mps": 1.0,
                 "vy_mps": 0.0, "length_m": 0.5, "width_m": 0.4}]}).encode())], tick(k)))
        if bad and k == 30:
            cut = _scan_record(k)
            cut["count"] += 1   # says one point more than it holds
            world += [("/world/lidar", t, json.dumps(cut).encode())]
            world += [("/world/actors", t, b"not json"), ("/udp/EgoState", t + 1, b'{"x_m": 1.0}'),
                      ("/world/gnss_fix", t, json.dumps({"lat_deg": float("nan"), "lon_deg": 11.0}).encode())]
        rec.add_batch("world", encode_records(world, tick(k)))
        if world_first:
            rec.add_batch("ecu", ego_batch)
    rec.close()
    return rec


def test_the_scene_does_not_depend_on_which_process_batch_comes_first(tmp_path):
    """A tick's scene shows the latest ego pose before it, whether the world's batch or the ECU's
    reached the recorder first: lockstep batches carry their tick and the recorder merges them (the
    lockstep barrier does not order the record batches)."""
    for d in ("ecu_first", "world_first"):
        (tmp_path / d).mkdir()
    _write_scene_run(tmp_path / "ecu_first", lockstep=True)
    _write_scene_run(tmp_path / "world_first", world_first=True, lockstep=True)
    a, b = (decode_foxglove(tmp_path / d / "run.mcap") for d in ("ecu_first", "world_first"))
    assert len(a["/foxglove/scene"]) == 60 and a["/foxglove/scene"] == b["/foxglove/scene"]


def test_every_foxglove_channel_has_foxgloves_schema_and_every_message_decodes_with_it(tmp_path):
    rec = _write_scene_run(tmp_path)
    got = decode_foxglove(tmp_path / "run.mcap")
    assert set(got) == set(TOPICS)
    counts = {t: len(v) for t, v in got.items()}
    assert counts == {"/foxglove/map": 1, "/foxglove/tf_static": 1, "/foxglove/tf": 60, "/foxglove/scene": 60,
                      "/foxglove/gnss_fix": 6, "/foxglove/lidar": 6, "/foxglove/perception": 6}
    assert rec.report()["foxglove"] == {"enabled": True, "written": counts, "unconvertible": {}}
    # the scans are written once, as Foxglove's point clouds; the ECU's tracks also as they came
    assert "/world/lidar" not in rec.per_topic and rec.per_topic["/ecu/perception"] == 6
    assert sum(rec.per_topic.values()) == rec.records_written == 60 * 2 + 59 + 6 + 6 + sum(counts.values())
    # every message in wall-clock time; the simulated time is publish_time, and inside it
    for msgs in got.values():
        for log_time, publish_time, _m in msgs:
            assert log_time == T0_NS + publish_time


def test_the_map_holds_lanes_crossings_signs_the_route_the_conflict_zones_and_the_egos_body(tmp_path):
    _write_scene_run(tmp_path, ticks=2)
    [(_lt, _pt, m)] = decode_foxglove(tmp_path / "run.mcap")["/foxglove/map"]
    ents = _entities(m)
    assert set(ents) == {"lane/north", "intersection/0", "stop_sign/0", "crosswalk/0", "ego/route",
                         "conflict_zone/1", "ego"}
    lane = ents["lane/north"]
    edges = sorted({round(p.get("x", 0.0), 6) for p in lane["lines"][0]["points"]})
    assert edges == [0.0, 3.5]   # the lane's edges, 1.75 m either side of its centre line
    assert len(lane["triangles"][0]["points"]) == 6
    assert len(ents["crosswalk/0"]["cubes"]) == 10   # a zebra bar every metre of its 10 m
    zone = ents["conflict_zone/1"]["cylinders"][0]
    assert _xy(zone["pose"]["position"]) == pytest.approx((1.75, 0.0)) and zone["size"]["x"] == pytest.approx(5.0)
    body = ents["ego"]
    assert body["frame_id"] == "ego" and body["frame_locked"] is True
    assert (body["cubes"][0]["size"]["x"], body["cubes"][0]["size"]["y"]) == pytest.approx((4.8, 1.9))
    assert all(e["frame_id"] == "map" for i, e in ents.items() if i != "ego")


def test_frames_actors_and_the_distance_lines_are_where_the_records_put_them(tmp_path):
    _write_scene_run(tmp_path)
    got = decode_foxglove(tmp_path / "run.mcap")
    tf = {pt: m for _, pt, m in got["/foxglove/tf"]}
    for k in (0, 17, 59):
        m = tf[k * TICK_NS]
        x, y, yaw = _ego(k)
        assert (m["parent_frame_id"], m["child_frame_id"]) == ("map", "ego")
        assert _xy(m["translation"]) == pytest.approx((x, y)) and _yaw(m["rotation"]) == pytest.approx(yaw)
        assert _stamp_ns(m["timestamp"]) == T0_NS + k * TICK_NS
    [(_, _, static)] = got["/foxglove/tf_static"]
    assert (static["parent_frame_id"], static["child_frame_id"]) == ("map", "enu")
    assert _xy(static["translation"]) == pytest.approx((1.75, -20.0)) and _yaw(static["rotation"]) == pytest.approx(0.5)

    scenes = {pt: _entities(m) for _, pt, m in got["/foxglove/scene"]}
    best = math.inf
    for k in range(60):
        ents = scenes[k * TICK_NS]
        cube = ents["actor/1"]["cubes"][0]
        assert _xy(cube["pose"]["position"]) == pytest.approx(_ped(k)[:2])
        assert (cube["size"]["x"], cube["size"]["y"]) == pytest.approx((0.5, 0.5))
        assert cube["color"]["a"] == pytest.approx(0.3 if k < 10 else 0.9)   # not yet walking: faint
        assert ents["actor/1"]["metadata"] == [{"key": "kind", "value": "pedestrian"}]
        if k == 0:   # no distance from the world yet
            assert set(ents) == {"actor/1"}
            continue
        ex, ey, eyaw = _ego(k - 1)
        px, py, pyaw = _ped(k)
        d = footprint_distance_m(Footprint(ex, ey, eyaw, 4.8, 1.9), Footprint(px, py, pyaw, 0.5, 0.5))
        best = min(best, d)
        near = ents["distance/nearest_vru"]
        p, q = (_xy(pt) for pt in near["lines"][0]["points"])
        assert math.dist(p, q) == pytest.approx(d, abs=1e-9) and near["texts"][0]["text"] == f"VRU 1: {d:.2f} m"
        low = ents["distance/minimum"]
        p, q = (_xy(pt) for pt in low["lines"][0]["points"])
        assert math.dist(p, q) == pytest.approx(best, abs=1e-9)
        assert low["texts"][0]["text"].startswith(f"minimum distance {best:.2f} m (VRU 1), t = ")


def test_gnss_fixes_are_location_fixes_with_heading_and_velocity_in_enu(tmp_path):
    _write_scene_run(tmp_path)
    fixes = decode_foxglove(tmp_path / "run.mcap")["/foxglove/gnss_fix"]
    assert [pt for _, pt, _ in fixes] == [k * TICK_NS for k in range(0, 60, 10)]
    for (_, pt, m) in fixes:
        k = pt // TICK_NS
        assert (m["latitude"], m["longitude"], m["altitude"]) == pytest.approx((48.0 + 1e-6 * k, 11.0, 500.5))
        assert m["position_covariance"] == [0.0] * 9 and m["position_covariance_type"] == "UNKNOWN"
        yaw_enu = math.pi / 2 - 0.5            # map yaw minus the transform's rotation
        assert m["heading"] == pytest.approx(0.5)   # clockwise from north
        assert _xy(m["velocity"]) == pytest.approx((10 * math.cos(yaw_enu), 10 * math.sin(yaw_enu)))
        assert m["color"]["g"] == pytest.approx(0.8)   # RTK fixed: green


def test_a_record_the_converter_cannot_read_is_counted_and_the_recording_goes_on(tmp_path):
    rec = _write_scene_run(tmp_path, bad=True)
    assert rec.report()["foxglove"]["unconvertible"] == {"/world/actors": 1, "/udp/EgoState": 1,
                                                          "/world/gnss_fix": 1, "/world/lidar": 1}
    assert rec.bad_batches == 0 and rec.records_in == 60 * 2 + 59 + 6 + 6 + 6 + 4
    got = decode_foxglove(tmp_path / "run.mcap")
    assert len(got["/foxglove/scene"]) == 60 and len(got["/foxglove/gnss_fix"]) == 6
    with open(tmp_path / "run.mcap", "rb") as f:
        counts = Counter(c.topic for _, c, _ in make_reader(f).iter_messages())
    assert counts["/world/actors"] == 61 and counts["/udp/EgoState"] == 61   # the rig's channels keep them all
    assert counts["/world/lidar"] == 1 and counts["/foxglove/lidar"] == 6   # the broken scan kept as it came


def test_closest_points_of_two_boxes_are_as_far_apart_as_the_worlds_footprint_distance():
    rng = random.Random(13)
    n = 0
    for _ in range(5000):
        a, b = ((rng.uniform(-8, 8), rng.uniform(-8, 8), rng.uniform(-4, 4), rng.uniform(0.3, 6), rng.uniform(0.3, 3))
                for _ in range(2))
        d = footprint_distance_m(Footprint(*a), Footprint(*b))
        if d <= 0.0:
            continue
        p, q, got = closest_points(a, b)
        n += 1
        assert got == pytest.approx(d, abs=1e-9) and math.dist(p, q) == pytest.approx(d, abs=1e-9)
        assert footprint_distance_m(Footprint(p[0], p[1], 0.0, 1e-9, 1e-9), Footprint(*a)) < 1e-6
        assert footprint_distance_m(Footprint(q[0], q[1], 0.0, 1e-9, 1e-9), Footprint(*b)) < 1e-6
    assert n > 3000


def test_the_layout_has_a_3d_panel_of_the_scene_and_in_vve_runs_a_map_panel_of_the_fixes(tmp_path):
    _write_scene_run(tmp_path)
    rec = read_recording(tmp_path / "run.mcap")
    plain = foxglove_layout([1])
    vve = foxglove_layout([1], gnss=True, enu=True)
    assert "3D!scene" in plain["configById"] and "map!gnss" not in plain["configById"]
    assert layout_topics(plain) == list(SCENE_TOPICS)
    assert layout_topics(vve) == [*SCENE_TOPICS, VVE_FRAME_TOPIC, GNSS_FIX_TOPIC]
    three_d = vve["configById"]["3D!scene"]
    assert three_d["followTf"] == "ego" and three_d["fixedFrame"] == "map"
    assert vve["configById"]["map!gnss"]["followTopic"] == GNSS_FIX_TOPIC
    foxglove_problems = lambda layout, r: [p for p in check_layout(layout, r) if p.startswith("/foxglove/")]
    assert foxglove_problems(vve, rec) == []   # (the plots' topics are not in this small recording)
    assert foxglove_problems(vve, read_recording(_no_fix_copy(tmp_path))) == [   # no actors, not VVE
        f"{t}: topic is not in the recording" for t in ("/foxglove/scene", VVE_FRAME_TOPIC, GNSS_FIX_TOPIC)]
    assert "3D!scene" not in foxglove_layout([1], scene=False)["configById"]   # a recording without them


def _no_fix_copy(tmp_path: Path) -> Path:
    run = tmp_path / "plain"
    run.mkdir()
    rec = McapRecorder(run, wall_t0_ns=T0_NS, foxglove=FoxgloveScene(SCENARIO, None, T0_NS))
    rec.add_batch("ecu", encode_records([("/udp/EgoState", 0, json.dumps(
        {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0}).encode())]))
    rec.close()
    return run / "run.mcap"


# --- end to end: real runs ----------------------------------------------------------------------------

def _rig_json(path: Path) -> dict[str, list[tuple[int, dict]]]:
    out: dict[str, list[tuple[int, dict]]] = defaultdict(list)
    with open(path, "rb") as f:
        for _s, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                out[channel.topic].append((message.publish_time, json.loads(message.data)))
    return out


@pytest.mark.e2e
def test_every_foxglove_message_of_a_real_run_decodes_and_shows_what_the_world_recorded(fars145_safe):
    run = fars145_safe
    assert run.returncode == 0, run.stderr[-3000:]
    got = decode_foxglove(run.out / "run.mcap")
    rig = _rig_json(run.out / "run.mcap")
    s = run.summary
    counts = {t: len(v) for t, v in got.items()}
    print(f"\n[foxglove] fars145: {counts}; recorder {s['recorder']['cpu_us_per_record_in']} us CPU per record")
    assert set(got) == {"/foxglove/map", "/foxglove/scene", "/foxglove/tf"}   # not VVE: no fixes, no enu frame
    assert s["recorder"]["foxglove"]["unconvertible"] == {}
    assert counts["/foxglove/scene"] == len(rig["/world/actors"])
    assert counts["/foxglove/tf"] == len(rig["/udp/EgoState"])
    # every actor's box where the world put it, at the world's tick
    actors = {t: m["actors"] for t, m in rig["/world/actors"]}
    for _lt, pt, m in got["/foxglove/scene"][::50]:
        ents = _entities(m)
        for a in actors[pt]:
            cube = ents[f"actor/{a['actor_id']}"]["cubes"][0]
            assert _xy(cube["pose"]["position"]) == pytest.approx((a["x_m"], a["y_m"]), abs=1e-9)
    # the minimum-distance line at the end: the world's minimum, at its time, as long as it says
    last = _entities(got["/foxglove/scene"][-1][2])["distance/minimum"]
    text = last["texts"][0]["text"]
    m = re.fullmatch(r"minimum distance ([\d.]+) m \(VRU 1\), t = ([\d.]+) s", text)
    assert m, text
    assert float(m.group(1)) == pytest.approx(s["min_distance_m"], abs=0.005)
    assert float(m.group(2)) == pytest.approx(s["vru"]["1"]["min_distance_t_s"], abs=0.005)
    p, q = (_xy(pt) for pt in last["lines"][0]["points"])
    print(f"[foxglove] minimum-distance line {math.dist(p, q):.4f} m, the world's {s['min_distance_m']:.4f} m")
    assert math.dist(p, q) == pytest.approx(s["min_distance_m"], abs=0.02)
    # the report's layout: the 3D panel's topics are in the recording
    rec = read_recording(run.out / "run.mcap")
    layout = foxglove_layout([1])
    assert check_layout(layout, rec) == [] and "3D!scene" in layout["configById"]


@pytest.fixture(scope="module")
def vve_replay(rig, tmp_path_factory):
    return rig.up(tmp_path_factory.mktemp("vve_foxglove") / "run", "--scenario", "fars145", "--vve",
                  "--trace", str(CAR_DRIVE), "--quiet")


@pytest.mark.e2e
def test_a_vve_runs_fixes_are_location_fixes_and_the_layout_maps_them(vve_replay, tmp_path):
    run = vve_replay
    assert run.returncode == 0, run.stderr[-3000:]
    got = decode_foxglove(run.out / "run.mcap")
    rig = _rig_json(run.out / "run.mcap")
    placed = rig["/world/gnss_fix"]
    fixes = got["/foxglove/gnss_fix"]
    print(f"\n[foxglove] VVE replay: {len(fixes)} location fixes, {len(got['/foxglove/scene'])} scene updates")
    assert len(fixes) == len(placed) >= 5
    for (t_fix, f), (_lt, pt, m) in zip(placed, fixes):
        assert pt == t_fix
        assert (m["latitude"], m["longitude"], m["altitude"]) == (f["lat_deg"], f["lon_deg"], f["height_m"])
        assert 0.0 <= m["heading"] < 2 * math.pi
    tf = run.summary["vve"]["transform"] if "transform" in run.summary.get("vve", {}) else \
        json.loads((run.out / "config.json").read_text())["options"]["vve"]["transform"]
    [(_, _, static)] = got["/foxglove/tf_static"]
    assert _yaw(static["rotation"]) == pytest.approx(tf["rotation_rad"])
    from rig.report import report
    result = report(run.out, tmp_path / "report", progress=None)
    # (a replay has no plant: the plots of /telemetry/plant stay empty, as before)
    assert [p for p in result["layout_problems"] if not p.startswith("/telemetry/plant.")] == []
    layout = json.loads((tmp_path / "report" / "foxglove_layout.json").read_text())
    assert {"3D!scene", "map!gnss"} <= set(layout["configById"])
    assert layout["configById"]["map!gnss"]["followTopic"] == GNSS_FIX_TOPIC


def test_a_lidar_scan_is_drawn_where_the_sensor_saw_it(tmp_path):
    """/foxglove/lidar holds the wire's points (1 cm steps) as float32 in the sensor frame, posed at
    the sensor in ``map``: turned by the pose they lie on the pedestrian's box or the ground."""
    import base64
    import numpy as np
    _write_scene_run(tmp_path, ticks=20)
    (log_ns, pub_ns, cloud), _ = decode_foxglove(tmp_path / "run.mcap")["/foxglove/lidar"]
    raw = _scan_record(5)
    wire = np.frombuffer(base64.b64decode(raw["points_b64"]), dtype=[("x", "<i2"), ("y", "<i2"), ("z", "<i2"),
                                                                      ("ring", "u1")])
    assert pub_ns == 5 * TICK_NS and log_ns == T0_NS + pub_ns and cloud["frame_id"] == "map"
    assert [f["name"] for f in cloud["fields"]] == ["x", "y", "z", "ring"] and cloud["point_stride"] == 13
    pts = np.frombuffer(base64.b64decode(cloud["data"]), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                                ("ring", "u1")])
    assert len(pts) == raw["count"] == len(wire) > 100
    for k in ("x", "y", "z"):
        np.testing.assert_allclose(pts[k], wire[k] * 0.01, atol=1e-5)
    sx, sy, sz, syaw = raw["sensor_pose"]
    pose = cloud["pose"]
    assert (pose["position"]["x"], pose["position"]["y"], pose["position"]["z"]) == pytest.approx((sx, sy, sz))
    assert _yaw(pose["orientation"]) == pytest.approx(syaw)
    c, s = math.cos(syaw), math.sin(syaw)
    mx, my, mz = sx + c * pts["x"] - s * pts["y"], sy + s * pts["x"] + c * pts["y"], sz + pts["z"]
    px, py, _ = _ped(5)
    on_ped = (np.abs(mx - px) <= 0.35) & (np.abs(my - py) <= 0.35) & (mz <= 1.85)   # 0.1 m: 5 sigma of range noise
    assert on_ped.sum() > 0 and np.all(on_ped | (np.abs(mz) < 0.1))   # the pedestrian or the ground
