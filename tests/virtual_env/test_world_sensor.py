"""virtual_env.sensor: range and field-of-view rule, mount offset, noise and detection probability."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from virtual_env.geometry import Footprint
from transport.udp_codec import ObjectRecord
from virtual_env.sensor import VirtualSensor

EGO = Footprint(0.0, 0.0, 0.0, 4.5, 1.8)        # heading east; sensor at (2.4, 0)
TINY = (0.1, 0.1)


def ped(x, y, yaw=0.0, size=TINY):
    return Footprint(x, y, yaw, *size)


def seen(sensor, ego, f):
    return [d.object_id for d in sensor.detect(ego, [(7, "pedestrian", f, 0.0, 0.0)])] == [7]


def polar(r, bearing_deg, origin=(2.4, 0.0), heading=0.0):
    b = heading + math.radians(bearing_deg)
    return origin[0] + r * math.cos(b), origin[1] + r * math.sin(b)


def test_detection_carries_map_frame_fields():
    s = VirtualSensor()
    f = Footprint(20.0, 3.0, 1.2, 1.8, 0.6)
    (d,) = s.detect(EGO, [(42, "bicyclist", f, 1.5, -2.0)])
    assert d == ObjectRecord(42, "bicyclist", 20.0, 3.0, 1.2, 1.5, -2.0, 1.8, 0.6)


def test_range_edges_and_behind():
    s = VirtualSensor(range_m=60.0, fov_deg=120.0)
    assert seen(s, EGO, ped(*polar(30.0, 0.0), size=(1e-3, 1e-3)))
    assert seen(s, EGO, ped(*polar(59.9, 0.0), size=(1e-3, 1e-3)))
    assert not seen(s, EGO, ped(*polar(60.1, 0.0), size=(1e-3, 1e-3)))
    assert not seen(s, EGO, ped(-10.0, 0.0))                  # behind the ego
    assert not seen(s, EGO, ped(1.0, 0.0))                    # beside the ego centre, behind the bumper
    assert seen(s, EGO, ped(2.5, 0.0))                        # just ahead of the bumper
    # range is measured from the sensor, not from the ego centre
    assert seen(s, EGO, ped(2.4 + 59.95, 0.0, size=(1e-3, 1e-3)))


@pytest.mark.parametrize("fov_deg", [30.0, 90.0, 120.0, 200.0])
def test_fov_edges(fov_deg):
    s = VirtualSensor(fov_deg=fov_deg)
    half = fov_deg / 2
    for side in (1.0, -1.0):
        assert seen(s, EGO, ped(*polar(10.0, side * (half - 0.5)), size=(1e-3, 1e-3)))
        assert not seen(s, EGO, ped(*polar(10.0, side * (half + 0.5)), size=(1e-3, 1e-3)))


def test_corner_inside_rule():
    s = VirtualSensor(range_m=60.0, fov_deg=120.0)
    # centre at bearing 63 deg (outside the 60 deg half fov), 4 m long: its front corners are inside
    cx, cy = polar(8.0, 63.0)
    big = Footprint(cx, cy, 0.0, 4.0, 0.5)
    assert not s.sees_point(EGO, cx, cy)
    assert any(s.sees_point(EGO, *c) for c in big.corners())
    assert seen(s, EGO, big)
    # same centre, small: no point inside
    assert not seen(s, EGO, ped(cx, cy))
    # centre beyond range, a corner within it
    long_truck = Footprint(2.4 + 63.0, 0.0, 0.0, 8.0, 2.5)
    assert seen(s, EGO, long_truck)
    assert not seen(s, EGO, long_truck.translated(2.0, 0.0))


def test_known_miss_of_the_rule_is_real():
    # documented limit: a long side crossing the fov with all five test points outside is not seen
    s = VirtualSensor(range_m=60.0, fov_deg=20.0)
    wall = Footprint(12.4, 6.0, math.pi / 2, 20.0, 0.2)       # 10 m ahead, spans y -4..16 across the view
    assert not seen(s, EGO, wall)


def ref_sees(px, py, mount=(2.4, 0.5), boresight=0.3, range_m=60.0, half_fov=math.radians(60.0)):
    """The rule for an ego at the origin heading +x, written out directly; also the distance of
    the point from the rule's range and bearing boundaries."""
    r = math.hypot(px - mount[0], py - mount[1])
    b = abs(math.remainder(math.atan2(py - mount[1], px - mount[0]) - boresight, 2 * math.pi))
    return (r <= range_m and b <= half_fov), min(abs(r - range_m), abs(b - half_fov) * max(r, 1.0))


@settings(max_examples=150, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-3.2, 3.2),
       st.floats(-40, 40), st.floats(-40, 40), st.floats(-3.2, 3.2))
def test_rule_in_any_ego_pose(ex, ey, eyaw, ax, ay, ayaw):
    # actor given in the ego frame, moved to the map with the ego pose; rule evaluated in the ego frame
    s = VirtualSensor(mount_x_m=2.4, mount_y_m=0.5, mount_yaw_rad=0.3)
    ego = Footprint(ex, ey, eyaw, 4.5, 1.8)
    c, sn = math.cos(eyaw), math.sin(eyaw)
    actor_local = Footprint(ax, ay, ayaw, 1.8, 0.6)
    actor_map = Footprint(ex + c * ax - sn * ay, ey + sn * ax + c * ay, eyaw + ayaw, 1.8, 0.6)
    refs = [ref_sees(px, py) for px, py in np.vstack([actor_local.corners(), [[ax, ay]]])]
    # a test point within 1e-6 of a boundary may legitimately flip under rounding
    if min(m for _, m in refs) > 1e-6:
        assert seen(s, ego, actor_map) == any(v for v, _ in refs)


@pytest.mark.parametrize("corner", range(4))
def test_each_corner_alone_makes_it_visible(corner):
    # a 3 m x 1.5 m actor turned so that only the chosen corner sits on the boresight of a 2 deg
    # sensor, 10 m ahead; the rest of the actor lies to the left, outside the view
    s = VirtualSensor(fov_deg=2.0)
    local = [(1.5, 0.75), (-1.5, 0.75), (-1.5, -0.75), (1.5, -0.75)][corner]
    yaw = -math.pi / 2 - math.atan2(local[1], local[0])       # corner points to -y (right)
    cx = 12.4 - (math.cos(yaw) * local[0] - math.sin(yaw) * local[1])
    cy = 0.0 - (math.sin(yaw) * local[0] + math.cos(yaw) * local[1])
    f = Footprint(cx, cy, yaw, 3.0, 1.5)
    pts = np.vstack([f.corners(), [[cx, cy]]])
    visible = [s.sees_point(EGO, *p) for p in pts]
    assert visible == [i == corner for i in range(5)]
    assert seen(s, EGO, f)
    assert not seen(s, EGO, f.translated(0.0, 0.2))            # lifted off the boresight: nothing seen


def test_rotated_ego_and_sensor_pose():
    s = VirtualSensor()
    north = Footprint(10.0, 10.0, math.pi / 2, 4.5, 1.8)
    x, y, yaw = s.sensor_pose(north)
    assert (x, y, yaw) == pytest.approx((10.0, 12.4, math.pi / 2))
    assert seen(s, north, ped(10.0, 30.0))
    assert not seen(s, north, ped(30.0, 10.0))                # east of a north-facing ego: 90 deg off
    side = VirtualSensor(mount_x_m=1.0, mount_y_m=0.8, mount_yaw_rad=math.pi / 2, fov_deg=40.0)
    assert side.sensor_pose(north) == pytest.approx((10.0 - 0.8, 11.0, -math.pi))   # wrapped to [-pi, pi)
    assert seen(side, north, ped(0.0, 11.0))                  # to the west = left of a north-facing ego
    assert not seen(side, north, ped(20.0, 11.0))
    rear = VirtualSensor(mount_x_m=-2.25, mount_yaw_rad=math.pi, fov_deg=90.0)
    assert seen(rear, north, ped(10.0, -5.0))
    assert not seen(rear, north, ped(10.0, 30.0))


def test_full_circle_and_point_at_origin():
    s = VirtualSensor(fov_deg=360.0, range_m=10.0)
    assert seen(s, EGO, ped(-5.0, 0.0))
    assert not seen(s, EGO, ped(-12.0, 0.0))
    narrow = VirtualSensor(fov_deg=10.0, mount_yaw_rad=1.0)  # atan2(0, 0) = 0 is outside its view
    assert narrow.sees_point(EGO, 2.4, 0.0)                   # exactly at the sensor origin
    assert not narrow.sees_point(EGO, 2.5, 0.0)


def test_order_kept_and_empty():
    s = VirtualSensor()
    actors = [(3, "pedestrian", ped(10, 0), 0, 0), (1, "pedestrian", ped(-10, 0), 0, 0),
              (2, "vehicle", Footprint(30, 2, 0, 4.5, 1.8), 5, 0)]
    assert [d.object_id for d in s.detect(EGO, actors)] == [3, 2]
    assert s.detect(EGO, []) == []


def test_noise_seeded_and_statistics():
    actors = [(i, "pedestrian", ped(10.0 + i * 0.1, 0.0), 0.0, 0.0) for i in range(50)]
    a = VirtualSensor(position_noise_std_m=0.3, seed=5)
    b = VirtualSensor(position_noise_std_m=0.3, rng=np.random.default_rng(5))
    errs = []
    for _ in range(40):
        da, db = a.detect(EGO, actors), b.detect(EGO, actors)
        assert da == db
        errs += [(d.x_m - f[2].x_m, d.y_m - f[2].y_m) for d, f in zip(da, actors)]
    errs = np.array(errs)
    assert np.abs(errs.mean(axis=0)).max() < 0.03               # 2000 samples: sigma/sqrt(n) ~ 0.007
    np.testing.assert_allclose(errs.std(axis=0), 0.3, rtol=0.08)
    other = VirtualSensor(position_noise_std_m=0.3, seed=6).detect(EGO, actors)
    assert other != VirtualSensor(position_noise_std_m=0.3, seed=5).detect(EGO, actors)
    # no noise by default: exact positions
    assert all(d.x_m == f[2].x_m for d, f in zip(VirtualSensor().detect(EGO, actors), actors))


def test_detection_probability():
    actors = [(i, "pedestrian", ped(10.0, -5.0 + 0.2 * i), 0.0, 0.0) for i in range(50)]
    s = VirtualSensor(detection_probability=0.7, seed=1)
    n = sum(len(s.detect(EGO, actors)) for _ in range(100))
    # binomial(5000, 0.7): sd ~ 32
    assert abs(n - 3500) < 200
    assert VirtualSensor(detection_probability=0.0).detect(EGO, actors) == []
    assert len(VirtualSensor(detection_probability=1.0).detect(EGO, actors)) == 50
    # invisible actors never appear, whatever the draw
    behind = [(i, "pedestrian", ped(-10.0, 0.0), 0.0, 0.0) for i in range(20)]
    assert VirtualSensor(detection_probability=0.99).detect(EGO, behind) == []


@pytest.mark.parametrize("kwargs", [{"range_m": 0.0}, {"fov_deg": 0.0}, {"fov_deg": 361.0},
                                    {"position_noise_std_m": -0.1}, {"detection_probability": 1.1},
                                    {"mount_x_m": math.nan}])
def test_rejects_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        VirtualSensor(**kwargs)


# --- occlusion (virtual_env.occlusion through the sensor) ----------------------------------------------
def test_a_parked_car_hides_a_pedestrian_behind_it_until_it_steps_out():
    from virtual_env.occlusion import Occluder
    ego = Footprint(0.0, 0.0, 0.0, 4.8, 1.9)           # sensor at (2.4, 0), looking along +x
    car = Occluder.box("parked car", 15.0, -3.0, 0.0, 4.5, 1.8)
    sensor = VirtualSensor(range_m=60.0, fov_deg=120.0, occluders=[car])
    hidden = Footprint(22.0, -4.6, 0.0, 0.5, 0.5)      # behind the car, seen from the sensor
    out = Footprint(22.0, -1.0, 0.0, 0.5, 0.5)         # stepped out past the car's line
    assert sensor.visible_mask(ego, [hidden, out]).tolist() == [True, True]   # range and field of view
    assert sensor.unoccluded_mask(ego, [hidden, out]).tolist() == [False, True]
    ids = [o.object_id for o in sensor.detect(ego, [(1, "pedestrian", hidden, 0.0, 0.0), (2, "pedestrian", out, 0.0, 0.0)])]
    assert ids == [2]
    assert [o.object_id for o in VirtualSensor(range_m=60.0, fov_deg=120.0).detect(
        ego, [(1, "pedestrian", hidden, 0.0, 0.0)])] == [1]                    # the ideal sensor sees it


def test_actors_hide_each_other_only_when_asked():
    ego = Footprint(0.0, 0.0, 0.0, 4.8, 1.9)
    truck = Footprint(20.0, 0.0, 0.0, 10.0, 2.5)
    walker = Footprint(35.0, 0.0, 0.0, 0.5, 0.5)       # straight behind the truck
    actors = [(1, "vehicle", truck, 0.0, 0.0), (2, "pedestrian", walker, 0.0, 0.0)]
    assert [o.object_id for o in VirtualSensor(actors_occlude=True).detect(ego, actors)] == [1]
    assert [o.object_id for o in VirtualSensor(actors_occlude=False).detect(ego, actors)] == [1, 2]
    half = VirtualSensor(actors_occlude=True, min_visible_fraction=0.5)
    # the truck's silhouette ends at the bearing of its near corner (15, 1.25) from the sensor (2.4, 0):
    # a walker centred on that bearing, 32.6 m out, is half hidden
    edge = Footprint(35.0, 32.6 * 1.25 / 12.6, 0.0, 0.5, 0.5)
    frac = half.visible_fractions(ego, [truck, edge])
    assert frac[0] == 1.0 and 0.3 < frac[1] < 0.7
    assert [o.object_id for o in half.detect(ego, [(1, "vehicle", truck, 0.0, 0.0), (3, "pedestrian", edge, 0.0, 0.0)])] \
        == ([1, 3] if frac[1] >= 0.5 else [1])
