"""The LiDAR perception stage: one scan in, the confirmed object tracks (map frame) out.

Stages, each in its own module (their docstrings give the algorithm, reference and limits):

1. ground (``ground.py``): returns that are not finite are dropped and counted; the rest are
   kept when within ``max_range_m`` horizontally and between ``ground_height_m`` and
   ``max_height_m`` above the flat ground the sensor pose implies (``z = -z_m`` in the sensor
   frame); those above ``max_height_m`` only mark the cells they stand over as tall;
2. cluster (``clustering.py``): ``voxel_m`` ground-plane cells, Euclidean clusters of radius
   ``cluster_distance_m`` of at least ``min_cluster_points`` returns; a cluster with a tall cell
   is static structure (a building's face);
3. fit (``box_fit.py``, ``classify.py``): an L-shape box per cluster; clusters longer than
   ``max_object_length_m`` or taller than ``max_object_height_m`` are static structure (walls,
   buildings) and are dropped; each box is classified from its size and height, then moved
   into the map frame by the sensor pose;
4. track (``tracker.py``): each box completed to the typical size of its track's kind away from
   the sensor, one constant-velocity Kalman filter (filterpy) per track, Hungarian association
   with a gate, M-of-M confirmation, deletion after K misses, the kind a vote over the track's
   boxes.

Frames: the points are in the sensor frame (x along the boresight, y left, z up, origin at the
sensor); ``sensor_pose = (x_m, y_m, z_m, yaw_rad)`` is the sensor in the map frame (ENU, yaw
counter-clockwise from +x, ``z_m`` the mount height above the ground). Stages 1-3 work in the
sensor frame (only the boxes are moved), stage 4 in the map frame.

Bad input is data, not a crash: NaN/inf points are dropped (``last_stats["points_bad"]``); a
scan whose pose or time is not finite, or whose time is not after the last scan's, is skipped
(``last_stats["scan_skipped"] = 1``) and the previous output is returned unchanged. Arrays of
the wrong shape are a caller's bug and raise ValueError.

``last_stats`` (a flat dict of floats, for telemetry) after each :meth:`LidarPerception.process`:
``ground_ms``, ``cluster_ms``, ``fit_ms``, ``track_ms``, ``total_ms`` (``time.perf_counter``);
``points_in``, ``points_bad``, ``points_after_ground``, ``points_after_voxel`` (cells),
``clusters``, ``clusters_static``, ``boxes``, ``tracks_tentative``, ``tracks_confirmed``,
``scan_skipped``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields

import numpy as np

from ecu.interfaces import TrackedObject
from ecu.perception.box_fit import Boxes, complete_boxes, fit_boxes
from ecu.perception.classify import ambiguous, classify, size_caps, size_priors
from ecu.perception.clustering import euclidean_clusters, voxel_downsample
from ecu.perception.ground import non_ground_mask, plane_from_mount
from ecu.perception.tracker import MultiObjectTracker

__all__ = ["PerceptionConfig", "LidarPerception"]


@dataclass(frozen=True)
class PerceptionConfig:
    """Settings of the perception stage; lengths in m, angles in deg, counts in scans or returns."""

    # ground and region of interest
    ground_height_m: float = 0.2          # returns lower than this above the ground are ground
    max_height_m: float = 4.0             # higher returns are not clustered; a cluster under them is structure
    max_range_m: float = 60.0             # region of interest: horizontal distance from the sensor
    min_range_m: float = 0.0              # returns nearer than this are dropped (the ego's own body)
    # clustering
    voxel_m: float = 0.1                  # ground-plane cell size of the downsampling before clustering (0 = off)
    cluster_distance_m: float = 0.6       # Euclidean clustering radius (2D, on the ground plane)
    min_cluster_points: int = 3           # fewer returns are noise
    # box fitting and static structure
    max_object_length_m: float = 7.0      # longer clusters are static structure (walls, buildings), not objects
    max_object_height_m: float = 3.0      # so are taller ones (a building's face)
    fit_angle_step_deg: float = 1.0       # L-shape search step over [0, 90) deg
    fit_min_distance_m: float = 0.05      # the closeness criterion's d0: nearer an edge than this counts alike
    min_yaw_length_m: float = 1.0         # a shorter box has no reliable yaw (a pedestrian's)
    # classification (classify.py) and the size priors of the box completion
    min_object_height_m: float = 0.5      # lower clusters are "unknown"
    pedestrian_max_length_m: float = 1.0  # a box no longer is a pedestrian (and a pedestrian's largest size)
    bicyclist_max_length_m: float = 2.4   # a longer box is a vehicle (and a bicyclist's largest length)
    bicyclist_max_width_m: float = 1.0    # a wider box is a vehicle (and a bicyclist's largest width)
    bicyclist_min_height_m: float = 1.6   # a box between the two: bicyclist if this tall, else a car's face
    vehicle_max_width_m: float = 3.0      # a wider box is "unknown" (and a vehicle's largest width)
    pedestrian_size_m: tuple[float, float] = (0.5, 0.5)   # typical (length, width): the box completion's prior
    bicyclist_size_m: tuple[float, float] = (1.8, 0.6)    # the same for a bicyclist
    vehicle_size_m: tuple[float, float] = (4.5, 1.8)      # and a vehicle (largest length: max_object_length_m)
    # tracking (tracker.py)
    gate_m: float = 2.5                   # a box farther than this from a track's prediction never matches it
    confirm_hits: int = 3                 # M: scans in a row that confirm a track
    max_misses: int = 5                   # K: a confirmed track is deleted at its K-th miss in a row
    accel_std_mps2: float = 2.0           # process noise: white acceleration std
    measurement_std_m: float = 0.15       # box centre std
    initial_speed_std_mps: float = 10.0   # a new track's velocity std (its velocity starts at 0)
    yaw_min_speed_mps: float = 0.5        # faster: yaw from the velocity, else from the box
    pedestrian_max_speed_mps: float = 3.0  # a pedestrian-sized track faster than this votes "bicyclist"
    history_scans: int = 10               # boxes a track's size and kind vote go by

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name.endswith("_size_m"):
                if (not isinstance(v, tuple) or len(v) != 2 or not all(_number(x) and x > 0 for x in v)
                        or v[0] < v[1]):
                    raise ValueError(f"PerceptionConfig.{f.name} must be (length_m, width_m), "
                                     f"length >= width > 0, got {v!r}")
            elif f.type == "int":
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                    raise ValueError(f"PerceptionConfig.{f.name} must be a whole number >= 1, got {v!r}")
            elif not _number(v):
                raise ValueError(f"PerceptionConfig.{f.name} must be a finite number, got {v!r}")
        nonneg = ("ground_height_m", "min_range_m", "voxel_m", "accel_std_mps2", "yaw_min_speed_mps")
        for name in nonneg:
            if getattr(self, name) < 0.0:
                raise ValueError(f"PerceptionConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name not in nonneg and not f.name.endswith("_size_m") and _number(v) and v <= 0:
                raise ValueError(f"PerceptionConfig.{f.name} must be > 0, got {v!r}")
        if not self.min_range_m < self.max_range_m:
            raise ValueError(f"PerceptionConfig: min_range_m ({self.min_range_m}) must be < max_range_m "
                             f"({self.max_range_m})")
        if not self.ground_height_m < self.max_height_m:
            raise ValueError(f"PerceptionConfig: ground_height_m ({self.ground_height_m}) must be < max_height_m "
                             f"({self.max_height_m})")
        if not self.fit_angle_step_deg <= 45.0:
            raise ValueError(f"PerceptionConfig.fit_angle_step_deg must be in (0, 45], "
                             f"got {self.fit_angle_step_deg}")
        if not (self.pedestrian_max_length_m <= self.bicyclist_max_length_m <= self.max_object_length_m
                and self.bicyclist_max_width_m <= self.vehicle_max_width_m):
            raise ValueError("PerceptionConfig: need pedestrian_max_length_m <= bicyclist_max_length_m <= "
                             "max_object_length_m and bicyclist_max_width_m <= vehicle_max_width_m")


def _number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)


class LidarPerception:
    """Scans in (sensor frame), confirmed tracks out (map frame): see the module docstring."""

    def __init__(self, config: PerceptionConfig = PerceptionConfig()) -> None:
        if not isinstance(config, PerceptionConfig):
            raise ValueError(f"config must be a PerceptionConfig, got {type(config).__name__}")
        c = self.config = config
        self._priors = {"pedestrian": c.pedestrian_size_m, "bicyclist": c.bicyclist_size_m,
                        "vehicle": c.vehicle_size_m}
        self._classes = dict(min_height_m=c.min_object_height_m, pedestrian_max_length_m=c.pedestrian_max_length_m,
                             bicyclist_max_length_m=c.bicyclist_max_length_m,
                             bicyclist_max_width_m=c.bicyclist_max_width_m,
                             bicyclist_min_height_m=c.bicyclist_min_height_m,
                             vehicle_max_width_m=c.vehicle_max_width_m)
        caps = size_caps(pedestrian_max_length_m=c.pedestrian_max_length_m,
                         bicyclist_max_length_m=c.bicyclist_max_length_m,
                         bicyclist_max_width_m=c.bicyclist_max_width_m,
                         vehicle_max_length_m=c.max_object_length_m, vehicle_max_width_m=c.vehicle_max_width_m)
        self.tracker = MultiObjectTracker(
            gate_m=c.gate_m, confirm_hits=c.confirm_hits, max_misses=c.max_misses,
            accel_std_mps2=c.accel_std_mps2, measurement_std_m=c.measurement_std_m,
            initial_speed_std_mps=c.initial_speed_std_mps, yaw_min_speed_mps=c.yaw_min_speed_mps,
            history_scans=c.history_scans, pedestrian_max_speed_mps=c.pedestrian_max_speed_mps,
            size_priors_m=self._priors, size_caps_m=caps)
        self.reset()

    def reset(self) -> None:
        """As constructed: no tracks, ids from 1, no last scan."""
        self.tracker.reset()
        self.last_stats: dict[str, float] = {}
        self._last_output: list[TrackedObject] = []

    def process(self, points_m, ring, sensor_pose, t_s: float) -> list[TrackedObject]:
        """The confirmed tracks after the scan ``points_m`` ((N, 3), sensor frame; ``ring`` (N,)
        channel indices, checked for length only) taken from ``sensor_pose`` at ``t_s``."""
        t0 = time.perf_counter()
        pts = np.asarray(points_m)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number):
            raise ValueError(f"points_m must be a numeric (N, 3) array, got shape {pts.shape} of {pts.dtype}")
        if ring is not None and np.shape(ring) != (len(pts),):
            raise ValueError(f"ring must have shape ({len(pts)},), got {np.shape(ring)}")
        try:
            x_s, y_s, z_s, yaw_s = (float(v) for v in sensor_pose)
            t_s = float(t_s)
        except (TypeError, ValueError):
            raise ValueError(f"sensor_pose must be (x_m, y_m, z_m, yaw_rad) and t_s a number, "
                             f"got {sensor_pose!r} and {t_s!r}") from None
        stats = dict.fromkeys(("ground_ms", "cluster_ms", "fit_ms", "track_ms", "total_ms", "points_bad",
                               "points_after_ground", "points_after_voxel", "clusters", "clusters_static",
                               "boxes", "tracks_tentative", "tracks_confirmed", "scan_skipped"), 0.0)
        stats["points_in"] = float(len(pts))
        self.last_stats = stats
        last_t = self.tracker.t_s
        if not all(map(math.isfinite, (x_s, y_s, z_s, yaw_s, t_s))) or (last_t is not None and t_s <= last_t):
            stats["scan_skipped"] = 1.0
            self._count_tracks(stats)
            stats["total_ms"] = (time.perf_counter() - t0) * 1e3
            return list(self._last_output)
        boxes, kinds, either = self._detect(pts, (x_s, y_s, z_s, yaw_s), stats, t0)
        t3 = time.perf_counter()
        objects = self.tracker.step(t_s, boxes, kinds, (x_s, y_s), either)
        self._last_output = objects
        t4 = time.perf_counter()
        self._count_tracks(stats)
        stats.update(track_ms=(t4 - t3) * 1e3, total_ms=(t4 - t0) * 1e3)
        return list(objects)

    def detect(self, points_m, sensor_pose) -> tuple[Boxes, np.ndarray]:
        """Stages 1-3 alone (no tracking, no state): the scan's boxes in the map frame, each
        completed to the typical size of its kind, and their kinds."""
        x_s, y_s, z_s, yaw_s = (float(v) for v in sensor_pose)
        boxes, kinds, _ = self._detect(np.asarray(points_m), (x_s, y_s, z_s, yaw_s), {}, time.perf_counter())
        return complete_boxes(boxes, *size_priors(kinds, self._priors), (x_s, y_s)), kinds

    def _detect(self, pts: np.ndarray, pose, stats: dict, t0: float) -> tuple[Boxes, np.ndarray, np.ndarray]:
        """The visible boxes of a scan (map frame), their kinds and which kinds only the height told."""
        c = self.config
        x_s, y_s, z_s, yaw_s = pose
        finite = np.isfinite(pts[:, 0]) & np.isfinite(pts[:, 1]) & np.isfinite(pts[:, 2])   # (column-wise: faster)
        stats["points_bad"] = float(len(pts) - np.count_nonzero(finite))
        pts = pts[finite] if stats["points_bad"] else pts
        keep, height = non_ground_mask(pts, plane_from_mount(z_s), c.ground_height_m, np.inf,
                                       c.max_range_m, c.min_range_m)
        low = height <= c.max_height_m
        tall_xy = pts[keep & ~low, :2].astype(np.float64)    # above the limit: marks, is not clustered
        keep &= low
        xy, height = pts[keep, :2].astype(np.float64), height[keep]   # sensor frame; height above the ground
        stats["points_after_ground"] = float(len(xy))
        t1 = time.perf_counter()

        cells = voxel_downsample(xy, height, c.voxel_m, tall_xy)
        labels = euclidean_clusters(cells.xy_m, c.cluster_distance_m, c.min_cluster_points, cells.n_points)
        stats["points_after_voxel"] = float(len(cells.xy_m))
        stats["clusters"] = float(labels.max() + 1) if len(labels) else 0.0
        tall = np.zeros(int(stats["clusters"]) + 1, dtype=bool)           # [-1] stays False
        tall[labels[cells.tall & (labels >= 0)]] = True
        labels[tall[labels]] = -1                                          # building faces
        t2 = time.perf_counter()

        boxes = fit_boxes(cells.xy_m, labels, cells.z_min_m, cells.z_max_m, cells.n_points,
                          angle_step_deg=c.fit_angle_step_deg, max_length_m=c.max_object_length_m,
                          min_extent_m=max(c.voxel_m, 0.05), min_yaw_length_m=c.min_yaw_length_m,
                          d0_m=c.fit_min_distance_m)
        boxes = boxes.select(boxes.z_max_m <= c.max_object_height_m)
        stats["clusters_static"] = stats["clusters"] - len(boxes)
        stats["boxes"] = float(len(boxes))
        kinds = classify(boxes.length_m, boxes.width_m, boxes.z_max_m, **self._classes)
        either = ambiguous(boxes.length_m, boxes.width_m, boxes.z_max_m, **self._classes)
        stats.update(ground_ms=(t1 - t0) * 1e3, cluster_ms=(t2 - t1) * 1e3,
                     fit_ms=(time.perf_counter() - t2) * 1e3)
        return boxes.transformed(x_s, y_s, yaw_s), kinds, either

    def _count_tracks(self, stats: dict) -> None:
        confirmed = sum(tr.confirmed for tr in self.tracker.tracks)
        stats["tracks_confirmed"] = float(confirmed)
        stats["tracks_tentative"] = float(len(self.tracker.tracks) - confirmed)
