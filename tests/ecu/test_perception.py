"""The ECU's LiDAR perception (ecu.perception) on synthetic scans of boxes on flat ground.

The scans come from the small ray caster below (not the world's ``virtual_env.lidar``, so these
tests check the perception against an independent model of the sensor): a 16-channel scanner
(-15..+15 deg, 900 azimuths) at 1.9 m, every ray's first hit on the ground plane or on an
oriented box standing on it (slab method), 2 cm Gaussian range noise, the points in the sensor
frame.
"""
from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from ecu.interfaces import TrackedObject
from ecu.perception import LidarPerception, PerceptionConfig
from ecu.perception.box_fit import Boxes, complete_boxes, fit_boxes
from ecu.perception.classify import classify
from ecu.perception.clustering import cluster_points, euclidean_clusters, voxel_downsample
from ecu.perception.ground import non_ground_mask, plane_from_mount
from ecu.perception.tracker import MultiObjectTracker

MOUNT_M = 1.9
ELEVATIONS_RAD = np.radians(np.linspace(-15.0, 15.0, 16))
AZIMUTHS_RAD = np.radians(np.arange(900) * 0.4 - 180.0)
GROUND = -1


@dataclass(frozen=True)
class Solid:
    """A box standing on the ground (map frame): centre, heading of its length, size."""

    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    height_m: float


def pedestrian(x, y, yaw=0.0):
    return Solid(x, y, yaw, 0.5, 0.5, 1.75)


def bicyclist(x, y, yaw=0.0):
    return Solid(x, y, yaw, 1.8, 0.6, 1.75)


def vehicle(x, y, yaw=0.0):
    return Solid(x, y, yaw, 4.5, 1.8, 1.5)


def wall(x, y, yaw, length=20.0, height=3.0):
    return Solid(x, y, yaw, length, 0.3, height)


def scan(solids, pose=(0.0, 0.0, MOUNT_M, 0.0), rng=None, noise_m=0.02, range_m=100.0):
    """(points (N, 3) float32 in the sensor frame, ring (N,) uint8, label (N,): the solid's index
    or GROUND) of one scan from the sensor at ``pose`` = (x, y, z, yaw) in the map frame."""
    rng = rng if rng is not None else np.random.default_rng(0)
    sx, sy, sz, syaw = pose
    el, az = np.meshgrid(ELEVATIONS_RAD, AZIMUTHS_RAD)            # (A, C)
    ring = np.broadcast_to(np.arange(16, dtype=np.uint8), el.shape).ravel()
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    best = np.where(d[:, 2] < 0.0, sz / np.maximum(-d[:, 2], 1e-12), np.inf)   # ground, slant range
    label = np.full(len(d), GROUND)
    for i, s in enumerate(solids):
        # the solid in the sensor frame, then the rays in the solid's frame
        c, si = math.cos(syaw), math.sin(syaw)
        cx, cy = c * (s.x_m - sx) + si * (s.y_m - sy), -si * (s.x_m - sx) + c * (s.y_m - sy)
        psi = s.yaw_rad - syaw
        cp, sp = math.cos(psi), math.sin(psi)
        o = np.array([-(cp * cx + sp * cy), -(-sp * cx + cp * cy), sz - 0.5 * s.height_m])
        dd = np.stack([cp * d[:, 0] + sp * d[:, 1], -sp * d[:, 0] + cp * d[:, 1], d[:, 2]], axis=1)
        half = np.array([s.length_m, s.width_m, s.height_m]) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - o) / dd, (half - o) / dd
        t_near = np.nanmax(np.minimum(t1, t2), axis=1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (t_near <= t_far) & (t_near > 0.0) & (t_near < best)
        best[hit], label[hit] = t_near[hit], i
    keep = best <= range_m
    r = best[keep] + rng.normal(0.0, noise_m, keep.sum())
    return (d[keep] * r[:, None]).astype(np.float32), ring[keep].copy(), label[keep]


def true_height(points, pose):
    return points[:, 2].astype(float) + pose[2]


def angle_mod_pi(a):
    return (a + 0.5 * math.pi) % math.pi - 0.5 * math.pi


def run_scans(perception, frames, pose=(0.0, 0.0, MOUNT_M, 0.0), dt_s=0.1, seed=0):
    """``frames``: a list of solid lists, one per scan; the outputs, one list per scan."""
    rng = np.random.default_rng(seed)
    outputs = []
    for k, solids in enumerate(frames):
        points, ring, _ = scan(solids, pose, rng)
        outputs.append(perception.process(points, ring, pose, k * dt_s))
    return outputs


# --- ground ---------------------------------------------------------------------------------------

def test_ground_removal_removes_every_ground_return_and_keeps_the_objects():
    pose = (5.0, -3.0, MOUNT_M, 0.7)
    solids = [pedestrian(12.0, 2.0), vehicle(20.0, 10.0, 0.3), bicyclist(-4.0, -9.0, 2.0)]
    points, _, labels = scan(solids, pose)
    keep, height = non_ground_mask(points.astype(float), plane_from_mount(pose[2]), 0.2)
    assert np.count_nonzero(labels == GROUND) > 5000
    assert not keep[labels == GROUND].any()                 # every ground return removed
    above = (labels != GROUND) & (true_height(points, pose) > 0.25)
    assert above.sum() > 200 and keep[above].all()           # every object return above 0.25 m kept
    np.testing.assert_allclose(height, true_height(points, pose), atol=1e-5)


def test_ground_removal_takes_any_plane_and_the_region_of_interest():
    # a plane through z = -1 at y = 0, rising 0.1 rad towards +y (a fitted plane could be this)
    tilted = np.array([0.0, -math.sin(0.1), math.cos(0.1), math.cos(0.1)])
    pts = np.array([[1.0, 0.0, 0.0], [5.0, 10.0, 0.0], [70.0, 0.0, 0.0], [0.5, 0.0, 0.0], [10.0, 0.0, 5.0]])
    keep, h = non_ground_mask(pts, tilted, 0.2, max_height_m=4.0, max_range_m=60.0, min_range_m=0.8)
    # kept; on the rising ground; too far; too near; too high
    assert keep.tolist() == [True, False, False, False, False]
    assert h[0] == pytest.approx(math.cos(0.1))
    assert h[1] == pytest.approx(math.cos(0.1) - 10.0 * math.sin(0.1))


# --- clustering -----------------------------------------------------------------------------------

def _clusters_of(solids, pose=(0.0, 0.0, MOUNT_M, 0.0)):
    points, _, labels = scan(solids, pose)
    keep, height = non_ground_mask(points.astype(float), plane_from_mount(pose[2]), 0.2)
    obj = np.column_stack([points[keep, :2], height[keep]])
    return cluster_points(obj, 0.1, 0.6, 3), labels[keep]


def test_clustering_separates_two_pedestrians_1_5_m_apart_and_keeps_a_vehicle_whole():
    clusters, truth = _clusters_of([pedestrian(8.0, -0.75), pedestrian(8.0, 0.75), vehicle(6.0, 9.0, 0.0)])
    per_object = [set(clusters[truth == i].tolist()) for i in range(3)]
    assert all(len(s) == 1 and -1 not in s for s in per_object), per_object   # each object one cluster
    assert len(set.union(*per_object)) == 3                                    # and three apart
    assert set(clusters.tolist()) == set.union(*per_object)                    # nothing else


def test_voxel_downsampling_keeps_the_height_span_and_counts():
    pts = np.array([[0.01, 0.01, 0.5], [0.02, 0.05, 1.5], [0.31, 0.0, 0.7]])
    cells = voxel_downsample(pts[:, :2], pts[:, 2], 0.1)
    assert len(cells.xy_m) == 2 and sorted(cells.n_points.tolist()) == [1, 2]
    two = int(np.argmax(cells.n_points))
    assert (cells.z_min_m[two], cells.z_max_m[two]) == (0.5, 1.5)
    np.testing.assert_allclose(cells.xy_m[two], [0.015, 0.03])
    assert cells.cell_of_point[0] == cells.cell_of_point[1] != cells.cell_of_point[2]


# --- box fitting ----------------------------------------------------------------------------------

POSE = (5.0, -3.0, MOUNT_M, 0.7)


def in_map(x_s, y_s, pose=POSE):
    """A sensor-frame ground point of ``pose`` in the map frame."""
    c, s = math.cos(pose[3]), math.sin(pose[3])
    return pose[0] + c * x_s - s * y_s, pose[1] + s * x_s + c * y_s


def _raw_box(solid, pose, seed):
    """The L-shape fit of the solid's cluster (sensor frame, no completion)."""
    points, _, _ = scan([solid], pose, np.random.default_rng(seed))
    keep, height = non_ground_mask(points.astype(float), plane_from_mount(pose[2]), 0.2)
    cells = voxel_downsample(points[keep, :2].astype(float), height[keep], 0.1)
    labels = euclidean_clusters(cells.xy_m, 0.6, 3, cells.n_points)
    boxes = fit_boxes(cells.xy_m, labels, cells.z_min_m, cells.z_max_m, cells.n_points)
    assert len(boxes) == 1
    return boxes


@pytest.mark.parametrize("seed", range(5))
def test_box_fit_recovers_a_vehicle_from_an_l_shaped_view(seed):
    # at 20 deg to the boresight, its rear and right faces towards the sensor
    car = vehicle(*in_map(10.0, 8.0), POSE[3] + math.radians(20.0))
    box = _raw_box(car, POSE, seed)
    c, s = math.cos(POSE[3]), math.sin(POSE[3])   # the truth in the sensor frame
    dx, dy = car.x_m - POSE[0], car.y_m - POSE[1]
    centre = (c * dx + s * dy, -s * dx + c * dy)
    assert abs(math.degrees(angle_mod_pi(box.yaw_rad[0] - math.radians(20.0)))) < 3.0
    assert math.dist(box.centre_m[0], centre) < 0.3
    assert box.length_m[0] == pytest.approx(4.5, abs=0.3) and box.width_m[0] == pytest.approx(1.8, abs=0.3)
    assert box.z_max_m[0] <= 1.5 + 0.05 and box.yaw_reliable[0]
    # the whole stage: map frame, classified, completed (nothing to complete here)
    boxes, kinds = LidarPerception().detect(scan([car], POSE, np.random.default_rng(seed))[0], POSE)
    assert kinds.tolist() == ["vehicle"]
    assert abs(math.degrees(angle_mod_pi(boxes.yaw_rad[0] - car.yaw_rad))) < 3.0
    assert math.dist(boxes.centre_m[0], (car.x_m, car.y_m)) < 0.3


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("view", ["rear", "front", "side"])
def test_box_fit_recovers_a_vehicle_seen_straight_on(view, seed):
    """One face seen: the fit is that face (its centre on it); completed to a vehicle's size away
    from the sensor the box is the car's."""
    x_s, y_s, yaw_s = {"rear": (12.0, 0.0, 0.0), "front": (15.0, 0.0, math.pi), "side": (0.0, 8.0, 0.0)}[view]
    car = vehicle(*in_map(x_s, y_s), POSE[3] + yaw_s)
    box = _raw_box(car, POSE, seed)
    # the visible face (and some roof: the channel that passes over the face reaches the roof):
    # a thin box whose near edge is the face
    away = np.array([1.0, 0.0]) if view != "side" else np.array([0.0, 1.0])   # from the sensor, across the face
    face = np.array([x_s, y_s]) - away * (2.25 if view != "side" else 0.9)
    depth, lateral = (box.centre_m[0] - face) @ away, (box.centre_m[0] - face) @ away[::-1]
    assert box.width_m[0] < 0.8 and abs(depth - box.width_m[0] / 2) < 0.1 and abs(lateral) < 0.15
    boxes, kinds = LidarPerception().detect(scan([car], POSE, np.random.default_rng(seed))[0], POSE)
    assert kinds.tolist() == ["vehicle"]
    assert abs(math.degrees(angle_mod_pi(boxes.yaw_rad[0] - car.yaw_rad))) < 3.0
    assert math.dist(boxes.centre_m[0], (car.x_m, car.y_m)) < 0.3
    assert (boxes.length_m[0], boxes.width_m[0]) == pytest.approx((4.5, 1.8), abs=0.1)


def test_box_fit_degenerates_gracefully_for_tiny_clusters():
    xy = np.array([[3.0, 1.0], [8.0, 2.0], [8.05, 2.02], [8.2, 2.1], [8.1, 2.3]])
    labels = np.array([0, 1, 1, 2, 2])
    boxes = fit_boxes(xy, labels, np.zeros(5), np.full(5, 1.7), np.ones(5, dtype=int), min_extent_m=0.1)
    assert len(boxes) == 3 and np.isfinite(boxes.centre_m).all() and np.isfinite(boxes.yaw_rad).all()
    assert (boxes.length_m >= boxes.width_m).all() and (boxes.width_m >= 0.1).all()
    assert not boxes.yaw_reliable.any()
    np.testing.assert_allclose(boxes.centre_m[0], [3.0, 1.0])
    assert boxes.n_points.tolist() == [1, 2, 2]
    # a pedestrian's box grows to a pedestrian's size, away from the sensor
    grown = complete_boxes(boxes.select([0]), [0.5], [0.5])
    assert (grown.length_m[0], grown.width_m[0]) == (0.5, 0.5)
    assert math.hypot(*grown.centre_m[0]) > math.hypot(3.0, 1.0)
    assert fit_boxes(xy, np.full(5, -1), np.zeros(5), np.ones(5), np.ones(5, dtype=int)).centre_m.shape == (0, 2)


# --- classification -------------------------------------------------------------------------------

CLASSES = dict(min_height_m=0.5, pedestrian_max_length_m=1.0, bicyclist_max_length_m=2.4,
               bicyclist_max_width_m=1.0, bicyclist_min_height_m=1.6, vehicle_max_width_m=3.0)


def test_classification_of_full_view_boxes():
    kinds = classify([0.5, 1.8, 4.5, 0.6, 4.0, 6.0], [0.5, 0.6, 1.8, 0.4, 3.5, 2.0],
                     [1.75, 1.75, 1.5, 0.3, 1.5, 2.8], **CLASSES)
    assert kinds.tolist() == ["pedestrian", "bicyclist", "vehicle", "unknown", "unknown", "vehicle"]
    # a car's face alone (about a bicycle long, but lower than a rider): a vehicle
    assert classify([1.8], [0.05], [1.4], **CLASSES).tolist() == ["vehicle"]


def test_classification_from_scans():
    solids = [pedestrian(*in_map(8.0, 3.0)), bicyclist(*in_map(9.0, -3.0), POSE[3] + 0.8),
              vehicle(*in_map(14.0, 9.0), POSE[3] + 0.3)]
    boxes, kinds = LidarPerception().detect(scan(solids, POSE)[0], POSE)
    found = {}
    for solid, kind in zip(solids, ("pedestrian", "bicyclist", "vehicle")):
        i = int(np.argmin(np.hypot(boxes.centre_m[:, 0] - solid.x_m, boxes.centre_m[:, 1] - solid.y_m)))
        assert math.dist(boxes.centre_m[i], (solid.x_m, solid.y_m)) < 0.3
        found[kind] = kinds[i]
    assert found == {"pedestrian": "pedestrian", "bicyclist": "bicyclist", "vehicle": "vehicle"}
    assert len(boxes) == 3


# --- tracking -------------------------------------------------------------------------------------

def test_a_walking_pedestrian_is_one_track_with_its_velocity():
    pose = (2.0, -1.0, MOUNT_M, 0.4)
    c, s = math.cos(pose[3]), math.sin(pose[3])
    x0, y0 = in_map(10.0, -2.1, pose)
    vx, vy = -s * 1.4, c * 1.4                      # across the boresight, 10 m ahead
    truth = [(x0 + vx * 0.1 * k, y0 + vy * 0.1 * k) for k in range(31)]
    perception = LidarPerception()
    outputs = run_scans(perception, [[pedestrian(x, y, math.atan2(vy, vx))] for x, y in truth], pose)
    confirm = perception.config.confirm_hits
    assert all(out == [] for out in outputs[:confirm - 1])
    assert all(len(out) == 1 for out in outputs[confirm - 1:])
    assert {out[0].object_id for out in outputs[confirm - 1:]} == {1}
    pos_err = [math.dist((o.x_m, o.y_m), p) for out, p in zip(outputs, truth) for o in out]
    vel_err = [math.hypot(out[0].vx_mps - vx, out[0].vy_mps - vy) for out in outputs[10:]]
    assert max(pos_err) < 0.2, max(pos_err)
    assert max(vel_err) < 0.2, max(vel_err)
    last = outputs[-1][0]
    assert last.kind == "pedestrian" and last.t_s == pytest.approx(3.0)
    assert abs(math.degrees(last.yaw_rad - math.atan2(vy, vx))) < 10.0    # from the velocity: not 180 deg off
    assert (last.length_m, last.width_m) == pytest.approx((0.5, 0.5), abs=0.15)
    assert isinstance(last, TrackedObject)


def test_a_track_is_confirmed_after_m_scans_and_deleted_after_k_misses():
    cfg = PerceptionConfig(confirm_hits=4, max_misses=3)
    perception = LidarPerception(cfg)
    standing = [pedestrian(9.0, 1.0)]
    outputs = run_scans(perception, [standing] * 6 + [[]] * 4)
    assert [len(o) for o in outputs] == [0, 0, 0, 1, 1, 1, 1, 1, 0, 0]   # coasts 2 misses, gone at the 3rd
    assert perception.last_stats["tracks_confirmed"] == 0 and perception.last_stats["tracks_tentative"] == 0
    coasting = outputs[7][0]
    assert coasting.t_s == pytest.approx(0.7) and math.dist((coasting.x_m, coasting.y_m), (9.0, 1.0)) < 0.2
    # a tentative track is dropped at its first miss: seen, missed, seen ... never confirmed
    perception.reset()
    assert [len(o) for o in run_scans(perception, [standing, [], standing, [], standing, []] * 2)] == [0] * 12


@pytest.mark.parametrize("seed", range(3))
def test_two_crossing_pedestrians_keep_their_ids(seed):
    """Their paths cross at 60 deg, one a second after the other (0.7 m apart at the closest,
    0.2 m between their bodies: one cluster for a few scans, the other track coasts). Limit: two
    pedestrians in one cluster for max_misses scans or more (walking together) lose a track; it
    comes back with a new id."""
    def at(t, heading_deg):
        h = math.radians(heading_deg)
        return 10.0 + 1.4 * t * math.cos(h), 1.4 * t * math.sin(h)
    times = [0.1 * k - 2.0 for k in range(50)]
    a = [at(t, 60.0) for t in times]
    b = [at(t - 1.0, -60.0) for t in times]
    outputs = run_scans(LidarPerception(), [[pedestrian(*pa), pedestrian(*pb)] for pa, pb in zip(a, b)], seed=seed)
    ids = {"a": set(), "b": set()}
    for out, pa, pb in zip(outputs, a, b):
        for o in out:
            da, db = math.dist((o.x_m, o.y_m), pa), math.dist((o.x_m, o.y_m), pb)
            assert min(da, db) < 0.5
            ids["a" if da < db else "b"].add(o.object_id)
    assert len(ids["a"]) == 1 and len(ids["b"]) == 1 and ids["a"] != ids["b"], ids
    assert all(len(out) == 2 for out in outputs[3:])


def test_the_tracker_runs_filterpy_kalman_filters():
    perception = LidarPerception()
    run_scans(perception, [[vehicle(15.0, 4.0, 0.2)]] * 3)
    tracks = perception.tracker.tracks
    assert len(tracks) == 1 and isinstance(tracks[0].kf, KalmanFilter)
    assert tracks[0].kf.x.shape == (4, 1) and tracks[0].kf.dim_z == 2


def test_a_parked_car_is_a_standing_vehicle():
    out = run_scans(LidarPerception(), [[vehicle(12.0, 6.0, 0.4)]] * 8)[-1]
    assert len(out) == 1 and out[0].kind == "vehicle"
    assert math.hypot(out[0].vx_mps, out[0].vy_mps) < 0.3
    assert abs(math.degrees(angle_mod_pi(out[0].yaw_rad - 0.4))) < 3.0
    assert (out[0].length_m, out[0].width_m) == pytest.approx((4.5, 1.8), abs=0.2)


def test_the_motion_tells_a_far_bicyclist_from_a_car_face():
    """At 25 m a bicyclist's side and a car's rear face are both a thin 1.8 m face whose top the
    channels see at about 1.46 m: each scan says "vehicle". The motion settles it: a bicyclist
    side-on moves along its face, a car seen from behind across it."""
    frames = [[bicyclist(-8.0 + 0.5 * k, 25.0)] for k in range(30)]          # 5 m/s, side-on
    perception = LidarPerception()
    rng = np.random.default_rng(0)
    per_scan = [perception.detect(scan(f, rng=rng)[0], (0, 0, MOUNT_M, 0))[1].tolist() for f in frames[:3]]
    assert per_scan == [["vehicle"]] * 3
    bike = run_scans(perception, frames)[-1]
    assert len(bike) == 1 and bike[0].kind == "bicyclist"
    assert math.dist((bike[0].x_m, bike[0].y_m), (-8.0 + 0.5 * 29, 25.0)) < 0.3
    assert (bike[0].vx_mps, bike[0].vy_mps) == pytest.approx((5.0, 0.0), abs=0.3)
    car = run_scans(LidarPerception(), [[vehicle(22.0 + 0.5 * k, 0.5)] for k in range(30)])[-1]
    assert len(car) == 1 and car[0].kind == "vehicle"
    assert math.dist((car[0].x_m, car[0].y_m), (22.0 + 0.5 * 29, 0.5)) < 0.3


def test_the_tracker_refuses_time_going_back():
    tracker = MultiObjectTracker()
    tracker.step(1.0, Boxes.empty(), [])
    with pytest.raises(ValueError, match="before"):
        tracker.step(0.5, Boxes.empty(), [])


# --- static structure and bad input ---------------------------------------------------------------

def test_a_20_m_wall_and_a_building_give_no_object():
    frames = [[wall(12.0, 0.0, math.pi / 2), Solid(-20.0, 5.0, 0.3, 30.0, 12.0, 15.0)]] * 5
    perception = LidarPerception()
    outputs = run_scans(perception, frames)
    assert all(out == [] for out in outputs)
    assert perception.last_stats["clusters_static"] >= 2 and perception.last_stats["boxes"] == 0
    assert perception.tracker.tracks == []
    # a building's face 47 m off: below 4 m the channels see under 3 m of it (it would pass for a
    # parked car), but its returns above 4 m mark it as structure
    frames = [[Solid(50.0, 0.0, 0.0, 6.0, 6.0, 20.0), pedestrian(30.0, 5.0)]] * 4
    perception = LidarPerception()
    out = run_scans(perception, frames)[-1]
    assert [o.kind for o in out] == ["pedestrian"] and perception.last_stats["clusters_static"] >= 1
    # a pedestrian in front of the wall is still seen
    frames = [[wall(12.0, 0.0, math.pi / 2), pedestrian(9.0, 3.0)]] * 4
    out = run_scans(LidarPerception(), frames)[-1]
    assert len(out) == 1 and out[0].kind == "pedestrian"


def test_an_empty_scan_gives_no_objects():
    perception = LidarPerception()
    assert perception.process(np.zeros((0, 3), np.float32), np.zeros(0, np.uint8), (0, 0, MOUNT_M, 0), 0.0) == []
    assert perception.last_stats["points_in"] == 0 and perception.last_stats["tracks_confirmed"] == 0
    points, ring, _ = scan([])                                      # ground alone
    assert perception.process(points, ring, (0, 0, MOUNT_M, 0), 0.1) == []
    assert perception.last_stats["points_after_ground"] == 0
    for key in ("ground_ms", "cluster_ms", "fit_ms", "track_ms", "total_ms"):
        assert perception.last_stats[key] >= 0.0


def test_bad_points_are_dropped_and_counted_and_bad_scans_skipped():
    perception = LidarPerception()
    solids = [pedestrian(9.0, 1.0)]
    run_scans(perception, [solids] * 3)
    points, ring, _ = scan(solids, rng=np.random.default_rng(7))
    points[::50, 0] = np.nan
    points[1::97, 2] = np.inf
    points[2::89, 1] = -np.inf
    bad = int((~np.isfinite(points).all(axis=1)).sum())
    out = perception.process(points, ring, (0, 0, MOUNT_M, 0), 0.3)
    assert perception.last_stats["points_bad"] == bad > 0 and perception.last_stats["scan_skipped"] == 0
    assert len(out) == 1 and math.dist((out[0].x_m, out[0].y_m), (9.0, 1.0)) < 0.2
    # all points NaN: a scan that saw nothing (the track coasts)
    coasting = perception.process(np.full((100, 3), np.nan, np.float32), None, (0, 0, MOUNT_M, 0), 0.4)
    assert perception.last_stats["points_bad"] == 100 and len(coasting) == 1 and coasting[0].t_s == 0.4
    # a NaN pose, a time that goes back or is not finite: skipped, the last output returned again
    misses = perception.tracker.tracks[0].misses
    for pose, t in (((np.nan, 0, MOUNT_M, 0), 0.5), ((0, 0, MOUNT_M, 0), 0.2), ((0, 0, MOUNT_M, 0), math.inf)):
        assert perception.process(points, ring, pose, t) == coasting
        assert perception.last_stats["scan_skipped"] == 1 and perception.tracker.tracks[0].misses == misses
    with pytest.raises(ValueError, match="points_m"):
        perception.process(np.zeros((5, 4)), None, (0, 0, MOUNT_M, 0), 1.0)
    with pytest.raises(ValueError, match="ring"):
        perception.process(np.zeros((5, 3)), np.zeros(4), (0, 0, MOUNT_M, 0), 1.0)
    with pytest.raises(ValueError, match="sensor_pose"):
        perception.process(np.zeros((5, 3)), None, (0, 0, MOUNT_M), 1.0)


@pytest.mark.parametrize("bad", [dict(voxel_m=-0.1), dict(cluster_distance_m=0.0), dict(min_cluster_points=0),
                                 dict(confirm_hits=2.5), dict(max_range_m=math.nan), dict(gate_m="2"),
                                 dict(vehicle_size_m=(1.8, 4.5)), dict(min_range_m=70.0),
                                 dict(fit_angle_step_deg=60.0), dict(max_misses=True)])
def test_bad_config_is_a_value_error(bad):
    with pytest.raises(ValueError, match="PerceptionConfig"):
        PerceptionConfig(**bad)


def test_reset_starts_over():
    perception = LidarPerception()
    assert run_scans(perception, [[pedestrian(9.0, 1.0)]] * 3)[-1][0].object_id == 1
    perception.reset()
    assert perception.tracker.tracks == [] and perception.last_stats == {}
    assert run_scans(perception, [[pedestrian(9.0, 1.0)]] * 3)[-1][0].object_id == 1


def test_the_package_imports_neither_torch_gymnasium_nor_the_world():
    probe = ("import sys, ecu.perception; print(sorted({m.split('.')[0] for m in sys.modules} & "
             "{'torch', 'gymnasium', 'virtual_env'}))")
    p = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip() == "[]"
