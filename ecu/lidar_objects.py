"""The ECU's object list from the LiDAR (sensor kind "lidar"): scans in, tracked objects out.

The world sends each scan as PointCloud datagrams (``transport.udp_codec.PointCloud``: the
returns in the sensor frame, split into parts). This module gathers the parts of a scan, places
the sensor in the map with the ECU's own ego pose of the time the scan was taken from (the
datagrams' ``pose_time_ns``, an EgoState the ECU sent: in lockstep and real time alike the ECU
holds that very pose), and hands the points to the perception stage (``ecu.perception``: ground
removal, clustering, box fitting, tracking). Its confirmed tracks are the object list the
controllers see, valid at the scan's time.

Counted, never fatal: a scan that was still missing parts when a newer one completed
(``incomplete``), one whose ego pose the ECU no longer holds (``no_pose``), and the perception's
own bad points (NaN/inf, in its stats). Each scan's processing time, in wall time and in the
thread's CPU time (the difference is time spent preempted on a busy machine), goes into a 10 us
histogram (an hour at 10 Hz would otherwise be 36,000 floats), for the summary's median, p99 and max.
"""
from __future__ import annotations

import math
import time
from collections import deque

import numpy as np

from ecu.interfaces import EgoState, TrackedObject
from ecu.perception import LidarPerception, PerceptionConfig
from runtime.scenario import LidarSpec
from transport import udp_codec

__all__ = ["LidarObjectSource"]

POSE_HISTORY = 200            # ego poses kept (2 s at 100 Hz): a scan older than that has no pose
TIME_BIN_MS = 0.01
TIME_BINS = 20_000            # 0 .. 200 ms; slower scans land in the last bin (max is exact)


class LidarObjectSource:
    """Gathers PointCloud parts into scans and turns each into the ECU's object list."""

    def __init__(self, spec: LidarSpec, config: PerceptionConfig | None = None) -> None:
        self.spec = spec
        self.perception = LidarPerception(config or PerceptionConfig())
        self._poses: deque[tuple[int, float, float, float]] = deque(maxlen=POSE_HISTORY)
        self._parts: dict[int, dict[int, udp_codec.PointCloud]] = {}
        self.scans = 0
        self.incomplete = 0
        self.no_pose = 0
        self.points = 0
        self.max_tracks = 0
        self.bad_points = 0
        self._time_hist = np.zeros(TIME_BINS, dtype=np.int64)
        self._time_max_ms = 0.0
        # the same in this thread's CPU time: the wall time above includes being preempted on a busy
        # machine, this is what the perception itself costs
        self._cpu_hist = np.zeros(TIME_BINS, dtype=np.int64)
        self._cpu_max_ms = 0.0
        self.last_stats: dict = {}

    def ego_sent(self, t_ns: int, ego: EgoState) -> None:
        """The ego pose the ECU sent the world at ``t_ns`` (the world scans from the latest it has)."""
        self._poses.append((int(t_ns), ego.x_m, ego.y_m, ego.yaw_rad))

    def _pose_at(self, t_ns: int) -> tuple[float, float, float] | None:
        for pt_ns, x, y, yaw in reversed(self._poses):
            if pt_ns == t_ns:
                return x, y, yaw
            if pt_ns < t_ns:
                break
        return None

    def sensor_pose(self, x_m: float, y_m: float, yaw_rad: float) -> tuple[float, float, float, float]:
        """The LiDAR's pose (x, y, z, yaw) in the map for an ego pose (its mount in the ego frame)."""
        s = self.spec
        c, si = math.cos(yaw_rad), math.sin(yaw_rad)
        return (x_m + c * s.mount_x_m - si * s.mount_y_m, y_m + si * s.mount_x_m + c * s.mount_y_m,
                s.mount_z_m, yaw_rad + s.mount_yaw_rad)

    def on_part(self, header: udp_codec.Header, msg: udp_codec.PointCloud) -> list[TrackedObject] | None:
        """Take one datagram; when it completes its scan, the scan's objects (else None)."""
        parts, given_up = udp_codec.gather_part(self._parts, msg.scan_id, msg.part, msg.parts, msg)
        if parts is None:
            return None
        self.incomplete += given_up
        pose = self._pose_at(msg.pose_time_ns)
        if pose is None:
            self.no_pose += 1
            return None
        records = np.concatenate([p.points for p in parts])
        t_s = header.sender_time_ns / 1e9
        t0, c0 = time.perf_counter(), time.thread_time()
        objects = self.perception.process(udp_codec.PointCloud.xyz_m(records), records["ring"],
                                          self.sensor_pose(*pose), t_s)
        ms, cpu_ms = (time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3
        self._time_hist[min(int(ms / TIME_BIN_MS), TIME_BINS - 1)] += 1
        self._time_max_ms = max(self._time_max_ms, ms)
        self._cpu_hist[min(int(cpu_ms / TIME_BIN_MS), TIME_BINS - 1)] += 1
        self._cpu_max_ms = max(self._cpu_max_ms, cpu_ms)
        self.scans += 1
        self.points += len(records)
        self.max_tracks = max(self.max_tracks, len(objects))
        self.last_stats = dict(self.perception.last_stats)
        self.bad_points += int(self.last_stats.get("points_bad", 0))
        return objects

    @staticmethod
    def _quantile_ms(hist: np.ndarray, q: float) -> float | None:
        n = int(hist.sum())
        if n == 0:
            return None
        i = int(np.searchsorted(np.cumsum(hist), q * n, side="left"))
        return round((i + 0.5) * TIME_BIN_MS, 3)

    def summary(self) -> dict:
        return {"scans": self.scans, "incomplete_scans": self.incomplete, "scans_without_pose": self.no_pose,
                "mean_points_per_scan": round(self.points / self.scans, 1) if self.scans else None,
                "bad_points": self.bad_points, "max_objects": self.max_tracks,
                "processing_ms": {"median": self._quantile_ms(self._time_hist, 0.5),
                                  "p99": self._quantile_ms(self._time_hist, 0.99),
                                  "max": round(self._time_max_ms, 3) if self.scans else None},
                "processing_cpu_ms": {"median": self._quantile_ms(self._cpu_hist, 0.5),
                                      "p99": self._quantile_ms(self._cpu_hist, 0.99),
                                      "max": round(self._cpu_max_ms, 3) if self.scans else None}}
