"""virtual_env.metrics on scripted crossings, checked against closed-form axis-aligned references."""

import json
import math

import pytest

from virtual_env.geometry import Footprint
from virtual_env.metrics import (TTZ_BLUE_S, TTZ_CLASSES, TTZ_ORANGE_S, TTZ_RED_S, DiscZone, PolygonZone, RunMetrics,
                                 VruMetrics, time_to_zone_s, ttz_class)

DT = 0.01
EGO_L, EGO_W = 4.5, 1.8
PED = 0.5
ZONE = DiscZone(0.0, 0.0, 1.0)


def ego_constant(t, x_front0=-30.0, v=10.0):
    """Ego heading east along y = 0: (centre x, vx)."""
    return x_front0 - EGO_L / 2 + v * t, v


def ego_braking(t, x_front0=-30.0, v0=10.0, t_brake=1.0, x_front_stop=-1.5):
    a = -v0 ** 2 / (2.0 * (x_front_stop - (x_front0 + v0 * t_brake)))
    if t <= t_brake:
        return x_front0 - EGO_L / 2 + v0 * t, v0
    tau = min(t - t_brake, -v0 / a)
    return x_front0 + v0 * t_brake + v0 * tau + 0.5 * a * tau ** 2 - EGO_L / 2, v0 + a * tau


def ped_north(t, y0, v=1.5):
    """Pedestrian walking north along x = 0: (centre y, vy)."""
    return y0 + v * t, v


def axis_gap(c1, h1, c2, h2):
    return max(0.0, abs(c1 - c2) - h1 - h2)


def ref_distance(ex, py):
    return math.hypot(axis_gap(ex, EGO_L / 2, 0.0, PED / 2), axis_gap(0.0, EGO_W / 2, py, PED / 2))


def ref_ttc(ex, evx, py, pvy, horizon=10.0):
    """Per-axis overlap intervals of two axis-aligned boxes (ego moving in x, pedestrian in y)."""
    lo, hi = 0.0, horizon
    for c, w, r in ((ex - 0.0, evx, EGO_L / 2 + PED / 2), (0.0 - py, -pvy, EGO_W / 2 + PED / 2)):
        if w == 0.0:
            if abs(c) > r:
                return math.inf
            continue
        t1, t2 = sorted(((-r - c) / w, (r - c) / w))
        lo, hi = max(lo, t1), min(hi, t2)
    return lo if lo <= hi else math.inf


def ref_ttz_ego(ex, evx, r=1.0, stopped=0.05):
    front, rear = ex + EGO_L / 2, ex - EGO_L / 2
    if front >= -r and rear <= r:
        return 0.0
    if evx <= stopped or front > -r:
        return math.inf
    return (-r - front) / evx


def ref_ttz_ped(py, pvy, r=1.0):
    top, bottom = py + PED / 2, py - PED / 2
    if top >= -r and bottom <= r:
        return 0.0
    if pvy <= 0.05 or top > -r:
        return math.inf
    return (-r - top) / pvy


def run(ego_fn, ped_y0, ped_v=1.5, t_end=8.0, zone=ZONE, **kw):
    m = VruMetrics(1, "pedestrian", **kw)
    ref = []
    for k in range(int(round(t_end / DT)) + 1):
        t = k * DT
        ex, evx = ego_fn(t)
        py, pvy = ped_north(t, ped_y0, ped_v)
        rec = m.update(t, Footprint(ex, 0.0, 0.0, EGO_L, EGO_W), (evx, 0.0),
                       Footprint(0.0, py, math.pi / 2, PED, PED), (0.0, pvy), zone)
        ref.append((t, ref_distance(ex, py), ref_ttc(ex, evx, py, pvy),
                    ref_ttz_ego(ex, evx), ref_ttz_ped(py, pvy), rec))
    return m, ref


def check_against_reference(m, ref, collision_expected):
    s = m.summary()
    json.dumps(s, allow_nan=False)
    for t, d, ttc, tze, tzp, rec in ref:
        assert rec["distance_m"] == pytest.approx(d, abs=1e-9)
        assert (rec["ttc_s"] is None) == math.isinf(ttc)
        if rec["ttc_s"] is not None:
            assert rec["ttc_s"] == pytest.approx(ttc, abs=1e-9)
        for got, want in ((rec["ttz_ego_s"], tze), (rec["ttz_vru_s"], tzp)):
            assert (got is None) == math.isinf(want)
            if got is not None:
                assert got == pytest.approx(want, abs=1e-9)
        json.dumps(rec, allow_nan=False)
    if not collision_expected:
        d_min = min(r[1] for r in ref)
        assert s["min_distance_m"] == pytest.approx(d_min, abs=1e-9)
        at = [r[1] for r in ref if r[0] == pytest.approx(s["min_distance_t_s"])]
        assert at and at[0] == pytest.approx(d_min, abs=1e-9)
    finite = [(r[2], r[0]) for r in ref if math.isfinite(r[2])]
    if finite:
        assert s["min_ttc_s"] == pytest.approx(min(finite)[0], abs=1e-9)
    else:
        assert s["min_ttc_s"] is None and s["min_ttc_t_s"] is None
    gaps = [(abs(r[3] - r[4]), r[0]) for r in ref
            if 0 < r[3] < math.inf and 0 < r[4] < math.inf]
    if gaps:
        assert s["min_ttz_gap_s"] == pytest.approx(min(gaps)[0], abs=1e-9)
        assert s["min_ttz_gap_t_s"] == pytest.approx(min(gaps)[1])
    else:
        assert s["min_ttz_gap_s"] is None
    assert s["collision"] is collision_expected
    return s


def test_crossing_collision_time_between_ticks():
    # front reaches the pedestrian's x-extent at t = 2.975 s, the pedestrian is already in the lane
    m, ref = run(ego_constant, ped_y0=-5.0)
    s = check_against_reference(m, ref, collision_expected=True)
    assert s["collision_t_s"] == pytest.approx(2.975, abs=1e-9)       # swept: between the ticks
    assert s["min_distance_m"] == 0.0 and s["min_ttc_s"] == 0.0
    assert s["passed"] is False
    m2, _ = run(ego_constant, ped_y0=-5.0, swept_collision=False)
    assert m2.summary()["collision_t_s"] == pytest.approx(2.98)       # first tick in contact


def test_swept_collision_catches_tunnelling_between_ticks():
    # 80 m/s past a pedestrian at 10 Hz ticks: in contact for 62.5 ms between the ticks at 1.0 s
    # and 1.1 s, so no tick is in contact; the straight-line sweep between ticks finds it
    def tick(m, k):
        t = 0.1 * k
        ego = Footprint(-84.1 + 80.0 * t, 0.0, 0.0, EGO_L, EGO_W)
        return m.update(t, ego, (80.0, 0.0), Footprint(0.0, 0.0, 0.0, PED, PED), (0.0, 0.0))

    swept, sampled = VruMetrics(1), VruMetrics(1, swept_collision=False)
    for k in range(20):
        assert tick(swept, k)["contact"] is False
        tick(sampled, k)
    s = swept.summary()
    assert s["collision"] is True
    assert s["collision_t_s"] == pytest.approx(1.02, abs=1e-9)
    assert s["min_distance_m"] == 0.0 and s["min_distance_t_s"] == pytest.approx(1.02)
    assert sampled.summary()["collision"] is False
    assert sampled.summary()["min_distance_m"] > 0.0


def test_crossing_ego_first_no_collision():
    # the pedestrian reaches the lane 1.1 s after the ego has cleared it
    m, ref = run(ego_constant, ped_y0=-8.003)
    s = check_against_reference(m, ref, collision_expected=False)
    assert s["min_ttc_s"] is None                    # constant velocities, no contact: TTC never finite
    assert s["min_ttz_gap_s"] is not None and s["min_ttz_gap_s"] > 0.5
    # pedestrian enters when its front edge reaches y = -1: t = (8.003 - 1 - 0.25) / 1.5
    t_entry = math.ceil((8.003 - 1.25) / 1.5 / DT) * DT
    assert s["vru_zone_entry_t_s"] == pytest.approx(t_entry)
    assert s["ego_ttz_at_vru_entry_s"] is None       # the ego has passed the zone by then
    assert len(s["vru_zone_entries"]) == 1
    assert s["passed"] is (s["min_distance_m"] >= 2.0)


def test_crossing_pedestrian_first_no_collision():
    m, ref = run(ego_constant, ped_y0=-3.003)
    s = check_against_reference(m, ref, collision_expected=False)
    t_entry = math.ceil((3.003 - 1.25) / 1.5 / DT) * DT
    assert s["vru_zone_entry_t_s"] == pytest.approx(t_entry)
    ex, _ = ego_constant(t_entry)
    assert s["ego_ttz_at_vru_entry_s"] == pytest.approx((-1.0 - (ex + EGO_L / 2)) / 10.0)
    assert 0.0 < s["min_distance_m"] < 2.0 and s["passed"] is False


def test_ego_brakes_before_crosswalk():
    m, ref = run(ego_braking, ped_y0=-5.003, ped_v=1.2)
    s = check_against_reference(m, ref, collision_expected=False)
    # constant-velocity prediction saw a collision early on, the braking ego never touched
    assert s["min_ttc_s"] is not None and s["min_ttc_s"] < 3.5
    assert s["min_distance_m"] == pytest.approx(1.25, abs=1e-9)       # front stops 1.25 m short
    assert s["passed"] is False
    rec = m.tick_record()
    assert rec["ttz_ego_s"] is None                                    # stopped outside the zone
    assert rec["vru_in_zone"] is False


def test_square_and_disc_zones():
    sq = PolygonZone(((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)))
    ego = Footprint(-10.0, 0.0, 0.0, EGO_L, EGO_W)
    assert time_to_zone_s(sq, ego, (10.0, 0.0)) == pytest.approx((10.0 - 2.25 - 1.0) / 10.0)
    assert time_to_zone_s(ZONE, ego, (10.0, 0.0)) == pytest.approx((10.0 - 2.25 - 1.0) / 10.0)
    # lower edge 1.5 m left of the route: passes both zones
    side = Footprint(-10.0, 1.5 + 0.9, 0.0, EGO_L, EGO_W)
    assert math.isinf(time_to_zone_s(sq, side, (10.0, 0.0)))
    assert math.isinf(time_to_zone_s(ZONE, side, (10.0, 0.0)))
    side = Footprint(-10.0, 0.5 + 0.9, 0.0, EGO_L, EGO_W)             # lower edge at y = 0.5
    assert time_to_zone_s(sq, side, (10.0, 0.0)) == pytest.approx(0.675)
    # disc: the corner reaches x = -sqrt(1 - 0.25)
    assert time_to_zone_s(ZONE, side, (10.0, 0.0)) == pytest.approx((10.0 - 2.25 - math.sqrt(0.75)) / 10.0)
    assert time_to_zone_s(sq, ego, (0.01, 0.0)) == math.inf            # stopped
    assert time_to_zone_s(sq, ego, (-10.0, 0.0)) == math.inf           # moving away
    assert time_to_zone_s(sq, Footprint(0.0, 0.0, 0.3, 1, 1), (0.0, 0.0)) == 0.0
    with pytest.raises(ValueError):
        PolygonZone(((0, 0), (2, 0), (1, 0.2), (2, 2), (0, 2)))
    with pytest.raises(ValueError):
        DiscZone(0, 0, -1.0)


def test_zone_entries_back_and_forth():
    # a pedestrian that starts inside the zone, walks out south, turns and walks north through it
    # and out, then comes back: entries are the outside -> inside transitions only
    m = VruMetrics(5)
    ego = Footprint(-40.0, 0.0, 0.0, EGO_L, EGO_W)                     # stopped far away
    path = [(k * DT, -1.0 * k * DT if k <= 300 else -3.0 + 1.0 * (k * DT - 3.0)) for k in range(601)]
    path += [(6.0 + k * DT, 3.0 - 1.0 * k * DT) for k in range(1, 301)]
    for t, y in path:
        vy = -1.0 if t <= 3.0 else (1.0 if t <= 6.0 else -1.0)
        m.update(t, ego, (0.0, 0.0), Footprint(0.0, y, 0.0, PED, PED), (0.0, vy), ZONE)
    s = m.summary()
    # inside while |y| <= 1.25; from -3 northbound it enters at y = -1.25 (t = 4.75 s), and
    # southbound from +3 at y = +1.25 (t = 7.75 s)
    assert [e["t_s"] for e in s["vru_zone_entries"]] == pytest.approx([4.75, 7.75], abs=DT + 1e-9)
    assert s["vru_zone_entry_t_s"] == pytest.approx(4.75, abs=DT + 1e-9)
    assert s["ego_ttz_at_vru_entry_s"] is None                          # stopped ego
    assert s["min_ttz_gap_s"] is None


def test_tick_record_before_update_and_time_order():
    m = VruMetrics(3, "bicyclist")
    rec = m.tick_record()
    assert rec["t_s"] is None and rec["actor_id"] == 3 and rec["distance_m"] is None
    s = m.summary()
    assert s["ticks"] == 0 and s["passed"] is None and s["min_distance_m"] is None
    json.dumps(s, allow_nan=False)
    f = Footprint(0, 0, 0, 1, 1)
    m.update(1.0, f, (0, 0), f.translated(5, 0), (0, 0))
    with pytest.raises(ValueError):
        m.update(1.0, f, (0, 0), f.translated(5, 0), (0, 0))
    with pytest.raises(ValueError):
        m.update(2.0, f, (math.inf, 0), f.translated(5, 0), (0, 0))
    m.reset()
    assert m.summary()["ticks"] == 0
    m.update(0.5, f, (0, 0), f.translated(5, 0), (0, 0))               # time may restart after reset
    assert m.summary()["min_distance_m"] == pytest.approx(4.0)
    assert m.tick_record()["vru_in_zone"] is None                      # no zone given


def test_run_metrics_two_vrus():
    rm = RunMetrics(ttc_horizon_s=5.0)
    for k in range(401):
        t = k * DT
        ex, evx = ego_constant(t)
        ego = Footprint(ex, 0.0, 0.0, EGO_L, EGO_W)
        p1 = Footprint(0.0, ped_north(t, -5.0)[0], 0.0, PED, PED)          # hit
        p2 = Footprint(30.0, 8.0, 0.0, PED, PED)                           # far off the road
        recs = rm.update(t, ego, (evx, 0.0), [(11, "pedestrian", p1, 0.0, 1.5, ZONE),
                                              (12, "pedestrian", p2, 0.0, 0.0, None)])
        assert [r["actor_id"] for r in recs] == [11, 12]
    s = rm.summary()
    json.dumps(s, allow_nan=False)
    assert [v["actor_id"] for v in s["vrus"]] == [11, 12]
    assert s["collision"] is True and s["passed"] is False and s["min_distance_m"] == 0.0
    assert s["vrus"][1]["passed"] is True and s["vrus"][1]["collision"] is False
    assert rm.vrus[12].ttc_horizon_s == 5.0
    assert RunMetrics().summary() == {"vrus": [], "collision": False, "min_distance_m": None, "passed": None}


# --- the seed report's TTZ classes (sec. 5.3.1, fig. 5.13) ----------------------------------------

def test_ttz_class_bounds_are_the_reports_and_strict():
    assert (TTZ_RED_S, TTZ_ORANGE_S, TTZ_BLUE_S) == (2.0, 4.0, 6.0)
    assert TTZ_CLASSES == ("red", "orange", "blue", "none")
    below = lambda x: math.nextafter(x, 0.0)
    cases = [
        ((0.0, 0.0), "red"),                      # both in the zone
        ((0.0, below(2.0)), "red"),
        ((below(2.0), below(2.0)), "red"),
        ((2.0, 2.0), "orange"),                   # exactly 2 s is not "less than 2 s"
        ((1.0, 2.0), "orange"),                   # the worse of the two decides
        ((2.0, 0.0), "orange"),
        ((below(4.0), 0.5), "orange"),
        ((4.0, 4.0), "blue"),
        ((0.0, 4.0), "blue"),
        ((below(6.0), below(6.0)), "blue"),
        ((6.0, 6.0), "none"),                     # exactly 6 s is none
        ((6.0, 0.0), "none"),
        ((0.0, math.inf), "none"),                # one stopped or heading past: not both below
        ((math.inf, 0.0), "none"),
        ((math.inf, math.inf), "none"),
        ((None, 1.0), "none"),                    # JSON's null for inf
        ((1.0, None), "none"),
        ((math.nan, 1.0), "none"),
        ((1.0, math.nan), "none"),
    ]
    for (ego, vru), want in cases:
        assert ttz_class(ego, vru) == want, (ego, vru)
        assert ttz_class(vru, ego) == want, (vru, ego)   # symmetric: "both"


def test_ttz_class_counts_in_the_summary_match_the_reference_ttz():
    # the pedestrian first, close (red, orange, none); then the ego first from farther (blue too)
    seen = set()
    for ego_fn, ped_y0 in ((ego_constant, -3.003), (lambda t: ego_constant(t, x_front0=-55.0), -14.003)):
        m, ref = run(ego_fn, ped_y0=ped_y0)
        s = check_against_reference(m, ref, collision_expected=False)
        want = dict.fromkeys(TTZ_CLASSES, 0)
        for _t, _d, _ttc, tze, tzp, _rec in ref:
            worst = max(tze, tzp)
            want["red" if worst < 2.0 else "orange" if worst < 4.0 else "blue" if worst < 6.0 else "none"] += 1
        assert s["ttz_class_ticks"] == want
        assert sum(s["ttz_class_ticks"].values()) == s["ticks"]
        seen |= {k for k, n in want.items() if n}
        json.dumps(s, allow_nan=False)
    assert seen == set(TTZ_CLASSES)
    # no zone: every tick is "none"; reset clears the counts
    m2 = VruMetrics(4)
    f = Footprint(0, 0, 0, 1, 1)
    for k in range(5):
        m2.update(k * DT, f, (1.0, 0.0), f.translated(5, 0), (0.0, 0.0))
    assert m2.summary()["ttz_class_ticks"] == {"red": 0, "orange": 0, "blue": 0, "none": 5}
    m2.reset()
    assert m2.summary()["ttz_class_ticks"] == dict.fromkeys(TTZ_CLASSES, 0)
