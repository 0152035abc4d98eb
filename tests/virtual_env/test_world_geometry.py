"""virtual_env.geometry against independent brute-force references (dense sampling, analytic cases)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st, assume
from scipy.spatial import cKDTree

from virtual_env.geometry import (
    Footprint,
    footprint_distance_many_m,
    footprint_distance_m,
    footprints_as_array,
    footprints_intersect,
    footprints_intersect_many,
    point_segment_distance,
    time_to_collision_many_s,
    time_to_collision_s,
    time_to_reach_disc_s,
    time_to_reach_polygon_s,
)
from runtime.angles import wrap_angle

coord = st.floats(-12.0, 12.0, allow_nan=False, allow_infinity=False)
yaw = st.floats(-4.0, 4.0, allow_nan=False, allow_infinity=False)
footprints = st.builds(Footprint, coord, coord, yaw,
                       st.floats(0.2, 8.0), st.floats(0.2, 4.0))
speed = st.floats(-12.0, 12.0, allow_nan=False, allow_infinity=False)
velocity = st.tuples(speed, speed)


# --- independent reference implementations --------------------------------------------------

def ref_corners(f):
    """Corners from a rotation matrix, not from the module's own code."""
    rot = np.array([[math.cos(f.yaw_rad), -math.sin(f.yaw_rad)],
                    [math.sin(f.yaw_rad), math.cos(f.yaw_rad)]])
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [f.length_m / 2, f.width_m / 2]
    return local @ rot.T + [f.x_m, f.y_m]


def boundary_samples(f, n_per_edge):
    c = ref_corners(f)
    s = np.linspace(0.0, 1.0, n_per_edge, endpoint=False)[:, None]
    pts = [c[i] + s * (c[(i + 1) % 4] - c[i]) for i in range(4)]
    return np.concatenate(pts), max(f.length_m, f.width_m) / n_per_edge


def inside(f, pts, tol=0.0):
    """Points inside the closed rectangle (local-frame test)."""
    d = np.asarray(pts) - [f.x_m, f.y_m]
    c, s = math.cos(f.yaw_rad), math.sin(f.yaw_rad)
    u = d[..., 0] * c + d[..., 1] * s
    v = -d[..., 0] * s + d[..., 1] * c
    return (np.abs(u) <= f.length_m / 2 + tol) & (np.abs(v) <= f.width_m / 2 + tol)


def brute_distance(a, b, n=500):
    pa, ha = boundary_samples(a, n)
    pb, hb = boundary_samples(b, n)
    d, _ = cKDTree(pb).query(pa)
    return float(d.min()), ha + hb


def moved(f, v, t):
    return f.translated(v[0] * t, v[1] * t)


# --- Footprint, helpers -----------------------------------------------------------------------

def test_corners_known_values_and_ccw():
    f = Footprint(1.0, 2.0, math.pi / 2, 4.0, 2.0)      # heading north
    np.testing.assert_allclose(f.corners(), [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-12)
    for g in (f, Footprint(-3, 5, 2.5, 5.0, 1.5)):
        c = g.corners()
        area = 0.5 * np.sum(c[:, 0] * np.roll(c[:, 1], -1) - np.roll(c[:, 0], -1) * c[:, 1])
        assert area == pytest.approx(g.length_m * g.width_m)   # positive: counter-clockwise
        np.testing.assert_allclose(c, ref_corners(g), atol=1e-12)


@pytest.mark.parametrize("args", [(0, 0, 0, 0.0, 1), (0, 0, 0, 1, -1), (math.nan, 0, 0, 1, 1),
                                  (0, 0, math.inf, 1, 1)])
def test_footprint_rejects_bad_values(args):
    with pytest.raises(ValueError):
        Footprint(*args)


def test_footprint_array_checks():
    with pytest.raises(ValueError):
        footprints_as_array(np.zeros((3, 4)))
    with pytest.raises(ValueError):
        footprints_as_array(np.array([[0, 0, 0, 1, 0.0]]))
    assert footprints_as_array([]).shape == (0, 5)


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle(a):
    w = wrap_angle(a)
    assert -math.pi <= w < math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)
    wa = wrap_angle(np.array([a, a]))
    assert np.all((-math.pi <= wa) & (wa < math.pi))
    np.testing.assert_allclose(np.cos(wa), math.cos(a), atol=1e-9)
    np.testing.assert_allclose(np.sin(wa), math.sin(a), atol=1e-9)


def test_wrap_angle_edges():
    assert wrap_angle(math.pi) == -math.pi
    assert wrap_angle(-math.pi) == -math.pi
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    np.testing.assert_allclose(wrap_angle(np.array([0.5, 7.0])), [0.5, 7.0 - 2 * math.pi])


@given(st.tuples(coord, coord), st.tuples(coord, coord), st.tuples(coord, coord))
def test_point_segment_distance_against_sampling(p, a, b):
    s = np.linspace(0, 1, 20001)[:, None]
    seg = np.asarray(a) + s * (np.asarray(b) - np.asarray(a))
    brute = np.hypot(*(seg - p).T).min()
    d = point_segment_distance(p, a, b)
    h = math.dist(a, b) / 20000
    assert d <= brute + 1e-9
    assert brute <= d + h + 1e-9


def test_point_segment_distance_degenerate_and_broadcast():
    assert point_segment_distance((3, 4), (0, 0), (0, 0)) == pytest.approx(5.0)
    d = point_segment_distance(np.array([[0, 1], [5, 0], [-2, 0]]), (0, 0), (2, 0))
    np.testing.assert_allclose(d, [1.0, 3.0, 2.0])


# --- intersection and distance -----------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(footprints, footprints)
def test_distance_against_dense_boundary_sampling(a, b):
    d = footprint_distance_m(a, b)
    brute, h = brute_distance(a, b)
    if footprints_intersect(a, b):
        assert d == 0.0
        # a real overlap: boundaries come within the sampling step, or one contains the other
        assert brute <= h + 1e-9 or inside(b, [a.x_m, a.y_m]) or inside(a, [b.x_m, b.y_m])
    else:
        assert d > 0.0
        assert d <= brute + 1e-9          # exact is never above any sampled pair
        assert brute <= d + h + 1e-9      # and the samples come within their spacing of it
        assert not np.any(inside(b, boundary_samples(a, 100)[0]))


@settings(max_examples=200, deadline=None)
@given(footprints, footprints, st.floats(-3.2, 3.2), coord, coord)
def test_distance_symmetric_and_rigid_motion_invariant(a, b, rot, tx, ty):
    d = footprint_distance_m(a, b)
    assert footprint_distance_m(b, a) == pytest.approx(d, abs=1e-9)
    c, s = math.cos(rot), math.sin(rot)

    def rigid(f):
        return Footprint(c * f.x_m - s * f.y_m + tx, s * f.x_m + c * f.y_m + ty,
                         f.yaw_rad + rot, f.length_m, f.width_m)
    assert footprint_distance_m(rigid(a), rigid(b)) == pytest.approx(d, abs=1e-9)


@pytest.mark.parametrize("bx, by, byaw, bl, bw, expected", [
    (5.0, 0.0, 0.0, 2.0, 2.0, 2.0),                          # face to face
    (5.0, 4.0, 0.0, 2.0, 2.0, math.hypot(2.0, 2.0)),         # corner to corner
    (4.0, 0.0, 0.0, 2.0, 2.0, 1.0),
    (3.0, 0.0, 0.0, 2.0, 2.0, 0.0),                          # touching faces
    (0.0, 0.0, 0.7, 2.0, 2.0, 0.0),                          # same centre
    (4.0 + math.sqrt(0.5), 0.0, math.pi / 4, 1.0, 1.0, 2.0),  # diamond corner pointing at a face
    (0.0, 1.0 + 3.0 + 0.5 * math.hypot(6.0, 1.0), math.atan2(1.0, 6.0) + math.pi / 2, 6.0, 1.0, 3.0),
])
def test_distance_analytic_cases(bx, by, byaw, bl, bw, expected):
    a = Footprint(0.0, 0.0, 0.0, 4.0, 2.0)
    b = Footprint(bx, by, byaw, bl, bw)
    assert footprint_distance_m(a, b) == pytest.approx(expected, abs=1e-12)
    assert footprints_intersect(a, b) == (expected == 0.0)


@settings(max_examples=300, deadline=None)
@given(footprints, footprints, st.floats(-1e-6, 1e-6))
def test_intersect_iff_distance_zero_near_touching(a, b, eps):
    # place b exactly (up to eps) touching a's front face, possibly rotated
    c, s = math.cos(a.yaw_rad), math.sin(a.yaw_rad)
    off = a.length_m / 2 + b.length_m / 2 + eps
    b = Footprint(a.x_m + c * off, a.y_m + s * off, a.yaw_rad, b.length_m, b.width_m)
    d = footprint_distance_m(a, b)
    assert footprints_intersect(a, b) == (d == 0.0)
    assert d <= max(eps, 0.0) + 1e-9


@settings(max_examples=200, deadline=None)
@given(footprints, footprints)
def test_intersect_iff_distance_zero_random(a, b):
    assert footprints_intersect(a, b) == (footprint_distance_m(a, b) == 0.0)


@settings(max_examples=60, deadline=None)
@given(footprints, st.lists(footprints, min_size=0, max_size=12),
       st.lists(velocity, min_size=12, max_size=12), velocity)
def test_vectorised_matches_scalar(a, others, vels, va):
    vels = vels[:len(others)]
    np.testing.assert_array_equal(footprints_intersect_many(a, others),
                                  [footprints_intersect(a, b) for b in others])
    np.testing.assert_allclose(footprint_distance_many_m(a, others),
                               [footprint_distance_m(a, b) for b in others], atol=1e-9)
    ttc = time_to_collision_many_s(a, va, others, np.array(vels).reshape(-1, 2), horizon_s=5.0)
    ref = [time_to_collision_s(a, va, b, v, horizon_s=5.0) for b, v in zip(others, vels)]
    np.testing.assert_allclose(ttc, ref, atol=1e-9)
    arr = footprints_as_array(others)
    np.testing.assert_allclose(footprint_distance_many_m(a, arr), footprint_distance_many_m(a, others))


# --- time to collision -------------------------------------------------------------------------

def check_ttc_against_sampling(a, va, b, vb, horizon_s=5.0, n=4001):
    ttc = time_to_collision_s(a, va, b, vb, horizon_s=horizon_s)
    rel = (va[0] - vb[0], va[1] - vb[1])
    speed = math.hypot(*rel)
    ts = np.linspace(0.0, horizon_s, n)
    moved_a = np.tile(a.as_array(), (n, 1))
    moved_a[:, 0] += rel[0] * ts
    moved_a[:, 1] += rel[1] * ts
    d = footprint_distance_many_m(b, moved_a)     # distance along the relative motion
    hits = np.flatnonzero(d == 0.0)
    if hits.size:
        assert ttc <= ts[hits[0]] + 1e-9, "TTC later than a sampled contact"
    if math.isinf(ttc):
        assert hits.size == 0
        # distance is speed-Lipschitz in t: no sample gap can hide a contact
        assert np.all(d > 0.0)
    else:
        assert 0.0 <= ttc <= horizon_s
        at = footprint_distance_m(moved(a, rel, ttc), b)
        assert at <= 1e-7, "no contact at the reported TTC"
        if ttc > 0.0:
            delta = min(ttc, 1e-6 / max(speed, 1e-12))
            assert not footprints_intersect(moved(a, rel, ttc - delta), b), "contact before TTC"
            assert np.all(d[ts < ttc - delta] > 0.0)
    # if every sample is farther than the motion between samples can close, there is no contact
    if np.all(d > speed * (ts[1] - ts[0]) / 2 + 1e-9):
        assert math.isinf(ttc)
    return ttc


@settings(max_examples=150, deadline=None)
@given(footprints, velocity, footprints, velocity)
def test_ttc_against_time_sampling_random(a, va, b, vb):
    check_ttc_against_sampling(a, va, b, vb)


@settings(max_examples=150, deadline=None)
@given(footprints, footprints, st.floats(0.3, 6.0), st.tuples(st.floats(-2, 2), st.floats(-2, 2)),
       velocity)
def test_ttc_against_time_sampling_aimed(a, b, t_hit, miss, vb):
    # a aimed at where b will be at t_hit, with a miss offset: many glancing and near-miss cases
    target = (b.x_m + vb[0] * t_hit + miss[0], b.y_m + vb[1] * t_hit + miss[1])
    va = ((target[0] - a.x_m) / t_hit, (target[1] - a.y_m) / t_hit)
    assume(math.hypot(*va) < 60)
    check_ttc_against_sampling(a, va, b, vb, horizon_s=8.0)


def test_ttc_catches_contact_between_samples():
    # a thin box crossing a thin pole at 40 m/s: in contact for only 1.5 ms
    ped = Footprint(-10.2, 0.0, 0.0, 0.05, 0.5)
    pole = Footprint(0.0, 0.0, 0.0, 0.01, 0.1)
    ttc = time_to_collision_s(ped, (40.0, 0.0), pole, (0.0, 0.0))
    assert ttc == pytest.approx((10.2 - 0.025 - 0.005) / 40.0)
    # a 10 ms sampling misses it entirely
    assert not any(footprints_intersect(moved(ped, (40.0, 0.0), k * 0.01), pole) for k in range(1000))


def test_ttc_special_cases():
    a = Footprint(0.0, 0.0, 0.0, 4.0, 2.0)
    b = Footprint(10.0, 0.0, 0.0, 4.0, 2.0)
    assert time_to_collision_s(a, (2.0, 0.0), b, (0.0, 0.0)) == pytest.approx(3.0)
    assert time_to_collision_s(a, (2.0, 0.0), b, (1.0, 0.0)) == pytest.approx(6.0)
    assert time_to_collision_s(a, (2.0, 0.0), b, (1.0, 0.0), horizon_s=5.9) == math.inf
    assert time_to_collision_s(a, (2.0, 0.0), b, (1.9, 0.0), horizon_s=math.inf) == pytest.approx(60.0)
    assert time_to_collision_s(a, (-1.0, 0.0), b, (0.0, 0.0)) == math.inf      # moving apart
    assert time_to_collision_s(a, (0.0, 0.0), b, (0.0, 0.0)) == math.inf       # both still
    assert time_to_collision_s(a, (0.0, 0.0), a.translated(1, 1), (5.0, 5.0)) == 0.0  # overlapping
    # sliding past with the sides exactly touching counts as contact (closed sets)
    side = Footprint(10.0, 2.0, 0.0, 4.0, 2.0)
    assert time_to_collision_s(a, (2.0, 0.0), side, (0.0, 0.0)) == pytest.approx(3.0)
    assert time_to_collision_s(a, (2.0, 0.0), side.translated(0, 1e-9), (0.0, 0.0)) == math.inf
    with pytest.raises(ValueError):
        time_to_collision_s(a, (0, 0), b, (0, 0), horizon_s=-1.0)
    with pytest.raises(ValueError):
        time_to_collision_s(a, (math.nan, 0), b, (0, 0))


# --- swept footprint against zones -----------------------------------------------------------

def ref_rect_point_distance(f, p):
    d = np.asarray(p, float) - [f.x_m, f.y_m]
    c, s = math.cos(f.yaw_rad), math.sin(f.yaw_rad)
    u, v = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    return np.hypot(np.maximum(np.abs(u) - f.length_m / 2, 0), np.maximum(np.abs(v) - f.width_m / 2, 0))


@settings(max_examples=150, deadline=None)
@given(footprints, velocity, st.tuples(coord, coord), st.floats(0.2, 4.0))
def test_time_to_reach_disc_against_sampling(f, v, centre, r):
    horizon = 4.0
    t = time_to_reach_disc_s(f, v, centre, r, horizon_s=horizon)
    ts = np.linspace(0, horizon, 4001)
    # disc centre relative to the moving footprint
    pts = np.asarray(centre) - np.outer(ts, v)
    d = ref_rect_point_distance(f, pts) - r          # <= 0: touching
    speed = math.hypot(*v)
    hits = np.flatnonzero(d <= 0.0)
    if hits.size:
        assert t <= ts[hits[0]] + 1e-9
    if math.isinf(t):
        assert hits.size == 0
    else:
        assert abs(ref_rect_point_distance(f, np.asarray(centre) - np.asarray(v) * t) - r) <= 1e-7 or t == 0.0
        if t > 0:
            delta = min(t, 1e-6 / max(speed, 1e-12))
            assert ref_rect_point_distance(f, np.asarray(centre) - np.asarray(v) * (t - delta)) > r
    if np.all(d > speed * (ts[1] - ts[0]) / 2 + 1e-9):
        assert math.isinf(t)


def segments_cross(p1, p2, q1, q2):
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    return (orient(p1, p2, q1) * orient(p1, p2, q2) <= 0) and (orient(q1, q2, p1) * orient(q1, q2, p2) <= 0)


def ref_rect_polygon_intersect(f, poly):
    rc = ref_corners(f)
    if np.any(inside(f, poly)):
        return True
    # rectangle corner inside the convex (ccw) polygon
    for p in rc:
        if all((poly[(i + 1) % len(poly)][0] - poly[i][0]) * (p[1] - poly[i][1])
               - (poly[(i + 1) % len(poly)][1] - poly[i][1]) * (p[0] - poly[i][0]) >= 0
               for i in range(len(poly))):
            return True
    return any(segments_cross(rc[i], rc[(i + 1) % 4], poly[j], poly[(j + 1) % len(poly)])
               for i in range(4) for j in range(len(poly)))


HEXAGON = np.array([[math.cos(k * math.pi / 3) * 2.0, math.sin(k * math.pi / 3) * 1.2] for k in range(6)])


@settings(max_examples=60, deadline=None)
@given(footprints, velocity, coord, coord)
def test_time_to_reach_polygon_against_sampling(f, v, px, py):
    poly = HEXAGON + [px / 2, py / 2]
    horizon = 3.0
    t = time_to_reach_polygon_s(f, v, poly[::-1], horizon_s=horizon)   # clockwise input is fine
    ts = np.linspace(0, horizon, 201)
    hit = [ref_rect_polygon_intersect(moved(f, v, tk), poly) for tk in ts]
    if any(hit):
        assert t <= ts[hit.index(True)] + 1e-9
    if math.isinf(t):
        assert not any(hit)
    else:
        assert ref_rect_polygon_intersect(moved(f, v, t + 1e-7), poly) or \
            ref_rect_polygon_intersect(moved(f, v, t), poly)
        if t > 0:
            delta = min(t, 1e-6 / max(math.hypot(*v), 1e-12))
            assert not ref_rect_polygon_intersect(moved(f, v, t - delta), poly)


@settings(max_examples=100, deadline=None)
@given(footprints, velocity, footprints)
def test_polygon_of_a_footprint_matches_ttc(f, v, b):
    assert time_to_reach_polygon_s(f, v, b.corners(), horizon_s=6.0) == pytest.approx(
        time_to_collision_s(f, v, b, (0.0, 0.0), horizon_s=6.0), abs=1e-9)


def test_polygon_must_be_convex():
    with pytest.raises(ValueError):
        time_to_reach_polygon_s(Footprint(0, 0, 0, 1, 1), (1, 0), [(0, 0), (2, 0), (1, 0.2), (2, 2), (0, 2)])
    with pytest.raises(ValueError):
        time_to_reach_polygon_s(Footprint(0, 0, 0, 1, 1), (1, 0), [(0, 0), (1, 0), (2, 0)])
    with pytest.raises(ValueError):
        time_to_reach_disc_s(Footprint(0, 0, 0, 1, 1), (1, 0), (0, 0), 0.0)
