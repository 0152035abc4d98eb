"""Virtual rotating LiDAR of the virtual world: a point cloud of the scene's solids (pure numpy).

What it models: a spinning multi-beam scanner (a 16-channel unit by default) mounted on the ego. It
casts ``channels`` x ``A`` rays from one origin and reports, per ray, the first surface it meets:
the ground or one of the scene's :class:`Prism` solids (actors' footprints and occluders' polygons
extruded to a height).

Frames and units (m, rad): the map frame is ENU (x east, y north, z up, ground at z = 0), yaw
counter-clockwise from +x. The sensor sits at ``(mount_x_m, mount_y_m)`` in the ego frame (x forward,
y left, origin at the ego footprint centre), ``mount_z_m`` above the ground, its boresight along the
ego heading turned by ``mount_yaw_rad``. Its pose in the map frame is

    x_s = x + cos(yaw) mount_x - sin(yaw) mount_y,   y_s = y + sin(yaw) mount_x + cos(yaw) mount_y,
    z_s = mount_z,   yaw_s = wrap(yaw + mount_yaw).

The scan's points are in the *sensor* frame: x along the boresight, y left, z up, origin at the
sensor. ``(x, y)`` turned by ``yaw_s`` and moved by ``(x_s, y_s, z_s)`` is the map point.

Rays: channel ``c`` has elevation ``e_c`` (``channels`` values evenly spaced from
``lowest_elevation_deg``, channel 0, to ``highest_elevation_deg``); the azimuths ``a_k`` relative to
the boresight are the integer multiples ``k`` x ``horizontal_resolution_deg`` in [-180, 180) deg for
a full turn (``horizontal_fov_deg`` = 360), in [-fov/2, +fov/2] otherwise (so the boresight is always
a ray). A ray leaves the origin with horizontal heading ``yaw_s + a_k``; at horizontal distance
``h`` it is at height ``z_s + h tan(e_c)``, at slant range ``r = h / cos(e_c)``.

Hit rule: the return of a ray is its FIRST hit (smallest ``r``) among

* the ground plane z = 0 (descending rays only): ``h = z_s / tan(-e_c)``;
* the side walls of every prism: where the ray's horizontal line crosses an edge of the polygon
  with the ray's height within ``[z_min_m, z_max_m]`` (closed);
* the caps of every prism: where the ray reaches z = ``z_max_m`` or z = ``z_min_m`` at a horizontal
  point inside the polygon (closed; even-odd rule, so non-convex polygons are exact).

A prism is a closed surface: from outside this is the first point of the solid; from a sensor
inside one the ray returns on its inner wall or cap, and a face through the sensor origin itself
(nearer than 1e-9 m) is not hit (a sensor on a face looks out of it). A ray through a polygon
vertex or along an edge follows the half-open side rule (a vertex on the ray counts as lying on its
right), so a ray that only grazes a corner may or may not return. On a tie the ground wins, then
the prism listed first. The first hit is then kept only if
``min_range_m <= r <= range_m``; a hit nearer than ``min_range_m`` (the ego's own body, when passed
as a prism) blocks its ray and gives no point, as does a ray with no hit within range.

Noise and dropout, each drawn from the seeded generator only when its setting is above 0 and in
this order: every kept return's range gets Gaussian noise of ``range_noise_std_m`` along its ray (one
(N,) normal draw; the point is the unit direction times the noisy range, so a point may come out
nearer than ``min_range_m``), then each is lost with probability ``dropout_probability`` (one (N,)
uniform draw). So the same seed and inputs give the same scan, and with noise and dropout both 0
nothing is drawn at all (the default config has 0.02 m of noise: it draws).

Output order is deterministic: azimuth-major (ascending ``a_k``), then channel (ascending ``c``).

Algorithm: the horizontal geometry does not depend on the channel. Prisms whose nearest point is
beyond ``range_m`` are culled; each remaining edge's angular extent seen from the sensor selects the
few azimuths that can cross it (a conservative cull on the regular azimuth grid, one step of margin),
then the exact crossing distances of those (azimuth, edge) pairs, all prisms' edges stacked, are
sorted per (azimuth, prism) into the polygon's inside intervals along the ray (even-odd; odd count:
the sensor is inside). Per interval and channel the first face is the ray's entry into the box
[ta, tb] x [z_min, z_max] of its vertical plane (the slab rule: the wall at ta or the cap it
crosses), or from inside the face it leaves by; one (intervals x channels) pass, then a scattered
minimum with the ground per ray picks the return. :meth:`VirtualLidar.scan` measured on the
development VM (2 shared cores, Python 3.11, numpy 2.4), default config (16 x 900 rays, 0.02 m
noise), 20 actor boxes within 40 m and 6 occluder polygons (3 non-convex), 200 scans: median
0.9-1.2 ms, p99 1.3-1.8 ms, about 9,200 points (4,800 ground); the ground alone 0.2 ms. A 10 Hz
scan has 100 ms.

Known limits: flat ground (z = 0 everywhere, no slopes or kerbs); one instant per scan, no motion
distortion (a real scanner's rotation takes 1 / ``rate_hz``, during which the ego and the actors
move: 2 m at 20 m/s over a 10 Hz turn); no intensity, no multiple returns (the first hit only), no
beam divergence or mixed pixels (a ray is a line: what lies between two rays is missed); range
noise Gaussian and the same at every range, dropout independent per return (no weather); no
self-occlusion by the ego unless its body is passed as a prism, and then the sensor must be
outside it (from inside or on a face it sees the body's inner faces; ``min_range_m`` is the usual
stand-in for the body); prisms are vertical extrusions (no overhangs other than a prism with
``z_min_m`` > 0, e.g. a bridge deck or a canopy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from runtime.angles import wrap_angle
from runtime.scenario import LidarSpec
from virtual_env.geometry import Footprint, point_segment_distance
from virtual_env.occlusion import check_simple_polygon   # the simple-ring check Occluder uses too

__all__ = [
    "GROUND_LABEL",
    "LidarScan",
    "Prism",
    "VirtualLidar",
    "prism_of_footprint",
    "prism_of_polygon",
]

GROUND_LABEL = -1          # label of returns from the ground plane z = 0

_AT_SENSOR_M = 1e-9        # a face this near the origin is not hit (the sensor on a face looks out of it)


def _finite(owner: str, name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(v) or isinstance(value, bool):
        raise ValueError(f"{owner}.{name} must be a finite number, got {value!r}")
    return v


@dataclass(frozen=True, eq=False)
class Prism:
    """A solid the scanner sees: a simple polygon (map frame, (K,2), either winding, convex or not)
    extruded from z_min_m to z_max_m.

    Construction checks the shape, finiteness, heights and label only (one prism per actor per
    scan must be cheap); :func:`prism_of_polygon` also checks that the ring is simple.
    """

    polygon_m: np.ndarray
    z_min_m: float
    z_max_m: float
    label: int            # who: an actor id (>= 0) or an occluder's label chosen by the caller (<= -2)

    def __post_init__(self) -> None:
        # cheap checks only (a prism per actor per scan); prism_of_polygon also checks the ring is
        # simple. The even-odd rule keeps walls and caps consistent for any closed ring anyway.
        p = np.array(self.polygon_m, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
            raise ValueError(f"Prism.polygon_m must have shape (K, 2) with K >= 3, got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("Prism.polygon_m vertices must be finite (no nan or inf)")
        p.setflags(write=False)
        object.__setattr__(self, "polygon_m", p)
        z0 = _finite("Prism", "z_min_m", self.z_min_m)
        z1 = _finite("Prism", "z_max_m", self.z_max_m)
        if not z1 > z0:
            raise ValueError(f"Prism.z_max_m ({z1!r}) must be > z_min_m ({z0!r})")
        object.__setattr__(self, "z_min_m", z0)
        object.__setattr__(self, "z_max_m", z1)
        lab = self.label
        if isinstance(lab, bool) or not isinstance(lab, (int, np.integer)) or lab == GROUND_LABEL \
                or not -2**31 <= lab < 2**31:
            raise ValueError(f"Prism.label must be an int32 other than GROUND_LABEL ({GROUND_LABEL}): an actor id "
                             f">= 0 or an occluder label <= -2, got {lab!r}")
        object.__setattr__(self, "label", int(lab))

    # ndarray fields break the generated __eq__/__hash__: compare by value instead (as Occluder)
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Prism):
            return NotImplemented
        return (self.label == other.label and self.z_min_m == other.z_min_m and self.z_max_m == other.z_max_m
                and np.array_equal(self.polygon_m, other.polygon_m))

    def __hash__(self) -> int:
        return hash((self.label, self.z_min_m, self.z_max_m, self.polygon_m.tobytes()))


def _height(height_m: float) -> float:
    h = _finite("prism", "height_m", height_m)
    if not h > 0.0:
        raise ValueError(f"height_m must be > 0, got {height_m!r}")
    return h


def prism_of_footprint(footprint: Footprint, height_m: float, label: int) -> Prism:
    """The footprint's rectangle standing on the ground, ``height_m`` tall (an actor, a parked car)."""
    return Prism(footprint.corners(), 0.0, _height(height_m), label)


def prism_of_polygon(polygon_m, height_m: float, label: int) -> Prism:
    """A simple polygon (e.g. ``Occluder.polygon_m``) standing on the ground, ``height_m`` tall;
    ValueError if the ring is not simple (the check :class:`~virtual_env.occlusion.Occluder` does)."""
    h = _height(height_m)
    try:
        poly = check_simple_polygon(polygon_m)
    except ValueError as exc:
        raise ValueError(f"prism_of_polygon: {exc}") from None
    return Prism(poly, 0.0, h, label)


@dataclass(frozen=True, eq=False)
class LidarScan:
    """One scan: N returns in the sensor frame, azimuth-major then channel order."""

    points_m: np.ndarray      # float32 (N, 3), SENSOR frame: x forward along the boresight, y left, z up,
                              # origin at the sensor
    ring: np.ndarray          # uint8 (N,), channel index, 0 = lowest elevation
    label: np.ndarray         # int32 (N,), the Prism.label hit, or GROUND_LABEL
    sensor_pose: tuple[float, float, float, float]   # (x_m, y_m, z_m, yaw_rad) of the sensor in the map frame


class VirtualLidar:
    """Rotating multi-beam LiDAR mounted on the ego (see the module docstring)."""

    def __init__(self, config: LidarSpec = LidarSpec(), seed: int = 0,
                 rng: np.random.Generator | None = None) -> None:
        """``rng`` overrides ``seed``; without either the scanner is still deterministic (seed 0)."""
        if not isinstance(config, LidarSpec):
            raise ValueError(f"config must be a LidarSpec, got {type(config).__name__}")
        self.config = config
        self._rng = rng if rng is not None else np.random.default_rng(seed)
        self._k0, self._n_az = config._azimuth_steps()
        self._step_rad = math.radians(config.horizontal_resolution_deg)
        self._az = config.azimuths_rad                                   # (A,)
        e = config.elevations_rad                                        # (C,)
        self._tan_e = np.tan(e)
        self._cos_e = np.cos(e)
        with np.errstate(divide="ignore"):
            inv = 1.0 / self._tan_e
        self._inv_tan_e = inv                                            # +-inf for a level channel
        self._ground_h = np.where(self._tan_e < 0.0, config.mount_z_m * -inv, np.inf)   # (C,)
        self._level = self._tan_e == 0.0
        ca, sa = np.cos(self._az), np.sin(self._az)
        unit = np.stack([self._cos_e * ca[:, None], self._cos_e * sa[:, None],
                         np.broadcast_to(np.sin(e), (self._n_az, e.size))], axis=-1)
        self._unit_t = np.ascontiguousarray(unit.reshape(-1, 3).T)     # (3, A C): unit ray directions

    def sensor_pose(self, ego: Footprint) -> tuple[float, float, float, float]:
        """Sensor origin and boresight ``(x_m, y_m, z_m, yaw_rad)`` in the map frame."""
        cfg = self.config
        c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
        return (ego.x_m + c * cfg.mount_x_m - s * cfg.mount_y_m,
                ego.y_m + s * cfg.mount_x_m + c * cfg.mount_y_m,
                cfg.mount_z_m,
                wrap_angle(ego.yaw_rad + cfg.mount_yaw_rad))

    def scan(self, ego: Footprint, prisms: Sequence[Prism]) -> LidarScan:
        """One scan of ``prisms`` from the ego's sensor (module docstring: hit rule, noise, order).

        Draws from the scanner's generator only for noise and dropout above 0."""
        pose = self.sensor_pose(ego)
        r, lab = self._ranges(pose, prisms)                              # (A, C) each
        cfg = self.config
        idx = np.flatnonzero((r >= cfg.min_range_m) & (r <= cfg.range_m))
        rr = r.reshape(-1)[idx]
        if cfg.range_noise_std_m > 0.0 and idx.size:
            rr = rr + self._rng.normal(0.0, cfg.range_noise_std_m, size=idx.size)
        if cfg.dropout_probability > 0.0 and idx.size:
            kept = self._rng.random(idx.size) >= cfg.dropout_probability
            idx, rr = idx[kept], rr[kept]
        points = np.empty((idx.size, 3), dtype=np.float32)
        np.multiply(np.take(self._unit_t, idx, axis=1), rr, out=points.T, casting="same_kind")
        ring = (idx % self._tan_e.size).astype(np.uint8)
        return LidarScan(points, ring, np.take(lab, idx), pose)

    def _ranges(self, pose, prisms: Sequence[Prism]) -> tuple[np.ndarray, np.ndarray]:
        """Slant range of each ray's first hit (A, C), inf where there is none, and its label
        (A, C, int32). The float64 core of :meth:`scan`, before the range window, noise and dropout."""
        sx, sy, sz, syaw = pose
        n_az, n_ch = self._n_az, self._tan_e.size
        h = np.tile(self._ground_h, n_az)                                # (A C,) horizontal distance of the hit
        lab = np.full(n_az * n_ch, GROUND_LABEL, dtype=np.int32)
        iv = self._intervals(sx, sy, sz, syaw, prisms)
        if iv is not None:
            az, ta, tb, entered, z0, z1, iv_lab = iv
            hit = self._interval_hits(sz, ta, tb, entered, z0, z1)      # (I, C)
            rows, cols = np.nonzero(hit < self._ground_h)               # the ground wins a tie
            if rows.size:
                flat = az[rows] * n_ch + cols
                hv = hit[rows, cols]
                np.minimum.at(h, flat, hv)
                best = hv == h[flat]
                none = hit.shape[0]
                win = np.full(h.size, none, dtype=np.int64)             # lowest row wins: the prism listed first
                np.minimum.at(win, flat[best], rows[best])
                got = win < none
                lab[got] = iv_lab[win[got]]
        return (h.reshape(n_az, n_ch) / self._cos_e), lab.reshape(n_az, n_ch)

    def _interval_hits(self, sz: float, ta: np.ndarray, tb: np.ndarray, entered: np.ndarray,
                       z0: np.ndarray, z1: np.ndarray) -> np.ndarray:
        """Horizontal distance (I, C) of each channel's first hit on the faces of each interval
        ``[ta, tb]`` (I,) along its azimuth where the polygon's column ``z0``..``z1`` stands; inf: none.

        From outside the solid the first face is the entry of the ray into the box [ta, tb] x
        [z0, z1] of its vertical plane (slab rule: ``max(ta, lo)`` if not after ``min(tb, hi)``,
        ``[lo, hi]`` the distances at which the ray's height is within [z0, z1]); that is the wall
        at ``ta`` or the cap it crosses. A ray that starts inside (``entered`` false: the sensor is
        inside the polygon; and lo <= 0: inside the height range) hits the face it leaves by.
        """
        inv = self._inv_tan_e                                            # (C,), +-inf for a level channel
        with np.errstate(invalid="ignore"):
            a = (z0 - sz)[:, None] * inv                                 # where the ray is at z0, z1
            b = (z1 - sz)[:, None] * inv
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        if self._level.any():                                            # level: in the slab everywhere or nowhere
            inside = ((z0 <= sz) & (sz <= z1))[:, None]
            lo[:, self._level] = np.where(inside, -np.inf, np.inf)
            hi[:, self._level] = np.where(inside, np.inf, -np.inf)
        ta, tb = ta[:, None], tb[:, None]
        entry, leave = np.maximum(ta, lo), np.minimum(tb, hi)
        ok = entry <= leave
        if entered.all():
            return np.where(ok, entry, np.inf)                           # entry >= ta > _AT_SENSOR_M
        start_in = ~entered[:, None] & (lo <= _AT_SENSOR_M)
        hit = np.where(start_in, leave, entry)
        return np.where(ok & (hit > _AT_SENSOR_M), hit, np.inf)

    def _intervals(self, sx: float, sy: float, sz: float, syaw: float, prisms: Sequence[Prism]):
        """The inside intervals of the prisms' polygons along the rays' azimuths: azimuth index
        (I,), horizontal distances ``ta`` <= ``tb`` (I,), ``entered`` (I,; false: the interval starts
        at the sensor, inside the polygon), the prism's z_min, z_max and label (I,); None if no
        azimuth crosses a prism. Sorted by azimuth, then prism."""
        if len(prisms) == 0:
            return None
        for i, p in enumerate(prisms):
            if not isinstance(p, Prism):
                raise ValueError(f"prisms[{i}] must be a Prism, got {type(p).__name__}")
        cfg = self.config
        # --- stack every prism's edges: vertex i -> nxt[i] -------------------------------------
        counts = np.array([p.polygon_m.shape[0] for p in prisms])
        first_v = np.cumsum(counts) - counts
        verts = np.concatenate([p.polygon_m for p in prisms]) - (sx, sy)   # relative to the sensor
        n_e = verts.shape[0]
        nxt = np.arange(1, n_e + 1)
        nxt[first_v + counts - 1] = first_v
        owner = np.repeat(np.arange(counts.size), counts)               # prism of each edge
        z_lo = np.array([p.z_min_m for p in prisms])
        z_hi = np.array([p.z_max_m for p in prisms])
        labels = np.array([p.label for p in prisms], dtype=np.int32)
        # --- cull prisms whose nearest point is beyond range_m -----------------------------------
        d_edge = point_segment_distance((0.0, 0.0), verts, verts[nxt])
        d_h = np.minimum.reduceat(d_edge, first_v)
        far = d_h > cfg.range_m
        if far.any():   # a sensor inside a far-edged polygon is under its caps: horizontal distance 0
            a, b = verts, verts[nxt]
            up = (a[:, 1] > 0.0) != (b[:, 1] > 0.0)                       # +x ray crossings, half-open
            with np.errstate(divide="ignore", invalid="ignore"):
                x_cross = a[:, 0] + (0.0 - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
            inside = np.add.reduceat((up & (x_cross > 0.0)).astype(np.int64), first_v) % 2 == 1
            d_h = np.where(inside, 0.0, d_h)
        d_z = np.maximum(np.maximum(z_lo - sz, sz - z_hi), 0.0)
        keep_p = np.hypot(d_h, d_z) <= cfg.range_m
        if not keep_p.any():
            return None
        keep_e = keep_p[owner]
        # --- per edge, the azimuths that may cross it (conservative, 1 step margin) --------------
        e_idx = np.flatnonzero(keep_e)
        v0, v1 = verts[e_idx], verts[nxt[e_idx]]
        bear = wrap_angle(np.arctan2(verts[:, 1], verts[:, 0]) - syaw)   # per vertex, rel. boresight
        b0, b1 = bear[e_idx], bear[nxt[e_idx]]
        delta = wrap_angle(b1 - b0)
        lo = wrap_angle(b0 + np.minimum(delta, 0.0))
        hi = lo + np.abs(delta)
        # an edge through the sensor may get the wrong half turn here (a vertex at the sensor has
        # no bearing): its crossings are at t ~ 0, which are no hits, or at the arc's ends, which
        # the one-step margin keeps
        k0, n_az, step = self._k0, self._n_az, self._step_rad
        i_lo = np.maximum(np.ceil(lo / step).astype(np.int64) - k0 - 1, 0)
        i_hi = np.minimum(np.floor(hi / step).astype(np.int64) - k0 + 1, n_az - 1)
        j_lo = np.maximum(np.ceil((lo - 2 * math.pi) / step).astype(np.int64) - k0 - 1, 0)    # past -pi
        j_hi = np.minimum(np.floor((hi - 2 * math.pi) / step).astype(np.int64) - k0 + 1, i_lo - 1)
        start = np.concatenate([i_lo, j_lo])
        cnt = np.maximum(np.concatenate([i_hi, j_hi]) - start + 1, 0)
        total = int(cnt.sum())
        if total == 0:
            return None
        pair_e = np.repeat(np.tile(np.arange(e_idx.size), 2), cnt)       # into v0/v1
        pair_az = np.repeat(start - (np.cumsum(cnt) - cnt), cnt) + np.arange(total)
        # --- exact crossings of the (azimuth, edge) pairs ----------------------------------------
        heading = syaw + self._az
        dx, dy = np.cos(heading)[pair_az], np.sin(heading)[pair_az]
        p0, p1 = v0[pair_e], v1[pair_e]
        s0 = dx * p0[:, 1] - dy * p0[:, 0]                                 # side of each end: cross(d, v)
        s1 = dx * p1[:, 1] - dy * p1[:, 0]
        cross = np.flatnonzero((s0 > 0.0) != (s1 > 0.0))                 # half-open: a vertex on the ray counts once
        c01 = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]                  # cross(v0, v1) per edge
        t = c01[pair_e[cross]] / (s1[cross] - s0[cross])                 # horizontal distance along the ray
        ahead = t > _AT_SENSOR_M                                         # a face through the origin is not seen
        t, az, pe = t[ahead], pair_az[cross][ahead], pair_e[cross][ahead]
        if t.size == 0:
            return None
        pr = owner[e_idx][pe]
        # --- inside intervals per (azimuth, prism): sorted crossings, paired (even-odd) ----------
        key = az * counts.size + pr
        order = np.lexsort((t, key))
        t, key, az, pr = t[order], key[order], az[order], pr[order]
        n = t.size
        new = np.empty(n, dtype=bool)
        new[0] = True
        np.not_equal(key[1:], key[:-1], out=new[1:])
        g_start = np.flatnonzero(new)
        g = np.cumsum(new) - 1
        pos = np.arange(n) - g_start[g]
        odd = (np.diff(np.append(g_start, n)) % 2)[g]                    # odd count: the sensor is inside
        x = np.flatnonzero((pos + odd) % 2 == 1)                          # crossings where the ray leaves
        entered = pos[x] > 0                                             # else it starts inside (t = 0)
        ta = np.where(entered, t[np.maximum(x - 1, 0)], 0.0)
        pr = pr[x]
        return az[x], ta, t[x], entered, z_lo[pr], z_hi[pr], labels[pr]
