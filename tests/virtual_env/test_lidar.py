"""virtual_env.lidar: the rotating LiDAR's first-hit rule on hand-made geometry with known answers,
against an independent shapely ray cast on random seeded scenes, its sensor frame, seeded noise and
dropout, the field of view and the config checks."""

import math

import numpy as np
import pytest

from runtime.scenario import LidarSpec
from virtual_env.geometry import Footprint
from virtual_env.lidar import (
    GROUND_LABEL,
    LidarScan,
    Prism,
    VirtualLidar,
    prism_of_footprint,
    prism_of_polygon,
)

EGO = Footprint(0.0, 0.0, 0.0, 4.5, 1.8)          # default mount: sensor at (1.5, 0, 1.9), boresight +x
SX, SZ = 1.5, 1.9
EXACT = LidarSpec(range_noise_std_m=0.0)
F32_TOL_M = 2e-5                                  # float32 points: ~1e-7 relative at up to 100 m


def to_map(scan: LidarScan) -> np.ndarray:
    """The scan's points (N, 3) in the map frame, float64."""
    x, y, z, yaw = scan.sensor_pose
    p = scan.points_m.astype(float)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1], z + p[:, 2]], axis=1)


def box_ahead(near_x_m, depth_m, width_m, height_m, label, y_m=0.0):
    """An axis-aligned box whose near face is ``near_x_m`` ahead of the default sensor."""
    return prism_of_footprint(Footprint(SX + near_x_m + depth_m / 2, y_m, 0.0, depth_m, width_m), height_m, label)


# --- config --------------------------------------------------------------------------------------

def test_default_rays():
    cfg = LidarSpec()
    np.testing.assert_allclose(np.degrees(cfg.elevations_rad), np.arange(-15.0, 16.0, 2.0), atol=1e-12)
    az = np.degrees(cfg.azimuths_rad)
    assert az.size == 900 and cfg.rays_per_scan == 16 * 900
    np.testing.assert_allclose(np.diff(az), 0.4, atol=1e-9)
    assert az[0] == pytest.approx(-180.0) and az[-1] == pytest.approx(179.6) and np.any(az == 0.0)
    assert cfg.points_per_s_max == pytest.approx(144_000.0)
    one = LidarSpec(channels=1, lowest_elevation_deg=-5.0, highest_elevation_deg=-5.0)
    np.testing.assert_allclose(one.elevations_rad, [math.radians(-5.0)])


@pytest.mark.parametrize("fov_deg, res_deg, n", [(120.0, 0.4, 301), (90.0, 0.4, 225), (1.0, 2.0, 1),
                                                 (360.0, 0.7, 515), (360.0, 90.0, 4)])
def test_azimuth_grid(fov_deg, res_deg, n):
    az = np.degrees(LidarSpec(horizontal_fov_deg=fov_deg, horizontal_resolution_deg=res_deg).azimuths_rad)
    assert az.size == n
    assert np.all(np.abs(az) <= fov_deg / 2 + 1e-9) and np.any(np.abs(az) < 1e-12)   # boresight is a ray
    if fov_deg < 360.0:
        np.testing.assert_allclose(az, -az[::-1], atol=1e-9)                       # symmetric about it
    else:
        assert np.all(az < 180.0)                                                  # -180 once, not +180


@pytest.mark.parametrize("field, value", [
    ("channels", 0), ("channels", 2.5), ("channels", True), ("channels", 257),
    ("lowest_elevation_deg", -90.0), ("highest_elevation_deg", 90.0), ("lowest_elevation_deg", math.nan),
    ("lowest_elevation_deg", 20.0),                       # above highest
    ("horizontal_resolution_deg", 0.0), ("horizontal_resolution_deg", -1.0),
    ("horizontal_fov_deg", 0.0), ("horizontal_fov_deg", 361.0),
    ("range_m", 0.0), ("range_m", math.inf), ("min_range_m", -0.1), ("min_range_m", 100.0),
    ("rate_hz", 0.0), ("range_noise_std_m", -0.01), ("dropout_probability", 1.5),
    ("dropout_probability", -0.1), ("mount_x_m", math.inf), ("mount_y_m", "left"), ("mount_z_m", 0.0),
    ("mount_yaw_rad", math.nan),
])
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"^{field}"):
        LidarSpec(**{field: value})


def test_prism_errors():
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="polygon_m"):
        Prism(square[:2], 0.0, 1.0, 0)
    with pytest.raises(ValueError, match="finite"):
        Prism(np.where(square == 1.0, np.nan, square), 0.0, 1.0, 0)
    with pytest.raises(ValueError, match="z_max_m"):
        Prism(square, 1.0, 1.0, 0)
    with pytest.raises(ValueError, match="label"):
        Prism(square, 0.0, 1.0, GROUND_LABEL)
    with pytest.raises(ValueError, match="label"):
        Prism(square, 0.0, 1.0, 1.5)
    with pytest.raises(ValueError, match="height_m"):
        prism_of_footprint(EGO, 0.0, 3)
    with pytest.raises(ValueError, match="self-intersecting"):
        prism_of_polygon([[0, 0], [1, 1], [1, 0], [0, 1]], 2.0, -2)          # a bow tie
    with pytest.raises(ValueError, match="prisms\\[1\\]"):
        VirtualLidar(EXACT).scan(EGO, [prism_of_footprint(EGO, 1.0, 0), EGO])
    p = prism_of_polygon(square, 2.0, -2)
    assert p == Prism(square.tolist(), 0.0, 2.0, -2) and hash(p) == hash(Prism(square, 0, 2, -2))
    assert not p.polygon_m.flags.writeable


# --- known geometry by hand ----------------------------------------------------------------------

def test_wall_ahead_and_ground_radii():
    d, height = 10.0, 3.0
    lidar = VirtualLidar(EXACT)
    scan = lidar.scan(EGO, [box_ahead(d, 0.1, 60.0, height, 7)])
    e = LidarSpec().elevations_rad
    p = scan.points_m.astype(float)
    assert scan.points_m.dtype == np.float32 and scan.ring.dtype == np.uint8 and scan.label.dtype == np.int32
    # straight ahead, channel by channel
    ahead = np.abs(np.arctan2(p[:, 1], p[:, 0])) < 1e-6
    got = {int(r): (int(lab), pt) for r, lab, pt in zip(scan.ring[ahead], scan.label[ahead], p[ahead])}
    for c, ec in enumerate(e):
        ground_h = SZ / math.tan(-ec) if ec < 0 else math.inf
        z_wall = SZ + d * math.tan(ec)
        if ground_h < d:
            assert got[c][0] == GROUND_LABEL
            np.testing.assert_allclose(got[c][1], [ground_h, 0.0, -SZ], atol=F32_TOL_M)
        elif 0.0 <= z_wall <= height:
            assert got[c][0] == 7
            np.testing.assert_allclose(got[c][1], [d, 0.0, z_wall - SZ], atol=F32_TOL_M)
        else:
            assert c not in got                                    # over the wall, nothing within range
    assert sorted(got) == list(range(11))                          # -15 .. +5 deg: 3 ground, 8 wall
    # every wall point is on the plane x = d; behind the sensor only ground at the channels' radii
    np.testing.assert_allclose(p[scan.label == 7, 0], d, atol=F32_TOL_M)
    back = p[:, 0] < 0.0
    assert np.all(scan.label[back] == GROUND_LABEL)
    radius = SZ / np.tan(-e[scan.ring[back]])
    np.testing.assert_allclose(np.hypot(p[back, 0], p[back, 1]), radius, atol=F32_TOL_M)
    np.testing.assert_allclose(p[back, 2], -SZ, atol=F32_TOL_M)
    # the channels in range (slant <= 100 m): -15 .. -3 deg, at the 449 azimuths behind (|a| > 90 deg)
    assert set(np.unique(scan.ring[back]).tolist()) == set(range(7))
    assert np.count_nonzero(back) == 7 * (450 - 1)


def test_box_behind_box_is_hidden_unless_seen_over():
    front = box_ahead(10.0, 1.0, 4.0, 2.0, 1)
    lidar = VirtualLidar(EXACT)
    low = lidar.scan(EGO, [front, box_ahead(20.0, 2.0, 2.0, 1.5, 2)])
    assert 1 in low.label and 2 not in low.label
    tall = lidar.scan(EGO, [front, box_ahead(20.0, 2.0, 2.0, 5.0, 2)])
    z_map = to_map(tall)[:, 2]
    back = tall.label == 2
    assert back.any() and np.all(z_map[back] > 2.0)                # only what shows over the front box
    e = np.degrees(LidarSpec().elevations_rad)
    assert set(e[tall.ring[back]].round(6).tolist()) == {1.0, 3.0, 5.0, 7.0}
    # the front box is hit the same way in both scans
    np.testing.assert_array_equal(low.points_m[low.label == 1], tall.points_m[tall.label == 1])


def test_low_box_top_seen_from_above():
    lidar = VirtualLidar(EXACT)
    scan = lidar.scan(EGO, [box_ahead(4.0, 8.0, 6.0, 0.5, 3)])
    ahead = (np.abs(np.arctan2(scan.points_m[:, 1], scan.points_m[:, 0])) < 1e-6) & (scan.ring == 0)
    (x, y, z), = scan.points_m[ahead].astype(float)
    assert scan.label[ahead][0] == 3
    # -15 deg passes over the near edge (z = 0.83 m at 4 m) and lands on the top at 1.4 / tan 15
    np.testing.assert_allclose([x, z], [(SZ - 0.5) / math.tan(math.radians(15.0)), 0.5 - SZ], atol=F32_TOL_M)


def test_returns_nearer_than_min_range_are_dropped_and_block_their_ray():
    pole = box_ahead(0.2, 0.1, 0.1, 5.0, 4)                        # 0.2 m in front of the sensor
    cfg = LidarSpec(range_noise_std_m=0.0, min_range_m=0.5)
    scan = VirtualLidar(cfg).scan(EGO, [pole])
    assert 4 not in scan.label
    bearing = np.arctan2(scan.points_m[:, 1], scan.points_m[:, 0])
    assert not np.any((np.abs(bearing) < math.atan2(0.05, 0.3)) & (scan.ring <= 6))   # no ground behind it
    seen = VirtualLidar(LidarSpec(range_noise_std_m=0.0, min_range_m=0.1)).scan(EGO, [pole])
    assert 4 in seen.label


def test_culling_keeps_a_canopy_over_the_sensor_and_drops_far_prisms():
    big = np.array([[-400.0, -400.0], [400.0, -400.0], [400.0, 400.0], [-400.0, 400.0]])
    canopy = Prism(big, 5.0, 6.0, -2)                               # every edge beyond range
    far = prism_of_footprint(Footprint(150.0, 0.0, 0.0, 5.0, 5.0), 50.0, 5)
    scan = VirtualLidar(EXACT).scan(EGO, [canopy, far])
    up = LidarSpec().elevations_rad[scan.ring] > 0
    # 3 .. 15 deg reach the underside 3.1 m up within 100 m; 1 deg would need 178 m
    assert np.all(scan.label[up] == -2) and np.count_nonzero(up) == 900 * 7
    np.testing.assert_allclose(to_map(scan)[up, 2], 5.0, atol=F32_TOL_M)     # the underside
    assert 5 not in scan.label


def test_range_edge_and_a_prism_below_the_ground():
    lidar = VirtualLidar(EXACT)
    e1 = math.radians(1.0)
    for d, seen in ((99.5, True), (100.5, False)):        # the 1 deg channel: slant d / cos(1 deg)
        scan = lidar.scan(EGO, [box_ahead(d, 1.0, 10.0, 10.0, 5)])
        hit = scan.points_m[(scan.label == 5) & (scan.ring == 8)].astype(float)
        assert hit.size > 0 if seen else hit.size == 0
        if seen:
            np.testing.assert_allclose(np.linalg.norm(hit[np.abs(hit[:, 1]) < 1e-6], axis=1), d / math.cos(e1),
                                       atol=F32_TOL_M)
    # a box sunk from z = -1 m: the descending rays that reach the ground first stay on the ground
    sunk = Prism(Footprint(SX + 10.5, 0.0, 0.0, 1.0, 60.0).corners(), -1.0, 2.0, 6)
    scan = lidar.scan(EGO, [sunk])
    ahead = np.abs(np.arctan2(scan.points_m[:, 1], scan.points_m[:, 0])) < 1e-6
    labels = dict(zip(scan.ring[ahead].tolist(), scan.label[ahead].tolist()))
    assert [labels[c] for c in range(3)] == [GROUND_LABEL] * 3 and labels[3] == 6   # -9 deg: z = 0.32 m at 10 m


def test_rays_through_a_vertex_and_along_an_edge():
    lidar = VirtualLidar(EXACT)
    diamond = Prism(np.array([[SX + 8.5, 0.0], [SX + 10.5, 2.0], [SX + 12.5, 0.0], [SX + 10.5, -2.0]]), 0.0, 3.0, 1)
    along = Prism(np.array([[SX + 8.5, 0.0], [SX + 12.5, 0.0], [SX + 12.5, 3.0], [SX + 8.5, 3.0]]), 0.0, 3.0, 2)
    for prism in (diamond, along, Prism(along.polygon_m[::-1], 0.0, 3.0, 2)):     # either winding
        scan = lidar.scan(EGO, [prism])
        p = scan.points_m.astype(float)
        on = (np.abs(p[:, 1]) < 1e-9) & (p[:, 0] > 0) & (scan.label == prism.label)
        assert set(scan.ring[on].tolist()) == set(range(2, 12))       # -11 .. +7 deg reach the 8.5 m face
        np.testing.assert_allclose(p[on, 0], 8.5, atol=F32_TOL_M)     # the near vertex / the edge's near end


def test_sensor_inside_a_prism_sees_its_inner_faces():
    # a room 10 m each way from the sensor, from 0.5 m to 4 m up: its inner walls, ceiling and floor
    room = Prism(Footprint(SX, 0.0, 0.0, 20.0, 20.0).corners(), 0.5, 4.0, -9)
    scan = VirtualLidar(EXACT).scan(EGO, [room, box_ahead(15.0, 1.0, 4.0, 3.0, 1)])
    assert np.all(scan.label == -9)                                # nothing outside is seen
    p = scan.points_m.astype(float)
    e = LidarSpec().elevations_rad[scan.ring]
    ahead = np.abs(np.arctan2(p[:, 1], p[:, 0])) < 1e-6
    h = np.hypot(p[:, 0], p[:, 1])
    wall = ahead & (np.abs(np.tan(e) * 10.0) <= np.where(e > 0, 4.0 - SZ, SZ - 0.5))
    np.testing.assert_allclose(p[wall, 0], 10.0, atol=F32_TOL_M)
    np.testing.assert_allclose(h[ahead & ~wall], np.where(e > 0, 4.0 - SZ, SZ - 0.5)[ahead & ~wall]
                               / np.abs(np.tan(e[ahead & ~wall])), atol=F32_TOL_M)


@pytest.mark.parametrize("yaw", [0.0, 0.3, 1.0, -2.5, math.pi / 2])
def test_sensor_on_the_face_of_its_own_body_looks_out(yaw):
    ego = Footprint(3.0, -1.0, yaw, 4.5, 1.8)
    cfg = LidarSpec(range_noise_std_m=0.0, mount_x_m=2.25, mount_z_m=0.5)    # on the front bumper
    lidar = VirtualLidar(cfg)
    scan = lidar.scan(ego, [prism_of_footprint(ego, 1.5, 0)])
    p = scan.points_m.astype(float)
    forward = p[:, 0] > 1e-6                       # the +-90 deg rays run along the face: either way
    # looking forward nothing but the ground (all 8 descending channels); backward the body's inside:
    # its walls and roof, and its floor where a steep ray reaches z = 0 first (the ground wins the tie)
    assert np.all(scan.label[forward] == GROUND_LABEL)
    assert np.count_nonzero(forward) == 449 * 8
    backward = p[:, 0] < -1e-6
    assert np.all(scan.label[backward & (scan.ring >= 8)] == 0)
    assert set(scan.label[backward & (scan.ring < 8)].tolist()) == {0, GROUND_LABEL}


@pytest.mark.parametrize("yaw", [0.0, 0.3, -2.5])
def test_sensor_on_a_corner_or_the_roof_of_its_own_body(yaw):
    ego = Footprint(3.0, -1.0, yaw, 4.5, 1.8)
    body = prism_of_footprint(ego, 1.5, 0)
    # on the front-left corner: only the rays into the body's quadrant (behind and right) meet it
    corner = LidarSpec(range_noise_std_m=0.0, mount_x_m=2.25, mount_y_m=0.9, mount_z_m=0.5)
    scan = VirtualLidar(corner).scan(ego, [body])
    az = np.degrees(np.arctan2(scan.points_m[:, 1], scan.points_m[:, 0]))
    level_up = scan.ring >= 8
    into = (az > -179.0) & (az < -91.0)
    out = (az > -89.0) | (az < -181.0 + 360.0 * (az > 0))
    assert np.all(scan.label[into & level_up] == 0) and np.all(scan.label[out] == GROUND_LABEL)
    assert np.count_nonzero(out) == 8 * np.count_nonzero((np.degrees(LidarSpec().azimuths_rad) > -89.0))
    # on the roof (the sensor's height is the roof's): the rays going up look out of it, at a canopy
    canopy = Prism(Footprint(ego.x_m, ego.y_m, 0.0, 400.0, 400.0).corners(), 5.0, 6.0, -2)
    scan = VirtualLidar(LidarSpec(range_noise_std_m=0.0, mount_z_m=1.5)).scan(ego, [body, canopy])
    up = scan.ring >= 8                                   # 3 .. 15 deg reach 5 m within 100 m, 1 deg does not
    assert np.count_nonzero(up) == 900 * 7 and np.all(scan.label[up] == -2)


def test_prisms_out_of_every_rays_reach_leave_the_others_alone():
    # a band 30 m up in front of the sensor: crossed by 450 azimuths, hit by none (the 15 deg channel
    # gets there only 105 m out); listed first, it must not disturb the box's labels behind it
    band = Prism(Footprint(SX + 15.0, 0.0, 0.0, 10.0, 400.0).corners(), 30.0, 31.0, -2)
    box = prism_of_footprint(Footprint(SX + 10.0 * math.cos(1.0), 10.0 * math.sin(1.0), 0.0, 2.0, 2.0), 2.0, 3)
    scan = VirtualLidar(EXACT).scan(EGO, [band, box])
    alone = VirtualLidar(EXACT).scan(EGO, [box])
    assert -2 not in scan.label and 3 in scan.label
    for f in ("points_m", "ring", "label"):
        np.testing.assert_array_equal(getattr(scan, f), getattr(alone, f))


def test_no_prisms_gives_the_ground_only():
    scan = VirtualLidar(EXACT).scan(EGO, [])
    assert scan.points_m.shape == (7 * 900, 3) and np.all(scan.label == GROUND_LABEL)
    assert np.all(np.diff(scan.ring.astype(int)) != 0)                         # azimuth-major, channel minor


# --- the sensor frame ----------------------------------------------------------------------------

def test_points_turned_by_the_sensor_pose_lie_on_the_hit_surface():
    shapely = pytest.importorskip("shapely")
    cfg = LidarSpec(range_noise_std_m=0.0, mount_x_m=1.2, mount_y_m=0.4, mount_z_m=1.7, mount_yaw_rad=-0.3)
    ego = Footprint(3.0, -2.0, 0.7, 4.5, 1.8)
    lidar = VirtualLidar(cfg)
    sx = 3.0 + math.cos(0.7) * 1.2 - math.sin(0.7) * 0.4
    sy = -2.0 + math.sin(0.7) * 1.2 + math.cos(0.7) * 0.4
    assert lidar.sensor_pose(ego) == pytest.approx((sx, sy, 1.7, 0.4))
    prisms = [prism_of_footprint(Footprint(12.0, 6.0, 0.4, 4.5, 1.8), 1.5, 0),
              prism_of_footprint(Footprint(-6.0, 4.0, -1.0, 0.6, 0.6), 1.8, 1),
              prism_of_polygon([[0, -12], [10, -12], [10, -9], [3, -9], [3, 0], [0, 0]], 0.8, -3),
              Prism(np.array([[-10.0, -10.0], [-4.0, -10.0], [-4.0, -4.0], [-10.0, -4.0]]), 2.5, 3.0, -4)]
    scan = lidar.scan(ego, prisms)
    assert scan.sensor_pose == lidar.sensor_pose(ego)
    pts = to_map(scan)
    np.testing.assert_allclose(pts[scan.label == GROUND_LABEL, 2], 0.0, atol=F32_TOL_M)
    for p in prisms:
        on = scan.label == p.label
        assert on.any(), p.label
        poly = shapely.Polygon(p.polygon_m)
        xy = shapely.points(pts[on, :2])
        z = pts[on, 2]
        wall = (shapely.distance(poly.boundary, xy) < F32_TOL_M) & (z > p.z_min_m - F32_TOL_M) \
            & (z < p.z_max_m + F32_TOL_M)
        cap = ((np.abs(z - p.z_max_m) < F32_TOL_M) | (np.abs(z - p.z_min_m) < F32_TOL_M)) \
            & (shapely.distance(poly, xy) < F32_TOL_M)
        assert np.all(wall | cap), p.label
    assert np.any(np.abs(pts[scan.label == -4, 2] - 2.5) < F32_TOL_M)       # the floating slab's underside


# --- independent cross-check against shapely -----------------------------------------------------

def _reference(shapely, cfg: LidarSpec, pose, prisms):
    """First-hit slant range (A, C) (inf: none in [min, max]) and label, by shapely and by hand;
    then the first hits' slant range and label before the range window (out to 3 x range_m)."""
    sx, sy, sz, yaw = pose
    az, e = cfg.azimuths_rad, cfg.elevations_rad
    m = np.tan(e)
    d = np.stack([np.cos(yaw + az), np.sin(yaw + az)], axis=1)
    reach = 3.0 * cfg.range_m                                     # horizontal distance <= slant range
    rays = shapely.linestrings(np.stack([np.broadcast_to([sx, sy], d.shape), [sx, sy] + reach * d], axis=1))
    best = np.where(m < 0, sz / -np.where(m < 0, m, -1.0), np.inf)[None, :].repeat(az.size, 0)   # ground
    label = np.full(best.shape, GROUND_LABEL)
    for p in prisms:
        poly = shapely.Polygon(p.polygon_m)
        cross = shapely.intersection(rays, poly.boundary)
        xy, ray = shapely.get_coordinates(cross, return_index=True)
        cand = np.full(best.shape, np.inf)
        t = np.hypot(xy[:, 0] - sx, xy[:, 1] - sy)
        for k, tk in zip(ray.tolist(), t.tolist()):               # side walls
            z = sz + tk * m
            cand[k] = np.where((z >= p.z_min_m) & (z <= p.z_max_m), np.minimum(cand[k], tk), cand[k])
        for zc in (p.z_min_m, p.z_max_m):                           # caps
            with np.errstate(divide="ignore", invalid="ignore"):
                h = np.where(m != 0.0, (zc - sz) / m, np.nan)[None, :].repeat(az.size, 0)
            ok = (h > 1e-9) & (h <= reach)
            hx = np.where(ok, sx + h * d[:, :1], 0.0)
            hy = np.where(ok, sy + h * d[:, 1:], 0.0)
            ok &= shapely.covers(poly, shapely.points(hx, hy))
            cand = np.where(ok & (h < cand), h, cand)
        nearer = cand < best
        best = np.where(nearer, cand, best)
        label = np.where(nearer, p.label, label)
    r = best / np.cos(e)
    keep = (r >= cfg.min_range_m) & (r <= cfg.range_m)
    return np.where(keep, r, np.inf), np.where(keep, label, 0), r, label


def _random_scene(rng):
    """Boxes (one low and near), a non-convex L, a long wall running out of range and a canopy."""
    prisms = []
    for i in range(6):
        r, b = rng.uniform(4.0, 22.0), rng.uniform(-math.pi, math.pi)
        f = Footprint(r * math.cos(b), r * math.sin(b), rng.uniform(-math.pi, math.pi),
                      rng.uniform(0.5, 5.0), rng.uniform(0.5, 2.5))
        prisms.append(prism_of_footprint(f, rng.choice([0.4, 0.8, 1.5, 3.0]), i))
    b = rng.uniform(-math.pi, math.pi)                              # a low box near by: its top is seen
    prisms.append(prism_of_footprint(Footprint(8.0 * math.cos(b), 8.0 * math.sin(b), b, 5.0, 3.0), 0.4, 6))
    c = rng.uniform(-12.0, 12.0, 2) + 12.0 * np.sign(rng.uniform(-1, 1, 2))
    L = c + np.array([[0, 0], [8, 0], [8, 2], [2, 2], [2, 7], [0, 7]]) @ _rot(rng.uniform(-math.pi, math.pi)).T
    prisms.append(prism_of_polygon(L, rng.uniform(0.5, 4.0), -2))
    b = rng.uniform(-math.pi, math.pi)                              # a wall 30 m away, its ends at 50 m
    mid, along = 30.0 * np.array([math.cos(b), math.sin(b)]), 40.0 * np.array([-math.sin(b), math.cos(b)])
    prisms.append(prism_of_footprint(Footprint.strip(mid - along, mid + along, 0.4), 4.0, -3))
    f = Footprint(*rng.uniform(-8.0, 8.0, 2), 0.3, 6.0, 6.0)
    prisms.append(Prism(f.corners(), 2.6, 3.2, -4))                 # a canopy: seen from below
    return prisms


def _rot(a):
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


@pytest.mark.parametrize("seed, room, level", [(1, False, False), (2, False, False), (3, False, True),
                                               (4, False, True), (5, False, False), (9, False, False),
                                               (7, True, False), (8, True, True)])
def test_first_hits_match_shapely_on_random_scenes(seed, room, level):
    shapely = pytest.importorskip("shapely")
    rng = np.random.default_rng(seed)
    elevations = dict(channels=13, lowest_elevation_deg=-24.0, highest_elevation_deg=12.0) if level else \
        dict(channels=12, lowest_elevation_deg=-25.0, highest_elevation_deg=14.0)
    cfg = LidarSpec(**elevations,
                      horizontal_resolution_deg=1.5, range_m=40.0, min_range_m=0.5, range_noise_std_m=0.0,
                      mount_x_m=1.2, mount_y_m=-0.2, mount_z_m=1.8, mount_yaw_rad=rng.uniform(-1.0, 1.0))
    lidar = VirtualLidar(cfg)
    ego = Footprint(*rng.uniform(-2.0, 2.0, 2), rng.uniform(-math.pi, math.pi), 4.5, 1.8)
    prisms = _random_scene(rng)
    pose = lidar.sensor_pose(ego)
    if level:   # a level channel (0 deg), and a box top and a slab underside exactly at the sensor's height
        assert np.any(cfg.elevations_rad == 0.0)
        b = rng.uniform(-math.pi, math.pi)
        prisms.append(prism_of_footprint(Footprint(9 * math.cos(b), 9 * math.sin(b), b, 2.0, 6.0), cfg.mount_z_m, 10))
        prisms.append(Prism(Footprint(9 * math.cos(b + 2), 9 * math.sin(b + 2), b, 2.0, 6.0).corners(),
                            cfg.mount_z_m, 3.0, -5))
    if room:   # the sensor inside a non-convex (star) solid: its inner walls, floor and ceiling
        k = 11
        ang = (np.arange(k) + rng.uniform(0.2, 0.8, k)) * 2 * math.pi / k
        rad = np.where(np.arange(k) % 2 == 0, rng.uniform(12.0, 20.0, k), rng.uniform(3.0, 6.0, k))
        star = np.array(pose[:2]) + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
        star = prism_of_polygon(star, 1.0, -8).polygon_m         # (checks the ring is simple)
        prisms = [Prism(star, 1.0, 2.9, -8)] + prisms
    want_r, want_label, raw_r, raw_label = _reference(shapely, cfg, pose, prisms)

    # the float64 ranges behind the scan, ray by ray
    got_r, got_label = lidar._ranges(pose, prisms)
    got_keep = (got_r >= cfg.min_range_m) & (got_r <= cfg.range_m)
    np.testing.assert_array_equal(got_keep, np.isfinite(want_r))
    np.testing.assert_allclose(got_r[got_keep], want_r[got_keep], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(got_label[got_keep], want_label[got_keep])

    # the public scan: the same rays in azimuth-major order, float32
    scan = lidar.scan(ego, prisms)
    flat = np.flatnonzero(np.isfinite(want_r).reshape(-1))
    n_ch = cfg.channels
    np.testing.assert_array_equal(scan.ring, flat % n_ch)
    np.testing.assert_array_equal(scan.label, want_label.reshape(-1)[flat])
    np.testing.assert_allclose(np.linalg.norm(scan.points_m.astype(float), axis=1), want_r.reshape(-1)[flat],
                               rtol=0, atol=F32_TOL_M)
    np.testing.assert_allclose(np.arctan2(scan.points_m[:, 1], scan.points_m[:, 0]),
                               cfg.azimuths_rad[flat // n_ch], atol=1e-5)

    if room:
        assert np.mean(scan.label == -8) > 0.5                       # (the boxes standing inside it are seen)
        z_map = to_map(scan)[:, 2]
        assert np.any(np.abs(z_map - 1.0) < F32_TOL_M) and np.any(np.abs(z_map - 2.9) < F32_TOL_M)
        return
    # the scene exercised what it should
    z_map = to_map(scan)[:, 2]
    z_top = {p.label: p.z_max_m for p in prisms}
    top = np.array([lab >= 0 and abs(z - z_top[lab]) < F32_TOL_M for lab, z in zip(scan.label, z_map)])
    assert top.any(), "no ray landed on a box top"
    assert np.any((scan.label == -4) & (np.abs(z_map - 2.6) < F32_TOL_M)), "no canopy underside"
    assert np.any(scan.label == GROUND_LABEL) and np.any(scan.label == -2)
    if level:
        level_ring = int(np.flatnonzero(cfg.elevations_rad == 0.0)[0])
        assert np.any((scan.ring == level_ring) & (scan.label == 10)), "the level ray on the box top's edge"
        assert np.any((scan.ring == level_ring) & (scan.label == -5)), "the level ray on the slab's bottom edge"
    assert np.any(scan.label == -3), "the long wall gives returns in range"
    assert np.any((raw_label == -3) & (raw_r > cfg.range_m) & np.isfinite(raw_r)), "the long wall beyond range"


# --- field of view -------------------------------------------------------------------------------

def test_horizontal_fov_limits_the_azimuths_around_the_boresight():
    cfg = LidarSpec(range_noise_std_m=0.0, horizontal_fov_deg=90.0, mount_yaw_rad=0.5)
    ego = Footprint(0.0, 0.0, 0.2, 4.5, 1.8)
    lidar = VirtualLidar(cfg)
    yaw_s = lidar.sensor_pose(ego)[3]
    assert yaw_s == pytest.approx(0.7)
    # a box straight behind the boresight is outside the field of view, one on it is seen
    sx, sy, _, _ = lidar.sensor_pose(ego)
    behind = prism_of_footprint(Footprint(sx - 10 * math.cos(0.7), sy - 10 * math.sin(0.7), 0.7, 2, 2), 2, 8)
    ahead = prism_of_footprint(Footprint(sx + 10 * math.cos(0.7), sy + 10 * math.sin(0.7), 0.7, 2, 2), 2, 9)
    scan = lidar.scan(ego, [behind, ahead])
    assert 8 not in scan.label and 9 in scan.label
    bearing = np.arctan2(scan.points_m[:, 1], scan.points_m[:, 0])
    assert np.all(np.abs(bearing) <= math.radians(45.0) + 1e-6)
    assert bearing.min() == pytest.approx(math.radians(-44.8), abs=1e-5)
    assert bearing.max() == pytest.approx(math.radians(44.8), abs=1e-5)
    pts = to_map(scan)
    map_bearing = np.arctan2(pts[:, 1] - sy, pts[:, 0] - sx)
    assert np.all(np.abs(np.angle(np.exp(1j * (map_bearing - 0.7)))) <= math.radians(45.0) + 1e-5)
    ground = VirtualLidar(cfg).scan(ego, [])
    assert ground.points_m.shape[0] == 225 * 7


# --- noise, dropout, determinism -----------------------------------------------------------------

def _scene():
    return [box_ahead(8.0, 2.0, 3.0, 1.5, 0), box_ahead(-12.0, 4.0, 6.0, 4.0, -2, y_m=5.0)]


def test_no_draws_without_noise_and_dropout():
    rng = np.random.default_rng(7)
    before = rng.bit_generator.state
    a = VirtualLidar(EXACT, rng=rng).scan(EGO, _scene())
    assert rng.bit_generator.state == before
    b = VirtualLidar(EXACT, seed=123).scan(EGO, _scene())
    np.testing.assert_array_equal(a.points_m, b.points_m)
    # the default config has 0.02 m of range noise: it draws
    VirtualLidar(rng=rng).scan(EGO, _scene())
    assert rng.bit_generator.state != before


def test_same_seed_same_scan():
    cfg = LidarSpec(range_noise_std_m=0.05, dropout_probability=0.2)
    a, b, c = (VirtualLidar(cfg, seed=s).scan(EGO, _scene()) for s in (5, 5, 6))
    for f in ("points_m", "ring", "label"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.points_m.shape != c.points_m.shape or not np.array_equal(a.points_m, c.points_m)
    lidar = VirtualLidar(cfg, seed=5)
    first, second = lidar.scan(EGO, _scene()), lidar.scan(EGO, _scene())
    np.testing.assert_array_equal(first.points_m, a.points_m)
    assert not np.array_equal(first.points_m[:100], second.points_m[:100])   # the generator moved on


def test_range_noise_std():
    std = 0.05
    scan = VirtualLidar(LidarSpec(range_noise_std_m=std), seed=11).scan(EGO, [])
    assert scan.points_m.shape[0] == 6300
    true_r = SZ / np.sin(-LidarSpec().elevations_rad[scan.ring])
    err = np.linalg.norm(scan.points_m.astype(float), axis=1) - true_r
    assert abs(err.std() - std) < 0.1 * std
    assert abs(err.mean()) < 4 * std / math.sqrt(err.size)
    # the noise is along the ray: the direction is the exact one
    exact = VirtualLidar(EXACT).scan(EGO, [])
    np.testing.assert_array_equal(exact.ring, scan.ring)
    unit = exact.points_m / np.linalg.norm(exact.points_m, axis=1, keepdims=True)
    np.testing.assert_allclose(scan.points_m / np.linalg.norm(scan.points_m, axis=1, keepdims=True), unit, atol=1e-5)


def test_dropout_fraction():
    p = 0.3
    scan = VirtualLidar(LidarSpec(range_noise_std_m=0.0, dropout_probability=p), seed=3).scan(EGO, [])
    n = 6300
    kept = scan.points_m.shape[0] / n
    assert abs(kept - (1 - p)) < 4 * math.sqrt(p * (1 - p) / n)
    full = VirtualLidar(EXACT).scan(EGO, [])
    where = {tuple(r): i for i, r in enumerate(full.points_m.tolist())}
    kept_at = np.array([where[tuple(r)] for r in scan.points_m.tolist()])    # a subset ...
    assert np.all(np.diff(kept_at) > 0)                                       # ... in the same order
    assert VirtualLidar(LidarSpec(dropout_probability=1.0)).scan(EGO, []).points_m.shape == (0, 3)
