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
