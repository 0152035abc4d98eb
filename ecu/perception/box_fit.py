"""Oriented box fitting: one rectangle on the ground plane per cluster, plus its height span.

L-shape fitting by search (Zhang, Xu, Dolan, Zhang and Srinivasa 2017, "Efficient L-Shape
Fitting for Vehicle Detection Using Laser Scanners", IEEE IV, Algorithms 1, 2 and 4): for each
candidate heading ``theta`` in ``[0, pi/2)`` the cluster's points are projected on
``e1 = (cos theta, sin theta)`` and ``e2 = (-sin theta, cos theta)``; on each axis each point's
distance ``D`` to the nearer of the two bounding edges is taken, the edge being the one the
cluster as a whole is closer to (the smaller norm of the distance vectors), and the closeness
criterion ``beta(theta) = sum_i 1 / max(min(D1_i, D2_i), d0)`` scores how well the points lie
on two perpendicular edges. The best ``theta`` gives the rectangle of the projections' extremes.

Two departures from the paper, both measured on noisy synthetic scans: the paper's
``d0 = 0.01 m`` suits a 2D scanner of about 1 cm noise; with 2 cm range noise ``d0 = 0.05 m``
(points that near an edge count alike) is steadier (one 1.8 m face at 12 m: worst yaw of 30
scans 2 deg against 4; an L-shape at 22 m: no outlier against one of 43 deg). And the search
is coarse to fine (``COARSE_DEG`` steps, then ``angle_step_deg`` steps about the best): 35
angles instead of 90 for a 1 deg step, the same yaws on 150 random views. It runs for all
clusters and angles at once (arrays of points x angles, per-cluster ``ufunc.reduceat``).

A box has ``length_m >= width_m`` and ``yaw_rad`` along the length, in ``[-pi/2, pi/2)``: a
rectangle's heading is only known modulo pi. What a scan shows is the visible part of an object
(one or two faces), so the box is smaller than the object and its centre sits towards the
sensor; :func:`complete_boxes` grows each box to a typical size of its kind (a size prior),
keeping its visible edges and growing away from the sensor, in the spirit of the model-based
vehicle tracking of Petrovskaya and Thrun 2009 (Autonomous Robots 26(2-3)).

Known limits: a cluster of one or two cells (a far pedestrian) has no shape, so it becomes a
``min_extent_m`` box with an arbitrary yaw (``yaw_reliable`` False below ``min_yaw_length_m``);
a single visible face is ambiguous, its length either the object's width or part of its side
(:func:`complete_boxes` takes a face about a kind's width long for the short face, so a car
side occluded down to about 2 m is turned by 90 deg); a face seen at a grazing angle gets rays
too far apart to be one cluster, so it is missing from the box or a cluster of its own; a
cluster that is not box-shaped (a bush, a pedestrian next to a car) still gets a box.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

__all__ = ["Boxes", "fit_boxes", "complete_boxes"]

COARSE_DEG = 3.0   # the search's first pass; the second refines about its best at angle_step_deg


def _wrap_half_pi(a):
    """Angle(s) modulo pi, in [-pi/2, pi/2)."""
    return np.mod(np.asarray(a, dtype=float) + 0.5 * math.pi, math.pi) - 0.5 * math.pi


@dataclass(frozen=True)
class Boxes:
    """K oriented boxes; every field is an array of length K, in the frame of the points fitted."""

    centre_m: np.ndarray       # (K, 2)
    yaw_rad: np.ndarray        # direction of the length axis, in [-pi/2, pi/2)
    length_m: np.ndarray       # >= width_m
    width_m: np.ndarray
    z_min_m: np.ndarray        # height span of the cluster's returns
    z_max_m: np.ndarray
    n_points: np.ndarray       # returns in the cluster
    yaw_reliable: np.ndarray   # bool: the box is long enough for its yaw to mean something
    cluster_id: np.ndarray     # the cluster label each box was fitted to

    def __len__(self) -> int:
        return len(self.yaw_rad)

    @classmethod
    def empty(cls) -> "Boxes":
        return cls(np.zeros((0, 2)), *[np.zeros(0) for _ in range(5)], np.zeros(0, dtype=np.int64),
                   np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64))

    def select(self, mask) -> "Boxes":
        """The boxes of ``mask`` (bool or index array)."""
        return Boxes(*[getattr(self, f.name)[mask] for f in fields(self)])

    def tiled(self, n: int) -> "Boxes":
        """The K boxes n times over (n K boxes, the K in order, n times)."""
        return Boxes(*[np.concatenate([getattr(self, f.name)] * n) for f in fields(self)])

    def transformed(self, x_m: float, y_m: float, yaw_rad: float) -> "Boxes":
        """The boxes in the frame in which the points' frame sits at ``(x_m, y_m, yaw_rad)``."""
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        centre = self.centre_m @ np.array([[c, s], [-s, c]]) + (x_m, y_m)
        return Boxes(centre, _wrap_half_pi(self.yaw_rad + yaw_rad), self.length_m, self.width_m,
                     self.z_min_m, self.z_max_m, self.n_points, self.yaw_reliable, self.cluster_id)


def _edge_distances(proj: np.ndarray, group: np.ndarray, starts: np.ndarray):
    """Per point and angle, the distance to the cluster's chosen bounding edge on one axis, and
    the axis' (min, max) per cluster and angle (Zhang et al. 2017, Algorithm 4)."""
    hi = np.maximum.reduceat(proj, starts, axis=0)
    lo = np.minimum.reduceat(proj, starts, axis=0)
    to_hi = hi[group] - proj
    to_lo = proj - lo[group]
    use_hi = np.add.reduceat(to_hi * to_hi, starts, axis=0) < np.add.reduceat(to_lo * to_lo, starts, axis=0)
    return np.where(use_hi[group], to_hi, to_lo), lo, hi


def _closeness(xc: np.ndarray, group: np.ndarray, starts: np.ndarray, cos_t: np.ndarray,
               sin_t: np.ndarray, d0_m: float):
    """beta (K, A) of the clusters' centred points ``xc`` for the headings whose cos and sin are
    ``cos_t``, ``sin_t`` (shape (1, A): the same for every point; (n, A): per point), and the
    projections' (lo1, hi1, lo2, hi2), each (K, A)."""
    x, y = xc[:, :1], xc[:, 1:]
    d1, lo1, hi1 = _edge_distances(x * cos_t + y * sin_t, group, starts)
    d2, lo2, hi2 = _edge_distances(y * cos_t - x * sin_t, group, starts)
    beta = np.add.reduceat(1.0 / np.maximum(np.minimum(d1, d2), d0_m), starts, axis=0)
    return beta, lo1, hi1, lo2, hi2


def fit_boxes(xy_m: np.ndarray, labels: np.ndarray, z_min_m: np.ndarray, z_max_m: np.ndarray,
              n_points: np.ndarray, *, angle_step_deg: float = 1.0, max_length_m: float = np.inf,
              min_extent_m: float = 0.1, min_yaw_length_m: float = 1.0, d0_m: float = 0.05) -> Boxes:
    """One box per cluster of the (M, 2) points ``xy_m`` (``labels`` >= 0; -1 is left out), with
    the per-point height spans ``z_min_m``/``z_max_m`` and return counts ``n_points``.

    Clusters longer than ``max_length_m`` (static structure) give no box: those whose
    axis-aligned extent exceeds ``sqrt(2) max_length_m`` (they cannot fit) are dropped before the
    search, the rest after it. Extents are at least ``min_extent_m``."""
    sel = labels >= 0
    if not sel.any():
        return Boxes.empty()
    order = np.flatnonzero(sel)[np.argsort(labels[sel], kind="stable")]
    lab = labels[order]
    xy = xy_m[order]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    span = (np.maximum.reduceat(xy, starts, axis=0) - np.minimum.reduceat(xy, starts, axis=0)).max(axis=1)
    small = span <= math.sqrt(2.0) * max_length_m
    if not small.all():
        group = np.cumsum(np.r_[False, lab[1:] != lab[:-1]])
        keep = small[group]
        order, lab, xy = order[keep], lab[keep], xy[keep]
        if len(lab) == 0:
            return Boxes.empty()
        starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    group = np.cumsum(np.r_[False, lab[1:] != lab[:-1]])
    count = np.diff(np.r_[starts, len(lab)])
    mean = np.add.reduceat(xy, starts, axis=0) / count[:, None]
    xc = xy - mean[group]

    # coarse search over [0, pi/2), then the fine step about each cluster's best coarse heading
    step = math.radians(angle_step_deg)
    coarse = step * max(1, int(round(COARSE_DEG / angle_step_deg)))
    theta = np.arange(0.0, 0.5 * math.pi - 1e-9, coarse)
    beta = _closeness(xc, group, starts, np.cos(theta)[None, :], np.sin(theta)[None, :], d0_m)[0]
    fine = theta[np.argmax(beta, axis=1)][:, None] + np.arange(-coarse + step, coarse - 1e-9, step)   # (K, F)
    cos_f, sin_f = np.cos(fine), np.sin(fine)
    beta, lo1, hi1, lo2, hi2 = _closeness(xc, group, starts, cos_f[group], sin_f[group], d0_m)
    best = np.argmax(beta, axis=1)
    k = np.arange(len(starts))
    lo1, hi1, lo2, hi2 = lo1[k, best], hi1[k, best], lo2[k, best], hi2[k, best]
    t, c, s = fine[k, best], cos_f[k, best], sin_f[k, best]
    m1, m2 = 0.5 * (lo1 + hi1), 0.5 * (lo2 + hi2)
    centre = mean + np.stack([m1 * c - m2 * s, m1 * s + m2 * c], axis=1)
    ext1, ext2 = np.maximum(hi1 - lo1, min_extent_m), np.maximum(hi2 - lo2, min_extent_m)
    first_long = ext1 >= ext2
    length = np.where(first_long, ext1, ext2)
    width = np.where(first_long, ext2, ext1)
    yaw = _wrap_half_pi(np.where(first_long, t, t + 0.5 * math.pi))

    cells = order   # rows of the inputs, grouped per cluster
    boxes = Boxes(centre, yaw, length, width, np.minimum.reduceat(z_min_m[cells], starts),
                  np.maximum.reduceat(z_max_m[cells], starts), np.add.reduceat(n_points[cells], starts),
                  length >= min_yaw_length_m, lab[starts])
    return boxes.select(length <= max_length_m)


def complete_boxes(boxes: Boxes, prior_length_m: np.ndarray, prior_width_m: np.ndarray,
                   sensor_xy_m=(0.0, 0.0), face_tolerance_m: float = 0.3) -> Boxes:
    """The ``boxes`` grown to at least the size priors (per box; 0 leaves a box as it is), the
    hidden part on the far side from ``sensor_xy_m``.

    A box at most a prior width plus ``face_tolerance_m`` long (and nearer the prior width than
    the prior length) is taken for the object's short face and a little of its side: its length
    axis becomes the object's width axis. (An unoccluded box shows its visible faces whole, but a
    face seen at a grazing angle gets few rays, so the long side of a car seen nearly end-on
    shows as a short stub.) On each axis the box keeps the edge nearer the sensor and grows away
    from it; an axis along which the sensor lies within the box grows on both sides."""
    lp, wp = np.asarray(prior_length_m, dtype=float), np.asarray(prior_width_m, dtype=float)
    short_face = ((lp > 0) & (boxes.length_m <= wp + face_tolerance_m)
                  & (np.abs(boxes.length_m - wp) < np.abs(boxes.length_m - lp)))
    yaw = np.where(short_face, boxes.yaw_rad + 0.5 * math.pi, boxes.yaw_rad)
    vis_len = np.where(short_face, boxes.width_m, boxes.length_m)    # seen extent along the new yaw
    vis_wid = np.where(short_face, boxes.length_m, boxes.width_m)
    length, width = np.maximum(vis_len, lp), np.maximum(vis_wid, wp)
    u = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    rel = boxes.centre_m - np.asarray(sensor_xy_m, dtype=float)

    def grown(axis, seen, full):
        c = np.einsum("ij,ij->i", rel, axis)
        lo, hi = c - 0.5 * seen, c + 0.5 * seen
        return np.where(lo > 0.0, lo + 0.5 * full, np.where(hi < 0.0, hi - 0.5 * full, c))

    a, b = grown(u, vis_len, length), grown(v, vis_wid, width)
    centre = np.asarray(sensor_xy_m, dtype=float) + a[:, None] * u + b[:, None] * v
    long_first = length >= width
    return Boxes(centre, _wrap_half_pi(np.where(long_first, yaw, yaw + 0.5 * math.pi)),
                 np.maximum(length, width), np.minimum(length, width), boxes.z_min_m, boxes.z_max_m,
                 boxes.n_points, boxes.yaw_reliable, boxes.cluster_id)

