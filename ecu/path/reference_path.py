"""Reference path from sample waypoints (seed sec. 3.2): dense waypoints, segmentation, polynomial fit.

A route arrives as a sparse polyline of waypoints (map frame, ENU, metres). The path trackers need
a path with a continuous heading and a continuous, smooth curvature, because the curvature is fed
forward and into the CDOB's nominal model, and a polyline's curvature is a train of impulses.

Construction (:meth:`ReferencePath.from_waypoints`):

1. Clean: consecutive duplicate waypoints are dropped; at least two distinct finite points.
2. Dense waypoints: every leg between two waypoints is split into equal pieces of at most
   ``densify_step_m``; the dense points lie on a modified-Akima interpolant of the waypoints in
   their chord length u (C1, and unlike a cubic spline it does not overshoot where a straight
   meets a curve), so the fit below sees the curve and not the corners of the polyline.
3. Segmentation: the chord length [0, U] is cut into ``n = max(1, round(U / l_seg))`` equal
   segments with boundaries (knots) u_0 = 0 < u_1 < ... < u_n = U, where
   l_seg = max(``segment_length_m``, 2 x the median waypoint spacing).
4. Polynomial fit: on every segment, x(u) and y(u) are polynomials of degree ``degree`` (default 4),
   joined with C^(degree-1) continuity at the segment boundaries, fitted to the dense points in
   the least-squares sense. This is the least-squares B-spline with those knots
   (``scipy.interpolate.make_lsq_spline``); its knot spans are exactly the segments. The
   curvature

       kappa = (x' y'' - y' x'') / (x'^2 + y'^2)^(3/2)            [1/m, > 0 turning left]

   is then continuous within and across segments, and with degree 4 so is its slope dkappa/ds
   (degree 3 gives a continuous but kinked curvature; degree 5 rings more at curvature steps).
5. Arc length: s(u) = integral of |r'(u)| du (trapezoid rule on a grid 4x finer than the table);
   the path is then tabulated at equal arc-length steps of about ``table_step_m``: position,
   heading psi(s) = atan2(y', x') (unwrapped, so it is continuous over full turns) and curvature.

Queries take arc length s [m]. Before the start and past the end the path continues straight
along its end tangents (curvature 0 there), so a vehicle beyond either end still has a closest
point and a signed error.

Projection (:meth:`ReferencePath.project`): the closest point of (x, y) on the tabulated path (a
polyline with ``table_step_m`` legs, whose distance from the fitted curve is at most
kappa * step^2 / 8, 1e-5 m for R = 100 m). With ``s_hint`` only the legs within ``window_m`` of
s_hint are searched, so a call is O(window / step); without it the whole path is searched.

Signed lateral error (:meth:`ReferencePath.lateral_error`): for the point p ahead of the vehicle by
``preview_m`` along its heading, p = (x + l cos yaw, y + l sin yaw), the error is
e = t x (p - q) (z component), t the path tangent and q the closest point: positive when p is
left of the path. ``preview_m = 0`` gives the cross-track error of (x, y) itself.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PathProjection:
    """The closest path point to a query point, and the query point's signed lateral error."""

    s_m: float
    x_m: float
    y_m: float
    heading_rad: float
    curvature_1pm: float
    lateral_error_m: float  # > 0 when the query point is left of the path


def clean_waypoints(points) -> np.ndarray:
    """Waypoints as a finite (N, 2) array without repeated points; ValueError otherwise."""
    wp = np.asarray(points, dtype=float)
    if wp.ndim != 2 or wp.shape[1] != 2:
        raise ValueError(f"waypoints must have shape (N, 2), got {wp.shape}")
    if not np.all(np.isfinite(wp)):
        raise ValueError("waypoints must be finite")
    keep = np.ones(len(wp), dtype=bool)
    keep[1:] = np.any(np.diff(wp, axis=0) != 0.0, axis=1)
    wp = wp[keep]
    if len(wp) < 2:
        raise ValueError("a path needs at least two distinct waypoints")
    return wp


def closest_on_segments(x: float, y: float, ax: np.ndarray, ay: np.ndarray, leg: np.ndarray,
                        leg_len2: np.ndarray, open_start: bool, open_end: bool) -> tuple[int, float, float, float]:
    """Closest point of (x, y) on the segments starting at (ax, ay) with vectors ``leg`` (n, 2) and
    squared lengths ``leg_len2``: (index k, parameter t in [0, 1], ex, ey) with (ex, ey) the offset
    of (x, y) from that point. ``open_start``/``open_end`` extend the first/last segment beyond
    its end, so a path continues straight past its ends."""
    rel_x = x - ax
    rel_y = y - ay
    t = (rel_x * leg[:, 0] + rel_y * leg[:, 1]) / leg_len2
    lo = np.zeros_like(t)
    hi = np.ones_like(t)
    if open_start:
        lo[0] = -np.inf
    if open_end:
        hi[-1] = np.inf
    t = np.clip(t, lo, hi)
    ex = rel_x - t * leg[:, 0]
    ey = rel_y - t * leg[:, 1]
    k = int(np.argmin(ex * ex + ey * ey))
    return k, float(t[k]), float(ex[k]), float(ey[k])


def _densify(wp: np.ndarray, step_m: float, method: str) -> tuple[np.ndarray, np.ndarray]:
    """Dense points through the waypoints (every leg split into equal pieces <= step_m) and their
    parameter, the waypoints' chord length. ``method``: "linear" (on the polyline), "akima"
    (modified Akima, C1, no overshoot at curvature steps) or "cubic" (C2 cubic spline)."""
    legs = np.diff(wp, axis=0)
    lengths = np.hypot(legs[:, 0], legs[:, 1])
    chord = np.concatenate(([0.0], np.cumsum(lengths)))
    pieces = np.maximum(1, np.ceil(lengths / step_m - 1e-9).astype(int))
    u = np.concatenate([chord[:1]] + [a + (np.arange(1, n + 1) / n) * l
                                      for a, l, n in zip(chord[:-1], lengths, pieces)])
    if method not in ("linear", "akima", "cubic"):
        raise ValueError(f"densify method must be 'linear', 'akima' or 'cubic', got {method!r}")
    if method == "linear" or len(wp) < 3:  # two points: a straight line whatever the method
        dense = np.column_stack((np.interp(u, chord, wp[:, 0]), np.interp(u, chord, wp[:, 1])))
    elif method == "akima":
        from scipy.interpolate import Akima1DInterpolator   # here: scipy.interpolate costs 0.35 s of start-up
        dense = Akima1DInterpolator(chord, wp, axis=0, method="makima")(u)
    else:
        from scipy.interpolate import CubicSpline
        dense = CubicSpline(chord, wp, axis=0, bc_type="natural")(u)
    return dense, u


class ReferencePath:
    """A smooth path with arc-length queries (see the module docstring). Build it with
    :meth:`from_waypoints`; instances are immutable after construction."""

    def __init__(self, s_m: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, heading_rad: np.ndarray,
                 curvature_1pm: np.ndarray, segment_boundaries_m: np.ndarray) -> None:
        arrays = [np.asarray(a, dtype=float) for a in (s_m, x_m, y_m, heading_rad, curvature_1pm)]
        n = len(arrays[0])
        if n < 2 or any(a.shape != (n,) for a in arrays):
            raise ValueError("path tables must be 1-D arrays of one length >= 2")
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise ValueError("path tables must be finite")
        ds = np.diff(arrays[0])
        if arrays[0][0] != 0.0 or np.any(ds <= 0.0) or not np.allclose(ds, ds[0], rtol=1e-9, atol=0.0):
            raise ValueError("path arc-length table must start at 0 and be equally spaced")
        self._s, self._x, self._y, self._psi, self._kappa = arrays
        self._ds = float(ds[0])
        self._n = n
        leg = np.column_stack((np.diff(self._x), np.diff(self._y)))
        self._leg = leg
        self._leg_len2 = np.einsum("ij,ij->i", leg, leg)
        self._segment_boundaries = np.asarray(segment_boundaries_m, dtype=float)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_waypoints(cls, points, densify_step_m: float = 0.5, segment_length_m: float = 10.0,
                       degree: int = 4, table_step_m: float = 0.1, densify: str = "akima") -> "ReferencePath":
        """Fit a path to ``points`` (shape (N, 2), map frame, metres).

        ``densify_step_m``: largest spacing of the dense waypoints; ``segment_length_m``: chord
        length of one polynomial segment (at least two median waypoint legs are used);
        ``degree``: polynomial degree per segment (3..5); ``table_step_m``: arc-length step of the
        query tables; ``densify``: how the dense waypoints are placed between the given ones
        ("akima", "linear" or "cubic", see ``_densify``).
        """
        for name, value in (("densify_step_m", densify_step_m), ("segment_length_m", segment_length_m),
                            ("table_step_m", table_step_m)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not isinstance(degree, int) or isinstance(degree, bool) or not 3 <= degree <= 5:
            raise ValueError(f"degree must be an int in 3..5, got {degree!r}")
        if densify_step_m > segment_length_m / 2:
            raise ValueError("densify_step_m must be at most half of segment_length_m")
        wp = clean_waypoints(points)
        dense, u = _densify(wp, float(densify_step_m), densify)
        total_u = float(u[-1])
        # a segment spans at least two typical waypoint legs, so that a polynomial piece is
        # determined by the path and not by the corners of one leg of the densified polyline
        legs = np.hypot(*np.diff(wp, axis=0).T)
        seg_len = max(float(segment_length_m), 2.0 * float(np.median(legs)))
        n_seg = max(1, int(round(total_u / seg_len)))
        k = degree
        # a segment must hold enough dense points for its polynomial pieces to be determined
        while n_seg > 1 and len(dense) < 2 * (n_seg + k):
            n_seg -= 1
        k = min(k, len(dense) - 1)
        interior = total_u * np.arange(1, n_seg) / n_seg
        knots = np.concatenate((np.zeros(k + 1), interior, np.full(k + 1, total_u)))
        from scipy.interpolate import make_lsq_spline
        spline = make_lsq_spline(u, dense, knots, k=k)
        d1 = spline.derivative(1)
        d2 = spline.derivative(2) if k >= 2 else None

        # arc length s(u): trapezoid rule on a grid 4x finer than the table (|r'(u)| is close to 1
        # and smooth, so the error is far below the table step)
        n_fine = max(8, int(math.ceil(4.0 * total_u / table_step_m)))
        uf = np.linspace(0.0, total_u, n_fine + 1)
        speed = np.linalg.norm(d1(uf), axis=1)
        s_all = np.concatenate(([0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(uf))))
        total_s = float(s_all[-1])
        n_tab = max(1, int(math.ceil(total_s / table_step_m)))
        s_tab = np.linspace(0.0, total_s, n_tab + 1)
        u_tab = np.interp(s_tab, s_all, uf)
        xy = spline(u_tab)
        v1 = d1(u_tab)
        v2 = d2(u_tab) if d2 is not None else np.zeros_like(v1)
        speed_tab = np.linalg.norm(v1, axis=1)
        if np.any(speed_tab < 1e-9):
            raise ValueError("the fitted path has a cusp; the waypoints turn back on themselves")
        psi = np.unwrap(np.arctan2(v1[:, 1], v1[:, 0]))
        kappa = (v1[:, 0] * v2[:, 1] - v1[:, 1] * v2[:, 0]) / speed_tab ** 3
        boundaries = np.interp(np.concatenate(([0.0], interior, [total_u])), uf, s_all)
        s_tab = np.arange(n_tab + 1) * (total_s / n_tab)  # exactly equal steps
        return cls(s_tab, xy[:, 0], xy[:, 1], psi, kappa, boundaries)

    # ------------------------------------------------------------------ properties
    @property
    def length_m(self) -> float:
        return float(self._s[-1])

    @property
    def table_step_m(self) -> float:
        return self._ds

    @property
    def segment_boundaries_m(self) -> np.ndarray:
        """Arc length of the polynomial segments' boundaries, first 0, last the path length."""
        return self._segment_boundaries.copy()

    def samples(self) -> dict[str, np.ndarray]:
        """Copies of the query tables: s_m, x_m, y_m, heading_rad, curvature_1pm."""
        return {"s_m": self._s.copy(), "x_m": self._x.copy(), "y_m": self._y.copy(),
                "heading_rad": self._psi.copy(), "curvature_1pm": self._kappa.copy()}

    # ------------------------------------------------------------------ arc-length queries
    def _locate(self, s: float) -> tuple[int, float]:
        f = s / self._ds
        i = int(f)
        i = min(max(i, 0), self._n - 2)
        return i, f - i

    def position(self, s_m):
        """(x, y) at arc length ``s_m`` (a float, or an array -> two arrays)."""
        if np.ndim(s_m):
            s = np.asarray(s_m, dtype=float)
            x = np.interp(s, self._s, self._x)
            y = np.interp(s, self._s, self._y)
            lo, hi = s < 0.0, s > self._s[-1]
            x = np.where(lo, self._x[0] + s * math.cos(self._psi[0]), x)
            y = np.where(lo, self._y[0] + s * math.sin(self._psi[0]), y)
            ds = s - self._s[-1]
            x = np.where(hi, self._x[-1] + ds * math.cos(self._psi[-1]), x)
            y = np.where(hi, self._y[-1] + ds * math.sin(self._psi[-1]), y)
            return x, y
        s = float(s_m)
        if s < 0.0:
            return (float(self._x[0] + s * math.cos(self._psi[0])), float(self._y[0] + s * math.sin(self._psi[0])))
        if s > self._s[-1]:
            ds = s - self._s[-1]
            return (float(self._x[-1] + ds * math.cos(self._psi[-1])),
                    float(self._y[-1] + ds * math.sin(self._psi[-1])))
        i, f = self._locate(s)
        return (float(self._x[i] + f * (self._x[i + 1] - self._x[i])),
                float(self._y[i] + f * (self._y[i + 1] - self._y[i])))

    def heading(self, s_m):
        """Path heading [rad] at ``s_m``, unwrapped along the path (continuous over full turns)."""
        if np.ndim(s_m):
            return np.interp(np.asarray(s_m, dtype=float), self._s, self._psi)
        s = min(max(float(s_m), 0.0), float(self._s[-1]))
        i, f = self._locate(s)
        return float(self._psi[i] + f * (self._psi[i + 1] - self._psi[i]))

    def curvature(self, s_m):
        """Path curvature [1/m] at ``s_m`` (> 0 turning left); 0 on the straight extensions."""
        if np.ndim(s_m):
            s = np.asarray(s_m, dtype=float)
            k = np.interp(s, self._s, self._kappa)
            return np.where((s < 0.0) | (s > self._s[-1]), 0.0, k)
        s = float(s_m)
        if s < 0.0 or s > self._s[-1]:
            return 0.0
        i, f = self._locate(s)
        return float(self._kappa[i] + f * (self._kappa[i + 1] - self._kappa[i]))

    # ------------------------------------------------------------------ projection
    def _project(self, x: float, y: float, s_hint: float | None, window_m: float) -> tuple[float, float, int]:
        """(s, signed lateral error, leg index) of the closest point on the tabulated path."""
        n_leg = self._n - 1
        if s_hint is None or not math.isfinite(s_hint):
            i0, i1 = 0, n_leg
        else:
            i0 = int(math.floor((s_hint - window_m) / self._ds))
            i1 = int(math.ceil((s_hint + window_m) / self._ds))
            i0 = min(max(i0, 0), n_leg - 1)
            i1 = min(max(i1, i0 + 1), n_leg)
        leg = self._leg[i0:i1]
        k, tk, ex, ey = closest_on_segments(x, y, self._x[i0:i1], self._y[i0:i1], leg, self._leg_len2[i0:i1],
                                            i0 == 0, i1 == n_leg)
        i = i0 + k
        length = math.sqrt(self._leg_len2[i])
        lateral = float((leg[k, 0] * ey - leg[k, 1] * ex) / length)
        return float(self._s[i] + tk * self._ds), lateral, i

    def project(self, x_m: float, y_m: float, s_hint: float | None = None, window_m: float = 20.0) -> float:
        """Arc length of the point of the path closest to (x, y); with ``s_hint`` only the path
        within ``window_m`` of it is searched. Beyond the ends the result is < 0 or > length."""
        return self._project(float(x_m), float(y_m), s_hint, float(window_m))[0]

    def closest(self, x_m: float, y_m: float, s_hint: float | None = None, window_m: float = 20.0) -> PathProjection:
        """The closest path point to (x, y) with its heading and curvature, and the signed error."""
        s, lateral, _ = self._project(float(x_m), float(y_m), s_hint, float(window_m))
        qx, qy = self.position(s)
        return PathProjection(s, qx, qy, self.heading(s), self.curvature(s), lateral)

    def lateral_error(self, x_m: float, y_m: float, yaw_rad: float, preview_m: float = 0.0,
                      s_hint: float | None = None, window_m: float = 20.0) -> float:
        """Signed lateral error (left positive) of the point ``preview_m`` ahead of (x, y) along
        ``yaw_rad``; ``s_hint`` is an arc length near that point's projection."""
        px = float(x_m) + float(preview_m) * math.cos(yaw_rad)
        py = float(y_m) + float(preview_m) * math.sin(yaw_rad)
        return self._project(px, py, s_hint, float(window_m))[1]


__all__ = ["ReferencePath", "PathProjection"]
