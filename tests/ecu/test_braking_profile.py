"""The desired braking profile for the crosswalk stop (ecu/braking_profile.py): its shape (starts at
the set speed, monotone, 0 at the stop point, deceleration bounded), its anchoring when the stop is
decided, the speed PI's tracking form that follows it, and the decision's parameters for it."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ecu.braking_profile import STOP_PROFILES, StopProfile, constant_decel_accel_mps2, constant_decel_speed_mps
from ecu.controllers import make_controller
from ecu.controllers.ddqn_decision import STOP, DdqnCrosswalkParams
from ecu.controllers.speed_control import SpeedPIController
from ecu.interfaces import Decision, EgoState, Route, TrackedObject

DT = 0.01
V0, A = 15.0, 1.5        # the set speed and crosswalk_agent_profile's comfortable deceleration
KNEE_M = V0 ** 2 / (2 * A)  # 75 m: the braking distance, where the profile leaves the set speed


def test_the_profile_starts_at_the_set_speed_falls_monotonically_and_is_0_at_the_stop_point():
    d = np.linspace(-5.0, 120.0, 25_001)
    v = np.array([constant_decel_speed_mps(x, V0, A) for x in d])
    assert np.all(v[d >= KNEE_M] == V0)                 # the set speed while farther than the braking distance
    assert np.all(np.diff(v) >= 0.0)                    # monotone in the distance left (so in time, going on)
    assert np.all(v[d <= 0.0] == 0.0)                   # 0 at the stop point and past it
    assert constant_decel_speed_mps(0.0, V0, A) == 0.0
    assert np.all((v > 0.0) == (d > 0.0))
    # deceleration along the profile: d(v^2/2)/d(distance) = a on the descending part, 0 elsewhere
    decel = np.diff(v ** 2 / 2.0) / np.diff(d)
    assert decel.max() <= A * (1.0 + 1e-9)
    descending = (d[1:] < KNEE_M - 0.01) & (d[:-1] > 0.0)
    assert decel[descending] == pytest.approx(A, rel=1e-6)
    acc = np.array([constant_decel_accel_mps2(x, V0, A) for x in d])
    assert set(acc[(d > 0.0) & (d < KNEE_M - 1e-6)]) == {-A} and set(acc[(d <= 0.0) | (d >= KNEE_M)]) == {0.0}
    # in time: from the knee, v falls linearly to 0 in v0 / a and covers the braking distance
    t_stop = V0 / A
    t = np.linspace(0.0, t_stop, 101)
    for tk in t:
        dist_left = KNEE_M - (V0 * tk - 0.5 * A * tk * tk)
        assert constant_decel_speed_mps(dist_left, V0, A) == pytest.approx(V0 - A * tk, abs=1e-6)


def _frame():   # crosswalk_agent's road: north along x = 1.75 from y = -150
    return (1.75, -150.0), 0.0, 1.0


def test_a_profile_is_anchored_at_the_ego_and_brakes_harder_only_when_the_stop_comes_late():
    (o, c, s) = _frame()
    stop_s = 58.5 - 6.0 + 150.0     # 6 m before the near edge (y = 58.5), along the road
    # far enough: the comfortable deceleration, and the reference starts at the ego's own speed
    p = StopProfile.start(o, c, s, stop_s, 2.4, 1.75, -100.0, V0, A)
    assert p.decel_mps2 == A and p.start_speed_mps == V0
    assert p.distance_m(1.75, -100.0) == pytest.approx(52.5 - (-97.6))
    assert p.reference(1.75, -100.0) == (V0, 0.0)
    # 36 m left at 15 m/s needs 3.125 m/s^2: just that, and the reference still starts at 15 m/s
    late = StopProfile.start(o, c, s, stop_s, 2.4, 1.75, 52.5 - 36.0 - 2.4, V0, A)
    assert late.decel_mps2 == pytest.approx(V0 ** 2 / (2 * 36.0))
    v, a = late.reference(1.75, 52.5 - 36.0 - 2.4)
    assert v == pytest.approx(V0) and a in (0.0, -late.decel_mps2)   # at the knee: either side of it
    # slower (restarting from a stop): the profile keeps that speed, it never asks to speed up
    slow = StopProfile.start(o, c, s, stop_s, 2.4, 1.75, 0.0, 3.0, A)
    assert slow.start_speed_mps == 3.0 and slow.reference(1.75, 0.0)[0] == 3.0
    # the front at or past the stop point: no profile (a plain target of 0)
    assert StopProfile.start(o, c, s, stop_s, 2.4, 1.75, 52.5 - 2.4, V0, A) is None
    assert StopProfile.start(o, c, s, stop_s, 2.4, 1.75, 60.0, V0, A) is None


def test_a_decision_with_a_profile_gives_its_speed_and_deceleration_as_the_reference():
    (o, c, s) = _frame()
    p = StopProfile.start(o, c, s, 202.5, 2.4, 1.75, -100.0, V0, A)   # 150 m before: the comfortable a
    assert p.decel_mps2 == A
    ego = EgoState(0.0, 1.75, 20.0, math.pi / 2, 14.0)
    assert Decision(V0).speed_reference(ego) == (V0, None)
    assert Decision(V0, stop=True).speed_reference(ego) == (0.0, None)      # the shipped step to 0
    v, a = Decision(V0, stop=True, stop_profile=p).speed_reference(ego)
    assert v == pytest.approx(math.sqrt(2 * A * (52.5 - 22.4))) and a == -A
    assert Decision(V0, stop=False, stop_profile=p).speed_reference(ego) == (V0, None)   # go wins


def _closed_loop(ff: bool, lag_s=0.2, d0_m=80.0, v0=V0, t_end=25.0):
    """The speed PI on v' = a_act (first-order actuator lag), its target from the profile at the ego's
    position; ``ff``: with the profile's deceleration fed forward (the ECU's way), else the plain I-P."""
    (o, c, s) = _frame()
    ctrl = SpeedPIController()
    y = -150.0
    stop_s = d0_m + 2.4
    prof = StopProfile.start(o, c, s, stop_s, 2.4, 1.75, y, v0, A)
    v, a_act, out = v0, 0.0, []
    for k in range(int(round(t_end / DT))):
        ego = EgoState(k * DT, 1.75, y, math.pi / 2, v)
        v_des, a_des = Decision(v0, stop=True, stop_profile=prof).speed_reference(ego)
        a, _ = ctrl.update(ego, v_des, DT, target_accel_mps2=a_des) if ff else ctrl.update(ego, v_des, DT)
        out.append((k * DT, prof.distance_m(1.75, y), v, v_des, a_act, a))
        a_act += (a - a_act) * DT / lag_s
        v = max(0.0, v + a_act * DT)
        y += v * DT
    return np.array(out)


def test_the_speed_pi_tracks_the_profile_to_a_standstill_at_the_stop_point():
    r = _closed_loop(ff=True)
    t, d, v, v_des, a_act, a_cmd = r.T
    stood = np.nonzero(v <= 0.01)[0]
    assert stood.size, "never came to a standstill"
    k = stood[0]
    assert 0.0 <= d[k] < 0.3                     # stands at the stop point, short of it
    assert d.min() > -0.05                       # never past it (the crosswalk's near edge is 6 m further)
    # the speed within 0.5 m/s of the profile all the way: the largest gap is at the knee, where the
    # jerk limit (5 m/s^3) and the actuator's lag (0.2 s) let the speed trail the onset of the
    # deceleration by about a (0.2 + a / (2 * 5)) = 0.4 m/s; 3 s into the braking it is within 0.2 m/s
    moving = v > 0.1
    err = np.abs(v - v_des)
    assert err[moving].max() < 0.5
    knee_t = t[np.nonzero(v_des < V0)[0][0]]
    assert err[moving & (t > knee_t + 3.0)].max() < 0.2
    assert -a_act.min() < A + 0.25                  # deceleration: the profile's, plus the actuator lag's catch-up
    assert np.all(np.diff(a_cmd) <= 5.0 * DT + 1e-9) and np.all(np.diff(a_cmd) >= -5.0 * DT - 1e-9)  # jerk limit
    # the I-P form alone lags the ramp by a k_p / k_i (5 m/s here) and runs 20 m past the stop point
    plain = _closed_loop(ff=False)
    assert plain[:, 1].min() < -10.0
    assert np.abs(plain[:, 2] - plain[:, 3])[plain[:, 2] > 0.1].max() > 3.0


def test_switching_into_and_out_of_the_tracking_form_is_bumpless():
    # the unsaturated command u, less the fed-forward term, moves smoothly across every switch
    # (without the integrator's shift it would jump by k_p v_ref, 14 m/s^2 here)
    ctrl = SpeedPIController()
    ego = EgoState(0.0, 0.0, 0.0, 0.0, 12.0)
    prev = None
    switches = 0
    for k in range(600):
        tracking = 100 <= k < 300 or k >= 450
        target = 12.0 - 1.5 * DT * (k - 100) if 100 <= k < 300 else (15.0 if k < 450 else 11.0)
        ff = -1.5 if tracking else 0.0
        a, dbg = ctrl.update(ego, target, DT, target_accel_mps2=ff if tracking else None)
        assert ("reference_accel_mps2" in dbg) == tracking
        if prev is not None:
            assert abs((dbg["accel_unsat_mps2"] - ff) - prev[0]) < 0.05, k
            assert abs(a - prev[1]) <= 5.0 * DT + 1e-9, k          # and the command keeps the jerk limit
            switches += tracking != prev[2]
        prev = (dbg["accel_unsat_mps2"] - ff, a, tracking)
    assert switches == 3
    # entering with a fed-forward 0 gives exactly the I-P command of the same frame
    c1, c2 = SpeedPIController(), SpeedPIController()
    for c in (c1, c2):
        for _ in range(50):
            c.update(EgoState(0.0, 0.0, 0.0, 0.0, 10.0), 12.0, DT)
    a_ip, dbg_ip = c1.update(EgoState(0.0, 0.0, 0.0, 0.0, 10.0), 12.0, DT)
    a_tr, dbg_tr = c2.update(EgoState(0.0, 0.0, 0.0, 0.0, 10.0), 12.0, DT, target_accel_mps2=0.0)
    assert a_tr == pytest.approx(a_ip) and dbg_tr["accel_unsat_mps2"] == pytest.approx(dbg_ip["accel_unsat_mps2"])
    _, dbg = c2.update(EgoState(0.0, 0.0, 0.0, 0.0, 10.0), 12.0, DT, target_accel_mps2=math.nan)
    assert dbg["valid"] == 0.0


def _params(**kw):
    return {"crosswalk_start_m": [-5.0, 60.0], "crosswalk_end_m": [5.0, 60.0], "crosswalk_width_m": 3.0, **kw}


@pytest.mark.parametrize("kw, words", [
    ({"stop_profile": "cosine"}, "stop_profile must be one of ['none', 'constant_decel'], got 'cosine'"),
    ({"stop_profile": True}, "stop_profile must be one of"),
    ({"stop_profile": ""}, "stop_profile must be one of"),
    ({"stop_decel_mps2": 0.0}, "stop_decel_mps2 must be > 0"),
    ({"stop_decel_mps2": -1.0}, "stop_decel_mps2 must be > 0"),
    ({"stop_decel_mps2": 12.0}, "stop_decel_mps2 must be at most 9.81"),
    ({"stop_decel_mps2": "soft"}, "stop_decel_mps2 must be a finite number"),
    ({"stop_decel_mps2": math.inf}, "stop_decel_mps2 must be a finite number"),
    ({"stop_margin_m": -0.5}, "stop_margin_m must be >= 0"),
    ({"stop_profle": "constant_decel"}, "unknown parameter(s) ['stop_profle']"),
])
def test_bad_profile_parameters_fail_with_a_clear_message(kw, words):
    with pytest.raises(ValueError) as e:
        DdqnCrosswalkParams.from_dict(_params(**kw))
    assert words in str(e.value), str(e.value)


def test_the_default_is_the_shipped_step_and_the_profile_comes_with_a_stop():
    assert STOP_PROFILES == ("none", "constant_decel")
    assert DdqnCrosswalkParams.from_dict(_params()).stop_profile == "none"
    route = Route(np.array([[1.75, -150.0], [1.75, 200.0]]), V0)
    on_it = [TrackedObject(1, "pedestrian", 0.0, 1.0, 59.4, 0.0, 1.4, 0.0, 0.5, 0.5)]
    ego = EgoState(0.0, 1.75, -20.0, math.pi / 2, V0)     # crosswalk_agent's start, 76 m before the crosswalk
    plain = make_controller("decision", "ddqn_crosswalk", _params())
    d, dbg = plain.update(ego, on_it, route)
    assert d.stop and d.stop_profile is None and "stop_profile_decel_mps2" not in dbg
    dec = make_controller("decision", "ddqn_crosswalk", _params(stop_profile="constant_decel"))
    d, dbg = dec.update(ego, on_it, route)
    assert d.stop and isinstance(d.stop_profile, StopProfile)
    # the stop point: 6 m before the near edge (y = 58.5); 76.1 - 6 m left at 15 m/s needs 1.61 m/s^2 > 1.5
    assert d.stop_profile.distance_m(ego.x_m, ego.y_m) == pytest.approx(58.5 - 6.0 - (-20.0 + 2.4))
    assert d.stop_profile.decel_mps2 == pytest.approx(V0 ** 2 / (2 * 70.1)) == dbg["stop_profile_decel_mps2"]
    first = d.stop_profile
    d, _ = dec.update(EgoState(0.2, 1.75, -17.0, math.pi / 2, 14.8), on_it, route)
    assert d.stop and d.stop_profile is first              # kept while the agent keeps saying stop

    class _Go:
        obs_dim, n_actions = 25, 2

        def act(self, obs):
            return 0

    dec.policy = _Go()
    d, dbg = dec.update(ego, on_it, route)
    assert not d.stop and d.stop_profile is None and dbg["stop_profile_decel_mps2"] == 0.0
    assert STOP == 1
