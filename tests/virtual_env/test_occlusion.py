"""virtual_env.occlusion: ray-cast visible fraction behind static occluders and other actors, on
hand-made geometry with known answers and against shapely on random seeded scenes."""

import math
import time

import numpy as np
import pytest

from virtual_env.geometry import Footprint
from virtual_env.occlusion import (
    DEFAULT_MIN_VISIBLE_FRACTION,
    Occluder,
    ray_visibility,
    visible_fraction,
    visible_fractions,
)
from virtual_env.sensor import VirtualSensor

ORIGIN = (0.0, 0.0)
TARGET = Footprint(10.0, 0.0, 0.0, 1.0, 2.0)      # symmetric about the x axis seen from ORIGIN
HALF_EXTENT_RAD = math.atan2(1.0, 9.5)            # its extreme rays through the near corners


def wall(x_m, y0_m, y1_m, thick_m=0.2):
    """Axis-aligned wall at x = x_m from y0_m to y1_m, as a polygon ring."""
    h = thick_m / 2
    return np.array([[x_m - h, y0_m], [x_m + h, y0_m], [x_m + h, y1_m], [x_m - h, y1_m]])


# --- hand-made geometry --------------------------------------------------------------------------

def test_unobstructed_target_is_fully_visible():
    assert visible_fraction(ORIGIN, TARGET, []) == 1.0
    beside = Occluder.box("kiosk", 5.0, 6.0, 0.0, 2.0, 2.0)        # off the line of sight
    assert visible_fraction(ORIGIN, TARGET, [beside.polygon_m]) == 1.0
    assert visible_fractions(ORIGIN, [TARGET], [beside]).tolist() == [1.0]


def test_wall_fully_between_hides_everything():
    assert visible_fraction(ORIGIN, TARGET, [wall(5.0, -5.0, 5.0)]) == 0.0
    assert visible_fractions(ORIGIN, [TARGET], [Occluder("wall", wall(5.0, -5.0, 5.0))]).tolist() == [0.0]


@pytest.mark.parametrize("rays", [8, 32, 33, 64])
def test_wall_over_half_the_extent_hides_half(rays):
    half = wall(5.0, -5.0, 0.0)                  # ends exactly on the centre bearing
    f = visible_fraction(ORIGIN, TARGET, [half], rays=rays)
    assert abs(f - 0.5) <= 1.0 / rays
    if rays % 2 == 0:
        assert f == 0.5                          # midpoint rays: none on the wall's end
    bearings, vis = ray_visibility(ORIGIN, TARGET, [half], rays=rays)
    assert np.all(vis[bearings > 1e-12]) and not np.any(vis[bearings < -1e-12])


def test_rays_spread_evenly_over_the_extent():
    bearings, vis = ray_visibility(ORIGIN, TARGET, [], rays=32)
    step = 2 * HALF_EXTENT_RAD / 32
    np.testing.assert_allclose(bearings, -HALF_EXTENT_RAD + step * (np.arange(32) + 0.5), atol=1e-12)
    assert vis.all()


def test_occluder_behind_sensor_or_behind_target_does_not_hide():
    behind_sensor = wall(-5.0, -5.0, 5.0)
    behind_target = wall(15.0, -5.0, 5.0)
    flush_behind = wall(10.6, -5.0, 5.0)         # touches the target's far face
    assert visible_fraction(ORIGIN, TARGET, [behind_sensor, behind_target, flush_behind]) == 1.0
    # an occluder edge exactly at the hit distance is not strictly closer: the target's own outline
    # used as an occluder does not hide it (a car parked flush against a wall stays visible)
    assert visible_fraction(ORIGIN, TARGET, [TARGET.corners()]) == 1.0
    # but the same wall moved in front does
    assert visible_fraction(ORIGIN, TARGET, [wall(8.0, -5.0, 5.0)]) == 0.0


def test_target_spanning_the_pi_bearing_wrap():
    target = Footprint(-10.0, 0.0, 0.0, 1.0, 4.0)                  # due west: bearings around +-pi
    half_rad = math.atan2(2.0, 9.5)
    bearings, vis = ray_visibility(ORIGIN, target, [], rays=32)
    assert vis.all()
    dev = np.abs(np.mod(bearings, 2 * math.pi) - math.pi)           # angle from due west
    assert np.all(dev < half_rad) and dev.max() > 0.9 * half_rad   # over the extent, not around 0
    assert np.sum(bearings > 0) == 16                               # half each side of the wrap
    # a wall due east (where a naive min/max of atan2 would put the rays) changes nothing
    assert visible_fraction(ORIGIN, target, [wall(5.0, -5.0, 5.0)]) == 1.0
    # a wall west covering the north half (bearings just below +pi) hides half
    assert visible_fraction(ORIGIN, target, [wall(-5.0, 0.0, 5.0)]) == 0.5
    assert visible_fraction(ORIGIN, target, [wall(-5.0, -5.0, 5.0)]) == 0.0


def test_sensor_inside_target_sees_all_of_it():
    box = [wall(x, -20.0, 20.0) for x in (9.0, 11.0)] + [wall(y, -20.0, 20.0) for y in (-3.0, 3.0)]
    for s in [(10.0, 0.5), (10.0, 0.0), (10.5, 1.0)]:                # inside, at the centre, on a corner
        assert visible_fraction(s, TARGET, box) == 1.0
        b, v = ray_visibility(s, TARGET, box)
        assert b.size == 0 and v.size == 0
        assert visible_fractions(s, [TARGET], [Occluder("w", p) for p in box]).tolist() == [1.0]


def test_parked_car_hides_pedestrian_until_she_steps_out():
    ego = Footprint(0.0, 0.0, 0.0, 4.5, 1.8)
    sx, sy, _ = VirtualSensor().sensor_pose(ego)                      # (2.4, 0): front bumper
    parked = Footprint(12.0, 2.6, 0.0, 4.5, 1.8)                      # at the kerb, ahead on the left
    car = Occluder.from_footprint("parked car", parked)
    ys = np.linspace(3.0, 0.5, 26)                                     # she walks out into the lane
    f = np.array([visible_fractions((sx, sy), [Footprint(15.0, y, 0.0, 0.5, 0.5)], [car])[0] for y in ys])
    assert f[0] == 0.0 and f[-1] == 1.0
    assert np.all(np.diff(f) >= -1.0 / 32)                            # comes into view monotonically
    seen = f >= DEFAULT_MIN_VISIBLE_FRACTION
    first = int(np.argmax(seen))
    assert 0 < first and seen[first:].all() and not seen[:first].any()
    # the same car as a moving actor (a target, not a static occluder) hides her as well
    ped = Footprint(15.0, 3.0, 0.0, 0.5, 0.5)
    assert visible_fractions((sx, sy), [parked, ped], []).tolist() == [1.0, 0.0]
    assert visible_fractions((sx, sy), [parked, ped], [], actors_occlude=False).tolist() == [1.0, 1.0]


def test_actors_occlude_each_other_but_never_themselves():
    near = Footprint(8.0, 0.0, 0.0, 4.5, 1.8)
    far = Footprint(20.0, 0.0, 0.0, 4.5, 1.8)
    aside = Footprint(20.0, 10.0, 0.0, 4.5, 1.8)
    f = visible_fractions(ORIGIN, [far, near, aside], [])
    assert f.tolist() == [0.0, 1.0, 1.0]
    assert visible_fractions(ORIGIN, [far], []).tolist() == [1.0]
    assert visible_fractions(ORIGIN, [far, near, aside], [], actors_occlude=False).tolist() == [1.0] * 3
    assert visible_fractions(ORIGIN, [], []).shape == (0,)


def test_non_convex_occluder_shows_what_lies_in_its_notch():
    # a U-shaped building open towards the sensor; its convex hull would hide the courtyard
    u = Occluder("courtyard", [[8, -4], [14, -4], [14, 4], [8, 4], [8, 2], [13, 2], [13, -2], [8, -2]])
    in_yard = Footprint(11.0, 0.0, 0.0, 1.0, 1.5)
    behind = Footprint(16.0, 0.0, 0.0, 1.0, 1.5)
    at_arm = Footprint(11.0, 1.8, 0.0, 1.0, 1.0)                      # half behind the upper arm
    f = visible_fractions(ORIGIN, [in_yard, behind, at_arm], [u], actors_occlude=False)
    assert f[0] == 1.0 and f[1] == 0.0 and 0.0 < f[2] < 1.0
    assert visible_fraction(ORIGIN, in_yard, [u.polygon_m[[0, 1, 2, 3]]]) == 0.0   # the hull would


def test_edge_passing_behind_the_sensor_hides_the_near_end_of_a_wide_target():
    # a long target just ahead (extent ~174 deg, centre due north) and a thin triangle whose
    # edges sweep from bearing 170 deg behind the sensor (south of it) round to -30 deg: seen from
    # the target's direction it wraps through +-pi, yet it covers the bearings 170..177 deg
    target = Footprint(0.0, 1.5, 0.0, 20.0, 2.0)
    a = [math.cos(math.radians(170)), math.sin(math.radians(170))]
    b = [math.cos(math.radians(-30)), math.sin(math.radians(-30))]
    tri = np.array([a, [0.0, -0.6], b])
    bearings, vis = ray_visibility(ORIGIN, target, [tri], rays=128)
    np.testing.assert_array_equal(vis, bearings < math.radians(170))
    assert 3 <= np.count_nonzero(~vis) <= 8


def test_visible_fractions_agrees_with_visible_fraction():
    rng = np.random.default_rng(7)
    targets = [Footprint(*rng.uniform(-30, 30, 2), rng.uniform(-math.pi, math.pi),
                         rng.uniform(0.4, 5.0), rng.uniform(0.4, 2.0)) for _ in range(25)]
    static = [Occluder.box(f"b{k}", *rng.uniform(-30, 30, 2), rng.uniform(-3, 3),
                           rng.uniform(1, 8), rng.uniform(0.3, 4)) for k in range(10)]
    s = (0.5, -1.0)
    f = visible_fractions(s, targets, static, rays=16)
    for i, t in enumerate(targets):
        polys = [o.polygon_m for o in static] + [o.corners() for j, o in enumerate(targets) if j != i]
        assert f[i] == visible_fraction(s, t, polys, rays=16)
    assert 0.0 < f.mean() < 1.0                                         # the scene has some of each


# --- occluders and arguments ----------------------------------------------------------------------

def test_occluder_helpers():
    fp = Footprint(3.0, -2.0, 0.4, 4.5, 1.8)
    a = Occluder.from_footprint("car", fp)
    b = Occluder.box("car", 3.0, -2.0, 0.4, 4.5, 1.8)
    np.testing.assert_array_equal(a.polygon_m, fp.corners())
    assert a == b and hash(a) == hash(b) and a != Occluder.box("other", 3.0, -2.0, 0.4, 4.5, 1.8)
    with pytest.raises(ValueError):
        a.polygon_m[0, 0] = 1.0                                          # read-only
    src = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    c = Occluder("tri", src)
    src[0, 0] = 5.0                                                       # a copy was kept
    assert c.polygon_m[0, 0] == 0.0


@pytest.mark.parametrize("polygon, message", [
    ([[0, 0], [1, 0]], "at least 3 vertices"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "shape (N, 2)"),
    ([0, 1, 2, 3], "shape (N, 2)"),
    ([[0, 0], [1, 0], [math.nan, 1]], "finite"),
    ([[0, 0], [1, 0], [math.inf, 1]], "finite"),
    ([[0, 0], [1, 0], [0, 1], [0, 0]], "must not repeat the first vertex"),
    ([[0, 0], [1, 0], [1, 0], [0, 1]], "repeats vertex 1"),
    ([[0, 0], [1, 0], [2, 0]], "zero area"),
    ([[0, 0], [2, 0], [1, 0], [1, 1]], "folds back on itself at vertex 1"),
    ([[0, 0], [1, 1], [1, 0], [0, 1]], "self-intersecting"),
    ([[0, 0], [4, 0], [4, 4], [2, 0], [0, 4]], "self-intersecting"),   # vertex touching an edge
])
def test_invalid_occluder_polygons_raise(polygon, message):
    with pytest.raises(ValueError, match="Occluder 'bad'") as exc:
        Occluder("bad", polygon)
    assert message in str(exc.value)


def test_invalid_arguments_raise():
    with pytest.raises(ValueError, match="name must be a str"):
        Occluder(3, [[0, 0], [1, 0], [0, 1]])
    for rays in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="rays"):
            visible_fraction(ORIGIN, TARGET, [], rays=rays)
    with pytest.raises(ValueError, match="rays"):
        visible_fractions(ORIGIN, [TARGET], [], rays=0)
    with pytest.raises(ValueError, match="sensor_xy"):
        visible_fraction((0.0, math.nan), TARGET, [])
    with pytest.raises(ValueError, match="sensor_xy"):
        visible_fractions((0.0, 1.0, 2.0), [TARGET], [])


# --- independent cross-check against shapely ------------------------------------------------------

def _random_polygon(rng) -> np.ndarray:
    """A box or a star-shaped (generally non-convex) polygon; angle gaps < pi keep it simple."""
    c = rng.uniform(-15, 15, 2)
    if rng.random() < 0.4:
        return Occluder.box("b", *c, rng.uniform(-math.pi, math.pi), rng.uniform(0.5, 10),
                            rng.uniform(0.2, 4)).polygon_m
    k = int(rng.integers(4, 10))
    ang = (np.arange(k) + rng.uniform(0, 1, k)) * 2 * math.pi / k
    r = rng.uniform(0.5, 5, k)
    return c + np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)


def _random_footprint(rng) -> Footprint:
    return Footprint(*rng.uniform(-15, 15, 2), rng.uniform(-math.pi, math.pi),
                     rng.uniform(0.3, 6.0), rng.uniform(0.3, 3.0))


def _random_sensor(rng, shapely, polygons, near: Footprint):
    """A sensor point outside every polygon (inside one, shapely's nearest point would be the
    sensor itself while the ray test stops at the exit edge: a convention, not a disagreement);
    a third of them within 1 m of ``near``, where its extent is wide and edges pass behind."""
    area = shapely.union_all([shapely.Polygon(p) for p in polygons])
    close = rng.random() < 1 / 3
    while True:
        if close:
            r = 0.5 * math.hypot(near.length_m, near.width_m) + rng.uniform(0.0, 1.0)
            b = rng.uniform(-math.pi, math.pi)
            s = np.array([near.x_m + r * math.cos(b), near.y_m + r * math.sin(b)])
        else:
            s = rng.uniform(-25, 25, 2)
        if not area.covers(shapely.Point(s)):
            return s


def _shapely_visible(shapely, s, bearings, target, occluders):
    """Per-ray visibility by shapely: nearest hit on the target vs on the union of the occluders."""
    ends = s + 1000.0 * np.stack([np.cos(bearings), np.sin(bearings)], axis=1)
    rays = shapely.linestrings(np.stack([np.broadcast_to(s, ends.shape), ends], axis=1))
    origin = shapely.Point(s)
    d_target = shapely.distance(origin, shapely.intersection(rays, shapely.Polygon(target.corners())))
    assert not np.any(np.isnan(d_target)), "every ray must hit its target"
    if not occluders:
        return np.ones(bearings.size, dtype=bool)
    union = shapely.union_all([shapely.Polygon(p) for p in occluders])
    d_occ = shapely.distance(origin, shapely.intersection(rays, union))     # nan: ray misses them
    return np.isnan(d_occ) | (d_occ >= d_target - 1e-9)


def _near_a_corner(s, bearings, polygons, tol_rad=1e-6):
    v = np.concatenate(polygons) - s
    corner = np.arctan2(v[:, 1], v[:, 0])
    diff = np.abs(np.mod(bearings[:, None] - corner[None, :] + math.pi, 2 * math.pi) - math.pi)
    return diff.min(axis=1) < tol_rad


def test_ray_visibility_matches_shapely_on_random_scenes():
    shapely = pytest.importorskip("shapely")
    rng = np.random.default_rng(20240611)
    rays = 32
    mismatched = fully_hidden = fully_seen = 0
    for _ in range(200):
        target = _random_footprint(rng)
        occluders = [_random_polygon(rng) for _ in range(int(rng.integers(1, 6)))]
        s = _random_sensor(rng, shapely, occluders + [target.corners()], target)
        bearings, vis = ray_visibility(s, target, occluders, rays=rays)
        expected = _shapely_visible(shapely, s, bearings, target, occluders)
        bad = vis != expected
        assert not np.any(bad & ~_near_a_corner(s, bearings, occluders + [target.corners()])), \
            f"rays disagree with shapely away from any corner: sensor {s.tolist()}, target {target}"
        mismatched += int(bad.sum())
        f = visible_fraction(s, target, occluders, rays=rays)
        assert f == np.count_nonzero(vis) / rays
        assert visible_fractions(s, [target], [Occluder("o", p) for p in occluders], rays=rays)[0] == f
        fully_hidden += f == 0.0
        fully_seen += f == 1.0
    assert mismatched == 0                     # in practice no ray ever grazes a corner
    assert 10 < fully_hidden and 10 < fully_seen and fully_hidden + fully_seen < 190   # a varied set


def test_visible_fractions_with_actors_matches_shapely():
    shapely = pytest.importorskip("shapely")
    rng = np.random.default_rng(99)
    rays = 32
    for _ in range(40):
        targets = [_random_footprint(rng) for _ in range(int(rng.integers(2, 7)))]
        static = [_random_polygon(rng) for _ in range(int(rng.integers(0, 4)))]
        s = _random_sensor(rng, shapely, static + [t.corners() for t in targets], targets[0])
        f = visible_fractions(s, targets, [Occluder(f"o{k}", p) for k, p in enumerate(static)], rays=rays)
        for i, t in enumerate(targets):
            others = static + [o.corners() for j, o in enumerate(targets) if j != i]
            bearings, _ = ray_visibility(s, t, [], rays=rays)            # the ray set alone
            expected = _shapely_visible(shapely, s, bearings, t, others)
            slack = int(_near_a_corner(s, bearings, others + [t.corners()]).sum())
            assert abs(f[i] * rays - np.count_nonzero(expected)) <= slack


# --- cost (printed, not asserted: these VMs pause processes now and then; run with -s) ----------

def test_cost_of_40_targets_and_20_occluders():
    rng = np.random.default_rng(3)
    targets = [Footprint(rng.uniform(5, 60), rng.uniform(-30, 30), rng.uniform(-math.pi, math.pi),
                         rng.uniform(0.4, 5.0), rng.uniform(0.4, 2.0)) for _ in range(40)]
    static = [Occluder(f"o{k}", _random_polygon(rng) + [35.0, 0.0]) for k in range(20)]
    f = visible_fractions(ORIGIN, targets, static)
    assert f.shape == (40,) and np.all((0.0 <= f) & (f <= 1.0))
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(20):
            visible_fractions(ORIGIN, targets, static)
        best = min(best, (time.perf_counter() - t0) / 20)
    print(f"\nvisible_fractions, 40 targets x 20 occluders x 32 rays: {best * 1e3:.2f} ms per call "
          f"(20 Hz budget 50 ms)")
