"""Multi-object tracking: boxes of successive scans into tracks with ids, velocities, size and kind.

Each track is a linear Kalman filter (``filterpy.kalman.KalmanFilter``) on the constant-velocity
state ``[x, y, vx, vy]`` of its object's centre (map frame), measuring ``[x, y]``:

    x_k = F x_{k-1} + w,  F = [[I, dt I], [0, I]],  w ~ N(0, Q),  Q = piecewise white acceleration
    of std ``accel_std_mps2`` (``filterpy.common.Q_discrete_white_noise``; Bar-Shalom, Li and
    Kirubarajan 2001, "Estimation with Applications to Tracking and Navigation", section 6.3.3);
    z_k = H x_k + v,  H = [I, 0],  v ~ N(0, measurement_std_m^2 I).

Every scan all tracks are predicted to the scan's time (``dt`` from the scan times), and boxes
and tracks are matched one to one by the Hungarian method (``scipy.optimize.linear_sum_assignment``)
on the distance between a track's prediction and a box's centre, a pair farther apart than
``gate_m`` never matching (global nearest neighbour, as SORT: Bewley et al. 2016, "Simple Online
and Realtime Tracking", ICIP). A matched track is updated; a box left over starts a tentative
track (velocity 0 with std ``initial_speed_std_mps``); a tentative track is confirmed after
``confirm_hits`` hits in a row and dropped at its first miss; a confirmed track coasts on its
prediction through misses and is deleted at its ``max_misses``-th miss in a row. Ids are a
running integer from 1.

A box is the visible part of its object, so its centre is not the object's. Each box is grown to
the typical size of the *track's* kind (``box_fit.complete_boxes``: away from the sensor) before
it is compared with that track, so a car's rear face is a car's centre 2.25 m behind it for a
car's track and a bicyclist's 0.3 m for a bicyclist's, scan after scan whatever this scan's
kind; when a track's kind changes, its state moves by the difference, so the filter does not
take the new completion for motion.

What a track reports besides its filter state:

* yaw: the velocity's heading while faster than ``yaw_min_speed_mps``; else the box's yaw, of
  its two directions (a box is known modulo pi) the one nearer the track's last yaw; a box too
  small for a yaw (``Boxes.yaw_reliable``) leaves the yaw as it was;
* size: the largest length and width among the last ``history_scans`` completed boxes, capped by
  the kind's largest size;
* kind: a weighted vote over the last ``history_scans`` boxes ("unknown" counts only when there
  is nothing else; a tie goes to the latest). A part of an object looks smaller than the object,
  never larger, so a vehicle-sized footprint weighs ``STRONG_VOTE`` and a smaller one 1. Once the
  track moves (at least 1 m/s and 3 std of its velocity), the motion votes strongly: a
  pedestrian-sized track faster than ``pedestrian_max_speed_mps`` is a bicyclist, and a box only
  the height told a car's face from a bicyclist's side (``classify.ambiguous``) is the one whose
  heading the velocity follows (a car's face moves across itself, a bicyclist's side along).

Known limits: the centre of a completed box moves when the visible part changes (an object
turning, passing an occluder: the completion assumes the near part is seen), which the filter
takes for motion; a wrong kind puts the centre up to 2 m off; constant velocity lags a braking
or turning object; two objects in one cluster (pedestrians passing close, a group) leave one
track coasting, deleted after ``max_misses`` scans, and may swap ids when they part; a standing
object's kind is what its footprint and height say (a far standing bicyclist seen side-on is a
"vehicle", a car mostly hidden behind another a "pedestrian" or "bicyclist"); a reversing car's
yaw is its velocity's, so 180 deg off.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Sequence

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from ecu.interfaces import TrackedObject
from ecu.perception.box_fit import Boxes, complete_boxes
from runtime.angles import wrap_angle

__all__ = ["Track", "MultiObjectTracker"]

_H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
_NO_MATCH = 1e9
MOTION_CUE_MIN_SPEED_MPS = 1.0   # slower (or below 3 std), a velocity's direction is too noisy to tell a kind by
STRONG_VOTE = 3                  # the vote weight of a vehicle-sized footprint and of the motion cues (else 1)


def _weight(kind: str, ambiguous: bool) -> int:
    """A box's vote weight: a part of an object looks smaller than the object, never larger, so a
    vehicle's footprint is strong evidence and a small one (or one only the height told) weak."""
    return STRONG_VOTE if kind == "vehicle" and not ambiguous else 1


class Track:
    """One tracked object: its filter and what the tracker keeps of its boxes."""

    def __init__(self, track_id: int, kf: KalmanFilter, yaw_rad: float, history: int) -> None:
        self.track_id = track_id
        self.kf = kf
        self.yaw_rad = yaw_rad
        self.hits = 1
        self.misses = 0
        self.confirmed = False
        self.sizes: deque[tuple[float, float]] = deque(maxlen=history)
        self.votes: deque[tuple[str, int]] = deque(maxlen=history)   # (kind, weight)
        self.kind = "unknown"

    @property
    def xy_m(self) -> tuple[float, float]:
        return float(self.kf.x[0, 0]), float(self.kf.x[1, 0])

    @property
    def velocity_mps(self) -> tuple[float, float]:
        return float(self.kf.x[2, 0]), float(self.kf.x[3, 0])

    def vote(self, kind: str, weight: int) -> None:
        """Add this scan's vote; ``self.kind`` becomes the kind of most weight among the recent
        votes ("unknown" only alone), a tie going to the latest."""
        self.votes.append((kind, weight))
        known = [v for v in self.votes if v[0] != "unknown"] or list(self.votes)
        total: dict[str, int] = {}
        for k, w in known:
            total[k] = total.get(k, 0) + w
        best = max(total.values())
        self.kind = next(k for k, _ in reversed(known) if total[k] == best)

    def size_m(self, caps: dict[str, tuple[float, float]], kind: str) -> tuple[float, float]:
        """(length, width): the largest recent extents, capped by ``kind``'s largest size."""
        length = max(s[0] for s in self.sizes)
        width = max(s[1] for s in self.sizes)
        cap_l, cap_w = caps.get(kind, (math.inf, math.inf))
        return min(length, cap_l), min(width, cap_w, length)


class MultiObjectTracker:
    """Visible boxes (map frame) and their kinds per scan in, the confirmed tracks out (module docstring)."""

    def __init__(self, *, gate_m: float = 2.5, confirm_hits: int = 3, max_misses: int = 5,
                 accel_std_mps2: float = 2.0, measurement_std_m: float = 0.15,
                 initial_speed_std_mps: float = 10.0, yaw_min_speed_mps: float = 0.5,
                 history_scans: int = 10, pedestrian_max_speed_mps: float = 3.0,
                 size_priors_m: dict[str, tuple[float, float]] | None = None,
                 size_caps_m: dict[str, tuple[float, float]] | None = None) -> None:
        self.gate_m = gate_m
        self.confirm_hits = confirm_hits
        self.max_misses = max_misses
        self.accel_var = accel_std_mps2 ** 2
        self.r_var = measurement_std_m ** 2
        self.v0_var = initial_speed_std_mps ** 2
        self.yaw_min_speed_mps = yaw_min_speed_mps
        self.history_scans = history_scans
        self.pedestrian_max_speed_mps = pedestrian_max_speed_mps
        self.size_priors_m = dict(size_priors_m or {})
        self.size_caps_m = dict(size_caps_m or {})
        self.reset()

    def reset(self) -> None:
        """No tracks, ids from 1 again, no time."""
        self.tracks: list[Track] = []
        self.t_s: float | None = None
        self._next_id = 1

    def _new_track(self, x_m: float, y_m: float, yaw_rad: float) -> Track:
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.array([[x_m], [y_m], [0.0], [0.0]])
        kf.P = np.diag([self.r_var, self.r_var, self.v0_var, self.v0_var])
        kf.H = _H.copy()
        kf.R = np.eye(2) * self.r_var
        track = Track(self._next_id, kf, yaw_rad, self.history_scans)
        self._next_id += 1
        return track

    def _yaw(self, track: Track, box_yaw: float | None) -> float:
        vx, vy = track.velocity_mps
        if math.hypot(vx, vy) >= self.yaw_min_speed_mps:
            return math.atan2(vy, vx)
        if box_yaw is None:
            return track.yaw_rad
        # the box's yaw is known modulo pi: keep the direction nearer the track's
        if abs(wrap_angle(box_yaw - track.yaw_rad)) <= 0.5 * math.pi:
            return box_yaw
        return wrap_angle(box_yaw + math.pi)

    def _completions(self, boxes: Boxes, sensor_xy_m) -> dict[str, Boxes]:
        """Per kind, the boxes grown to its typical size (``complete_boxes``; "unknown": as
        seen), in one call for all kinds (the boxes tiled once per kind)."""
        kinds, n = list(self.size_priors_m), len(boxes)
        if not kinds:
            return {"unknown": boxes}
        lp = np.repeat([self.size_priors_m[k][0] for k in kinds], n)
        wp = np.repeat([self.size_priors_m[k][1] for k in kinds], n)
        grown = complete_boxes(boxes.tiled(len(kinds)), lp, wp, sensor_xy_m)
        out = {k: grown.select(slice(r * n, (r + 1) * n)) for r, k in enumerate(kinds)}
        out["unknown"] = boxes
        return out

    def _vote(self, tr: Track, kind: str, ambiguous: bool, as_kind: dict[str, Boxes], j: int) -> tuple[str, int]:
        """This scan's vote for the track's kind, and its weight (module docstring)."""
        vx, vy = tr.velocity_mps
        speed = math.hypot(vx, vy)
        speed_std = math.sqrt(tr.kf.P[2, 2] + tr.kf.P[3, 3])
        if tr.hits >= self.confirm_hits and speed >= max(MOTION_CUE_MIN_SPEED_MPS, 3.0 * speed_std):
            if kind == "pedestrian" and speed > self.pedestrian_max_speed_mps:
                return "bicyclist", STRONG_VOTE
            if ambiguous and {"vehicle", "bicyclist"} <= as_kind.keys():
                heading = math.atan2(vy, vx)
                along = {k: abs(math.cos(as_kind[k].yaw_rad[j] - heading)) for k in ("vehicle", "bicyclist")}
                if abs(along["vehicle"] - along["bicyclist"]) > 0.3:
                    return max(along, key=along.get), STRONG_VOTE
        return kind, _weight(kind, ambiguous)

    def step(self, t_s: float, boxes: Boxes, kinds: Sequence[str], sensor_xy_m=(0.0, 0.0),
             ambiguous: Sequence[bool] | None = None) -> list[TrackedObject]:
        """Predict to ``t_s``, associate and update with the visible ``boxes`` (map frame) of
        this scan's ``kinds``, seen from ``sensor_xy_m``; ``ambiguous`` marks the boxes whose
        kind only the height decided (``classify.ambiguous``). The confirmed tracks at ``t_s``,
        by id. ValueError for a time before the last step's."""
        dt = 0.0 if self.t_s is None else t_s - self.t_s
        if dt < 0.0:
            raise ValueError(f"scan time {t_s!r} is before the last one {self.t_s!r}")
        self.t_s = t_s
        if dt > 0.0 and self.tracks:
            F = np.eye(4)
            F[0, 2] = F[1, 3] = dt
            Q = Q_discrete_white_noise(dim=2, dt=dt, var=self.accel_var, block_size=2, order_by_dim=False)
            for tr in self.tracks:
                tr.kf.predict(F=F, Q=Q)

        kinds = [str(k) for k in kinds]
        ambiguous = np.zeros(len(boxes), dtype=bool) if ambiguous is None else np.asarray(ambiguous, dtype=bool)
        as_kind = self._completions(boxes, sensor_xy_m)
        track_kinds = [tr.kind for tr in self.tracks]
        rows = cols = np.zeros(0, dtype=np.int64)
        if self.tracks and len(boxes):
            # each box as the kind of the track it is compared with
            centres = np.stack([as_kind.get(k, boxes).centre_m for k in track_kinds])   # (T, K, 2)
            pred = np.array([tr.xy_m for tr in self.tracks])
            dist = np.hypot(*np.moveaxis(centres - pred[:, None, :], -1, 0))
            rows, cols = linear_sum_assignment(np.where(dist <= self.gate_m, dist, _NO_MATCH))
            ok = dist[rows, cols] <= self.gate_m
            rows, cols = rows[ok], cols[ok]

        matched = dict(zip(rows.tolist(), cols.tolist()))
        kept: list[Track] = []
        for i, tr in enumerate(self.tracks):
            j = matched.get(i)
            if j is None:
                tr.misses += 1
                if not tr.confirmed or tr.misses >= self.max_misses:
                    continue
                tr.yaw_rad = self._yaw(tr, None)
            else:
                box = as_kind.get(track_kinds[i], boxes)
                tr.kf.update(box.centre_m[j])
                tr.hits += 1
                tr.misses = 0
                tr.confirmed = tr.confirmed or tr.hits >= self.confirm_hits
                self._record(tr, box, j, self._vote(tr, kinds[j], bool(ambiguous[j]), as_kind, j))
                if tr.kind != track_kinds[i]:
                    # the box's centre as the new kind: a car's rear face is a car 2.25 m behind
                    # it, a bicyclist 0.3 m; move the state with it, or the filter takes the jump
                    # for motion
                    tr.kf.x[:2, 0] += as_kind.get(tr.kind, boxes).centre_m[j] - box.centre_m[j]
            kept.append(tr)
        for j in sorted(set(range(len(boxes))) - set(cols.tolist())):
            box = as_kind.get(kinds[j], boxes)
            tr = self._new_track(float(box.centre_m[j, 0]), float(box.centre_m[j, 1]), float(box.yaw_rad[j]))
            tr.confirmed = self.confirm_hits <= 1
            self._record(tr, box, j, (kinds[j], _weight(kinds[j], bool(ambiguous[j]))))
            kept.append(tr)
        self.tracks = kept
        return [self._report(tr, t_s) for tr in self.tracks if tr.confirmed]

    def _record(self, tr: Track, box: Boxes, j: int, vote: tuple[str, int]) -> None:
        tr.sizes.append((float(box.length_m[j]), float(box.width_m[j])))
        tr.vote(*vote)
        tr.yaw_rad = self._yaw(tr, float(box.yaw_rad[j]) if box.yaw_reliable[j] else None)

    def _report(self, tr: Track, t_s: float) -> TrackedObject:
        kind = tr.kind
        length, width = tr.size_m(self.size_caps_m, kind)
        (x, y), (vx, vy) = tr.xy_m, tr.velocity_mps
        return TrackedObject(tr.track_id, kind, t_s, x, y, float(tr.yaw_rad), vx, vy, length, width)
