"""The ECU's object list from the LiDAR (ecu/lidar_objects.py): a real scan of the virtual LiDAR,
split into PointCloud datagrams and encoded and decoded as on the wire, gathered back into the
scan, placed in the map with the ECU's own pose of the scan's time, and tracked; lost parts and
unknown poses are counted, never fatal."""
from __future__ import annotations

import math

import pytest

from ecu.interfaces import EgoState
from ecu.lidar_objects import LidarObjectSource
from runtime.scenario import LidarSpec
from transport import udp_codec as u
from virtual_env.geometry import Footprint
from virtual_env.lidar import VirtualLidar, prism_of_footprint

SPEC = LidarSpec()
DT_NS = 100_000_000   # 10 Hz


def _ego_at(k: int) -> EgoState:
    return EgoState(t_s=k * 0.1, x_m=10.0 + 1.0 * k, y_m=-3.0, yaw_rad=0.2, speed_mps=10.0)


def _ped_at(k: int) -> Footprint:
    return Footprint(30.0, 6.0 - 0.14 * k, -math.pi / 2, 0.5, 0.5)   # crossing at 1.4 m/s


def _datagrams(lidar: VirtualLidar, k: int, pose_ns: int) -> list[tuple[u.Header, u.PointCloud]]:
    e = _ego_at(k)
    scan = lidar.scan(Footprint(e.x_m, e.y_m, e.yaw_rad, 4.8, 1.9), [prism_of_footprint(_ped_at(k), 1.75, 7)])
    parts = u.PointCloud.split(k, pose_ns, u.PointCloud.points_of(scan.points_m, scan.ring))
    return [u.decode(u.encode(p, i, k * DT_NS)) for i, p in enumerate(parts)]


def test_a_scan_becomes_a_tracked_pedestrian_where_the_world_has_it():
    src, lidar = LidarObjectSource(SPEC), VirtualLidar(SPEC, seed=1)
    got = None
    for k in range(20):
        src.ego_sent(k * DT_NS, _ego_at(k))
        for header, msg in _datagrams(lidar, k, k * DT_NS):
            out = src.on_part(header, msg)
        assert out is not None   # the scan's last part completes it
        got = out
    (ped,) = got
    truth = _ped_at(19)
    assert ped.kind == "pedestrian" and ped.t_s == pytest.approx(1.9)
    assert math.hypot(ped.x_m - truth.x_m, ped.y_m - truth.y_m) < 0.3
    assert math.hypot(ped.vx_mps, ped.vy_mps + 1.4) < 0.3
    s = src.summary()
    assert s["scans"] == 20 and s["incomplete_scans"] == s["scans_without_pose"] == s["bad_points"] == 0
    assert s["processing_ms"]["p99"] is not None and s["processing_cpu_ms"]["median"] is not None


def test_a_scan_missing_a_part_and_one_without_its_pose_are_counted():
    src, lidar = LidarObjectSource(SPEC), VirtualLidar(SPEC, seed=2)
    src.ego_sent(0, _ego_at(0))
    first = _datagrams(lidar, 0, 0)
    assert len(first) > 2
    for header, msg in first[:-1]:          # the last part is lost
        assert src.on_part(header, msg) is None
    src.ego_sent(DT_NS, _ego_at(1))
    for header, msg in _datagrams(lidar, 1, DT_NS):
        out = src.on_part(header, msg)
    assert out is not None and src.incomplete == 1
    for header, msg in _datagrams(lidar, 2, 5 * DT_NS):   # a pose the ECU never sent
        out = src.on_part(header, msg)
    assert out is None and src.no_pose == 1 and src.scans == 1


def test_the_sensor_pose_is_the_mount_turned_with_the_ego():
    src = LidarObjectSource(LidarSpec(mount_x_m=2.0, mount_y_m=0.5, mount_z_m=1.7, mount_yaw_rad=0.1))
    x, y, z, yaw = src.sensor_pose(1.0, 2.0, math.pi / 2)
    assert (x, y, z, yaw) == pytest.approx((1.0 - 0.5, 2.0 + 2.0, 1.7, math.pi / 2 + 0.1))
