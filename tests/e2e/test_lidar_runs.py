"""The LiDAR in the rig (issue 17) as a user runs it: ``rig up --sensor lidar``. The world sends its
virtual LiDAR's scans as PointCloud datagrams, the ECU's perception turns them into the object list
the safety layer acts on, and the recording holds the scans as Foxglove point clouds and the ECU's
tracks, each decoded here with the schema stored in the file."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from google.protobuf import descriptor_pool, message_factory
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader

pytestmark = pytest.mark.e2e


def _decode(path, topics):
    """{topic: [(publish_time, message)]} of protobuf channels, parsed with the file's own schema."""
    out, classes = {t: [] for t in topics}, {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=list(topics)):
            cls = classes.get(schema.id)
            if cls is None:
                pool = descriptor_pool.DescriptorPool()
                for fd in FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(fd)
                cls = classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            out[channel.topic].append((message.publish_time, cls.FromString(message.data)))
    return out


def _json(path, topic):
    with open(path, "rb") as f:
        return [(m.publish_time, json.loads(m.data)) for _s, _c, m in make_reader(f).iter_messages(topics=[topic])]


def test_fars145_with_the_lidar_pipeline_sees_the_bicyclist_and_the_safety_layer_holds(tmp_path, rig):
    run = rig.up(tmp_path / "lidar", "--scenario", "fars145", "--sensor", "lidar")
    assert run.returncode == 0 and run.summary["verdict"] == "pass", run.stdout[-3000:]
    sensor = run.summary["sensor"]
    assert sensor["kind"] == "lidar" and sensor["lidar"]["channels"] == 16
    pe = sensor["perception"]
    assert pe["scans"] >= 100 and pe["incomplete_scans"] == pe["scans_without_pose"] == pe["bad_points"] == 0
    assert pe["processing_ms"]["p99"] is not None and "the ECU's perception of" in run.stdout
    udp = run.summary["links"]["udp"]
    assert udp["PointCloud"]["sent"] == udp["PointCloud"]["received"] > pe["scans"]   # many per scan, none lost
    assert "ObjectList" not in udp   # the world sends no object list with the LiDAR
    mcap = run.out / "run.mcap"
    clouds = _decode(mcap, ["/foxglove/lidar", "/foxglove/perception"])
    assert len(clouds["/foxglove/lidar"]) == sensor["lidar"]["scans"]   # every scan recorded
    _t, cloud = clouds["/foxglove/lidar"][len(clouds["/foxglove/lidar"]) // 2]
    assert cloud.DESCRIPTOR.full_name == "foxglove.PointCloud" and cloud.frame_id == "map"
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "ring"] and cloud.point_stride == 13
    pts = np.frombuffer(cloud.data, dtype=np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "u1")]))
    assert len(pts) > 3000
    # the ground, seen from the roof: the lowest points lie mount_z_m below the sensor
    assert abs(np.median(pts["z"][pts["ring"] == 0]) + 1.9) < 0.1
    assert _json(mcap, "/world/lidar") == []            # written once, as the Foxglove cloud
    # the ECU's tracks: the bicyclist is tracked within 0.5 m of where the world has it
    truth = {t: {a["actor_id"]: a for a in d["actors"]} for t, d in _json(mcap, "/world/actors")}
    errors = []
    for t, d in _json(mcap, "/ecu/perception"):
        bike = truth.get(t, {}).get(1)
        if bike is None or not bike["active"]:
            continue
        near = [math.hypot(o["x_m"] - bike["x_m"], o["y_m"] - bike["y_m"]) for o in d["objects"]]
        if near and min(near) < 2.0:
            errors.append(min(near))
    assert len(errors) > 40 and float(np.median(errors)) < 0.5, (len(errors), errors[:10])
    assert len(clouds["/foxglove/perception"]) == pe["scans"]


def test_two_lockstep_lidar_runs_record_the_same_scans_and_tracks(tmp_path, rig):
    runs = [rig.up(tmp_path / f"r{k}", "--scenario", "fars310", "--sensor", "lidar") for k in range(2)]
    for run in runs:
        assert run.returncode in (0, 1), run.stdout[-2000:]
    a, b = (_decode(r.out / "run.mcap", ["/foxglove/lidar"])["/foxglove/lidar"] for r in runs)
    assert len(a) == len(b) > 50
    assert all(ta == tb and ma.data == mb.data for (ta, ma), (tb, mb) in zip(a, b))
    strip = lambda recs: [(t, {k: v for k, v in d.items() if not k.endswith("_time_us")}) for t, d in recs]
    assert strip(_json(runs[0].out / "run.mcap", "/ecu/perception")) == \
        strip(_json(runs[1].out / "run.mcap", "/ecu/perception"))
