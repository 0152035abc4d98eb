"""The two QP safety filters' shared base (ecu.controllers.safety_filter) and their fallbacks.

The fallback is maximum braking in both, but the steering angle held differs on purpose:
``hocbf_qp`` holds the nominal angle, ``hoclf_hocbf_qp`` the measured one (module docstring of
``ecu.controllers.safety_filter``). Every case below has nominal != measured steering, so each
test tells which one a filter holds.
"""
from __future__ import annotations

import dataclasses
import math

import pytest

from ecu.controllers import make_controller
from ecu.controllers.hocbf_filter import HocbfParams, HocbfSafetyFilter
from ecu.controllers.hoclf_hocbf_qp import HoclfHocbfParams, HoclfHocbfQp
from ecu.controllers.safety_filter import QpSafetyFilter, SafetyFilterParams
from ecu.interfaces import EgoState, MotionCommand, TrackedObject

NAN, INF = float("nan"), float("inf")
SHARED = ("min_distance_m", "margin_m", "alpha1_1ps", "alpha2_1ps", "ego_length_m", "ego_width_m", "ego_circles",
          "max_object_circles", "max_objects", "max_range_m", "accel_min_mps2", "accel_max_mps2", "weight_accel",
          "weight_lat_accel", "eps_abs", "eps_rel", "max_iter", "feasibility_tol")
# the names scenarios use under [ecu.params.safety]: renaming one breaks scenario files
HOCBF_OWN = ("path_horizon_s", "wheelbase_m", "steer_max_rad", "friction_coeff", "gravity_mps2",
             "steer_min_speed_mps", "weight_yaw_rate", "solver", "exact_backend")
HOCLF_OWN = ("clf_rate_1ps", "clf_yaw_rate_scale_radps", "weight_steer", "weight_slack", "codegen", "vehicle")


def _ped(x, y, vx=0.0, vy=0.0, oid=1):
    return TrackedObject(oid, "pedestrian", 0.0, x, y, 0.0, vx, vy, 0.5, 0.5)


def _ego(v, steer, x=0.0, y=0.0, t=0.0):
    return EgoState(t, x, y, 0.0, v, 0.0, 0.0, steer)


@pytest.fixture(scope="module")
def hoclf() -> HoclfHocbfQp:
    return HoclfHocbfQp()


# --- the shared base ----------------------------------------------------------------------------

def test_both_params_derive_from_the_shared_params_and_keep_their_field_names():
    names = lambda cls: tuple(f.name for f in dataclasses.fields(cls))  # noqa: E731
    assert names(SafetyFilterParams) == SHARED
    assert issubclass(HocbfParams, SafetyFilterParams) and issubclass(HoclfHocbfParams, SafetyFilterParams)
    assert names(HocbfParams) == SHARED + HOCBF_OWN
    assert names(HoclfHocbfParams) == SHARED + HOCLF_OWN
    base = SafetyFilterParams()
    for cls in (HocbfParams, HoclfHocbfParams):
        p = cls()
        assert all(getattr(p, n) == getattr(base, n) for n in SHARED)  # one default per shared field
        # a mapping of field names, as a scenario file gives them
        q = cls.from_dict({"min_distance_m": 1.5, "max_objects": 4, "accel_min_mps2": -6})
        assert (q.min_distance_m, q.max_objects, q.accel_min_mps2) == (1.5, 4, -6.0)
        assert isinstance(q.accel_min_mps2, float) and isinstance(q.max_objects, int)
        with pytest.raises(ValueError, match=f"{cls.__name__}.accel_min_mps2 must be < 0"):
            cls(accel_min_mps2=0.5)
        with pytest.raises(ValueError, match=f"{cls.__name__}.alpha1_1ps must be > 0"):
            cls(alpha1_1ps=0.0)
        with pytest.raises(ValueError, match="unknown parameter"):
            cls.from_dict({"alpha_1": 1.0})
    with pytest.raises(ValueError, match="HocbfParams.steer_max_rad must be > 0"):
        HocbfParams(steer_max_rad=0.0)
    with pytest.raises(ValueError, match="HoclfHocbfParams.weight_slack must be > 0"):
        HoclfHocbfParams(weight_slack=0.0)


def test_both_filters_share_selection_bounds_and_the_input_check(hoclf):
    hocbf = HocbfSafetyFilter(None)
    assert isinstance(hocbf, QpSafetyFilter) and isinstance(hoclf, QpSafetyFilter)
    ego = _ego(10.0, 0.0, t=1.0)
    objs = [_ped(120.0, 0.0, oid=1), _ped(30.0, 2.0, oid=2), _ped(10.0, -1.0, vx=1.0, oid=3), _ped(-20.0, 0.0, oid=4)]
    picked = hocbf.select_objects(ego, objs)
    assert [o.object_id for o in picked] == [3, 4, 2]  # nearest first, the one beyond range left out
    assert picked[0].t_s == 1.0 and picked[0].x_m == 11.0  # predicted to the ego's time
    assert hoclf.select_objects(ego, objs) == picked
    assert hocbf.accel_bounds() == hoclf.accel_bounds() == (-8.0, 3.0)
    assert hocbf.input_bounds(10.0)[0][0] == hoclf.input_bounds()[0][0] == -8.0
    assert hocbf.clamp_steer(1.0) == 0.7 and hoclf.clamp_steer(-1.0) == -0.7
    nominal = MotionCommand(0.0, 0.0)
    for f in (hocbf, hoclf):
        assert f.inputs_finite(ego, nominal, objs)
        assert not f.inputs_finite(ego, MotionCommand(0.0, NAN), objs)
        assert not f.inputs_finite(ego, nominal, [_ped(10.0, INF)])
        assert not f.inputs_finite(EgoState(0.0, 0.0, 0.0, 0.0, NAN), nominal, [])
    # only hoclf_hocbf_qp reads the measured steering angle
    assert hocbf.inputs_finite(_ego(10.0, NAN), nominal, [])
    assert not hoclf.inputs_finite(_ego(10.0, NAN), nominal, [])


# --- hocbf_qp: holds the nominal steering ---------------------------------------------------------

@pytest.mark.parametrize("solver, status", [("exact", -4.0), ("osqp", 3.0)])
def test_hocbf_fallback_on_an_infeasible_qp_brakes_fully_and_holds_the_nominal_steering(solver, status):
    filt = HocbfSafetyFilter({"solver": solver})
    ego = _ego(12.0, steer=-0.03)  # measured angle differs from the nominal one
    cmd, dbg = filt.update(ego, MotionCommand(0.5, 0.05), [_ped(7.0, 0.0)])  # 7 m ahead at 12 m/s
    assert cmd == MotionCommand(-8.0, 0.05)
    assert (dbg["fallback"], dbg["intervened"], dbg["qp_status"]) == (1.0, 1.0, status)
    assert (dbg["accel_mps2"], dbg["steer_rad"]) == (-8.0, 0.05)
    # the nominal angle is clamped to steer_max_rad; accel_min_mps2 is the braking commanded
    filt = HocbfSafetyFilter({"solver": solver, "accel_min_mps2": -6.0, "steer_max_rad": 0.5})
    cmd, _ = filt.update(ego, MotionCommand(0.5, 0.6), [_ped(7.0, 0.0)])
    assert cmd == MotionCommand(-6.0, 0.5)


def test_hocbf_fallback_on_bad_input_holds_the_nominal_steering_or_zero():
    filt = HocbfSafetyFilter(None)
    ego = _ego(10.0, steer=0.2)
    cmd, dbg = filt.update(ego, MotionCommand(NAN, -0.1), [])
    assert cmd == MotionCommand(-8.0, -0.1) and dbg["qp_status"] == -1.0 and dbg["fallback"] == 1.0
    cmd, dbg = filt.update(ego, MotionCommand(0.0, -0.1), [_ped(20.0, NAN)])
    assert cmd == MotionCommand(-8.0, -0.1) and dbg["qp_status"] == -1.0
    cmd, dbg = filt.update(ego, MotionCommand(0.0, NAN), [])  # no finite nominal angle: straight
    assert cmd == MotionCommand(-8.0, 0.0) and dbg["qp_status"] == -1.0
    # a non-finite measured angle is not an input of this filter: no fallback
    nominal = MotionCommand(0.3, -0.1)
    cmd, dbg = filt.update(_ego(10.0, steer=NAN), nominal, [])
    assert cmd is nominal and dbg["fallback"] == 0.0


# --- hoclf_hocbf_qp: holds the measured steering --------------------------------------------------

def test_hoclf_fallback_on_an_unsatisfiable_row_brakes_fully_and_holds_the_measured_steering(hoclf):
    hoclf.reset()
    cmd, dbg = hoclf.update(_ego(15.0, steer=0.05), MotionCommand(0.5, -0.02), [_ped(10.0, 0.0)])
    assert cmd == MotionCommand(-8.0, 0.05)
    assert (dbg["fallback"], dbg["intervened"], dbg["qp_status"]) == (1.0, 1.0, -2.0)
    assert (dbg["accel_mps2"], dbg["steer_rad"], dbg["n_fallbacks"]) == (-8.0, 0.05, 1.0)
    # the measured angle is clamped to the vehicle's steer_max_rad (0.7)
    cmd, _ = hoclf.update(_ego(15.0, steer=0.9), MotionCommand(0.5, -0.02), [_ped(10.0, 0.0)])
    assert cmd == MotionCommand(-8.0, 0.7)


def test_hoclf_fallback_on_a_failed_solve_holds_the_measured_steering(hoclf):
    """Each row reachable within the bounds, both together not: OSQP fails."""
    hoclf.reset()
    objects = [_ped(17.0, 0.0), TrackedObject(2, "vehicle", 0.0, -16.0, 0.0, 0.0, 16.0, 0.0, 4.5, 1.8)]
    cmd, dbg = hoclf.update(_ego(10.0, steer=-0.03), MotionCommand(0.0, 0.01), objects)
    assert dbg["fallback"] == 1.0 and dbg["qp_status"] in (3.0, 4.0, 7.0)
    assert cmd == MotionCommand(-8.0, -0.03)


def test_hoclf_fallback_on_bad_input_holds_the_measured_steering_or_zero(hoclf):
    cmd, dbg = hoclf.update(_ego(10.0, steer=0.2), MotionCommand(NAN, -0.1), [])
    assert cmd == MotionCommand(-8.0, 0.2) and dbg["qp_status"] == -1.0 and dbg["fallback"] == 1.0
    cmd, dbg = hoclf.update(_ego(10.0, steer=0.2), MotionCommand(0.0, -0.1), [_ped(20.0, INF)])
    assert cmd == MotionCommand(-8.0, 0.2) and dbg["qp_status"] == -1.0
    cmd, dbg = hoclf.update(_ego(10.0, steer=NAN), MotionCommand(0.0, -0.1), [])  # no measured angle
    assert cmd == MotionCommand(-8.0, 0.0) and dbg["qp_status"] == -1.0
    assert all(isinstance(v, float) and math.isfinite(v) for v in dbg.values())


def test_hoclf_fallback_commands_its_accel_min():
    ctrl = make_controller("safety", "hoclf_hocbf_qp", {"accel_min_mps2": -6.0})
    cmd, _ = ctrl.update(_ego(10.0, steer=0.1), MotionCommand(NAN, 0.0), [])
    assert cmd == MotionCommand(-6.0, 0.1)
