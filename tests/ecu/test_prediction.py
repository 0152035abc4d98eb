"""The ECU's VRU prediction baselines (ecu.prediction): constant velocity and CTRV, on paths whose
future is known exactly (a line, a circle), and the turn-rate estimator on the same."""
from __future__ import annotations

import math

import pytest

from ecu.prediction import TurnRateEstimator, predict_ctrv, predict_cv


def test_constant_velocity_is_exact_on_a_line():
    assert predict_cv(1.0, 2.0, 3.0, -1.0, 2.0) == (7.0, 0.0)


@pytest.mark.parametrize("w", [0.3, -0.5, 1.2])
def test_ctrv_is_exact_on_a_circle(w):
    r, v = 8.0, 8.0 * abs(w)                      # a circle of radius 8 m about the origin
    def state(t):                                 # counter-clockwise for w > 0
        a = w * t
        return (r * math.cos(a), r * math.sin(a), -v * math.sin(a) * math.copysign(1, w),
                v * math.cos(a) * math.copysign(1, w))
    x, y, vx, vy = state(0.0)
    for h in (0.5, 1.0, 3.0):
        px, py = predict_ctrv(x, y, vx, vy, w, h)
        ex, ey, _, _ = state(h)
        assert (px, py) == pytest.approx((ex, ey), abs=1e-9)
    assert predict_ctrv(x, y, vx, vy, 0.0, 2.0) == predict_cv(x, y, vx, vy, 2.0)


def test_the_estimator_finds_the_turn_rate_of_a_circle_and_none_while_standing():
    est, w, v = TurnRateEstimator(), 0.4, 3.0
    rate = 0.0
    for k in range(40):                           # 20 Hz reports of a bicyclist on a circle
        t = 0.05 * k
        rate = est.update(7, t, v * math.cos(w * t + 0.3), v * math.sin(w * t + 0.3))
    assert rate == pytest.approx(w, abs=1e-6)
    assert est.update(7, 2.0, 0.1, 0.0) == 0.0    # too slow: no heading to go by
    assert est.update(7, 2.05, 3.0, 0.0) == 0.0   # moving again: a first report, no rate yet
    est.forget({8})
    assert not est._last
    assert TurnRateEstimator(max_turn_rate_radps=0.1).update(1, 0.0, 1, 0) == 0.0


def test_bad_estimator_settings():
    with pytest.raises(ValueError, match="smoothing"):
        TurnRateEstimator(smoothing=0.0)


# --- the ECU's use of them: ObjectPredictor ([ecu] prediction) -----------------------------------------

def _on_circle(t_s: float, r_m: float = 10.0, w: float = 0.5, oid: int = 4):
    from ecu.interfaces import TrackedObject
    a = w * t_s
    return TrackedObject(oid, "bicyclist", t_s, r_m * math.sin(a), r_m * (1.0 - math.cos(a)), a,
                         r_m * w * math.cos(a), r_m * w * math.sin(a), 1.8, 0.6)


def test_cv_moves_objects_on_as_the_ecu_always_did():
    from ecu.prediction import ObjectPredictor
    p = ObjectPredictor("cv")
    o = _on_circle(1.0)
    p.new_list([o])
    assert p.at([o], 1.07) == [o.predicted(1.07)]


def test_ctrv_hands_the_filter_the_chord_of_the_predicted_arc():
    """A bicyclist on a 10 m circle at 5 m/s (0.5 rad/s), reported at 20 Hz: after a second of
    reports the velocity the controllers get is the chord's over the horizon: turned by w h / 2 from
    the tangent, shorter by sin(w h / 2) / (w h / 2), and its position is on the circle."""
    from ecu.prediction import ObjectPredictor
    p = ObjectPredictor("ctrv", horizon_s=1.0)
    for k in range(21):
        o = _on_circle(0.05 * k)
        p.new_list([o])
    (got,) = p.at([o], 1.03)
    truth = _on_circle(1.03)
    assert math.hypot(got.x_m - truth.x_m, got.y_m - truth.y_m) < 0.01
    half = 0.5 * 0.5 * 1.0
    assert math.atan2(got.vy_mps, got.vx_mps) == pytest.approx(truth.yaw_rad + half, abs=0.01)
    assert math.hypot(got.vx_mps, got.vy_mps) == pytest.approx(5.0 * math.sin(half) / half, rel=0.01)
    far = _on_circle(2.03)
    assert got.x_m + got.vx_mps == pytest.approx(far.x_m, abs=0.05)   # where it will be a horizon on
    assert got.y_m + got.vy_mps == pytest.approx(far.y_m, abs=0.05)


def test_ctrv_forgets_objects_that_left_the_list_and_refuses_bad_settings():
    from ecu.prediction import ObjectPredictor
    p = ObjectPredictor("ctrv")
    p.new_list([_on_circle(0.0), _on_circle(0.0, oid=9)])
    p.new_list([_on_circle(0.05)])
    assert set(p.turn_rates._last) == {4}
    with pytest.raises(ValueError, match="cv or ctrv"):
        ObjectPredictor("kalman")
    with pytest.raises(ValueError, match="horizon"):
        ObjectPredictor("ctrv", horizon_s=0.0)
