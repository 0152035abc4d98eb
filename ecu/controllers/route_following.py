"""Route following: pure pursuit on the route's waypoint polyline (lateral slot, "pure_pursuit").

Geometry (map frame, ENU, yaw counter-clockwise from +x; the ego reference point p is the CG):

* The route is the polyline W_0 .. W_{N-1} (consecutive duplicates dropped), with segment
  tangents t_i, lengths l_i and arc length s_i of W_i. The first segment is extended backwards and
  the last one forwards without bound, so a car before the start or past the end of the route still
  has a closest point and a lookahead point (past the end it is led straight on).
* Closest point: the projection of p on the segments i_k .. i_k + window, where i_k is the segment
  found on the previous call and the window covers ``search_window_m`` of arc length ahead of the
  previous closest point. Each call is O(window); the search only moves forward along the route.
  After ``reset()`` (or when a different ``Route`` object is passed) the first call searches the
  whole route once.
* Cross-track error e_y = t x (p - q) (z component), positive when the ego is left of the route;
  heading error e_psi = wrap(psi - atan2(t_y, t_x)) [rad].
* Lookahead distance L_d = clamp(k_ld * v, L_d,min, L_d,max) [m]; the target point T is at arc
  length s(q) + L_d along the (extended) route.
* Pure pursuit steers the rear axle r = p - l_r [cos psi, sin psi] (the point of the kinematic
  single-track model that has no side slip) onto the circle through T:

      alpha = wrap(atan2(T_y - r_y, T_x - r_x) - psi)
      delta = atan(2 L sin(alpha) / |T - r|),     clamped to |delta| <= steer_max_rad.

  On a circular route of radius R this puts the rear axle exactly on the route in steady state;
  the CG then runs l_r^2 / (2 R) outside it.

Output: ``steer_rad`` (front road-wheel angle). Debug keys: ``cross_track_error_m``,
``heading_error_rad``, ``lookahead_m``, ``path_s_m``, ``segment_index``, ``steer_unclamped_rad``,
``past_end`` (1.0 once the closest point lies beyond the last waypoint), ``valid`` (0.0 when the
ego state was not finite; the output is then 0.0 and the search index is kept).
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from runtime.angles import wrap_angle
from ecu.path.reference_path import clean_waypoints
from ecu.controllers import check_finite_fields, params_from_dict
from ecu.interfaces import EgoState, Route


@dataclass(frozen=True)
class PurePursuitParams:
    wheelbase_m: float = 4.0
    lr_m: float = 2.0  # CG to rear axle
    # L_d = k_ld * v; 0.7 s keeps the 1 m offset step response well damped with 0.3 s of steering delay
    lookahead_gain_s: float = 0.7
    lookahead_min_m: float = 4.0
    lookahead_max_m: float = 30.0
    steer_max_rad: float = 0.7
    search_window_m: float = 25.0  # arc length searched ahead of the previous closest point

    def __post_init__(self) -> None:
        check_finite_fields(self, positive=("wheelbase_m", "lookahead_min_m", "lookahead_max_m",
                                            "steer_max_rad", "search_window_m"),
                            non_negative=("lr_m", "lookahead_gain_s"))
        if self.lookahead_max_m < self.lookahead_min_m:
            raise ValueError("PurePursuitParams.lookahead_max_m must be >= lookahead_min_m")
        if self.lr_m > self.wheelbase_m:
            raise ValueError("PurePursuitParams.lr_m must be <= wheelbase_m")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> "PurePursuitParams":
        return params_from_dict(cls, values)


class _Polyline:
    """Segment data of a route, computed once per route (O(N)).

    The per-frame queries (:meth:`project`, :meth:`point_at`) run on plain float lists: a route
    has a handful of segments, on which numpy's per-call overhead costs more than the arithmetic.
    Every value is the same IEEE operation, in the same order, as the vectorised form
    (``ecu.path.reference_path.closest_on_segments``), so the results are bit for bit the same.
    """

    def __init__(self, waypoints_m: np.ndarray) -> None:
        wp = clean_waypoints(waypoints_m)
        self.points = wp
        self.delta = np.diff(wp, axis=0)  # (N-1, 2)
        self.length = np.hypot(self.delta[:, 0], self.delta[:, 1])  # (N-1,)
        self.tangent = self.delta / self.length[:, None]
        self.s = np.concatenate(([0.0], np.cumsum(self.length)))  # (N,) arc length at each waypoint
        self.n_seg = len(self.length)
        # the same tables as float lists, for the per-frame loops
        self._px, self._py = wp[:, 0].tolist(), wp[:, 1].tolist()
        self._dx, self._dy = self.delta[:, 0].tolist(), self.delta[:, 1].tolist()
        self._len_m = self.length.tolist()
        self._len2_m2 = (self.length ** 2).tolist()
        self._tx, self._ty = self.tangent[:, 0].tolist(), self.tangent[:, 1].tolist()
        self.s_m = self.s.tolist()

    def tangent_at(self, seg: int) -> tuple[float, float]:
        """Unit tangent (tx, ty) of segment ``seg``."""
        return self._tx[seg], self._ty[seg]

    def project(self, x: float, y: float, i0: int, i1: int) -> tuple[int, float, float, float]:
        """Closest point of (x, y) on segments i0..i1-1: (segment, arc length, qx, qy). The first
        segment is open backwards and the last one forwards (the route goes on straight)."""
        px, py, dx, dy, len2 = self._px, self._py, self._dx, self._dy, self._len2_m2
        last = self.n_seg - 1
        seg, t_seg, best_d2 = i0, 0.0, 0.0
        for i in range(i0, i1):
            rel_x = x - px[i]
            rel_y = y - py[i]
            t = (rel_x * dx[i] + rel_y * dy[i]) / len2[i]
            # np.clip(t, lo, hi) exactly: max as (t > lo ? t : lo), then min as (t < hi ? t : hi)
            if i != 0:
                t = t if t > 0.0 else 0.0
            if i != last:
                t = t if t < 1.0 else 1.0
            ex = rel_x - t * dx[i]
            ey = rel_y - t * dy[i]
            d2 = ex * ex + ey * ey
            if i == i0 or d2 < best_d2:  # strict: the first of equal distances, as np.argmin
                seg, t_seg, best_d2 = i, t, d2
        return seg, self.s_m[seg] + t_seg * self._len_m[seg], px[seg] + t_seg * dx[seg], py[seg] + t_seg * dy[seg]

    def point_at(self, s: float) -> tuple[float, float]:
        """Point at arc length ``s`` on the polyline, extended beyond both ends."""
        k = bisect.bisect_right(self.s_m, s) - 1   # np.searchsorted(self.s, s, side="right") - 1
        k = min(max(k, 0), self.n_seg - 1)
        ds = s - self.s_m[k]
        return self._px[k] + ds * self._tx[k], self._py[k] + ds * self._ty[k]


class PurePursuitController:
    """Pure pursuit path tracking on a :class:`~ecu.interfaces.Route` (see the module docstring)."""

    def __init__(self, params: PurePursuitParams | Mapping[str, Any] | None = None) -> None:
        self.params = PurePursuitParams.from_dict(params)
        self._route: Route | None = None
        self._poly: _Polyline | None = None
        self._seg = 0
        self._s = 0.0
        self._full_search = True

    def reset(self) -> None:
        self._seg = 0
        self._s = 0.0
        self._full_search = True

    def update(self, ego: EgoState, route: Route) -> tuple[float, dict]:
        p = self.params
        if route is not self._route:
            self._poly = _Polyline(route.waypoints_m)
            self._route = route
            self.reset()
        poly = self._poly
        assert poly is not None
        x, y, psi, v = ego.x_m, ego.y_m, ego.yaw_rad, ego.speed_mps
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(psi) and math.isfinite(v)):
            return 0.0, {"cross_track_error_m": 0.0, "heading_error_rad": 0.0, "lookahead_m": 0.0,
                         "path_s_m": self._s, "segment_index": float(self._seg),
                         "steer_unclamped_rad": 0.0, "past_end": 0.0, "valid": 0.0}

        if self._full_search:
            i0, i1 = 0, poly.n_seg
            self._full_search = False
        else:
            i0 = self._seg
            i1 = bisect.bisect_right(poly.s_m, self._s + p.search_window_m)   # np.searchsorted(side="right")
            i1 = min(max(i1, i0 + 1), poly.n_seg)
        seg, s_q, qx, qy = poly.project(x, y, i0, i1)
        self._seg, self._s = seg, s_q

        tx, ty = poly.tangent_at(seg)
        cross_track = tx * (y - qy) - ty * (x - qx)
        heading_err = wrap_angle(psi - math.atan2(ty, tx))

        lookahead = min(max(p.lookahead_gain_s * abs(v), p.lookahead_min_m), p.lookahead_max_m)
        gx, gy = poly.point_at(s_q + lookahead)
        rx = x - p.lr_m * math.cos(psi)
        ry = y - p.lr_m * math.sin(psi)
        dist = math.hypot(gx - rx, gy - ry)
        alpha = wrap_angle(math.atan2(gy - ry, gx - rx) - psi)
        steer = math.atan(2.0 * p.wheelbase_m * math.sin(alpha) / dist) if dist > 1e-6 else 0.0
        steer_out = min(max(steer, -p.steer_max_rad), p.steer_max_rad)
        return steer_out, {
            "cross_track_error_m": cross_track,
            "heading_error_rad": heading_err,
            "lookahead_m": lookahead,
            "path_s_m": s_q,
            "segment_index": float(seg),
            "steer_unclamped_rad": steer,
            "past_end": 1.0 if s_q > poly.s_m[-1] else 0.0,
            "valid": 1.0,
        }
