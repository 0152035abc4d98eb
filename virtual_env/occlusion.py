"""Occlusion of the virtual world's objects seen from the sensor (2-D bird's-eye view, pure numpy).

Rule: from the sensor origin ``s`` (map frame, m) cast ``rays`` rays over the target footprint's
angular extent as seen from ``s``, one through the middle of each of ``rays`` equal slices of that
extent (midpoint rule: no ray runs exactly through the target's extreme corners). A ray *hits* the
target at its nearest crossing with the target's boundary, at distance ``t_hit``; it is *visible* if
no occluder edge crosses it at a distance ``t`` with ``0 <= t < t_hit - 1e-9 m`` (edges touching the
target, e.g. a parked car flush with a wall, do not hide it). The visible fraction is
``visible rays / rays``; a sensor inside (or on the edge of) the target footprint sees all of it,
1.0.

Occluders are polygon boundaries: static ones (parked cars, buildings, walls; convex or not) and,
in :func:`visible_fractions`, every other target's footprint. The extent is measured relative to the
bearing of the target centre, so a target straddling the +-pi bearing wrap behind the sensor is
handled like any other. A sensor inside an occluder is stopped by the edge where each ray leaves
the polygon: it sees only what lies inside that polygon before the exit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from runtime.angles import wrap_angle
from virtual_env.geometry import Footprint, corners_many, footprints_as_array, point_segment_distance

__all__ = [
    "DEFAULT_MIN_VISIBLE_FRACTION",
    "check_simple_polygon",
    "Occluder",
    "ray_visibility",
    "visible_fraction",
    "visible_fractions",
]

# An object counts as seen when at least this share of its silhouette (of the rays over its
# angular extent) is visible: a pedestrian a quarter out from behind a parked car is seen.
DEFAULT_MIN_VISIBLE_FRACTION = 0.25

_EPS_M = 1e-9     # an occluder must cross a ray this much nearer than the target to hide it
_U_TOL = 1e-9     # slack on the target's own edges, so rounding never lets a ray miss its target
_CULL_M = 1e-6    # margins (m, rad) of the edge cull: it may keep an edge that cannot hide a
_CULL_RAD = 1e-6  # target, never drop one that can


def check_simple_polygon(polygon_m) -> np.ndarray:
    """The validated (N, 2) float copy of a simple polygon ring, read-only; ValueError otherwise."""
    p = np.array(polygon_m, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"polygon_m must have shape (N, 2), got {p.shape}")
    n = p.shape[0]
    if n < 3:
        raise ValueError(f"polygon_m needs at least 3 vertices, got {n}")
    if not np.all(np.isfinite(p)):
        raise ValueError("polygon_m vertices must be finite (no nan or inf)")
    e = np.roll(p, -1, axis=0) - p
    if np.all(p[0] == p[-1]):
        raise ValueError("polygon_m must not repeat the first vertex at the end (the ring closes itself)")
    zero = np.flatnonzero(np.all(e == 0.0, axis=1))
    if zero.size:
        raise ValueError(f"polygon_m repeats vertex {int(zero[0])} (zero-length edge)")
    q = p - p[0]
    far = q[int(np.argmax(np.sum(q * q, axis=1)))]
    scale2 = float(far @ far)
    if np.max(np.abs(q[:, 0] * far[1] - q[:, 1] * far[0])) <= 1e-12 * scale2:
        raise ValueError("polygon_m has zero area (all vertices collinear)")
    # simple ring: adjacent edges must not fold back onto each other ...
    e_next = np.roll(e, -1, axis=0)
    cross = e[:, 0] * e_next[:, 1] - e[:, 1] * e_next[:, 0]
    dot = np.sum(e * e_next, axis=1)
    fold = np.flatnonzero((np.abs(cross) <= 1e-12 * scale2) & (dot < 0.0))
    if fold.size:
        raise ValueError(f"polygon_m folds back on itself at vertex {int((fold[0] + 1) % n)}")
    # ... and non-adjacent edges must not touch (closed-segment test, all pairs at once)
    if n > 3:
        i, j = np.triu_indices(n, k=2)
        keep = ~((i == 0) & (j == n - 1))             # edge 0 and edge n-1 share vertex 0
        i, j = i[keep], j[keep]
        a, b, c, d = p[i], p[(i + 1) % n], p[j], p[(j + 1) % n]

        def orient(o, v, r):  # side of r from the line o -> v: -1, 0, +1
            return np.sign((v[:, 0] - o[:, 0]) * (r[:, 1] - o[:, 1])
                           - (v[:, 1] - o[:, 1]) * (r[:, 0] - o[:, 0]))

        def on_seg(o, v, r):  # r collinear with o-v: inside its bounding box
            return ((np.minimum(o[:, 0], v[:, 0]) <= r[:, 0]) & (r[:, 0] <= np.maximum(o[:, 0], v[:, 0]))
                    & (np.minimum(o[:, 1], v[:, 1]) <= r[:, 1]) & (r[:, 1] <= np.maximum(o[:, 1], v[:, 1])))

        o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
        hit = ((o1 != o2) & (o3 != o4)) | ((o1 == 0) & on_seg(a, b, c)) | ((o2 == 0) & on_seg(a, b, d)) \
            | ((o3 == 0) & on_seg(c, d, a)) | ((o4 == 0) & on_seg(c, d, b))
        k = np.flatnonzero(hit)
        if k.size:
            raise ValueError(f"polygon_m is self-intersecting: edge {int(i[k[0]])} meets edge {int(j[k[0]])}")
    p.setflags(write=False)
    return p


@dataclass(frozen=True, eq=False)
class Occluder:
    """A static occluder: a simple polygon ``polygon_m`` (N x 2, map frame, m, either winding)."""

    name: str
    polygon_m: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.name, str):
            raise ValueError(f"Occluder.name must be a str, got {type(self.name).__name__}")
        try:
            poly = check_simple_polygon(self.polygon_m)
        except ValueError as exc:
            raise ValueError(f"Occluder {self.name!r}: {exc}") from None
        object.__setattr__(self, "polygon_m", poly)

    # ndarray fields break the generated __eq__/__hash__: compare by name and vertices instead
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Occluder):
            return NotImplemented
        return self.name == other.name and np.array_equal(self.polygon_m, other.polygon_m)

    def __hash__(self) -> int:
        return hash((self.name, self.polygon_m.tobytes()))

    @classmethod
    def from_footprint(cls, name: str, footprint: Footprint) -> "Occluder":
        """The footprint's rectangle (e.g. a parked car) as an occluder."""
        return cls(name, footprint.corners())

    @classmethod
    def box(cls, name: str, x_m: float, y_m: float, yaw_rad: float, length_m: float,
            width_m: float) -> "Occluder":
        """An oriented box centred on ``(x_m, y_m)``, ``length_m`` along ``yaw_rad`` (a wall, a building)."""
        return cls.from_footprint(name, Footprint(x_m, y_m, yaw_rad, length_m, width_m))


def _edges(polygons: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Start points and edge vectors (E, 2) of all polygon rings, stacked."""
    if len(polygons) == 0:
        return np.empty((0, 2)), np.empty((0, 2))
    starts, vecs = [], []
    for poly in polygons:
        p = np.asarray(poly, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
            raise ValueError(f"an occluder polygon must have shape (N, 2) with N >= 2, got {p.shape}")
        starts.append(p)
        vecs.append(np.roll(p, -1, axis=0) - p)
    return np.concatenate(starts), np.concatenate(vecs)


def _check_rays(rays: int) -> int:
    if isinstance(rays, bool) or int(rays) != rays or rays < 1:
        raise ValueError(f"rays must be an integer >= 1, got {rays!r}")
    return int(rays)


def _ray_directions(s: np.ndarray, corners: np.ndarray, rays: int):
    """Rays over each target's angular extent; ``corners`` is (T, 4, 2).

    Returns the unit directions (T, R, 2), the centre vectors (T, 2) and the extent ``lo``, ``hi``
    (T,) in rad relative to the centre bearing.
    """
    centre = corners.mean(axis=1) - s                              # (T, 2)
    v = corners - s                                                # (T, 4, 2)
    # corner bearings relative to the centre bearing: never near +-pi for a sensor outside a
    # convex footprint, so min/max is the extent whatever the absolute bearing (no wrap issue)
    rel = _rel_bearing(centre, v)                                  # (T, 4)
    lo, hi = rel.min(axis=1), rel.max(axis=1)
    k = (np.arange(rays) + 0.5) / rays
    bearing = np.arctan2(centre[:, 1], centre[:, 0])[:, None] + lo[:, None] + k * (hi - lo)[:, None]
    return np.stack([np.cos(bearing), np.sin(bearing)], axis=-1), centre, lo, hi


def _rel_bearing(ref: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bearing of vectors ``v`` ((T,) K, 2) relative to ``ref`` (T, 2), in (-pi, pi]; (T, K)."""
    return np.arctan2(ref[:, None, 0] * v[..., 1] - ref[:, None, 1] * v[..., 0],
                      np.sum(ref[:, None, :] * v, axis=-1))


def _crossings(s: np.ndarray, d: np.ndarray, a: np.ndarray, e: np.ndarray):
    """Ray distance ``t`` and edge parameter ``u`` of ray ``s + t d`` against edge ``a + u e``.

    ``d`` is (..., R, 2), ``a`` and ``e`` broadcast to (..., E, 2); the result is (..., R, E).
    Parallel pairs give inf/nan, which fail every range test below (no hit).
    """
    w = a - s
    we = (w[..., 0] * e[..., 1] - w[..., 1] * e[..., 0])[..., None, :]   # cross(w, e): per edge only
    dx, dy = d[..., :, None, 0], d[..., :, None, 1]
    ex, ey = e[..., None, :, 0], e[..., None, :, 1]
    wx, wy = w[..., None, :, 0], w[..., None, :, 1]
    denom = dx * ey - dy * ex                                             # cross(d, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / denom
        t = we * inv
        u = (wx * dy - wy * dx) * inv                                     # cross(w, d) / cross(d, e)
    return t, u


def _candidates(s: np.ndarray, centre: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                reach_m: np.ndarray, a: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Bool (T, E): edges that can possibly cut a ray of each target (a conservative cull).

    An edge can only hide target i if it comes nearer to the sensor than the target's farthest
    corner and its angular interval as seen from the sensor overlaps the target's extent. This
    cheap (T, E) test keeps the costly (rays x edges) work to the few pairs that matter.
    """
    near = point_segment_distance(s, a, a + e) < reach_m[:, None] + _CULL_M          # (T, E)
    ps, pe = _rel_bearing(centre, a - s), _rel_bearing(centre, a + e - s)             # (T, E)
    e_lo, e_hi = np.minimum(ps, pe), np.maximum(ps, pe)
    lo_t, hi_t = lo[:, None] - _CULL_RAD, hi[:, None] + _CULL_RAD
    span = e_hi - e_lo
    # the edge subtends the shorter arc between its end bearings: through 0 if span < pi, through
    # +-pi (behind the target's direction) if span > pi; near pi it passes by the sensor: keep it
    direct = (e_lo <= hi_t) & (e_hi >= lo_t)
    behind = (e_hi <= hi_t) | (e_lo >= lo_t)
    overlap = np.where(span < math.pi - _CULL_RAD, direct,
                       np.where(span > math.pi + _CULL_RAD, behind, True))
    return near & overlap


def _visibility(s: np.ndarray, corners: np.ndarray, rays: int, occ_a: np.ndarray,
                occ_e: np.ndarray, occ_mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Ray directions (T, R, 2) and bool (T, R): ray visible. ``occ_a``/``occ_e`` (E, 2) are the
    occluder edges, ``occ_mask`` (T, E) which of them may hide which target (None: all)."""
    d, centre, lo, hi = _ray_directions(s, corners, rays)
    tgt_e = np.roll(corners, -1, axis=1) - corners                        # (T, 4, 2)
    t, u = _crossings(s, d, corners, tgt_e)                               # (T, R, 4)
    on = (u >= -_U_TOL) & (u <= 1.0 + _U_TOL) & (t >= 0.0)
    t_hit = np.where(on, t, np.inf).min(axis=-1)                          # (T, R)
    visible = np.ones(t_hit.shape, dtype=bool)
    if occ_a.shape[0] == 0:
        return d, visible
    reach_m = np.hypot(*(corners - s).transpose(2, 0, 1)).max(axis=1)    # (T,)
    cand = _candidates(s, centre, lo, hi, reach_m, occ_a, occ_e)
    if occ_mask is not None:
        cand &= occ_mask
    ti, ei = np.nonzero(cand)                                             # sorted by target
    if ti.size == 0:
        return d, visible
    t, u = _crossings(s, d[ti], occ_a[ei][:, None, :], occ_e[ei][:, None, :])   # (P, R, 1)
    t, u = t[..., 0], u[..., 0]
    block = (u >= 0.0) & (u <= 1.0) & (t >= 0.0) & (t < t_hit[ti] - _EPS_M)     # (P, R)
    first = np.flatnonzero(np.r_[True, ti[1:] != ti[:-1]])
    visible[ti[first]] = ~np.logical_or.reduceat(block, first, axis=0)
    return d, visible


def _sensor(sensor_xy) -> np.ndarray:
    s = np.asarray(sensor_xy, dtype=float).reshape(-1)
    if s.shape != (2,) or not np.all(np.isfinite(s)):
        raise ValueError(f"sensor_xy must be a finite (x_m, y_m) pair, got {sensor_xy!r}")
    return s


def ray_visibility(sensor_xy, target: Footprint, occluder_polygons: Sequence[np.ndarray],
                   rays: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """The rays of :func:`visible_fraction`: their bearings (R,) in rad, wrapped to [-pi, pi), and
    whether each is visible (bool, R). A sensor inside the target gives no rays (two empty arrays)."""
    s = _sensor(sensor_xy)
    rays = _check_rays(rays)
    if target.contains(float(s[0]), float(s[1])):
        return np.empty(0), np.empty(0, dtype=bool)
    a, e = _edges(occluder_polygons)
    d, vis = _visibility(s, target.corners()[None], rays, a, e, None)
    return wrap_angle(np.arctan2(d[0, :, 1], d[0, :, 0])), vis[0]


def visible_fraction(sensor_xy, target: Footprint, occluder_polygons: Sequence[np.ndarray],
                     rays: int = 32) -> float:
    """Share of ``rays`` rays over ``target``'s angular extent that no occluder edge cuts short.

    ``occluder_polygons`` are (N, 2) vertex rings in the map frame (``Occluder.polygon_m``); 1.0 if
    the sensor is inside the target footprint. See the module docstring for the exact rule.
    """
    _, vis = ray_visibility(sensor_xy, target, occluder_polygons, rays)
    return 1.0 if vis.size == 0 else float(np.count_nonzero(vis)) / vis.size


def visible_fractions(sensor_xy, targets: Sequence[Footprint], static_occluders: Sequence[Occluder],
                      actors_occlude: bool = True, rays: int = 32) -> np.ndarray:
    """Visible fraction (T,) of each target, hidden by ``static_occluders`` and, with
    ``actors_occlude``, by every other target's footprint (never by its own).

    Vectorised: a (targets x edges) cull keeps only edges nearer than a target's far corner and
    inside its angular extent, then one numpy pass over (kept pairs x rays). Measured on the
    development VM (2 cores, Python 3.11, numpy 2.4), 40 targets, 20 static occluders (boxes and
    8-vertex polygons, 280 edges with the actors), 32 rays: 1.3-2.2 ms per call on scattered street
    scenes; about 15 ms if nothing can be culled (every edge in front of every target). A 20 Hz
    tick has 50 ms.
    """
    s = _sensor(sensor_xy)
    rays = _check_rays(rays)
    arr = footprints_as_array(targets)
    n = arr.shape[0]
    if n == 0:
        return np.empty(0)
    corners = corners_many(arr)                                          # (T, 4, 2)
    sa, se = _edges([o.polygon_m for o in static_occluders])
    mask = None
    if actors_occlude and n > 1:
        a = np.concatenate([sa, corners.reshape(-1, 2)])
        e = np.concatenate([se, (np.roll(corners, -1, axis=1) - corners).reshape(-1, 2)])
        mask = np.ones((n, a.shape[0]), dtype=bool)
        own = sa.shape[0] + 4 * np.arange(n)[:, None] + np.arange(4)      # a target never hides itself
        mask[np.arange(n)[:, None], own] = False
    else:
        a, e = sa, se
    frac = np.count_nonzero(_visibility(s, corners, rays, a, e, mask)[1], axis=1) / rays
    # inside (or on the edge of) its footprint the sensor sees the whole target
    c, sn = np.cos(arr[:, 2]), np.sin(arr[:, 2])
    dx, dy = s[0] - arr[:, 0], s[1] - arr[:, 1]
    inside = ((np.abs(c * dx + sn * dy) <= 0.5 * arr[:, 3] + 1e-9)
              & (np.abs(-sn * dx + c * dy) <= 0.5 * arr[:, 4] + 1e-9))
    return np.where(inside, 1.0, frac)

