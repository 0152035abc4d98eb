"""Frame transform: geodetic <-> ENU round trips, heading conventions, the start pose maps exactly onto
the spawn pose, the rigid map transform preserves the real car drive's geometry, lever arm, heading
selection and extrapolation."""
import math
from pathlib import Path

import numpy as np

from runtime.angles import wrap_angle
import pytest

from transport import gnss_trace as gt
from transport.gnss_fix import FixQuality, GnssFix
from virtual_env import frame_transform as ft

DATA = Path(__file__).parent / "data"
A_WGS84 = 6378137.0


def _angdiff(a, b):
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@pytest.mark.parametrize("lat0", [0.0, 40.1, -33.9, 78.2])
@pytest.mark.parametrize("h0", [-50.0, 0.0, 1580.0])
def test_geodetic_enu_round_trip_within_a_millimetre_over_20_km(lat0, h0):
    lon0 = -105.15
    for bearing_deg in range(0, 360, 30):
        for dist in (1.0, 1000.0, 20000.0):
            for dh in (-300.0, 0.0, 2500.0):
                b = math.radians(bearing_deg)
                e, n, u = dist * math.sin(b), dist * math.cos(b), dh
                lat, lon, h = ft.enu_to_geodetic(e, n, u, lat0, lon0, h0)
                e2, n2, u2 = ft.geodetic_to_enu(lat, lon, h, lat0, lon0, h0)
                assert math.dist((e, n, u), (e2, n2, u2)) < 1e-3
                lat3, lon3, h3 = ft.enu_to_geodetic(e2, n2, u2, lat0, lon0, h0)
                e3, n3, u3 = ft.geodetic_to_enu(lat3, lon3, h3, lat0, lon0, h0)
                assert math.dist((e, n, u), (e3, n3, u3)) < 1e-3


def test_enu_against_hand_computed_values_at_the_equator():
    e, n, u = ft.geodetic_to_enu(0.0, 1e-6, 0.0, 0.0, 0.0, 0.0)
    assert e == pytest.approx(A_WGS84 * math.radians(1e-6), rel=1e-9) and abs(n) < 1e-9
    # Meridian radius of curvature at the equator: a (1 - e^2).
    e2 = 6.69437999014e-3
    e, n, u = ft.geodetic_to_enu(1e-6, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert n == pytest.approx(A_WGS84 * (1 - e2) * math.radians(1e-6), rel=1e-7) and abs(e) < 1e-9
    e, n, u = ft.geodetic_to_enu(0.0, 0.0, 12.5, 0.0, 0.0, 0.0)
    assert u == pytest.approx(12.5, abs=1e-9)


@pytest.mark.parametrize("heading_deg, yaw", [(0.0, math.pi / 2), (90.0, 0.0), (180.0, -math.pi / 2),
                                              (270.0, -math.pi), (45.0, math.pi / 4), (315.0, 3 * math.pi / 4)])
def test_nmea_heading_and_map_yaw_conventions(heading_deg, yaw):
    assert _angdiff(ft.heading_to_yaw(math.radians(heading_deg)), yaw) < 1e-12
    assert ft.yaw_to_heading(yaw) == pytest.approx(math.radians(heading_deg) % (2 * math.pi), abs=1e-12)


def test_identity_transform_moves_north_along_plus_y_and_east_along_plus_x():
    t = ft.FrameTransform(40.0, -105.0, 1500.0, 0.0, 0.0, 0.0)
    lat_n, lon_n, h_n = ft.enu_to_geodetic(0.0, 10.0, 0.0, 40.0, -105.0, 1500.0)
    x, y, yaw = t.to_virtual(lat_n, lon_n, h_n, 0.0)  # driving north
    assert (x, y) == pytest.approx((0.0, 10.0), abs=1e-6) and yaw == pytest.approx(math.pi / 2)
    lat_e, lon_e, h_e = ft.enu_to_geodetic(10.0, 0.0, 0.0, 40.0, -105.0, 1500.0)
    x, y, yaw = t.to_virtual(lat_e, lon_e, h_e, math.pi / 2)  # driving east
    assert (x, y) == pytest.approx((10.0, 0.0), abs=1e-6) and yaw == pytest.approx(0.0, abs=1e-12)


def test_rotation_and_offset_of_explicit_construction():
    t = ft.FrameTransform(40.0, -105.0, 1500.0, math.pi / 2, 100.0, -20.0)
    lat, lon, h = ft.enu_to_geodetic(10.0, 0.0, 0.0, 40.0, -105.0, 1500.0)
    x, y, yaw = t.to_virtual(lat, lon, h, math.pi / 2)  # east in ENU -> +y in the map rotated by 90 deg
    assert (x, y) == pytest.approx((100.0, -10.0), abs=1e-6) and yaw == pytest.approx(math.pi / 2)
    with pytest.raises(ValueError):
        ft.FrameTransform(40.0, -105.0, 1500.0, float("nan"), 0.0, 0.0)
    with pytest.raises(ValueError):
        ft.FrameTransform(95.0, -105.0, 1500.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("lever", [(0.0, 0.0, 0.0), (1.5, -0.4, 1.8)])
def test_start_pose_maps_exactly_onto_the_spawn_pose(lever):
    rng = np.random.default_rng(2)
    fixes, _ = gt.read_rtklib_pos(DATA / "rtklib-py_demo5_b34f_f.pos")
    datum = fixes[0]
    for start in (fixes[0], fixes[1000], fixes[3000]):
        for _ in range(5):
            heading = rng.uniform(0, 2 * math.pi)
            spawn = (rng.uniform(-500, 500), rng.uniform(-500, 500), rng.uniform(-math.pi, math.pi))
            e, n, _u = ft.geodetic_to_enu(start.lat_deg, start.lon_deg, start.height_m, datum.lat_deg,
                                          datum.lon_deg, datum.height_m)
            t = ft.FrameTransform.from_start_pose(datum.lat_deg, datum.lon_deg, datum.height_m, (e, n), heading,
                                                  *spawn, lever_arm_m=lever)
            x, y, yaw = t.to_virtual(start.lat_deg, start.lon_deg, start.height_m, heading)
            assert abs(x - spawn[0]) < 1e-9 and abs(y - spawn[1]) < 1e-9 and _angdiff(yaw, spawn[2]) < 1e-9
    t = ft.FrameTransform.from_start_fix(fixes[5], 1.0, 12.0, 34.0, -2.0, lever_arm_m=lever)
    x, y, yaw = t.to_virtual(fixes[5].lat_deg, fixes[5].lon_deg, fixes[5].height_m, 1.0)
    assert abs(x - 12.0) < 1e-9 and abs(y - 34.0) < 1e-9 and _angdiff(yaw, -2.0) < 1e-9


def _path_length(x, y):
    return float(np.sum(np.hypot(np.diff(x), np.diff(y))))


def test_car_drive_geometry_is_preserved_by_the_rigid_transform():
    fixes, _ = gt.read_rtklib_pos(DATA / "rtklib-py_demo5_b34f_f.pos")
    lat = np.array([f.lat_deg for f in fixes])
    lon = np.array([f.lon_deg for f in fixes])
    h = np.array([f.height_m for f in fixes])
    d = fixes[0]
    e, n, _ = ft.geodetic_to_enu(lat, lon, h, d.lat_deg, d.lon_deg, d.height_m)
    enu_length = _path_length(e, n)
    assert 19_000 < enu_length < 23_000  # the README's 21 km
    t = ft.FrameTransform.from_start_pose(d.lat_deg, d.lon_deg, d.height_m, (0.0, 0.0), math.radians(37.0),
                                          -250.0, 80.0, 2.5)
    x, y, yaw = t.to_virtual(lat, lon, h, np.zeros_like(lat))
    assert _path_length(x, y) == pytest.approx(enu_length, rel=1e-6)
    # Every pairwise distance, not only the sum, survives: compare a sample of chords.
    idx = np.random.default_rng(0).integers(0, len(fixes), size=(200, 2))
    chords_enu = np.hypot(e[idx[:, 0]] - e[idx[:, 1]], n[idx[:, 0]] - n[idx[:, 1]])
    chords_map = np.hypot(x[idx[:, 0]] - x[idx[:, 1]], y[idx[:, 0]] - y[idx[:, 1]])
    assert np.allclose(chords_map, chords_enu, rtol=1e-9, atol=1e-9)
    assert np.allclose(yaw, wrap_angle(math.pi / 2 + t.rotation_rad))


def test_to_geodetic_inverts_to_virtual():
    t = ft.FrameTransform(40.097, -105.147, 1578.0, 0.7, 30.0, -12.0, lever_arm_m=(1.2, 0.3, 1.6))
    rng = np.random.default_rng(4)
    for _ in range(50):
        e, n, u = rng.uniform(-20000, 20000, 2).tolist() + [rng.uniform(-40, 40)]
        heading = rng.uniform(0, 2 * math.pi)
        lat, lon, h = ft.enu_to_geodetic(e, n, u, 40.097, -105.147, 1578.0)
        x, y, z, yaw = t.to_virtual_3d(lat, lon, h, heading)
        lat2, lon2, h2, heading2 = t.to_geodetic(x, y, yaw, z)
        e2, n2, u2 = ft.geodetic_to_enu(lat2, lon2, h2, 40.097, -105.147, 1578.0)
        assert math.dist((e, n, u), (e2, n2, u2)) < 1e-3 and _angdiff(heading, heading2) < 1e-9


def test_lever_arm_moves_the_reference_point_behind_a_forward_antenna():
    t = ft.FrameTransform(40.0, -105.0, 1500.0, 0.0, 0.0, 0.0, lever_arm_m=(1.5, 0.5, 1.8))
    # Antenna at the datum, car heading north: the reference point is 1.5 m south and 0.5 m east
    # (the antenna sits 0.5 m to the left, i.e. west, of it), and 1.8 m lower.
    x, y, z, yaw = t.to_virtual_3d(40.0, -105.0, 1500.0, 0.0)
    assert (x, y, z) == pytest.approx((0.5, -1.5, -1.8), abs=1e-9)
    # Heading east (left is north): the reference point is 1.5 m west and 0.5 m south of the antenna.
    x, y, z, yaw = t.to_virtual_3d(40.0, -105.0, 1500.0, math.pi / 2)
    assert (x, y) == pytest.approx((-1.5, -0.5), abs=1e-9)


def _fix(lat, lon, **kw):
    return GnssFix(0.0, lat, lon, 100.0, FixQuality.RTK_FIXED, **kw)


def test_heading_selection_order():
    true = ft.select_heading(_fix(40, -105, heading_deg=244.28, course_deg=10.0, speed_mps=5.0))
    assert true.source == "true_heading" and true.heading_rad == pytest.approx(math.radians(244.28))
    course = ft.select_heading(_fix(40, -105, course_deg=271.0, speed_mps=3.0))
    assert course.source == "course" and course.heading_rad == pytest.approx(math.radians(271.0))
    prev = _fix(40, -105)
    lat, lon, _ = ft.enu_to_geodetic(-3.0, -3.0, 0.0, 40, -105, 100.0)  # moved south-west
    slow = _fix(float(lat), float(lon), course_deg=10.0, speed_mps=0.2)
    track = ft.select_heading(slow, prev)
    assert track.source == "track" and track.heading_rad == pytest.approx(math.radians(225.0), abs=1e-6)
    assert ft.select_heading(slow).source == "none" and ft.select_heading(slow).heading_rad is None
    near = _fix(40.000000001, -105)
    assert ft.select_heading(near, prev).source == "none"


def test_skytraq_heading_is_taken_from_hdt():
    fixes, _ = gt.read_nmea_log(DATA / "gpsd_skytraq-PX1172RH_DS.log")
    est = ft.select_heading(fixes[0])
    assert est.source == "true_heading" and math.degrees(est.heading_rad) == pytest.approx(244.28)


def test_track_heading_follows_the_car_drive():
    fixes, _ = gt.read_rtklib_pos(DATA / "rtklib-py_demo5_b34f_f.pos")
    estimates = [ft.select_heading(b, a) for a, b in zip(fixes, fixes[1:])]
    moving = [e for e in estimates if e.source == "track"]
    # The .pos has no course, so while the car moves (0.5 m per 1 s epoch) heading comes from the track;
    # the car stands at lights and in the lot for the rest.
    assert 1500 < len(moving) < len(fixes) and all(e.source in ("track", "none") for e in estimates)
    # Check one estimate by hand: bearing of the displacement in ENU, clockwise from north.
    k = next(i for i, e in enumerate(estimates) if e.source == "track")
    e, n, _ = ft.geodetic_to_enu(fixes[k + 1].lat_deg, fixes[k + 1].lon_deg, fixes[k].height_m,
                                 fixes[k].lat_deg, fixes[k].lon_deg, fixes[k].height_m)
    assert estimates[k].heading_rad == pytest.approx(math.atan2(e, n) % (2 * math.pi), abs=1e-12)


@pytest.mark.parametrize("heading_deg, e_exp, n_exp", [(0.0, 0.0, 10.0), (90.0, 10.0, 0.0), (225.0, -7.0710678, -7.0710678)])
def test_extrapolate_moves_along_the_heading(heading_deg, e_exp, n_exp):
    fix = GnssFix(100.0, 40.0, -105.0, 1500.0, FixQuality.RTK_FIXED)
    out = ft.extrapolate(fix, 5.0, math.radians(heading_deg), 2.0)
    e, n, _ = ft.geodetic_to_enu(out.lat_deg, out.lon_deg, out.height_m, 40.0, -105.0, 1500.0)
    assert (e, n) == pytest.approx((e_exp, n_exp), abs=1e-3)
    assert out.t_s == 102.0 and out.height_m == 1500.0 and out.quality is fix.quality
    with pytest.raises(ValueError):
        ft.extrapolate(fix, float("inf"), 0.0, 1.0)


def test_extrapolating_the_walk_predicts_the_next_fix():
    fixes, _ = gt.read_ubx(DATA / "gnss_imu_walk_0827_gnss_1730.ubx")
    errors, still = [], []
    for a, b in zip(fixes, fixes[1:]):
        if a.speed_mps > 0.8:
            p = ft.extrapolate(a, a.speed_mps, math.radians(a.course_deg), b.t_s - a.t_s)
            e, n, _ = ft.geodetic_to_enu(b.lat_deg, b.lon_deg, a.height_m, p.lat_deg, p.lon_deg, a.height_m)
            errors.append(math.hypot(e, n))
            e0, n0, _ = ft.geodetic_to_enu(b.lat_deg, b.lon_deg, a.height_m, a.lat_deg, a.lon_deg, a.height_m)
            still.append(math.hypot(e0, n0))
    assert len(errors) > 100
    # Dead reckoning along the course beats assuming the walker stood still.
    assert np.median(errors) < 0.5 * np.median(still)
