"""Planar geometry of actor footprints for the virtual world (pure code, no I/O).

Frame and units: the map frame is ENU (x east, y north), yaw is counter-clockwise from +x, all
lengths in m, times in s, velocities in m/s. A :class:`Footprint` is an oriented rectangle centred on
its reference point ``(x_m, y_m)``, ``length_m`` along the heading and ``width_m`` across it.
Rectangles are closed sets: touching counts as intersecting.

Algorithms
----------
* Intersection: separating axis theorem (SAT). For two rectangles the only candidate axes are the
  two edge normals of each, so ``A`` and ``B`` overlap iff for every axis ``u``
  ``|(c_A - c_B) . u| <= r_A(u) + r_B(u)`` with the projected half-extent
  ``r(u) = l/2 |u . e_1| + w/2 |u . e_2|`` (``e_1`` heading, ``e_2`` its left normal).
* Distance: for disjoint convex polygons the minimum Euclidean distance is attained at a vertex of
  one of them, so it is the minimum of the 32 vertex-to-edge distances (4 vertices x 4 edges, both
  ways); 0.0 when SAT says they intersect. The largest SAT gap (a lower bound of the true distance)
  is folded in with ``max`` so that "not intersecting" always gives a distance > 0 despite rounding.
* Time to collision: the footprints translate at constant velocity without rotating, so only the
  relative translation ``(v_A - v_B) t`` matters and every SAT projection moves linearly in time.
  On each axis the overlap condition ``|s + w t| <= R`` (``s`` the projected centre offset, ``w``
  the projected relative velocity, ``R`` the summed half-extents) holds on one closed interval of
  ``t``; the footprints overlap exactly on the intersection of the four intervals, so the first
  contact is the largest interval start, if it is not after the smallest interval end. This is the
  ray-versus-Minkowski-sum test written in SAT form: exact, no time sampling, so no contact between
  samples can be missed (grazing contact included).
* The same swept-SAT test moves a footprint against a static convex polygon
  (:func:`time_to_reach_polygon_s`); against a disc it is a ray against the rectangle dilated by the
  radius (two boxes and four corner circles, :func:`time_to_reach_disc_s`).

Scalar functions use plain ``math`` (a few microseconds per call); the ``*_many`` functions do one
reference footprint against N others with numpy, for the 100-actor, 100 Hz world loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

__all__ = [
    "Footprint",
    "point_segment_distance",
    "footprints_intersect",
    "footprint_distance_m",
    "time_to_collision_s",
    "time_to_reach_polygon_s",
    "time_to_reach_disc_s",
    "footprints_as_array",
    "corners_many",
    "footprints_intersect_many",
    "footprint_distance_many_m",
    "time_to_collision_many_s",
]



@dataclass(frozen=True, slots=True)
class Footprint:
    """Oriented rectangle centred on ``(x_m, y_m)``, heading ``yaw_rad``, in the map frame."""

    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    # cos and sin of the yaw, once: every scalar kernel below needs them, several times a tick
    _cos: float = field(init=False, repr=False, compare=False)
    _sin: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        x, y, yaw, length, width = self.x_m, self.y_m, self.yaw_rad, self.length_m, self.width_m
        isfinite = math.isfinite
        # the common case (five finite floats, several footprints a tick) in one test; anything
        # else (ints, numpy scalars, inf, ...) is converted and checked field by field
        if not (type(x) is float and type(y) is float and type(yaw) is float and type(length) is float
                and type(width) is float and isfinite(x) and isfinite(y) and isfinite(yaw)
                and isfinite(length) and isfinite(width)):
            for name in ("x_m", "y_m", "yaw_rad", "length_m", "width_m"):
                value = float(getattr(self, name))
                if not isfinite(value):
                    raise ValueError(f"Footprint.{name} must be finite, got {value!r}")
                object.__setattr__(self, name, value)
            x, y, yaw, length, width = self.x_m, self.y_m, self.yaw_rad, self.length_m, self.width_m
        if length <= 0.0 or width <= 0.0:
            raise ValueError(f"Footprint length_m and width_m must be > 0, got "
                             f"{length!r} x {width!r}")
        object.__setattr__(self, "_cos", math.cos(yaw))
        object.__setattr__(self, "_sin", math.sin(yaw))

    def corners(self) -> np.ndarray:
        """Corners, shape (4, 2), counter-clockwise: front-left, rear-left, rear-right, front-right."""
        return np.array(_corners(self))

    @classmethod
    def strip(cls, start_m, end_m, width_m: float) -> "Footprint":
        """The strip ``width_m`` wide along the segment ``start_m`` -> ``end_m`` (e.g. a crosswalk)."""
        (ax, ay), (bx, by) = start_m, end_m
        return cls(0.5 * (ax + bx), 0.5 * (ay + by), math.atan2(by - ay, bx - ax), math.hypot(bx - ax, by - ay),
                   width_m)

    def contains(self, x_m: float, y_m: float) -> bool:
        """Whether the point is inside (or on the edge of) the rectangle."""
        dx, dy = x_m - self.x_m, y_m - self.y_m
        c, s = self._cos, self._sin
        return abs(c * dx + s * dy) <= 0.5 * self.length_m + 1e-9 and abs(-s * dx + c * dy) <= 0.5 * self.width_m + 1e-9

    def translated(self, dx_m: float, dy_m: float) -> "Footprint":
        """The same footprint moved by ``(dx_m, dy_m)``."""
        return Footprint(self.x_m + dx_m, self.y_m + dy_m, self.yaw_rad, self.length_m, self.width_m)

    def as_array(self) -> np.ndarray:
        """``[x_m, y_m, yaw_rad, length_m, width_m]``, shape (5,)."""
        return np.array([self.x_m, self.y_m, self.yaw_rad, self.length_m, self.width_m])


def point_segment_distance(p, a, b):
    """Euclidean distance from point(s) ``p`` to segment(s) ``a``-``b``.

    Arguments are array-like with a last axis of length 2 and broadcast against each other; the
    result is a float for single points and an array of the broadcast shape (without the last axis)
    otherwise. A degenerate segment (``a == b``) is treated as the point ``a``.
    """
    p = np.asarray(p, dtype=float)
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ab = b - a
    ap = p - a
    denom = np.sum(ab * ab, axis=-1)
    safe = np.where(denom > 0.0, denom, 1.0)
    t = np.clip(np.where(denom > 0.0, np.sum(ap * ab, axis=-1) / safe, 0.0), 0.0, 1.0)
    d = np.hypot(ap[..., 0] - t * ab[..., 0], ap[..., 1] - t * ab[..., 1])
    return float(d) if d.ndim == 0 else d


# --- scalar kernels (plain math: much faster than numpy for a single pair) ---------------------

def _corners(f: Footprint) -> list[tuple[float, float]]:
    c, s = f._cos, f._sin
    hl, hw = 0.5 * f.length_m, 0.5 * f.width_m
    lx, ly = hl * c, hl * s          # half length along the heading
    wx, wy = -hw * s, hw * c         # half width to the left
    x, y = f.x_m, f.y_m
    return [(x + lx + wx, y + ly + wy), (x - lx + wx, y - ly + wy),
            (x - lx - wx, y - ly - wy), (x + lx - wx, y + ly - wy)]


# The kernels below are called several times per VRU per 10 ms tick: the projected half-extent
# r(u) = l/2 |u . e_1| + w/2 |u . e_2| is written out in them (not a helper call per axis), with the
# same operations in the same order, so the results are the same to the bit.

def _sat_terms(a: Footprint, b: Footprint) -> list[tuple[float, float, float, float]]:
    """Per SAT axis: (ux, uy, centre offset a-b projected, summed half-extents)."""
    ca, sa, cb, sb = a._cos, a._sin, b._cos, b._sin
    nsa, nsb = -sa, -sb               # e_2 = (-s, c)
    hla, hwa = 0.5 * a.length_m, 0.5 * a.width_m
    hlb, hwb = 0.5 * b.length_m, 0.5 * b.width_m
    dx, dy = a.x_m - b.x_m, a.y_m - b.y_m
    return [(ux, uy, dx * ux + dy * uy,
             (hla * abs(ux * ca + uy * sa) + hwa * abs(ux * nsa + uy * ca))
             + (hlb * abs(ux * cb + uy * sb) + hwb * abs(ux * nsb + uy * cb)))
            for ux, uy in ((ca, sa), (nsa, ca), (cb, sb), (nsb, cb))]


def footprints_intersect(a: Footprint, b: Footprint) -> bool:
    """True if the closed rectangles ``a`` and ``b`` share at least one point (SAT)."""
    for _, _, s, r in _sat_terms(a, b):
        if abs(s) > r:
            return False
    return True


def footprint_distance_m(a: Footprint, b: Footprint) -> float:
    """Exact minimum Euclidean distance between the rectangles, 0.0 if they touch or overlap."""
    return _distance_m(a, b, _sat_terms(a, b))


def _distance_m(a: Footprint, b: Footprint, terms) -> float:
    """:func:`footprint_distance_m` given ``terms`` = ``_sat_terms(a, b)`` (the metrics reuse them)."""
    (_, _, s0, r0), (_, _, s1, r1), (_, _, s2, r2), (_, _, s3, r3) = terms
    gap = max(abs(s0) - r0, abs(s1) - r1, abs(s2) - r2, abs(s3) - r3)
    if gap <= 0.0:
        return 0.0
    hypot = math.hypot
    ca, cb = _corners(a), _corners(b)
    best = math.inf
    for p, poly in ((ca, cb), (cb, ca)):
        # each edge a -> b of the polygon as (ax, ay, abx, aby, |ab|^2), once for its 4 vertices
        edges = []
        for i in range(4):
            ax, ay = poly[i]
            bx, by = poly[(i + 1) % 4]
            abx, aby = bx - ax, by - ay
            edges.append((ax, ay, abx, aby, abx * abx + aby * aby))
        for px, py in p:
            for ax, ay, abx, aby, denom in edges:
                # point-segment distance, written out (32 of them per call)
                apx, apy = px - ax, py - ay
                t = (apx * abx + apy * aby) / denom if denom > 0.0 else 0.0
                t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
                d = hypot(apx - t * abx, apy - t * aby)
                if d < best:
                    best = d
    return max(best, gap)


def _sweep(terms, horizon_s: float) -> float:
    """First t in [0, horizon_s] with lo_k <= w_k t <= hi_k on every axis k, else inf.

    ``terms`` is an iterable of (w, lo, hi): the moving shape's projection overlaps the static one on
    axis k iff ``lo_k <= w_k t <= hi_k``.
    """
    t_lo, t_hi = 0.0, horizon_s
    for w, lo, hi in terms:
        if w == 0.0:
            if lo > 0.0 or hi < 0.0:
                return math.inf
            continue
        t1, t2 = lo / w, hi / w
        if t1 > t2:
            t1, t2 = t2, t1
        if t1 > t_lo:
            t_lo = t1
        if t2 < t_hi:
            t_hi = t2
        if t_lo > t_hi:
            return math.inf
    return t_lo


def _check_horizon(horizon_s: float) -> float:
    horizon_s = float(horizon_s)
    if not horizon_s >= 0.0:  # also rejects NaN
        raise ValueError(f"horizon_s must be >= 0, got {horizon_s!r}")
    return horizon_s


def _check_velocity(v, name: str) -> tuple[float, float]:
    vx, vy = float(v[0]), float(v[1])
    if not (math.isfinite(vx) and math.isfinite(vy)):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return vx, vy


def time_to_collision_s(a: Footprint, va_xy, b: Footprint, vb_xy,
                        horizon_s: float = 10.0) -> float:
    """First time in [0, horizon_s] at which ``a`` and ``b`` touch, both moving at constant velocity.

    ``va_xy`` and ``vb_xy`` are (vx, vy) in m/s in the map frame; the footprints translate and do not
    rotate. Returns 0.0 if they already touch or overlap, ``math.inf`` if they do not touch within
    the horizon (``horizon_s`` may be ``math.inf``). Exact swept SAT (see the module docstring).
    """
    horizon_s = _check_horizon(horizon_s)
    vax, vay = _check_velocity(va_xy, "va_xy")
    vbx, vby = _check_velocity(vb_xy, "vb_xy")
    return _collision_sweep_s(_sat_terms(a, b), vax - vbx, vay - vby, horizon_s)


def _collision_sweep_s(terms, rvx: float, rvy: float, horizon_s: float) -> float:
    """:func:`time_to_collision_s` on checked inputs: ``terms`` = ``_sat_terms(a, b)``, ``(rvx, rvy)``
    the velocity of ``a`` relative to ``b``."""
    # |s + w t| <= R  <=>  -R - s <= w t <= R - s
    return _sweep([(rvx * ux + rvy * uy, -r - s, r - s) for ux, uy, s, r in terms], horizon_s)


def _convex_ccw(vertices) -> np.ndarray:
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3 or not np.all(np.isfinite(v)):
        raise ValueError(f"polygon must be a finite (N>=3, 2) array of vertices, got shape {v.shape}")
    e = np.roll(v, -1, axis=0) - v
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    if np.all(cross > 0.0):
        return v
    if np.all(cross < 0.0):
        return v[::-1].copy()
    raise ValueError("polygon must be strictly convex (no repeated, collinear or reflex vertices)")


def _polygon_normals(poly: np.ndarray) -> tuple[tuple[float, float], ...]:
    """Unit outward edge normals of a counter-clockwise convex polygon."""
    e = np.roll(poly, -1, axis=0) - poly
    n = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.hypot(e[:, 0], e[:, 1])[:, None]
    return tuple((float(x), float(y)) for x, y in n)


def _polygon_sweep(f: Footprint, vx: float, vy: float, verts, normals, horizon_s: float) -> float:
    """Swept SAT of a translating footprint against a static convex polygon (validated inputs)."""
    c, s = f._cos, f._sin
    ns = -s                                   # e_2 = (-s, c)
    hl, hw = 0.5 * f.length_m, 0.5 * f.width_m
    terms = []
    for ux, uy in ((c, s), (ns, c), *normals):
        proj = [x * ux + y * uy for x, y in verts]
        cu = f.x_m * ux + f.y_m * uy
        r = hl * abs(ux * c + uy * s) + hw * abs(ux * ns + uy * c)
        # [cu - r + w t, cu + r + w t] overlaps [min(proj), max(proj)]
        terms.append((vx * ux + vy * uy, min(proj) - cu - r, max(proj) - cu + r))
    return _sweep(terms, horizon_s)


def time_to_reach_polygon_s(f: Footprint, v_xy, vertices, horizon_s: float = math.inf) -> float:
    """First time the footprint, translating at ``v_xy``, touches the static convex polygon.

    ``vertices`` is an (N, 2) array in either winding order; a polygon that is not strictly convex
    raises ``ValueError``. 0.0 if they already touch, ``math.inf`` if not within ``horizon_s``.
    """
    horizon_s = _check_horizon(horizon_s)
    vx, vy = _check_velocity(v_xy, "v_xy")
    poly = _convex_ccw(vertices)
    return _polygon_sweep(f, vx, vy, [tuple(p) for p in poly.tolist()], _polygon_normals(poly),
                          horizon_s)


def _ray_box(qx, qy, ux, uy, hx, hy, horizon_s) -> float:
    """First t in [0, horizon] with q + u t inside the box [-hx, hx] x [-hy, hy] (slab method)."""
    return _sweep(((ux, -hx - qx, hx - qx), (uy, -hy - qy, hy - qy)), horizon_s)


def time_to_reach_disc_s(f: Footprint, v_xy, centre_xy, radius_m: float,
                         horizon_s: float = math.inf) -> float:
    """First time the footprint, translating at ``v_xy``, comes within ``radius_m`` of ``centre_xy``.

    That is the first touch with the closed disc. 0.0 if they already touch, ``math.inf`` if not
    within ``horizon_s``. Solved as the disc centre moving at ``-v`` against the rectangle dilated by
    the radius (two boxes and four corner circles); exact.
    """
    horizon_s = _check_horizon(horizon_s)
    vx, vy = _check_velocity(v_xy, "v_xy")
    radius_m = float(radius_m)
    if not (radius_m > 0.0 and math.isfinite(radius_m)):
        raise ValueError(f"radius_m must be finite and > 0, got {radius_m!r}")
    return _disc_sweep_s(f, vx, vy, float(centre_xy[0]), float(centre_xy[1]), radius_m, horizon_s)


def _disc_sweep_s(f: Footprint, vx: float, vy: float, cx: float, cy: float, radius_m: float,
                  horizon_s: float) -> float:
    """:func:`time_to_reach_disc_s` on checked inputs (floats; the radius finite and > 0)."""
    c, s = f._cos, f._sin
    dx, dy = cx - f.x_m, cy - f.y_m
    qx, qy = c * dx + s * dy, -s * dx + c * dy      # disc centre in the footprint frame
    ux, uy = -(c * vx + s * vy), -(-s * vx + c * vy)  # its velocity relative to the footprint
    hl, hw = 0.5 * f.length_m, 0.5 * f.width_m
    best = _ray_box(qx, qy, ux, uy, hl + radius_m, hw, horizon_s)
    t = _ray_box(qx, qy, ux, uy, hl, hw + radius_m, horizon_s)
    if t < best:          # min(best, t)
        best = t
    if best == 0.0:       # already touching: no time is below 0, the corner circles cannot change it
        return best
    # rays against the four corner circles: the smaller root of a t^2 + b t + c, c > 0 outside
    r2 = radius_m * radius_m
    a = ux * ux + uy * uy
    for kx, ky in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)):
        ex, ey = qx - kx, qy - ky
        cc = ex * ex + ey * ey - r2
        if cc <= 0.0:
            return 0.0    # inside this circle: 0.0, the least possible time
        b = 2.0 * (ex * ux + ey * uy)
        disc = b * b - 4.0 * a * cc
        if a == 0.0 or disc < 0.0 or b >= 0.0:  # b >= 0 with c > 0: moving away, both roots <= 0
            continue      # inf: does not lower best
        # numerically stable smaller root
        t = 2.0 * cc / (-b + math.sqrt(disc))
        if t <= horizon_s and t < best:
            best = t
    return best


# --- vectorised: one footprint against N ------------------------------------------------------

def footprints_as_array(footprints: Sequence[Footprint] | np.ndarray) -> np.ndarray:
    """(N, 5) array of ``[x_m, y_m, yaw_rad, length_m, width_m]`` rows; arrays are checked and passed on."""
    if isinstance(footprints, np.ndarray):
        arr = np.asarray(footprints, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 5:
            raise ValueError(f"footprint array must have shape (N, 5), got {arr.shape}")
        if not np.all(np.isfinite(arr)) or np.any(arr[:, 3:] <= 0.0):
            raise ValueError("footprint array must be finite with length_m, width_m > 0")
        return arr
    if len(footprints) == 0:
        return np.empty((0, 5))
    return np.array([(f.x_m, f.y_m, f.yaw_rad, f.length_m, f.width_m) for f in footprints])


def corners_many(arr: np.ndarray) -> np.ndarray:
    """(N, 4, 2) corners in the order of :meth:`Footprint.corners`."""
    c, s = np.cos(arr[:, 2]), np.sin(arr[:, 2])
    hl, hw = 0.5 * arr[:, 3], 0.5 * arr[:, 4]
    sl = np.array([1.0, -1.0, -1.0, 1.0])
    sw = np.array([1.0, 1.0, -1.0, -1.0])
    lx, ly = (hl * c)[:, None], (hl * s)[:, None]
    wx, wy = (-hw * s)[:, None], (hw * c)[:, None]
    x = arr[:, 0:1] + sl * lx + sw * wx
    y = arr[:, 1:2] + sl * ly + sw * wy
    return np.stack([x, y], axis=-1)


def _sat_terms_many(a: Footprint, arr: np.ndarray):
    """Axes (N, 4, 2), projected centre offsets a-b (N, 4) and summed half-extents (N, 4)."""
    n = arr.shape[0]
    ca, sa = math.cos(a.yaw_rad), math.sin(a.yaw_rad)
    cb, sb = np.cos(arr[:, 2]), np.sin(arr[:, 2])
    ux = np.stack([np.full(n, ca), np.full(n, -sa), cb, -sb], axis=1)
    uy = np.stack([np.full(n, sa), np.full(n, ca), sb, cb], axis=1)
    dx = (a.x_m - arr[:, 0])[:, None]
    dy = (a.y_m - arr[:, 1])[:, None]
    s = dx * ux + dy * uy
    ra = 0.5 * a.length_m * np.abs(ux * ca + uy * sa) + 0.5 * a.width_m * np.abs(-ux * sa + uy * ca)
    cbn, sbn = cb[:, None], sb[:, None]
    rb = (0.5 * arr[:, 3:4] * np.abs(ux * cbn + uy * sbn)
          + 0.5 * arr[:, 4:5] * np.abs(-ux * sbn + uy * cbn))
    return ux, uy, s, ra + rb


def footprints_intersect_many(a: Footprint, others) -> np.ndarray:
    """:func:`footprints_intersect` of ``a`` with each of ``others``; bool array (N,)."""
    arr = footprints_as_array(others)
    _, _, s, r = _sat_terms_many(a, arr)
    return np.all(np.abs(s) <= r, axis=1)


def footprint_distance_many_m(a: Footprint, others) -> np.ndarray:
    """:func:`footprint_distance_m` of ``a`` to each of ``others``; float array (N,)."""
    arr = footprints_as_array(others)
    if arr.shape[0] == 0:
        return np.empty(0)
    _, _, s, r = _sat_terms_many(a, arr)
    gap = np.max(np.abs(s) - r, axis=1)
    ca = np.array(_corners(a))                      # (4, 2)
    cb = corners_many(arr)                         # (N, 4, 2)
    ca_next = np.roll(ca, -1, axis=0)
    cb_next = np.roll(cb, -1, axis=1)
    # vertices of a against edges of b: (N, 4 vertices, 4 edges)
    d1 = point_segment_distance(ca[None, :, None, :], cb[:, None, :, :], cb_next[:, None, :, :])
    # vertices of b against edges of a
    d2 = point_segment_distance(cb[:, :, None, :], ca[None, None, :, :], ca_next[None, None, :, :])
    best = np.minimum(d1.reshape(-1, 16).min(axis=1), d2.reshape(-1, 16).min(axis=1))
    return np.where(gap <= 0.0, 0.0, np.maximum(best, gap))


def time_to_collision_many_s(a: Footprint, va_xy, others, v_others_xy,
                             horizon_s: float = 10.0) -> np.ndarray:
    """:func:`time_to_collision_s` of ``a`` with each of ``others``; ``v_others_xy`` is (N, 2)."""
    horizon_s = _check_horizon(horizon_s)
    vax, vay = _check_velocity(va_xy, "va_xy")
    arr = footprints_as_array(others)
    vb = np.asarray(v_others_xy, dtype=float).reshape(-1, 2)
    if vb.shape[0] != arr.shape[0] or not np.all(np.isfinite(vb)):
        raise ValueError(f"v_others_xy must be finite with shape ({arr.shape[0]}, 2), got {vb.shape}")
    ux, uy, s, r = _sat_terms_many(a, arr)
    w = (vax - vb[:, 0:1]) * ux + (vay - vb[:, 1:2]) * uy
    lo, hi = -r - s, r - s
    moving = w != 0.0
    safe_w = np.where(moving, w, 1.0)
    with np.errstate(over="ignore"):   # |w| tiny: the interval bounds are +-inf, as in the scalar code
        t1, t2 = lo / safe_w, hi / safe_w
    t_start = np.where(moving, np.minimum(t1, t2), -np.inf)
    t_end = np.where(moving, np.maximum(t1, t2), np.inf)
    still_ok = np.all(~moving & (lo <= 0.0) & (hi >= 0.0) | moving, axis=1)
    t_lo = np.maximum(t_start.max(axis=1), 0.0)
    t_hi = np.minimum(t_end.min(axis=1), horizon_s)
    return np.where(still_ok & (t_lo <= t_hi), t_lo, np.inf)
