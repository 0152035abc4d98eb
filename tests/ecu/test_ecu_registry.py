"""Controller slots and the registry."""
from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from ecu import interfaces
from ecu.controllers import REGISTRY, SLOTS, known_controllers, make_controller
from ecu.interfaces import EgoState, MotionCommand, Route, TrackedObject

PROTOCOLS = {"decision": interfaces.DecisionMaker, "lateral": interfaces.LateralController, "longitudinal": interfaces.LongitudinalController,
             "safety": interfaces.SafetyFilter}


def test_slots_and_names():
    assert SLOTS == ("decision", "lateral", "longitudinal", "safety")
    assert known_controllers("decision") == ["ddqn_crosswalk", "ddqn_lane_change", "none"]
    assert known_controllers("lateral") == ["cdob_pid", "pid", "pure_pursuit"]
    assert known_controllers("longitudinal") == ["speed_pi"]
    assert known_controllers("safety") == ["hocbf_qp", "hoclf_hocbf_qp", "none", "report_hoclf_hocbf_qp"]


@pytest.mark.parametrize("slot,name", [(s, n) for s in REGISTRY for n in REGISTRY[s]])
def test_every_registered_controller_builds_and_matches_its_slot_protocol(slot, name):
    # the crosswalk agent needs to know where its crosswalk is (no default makes sense)
    needed = {"ddqn_crosswalk": {"crosswalk_start_m": [-5.0, 20.0], "crosswalk_end_m": [5.0, 20.0]}}
    ctrl = make_controller(slot, name, needed.get(name))
    proto = PROTOCOLS[slot]
    for method in ("reset", "update"):
        want = list(inspect.signature(getattr(proto, method)).parameters)
        got = list(inspect.signature(getattr(type(ctrl), method)).parameters)
        assert got == want, (slot, name, method)
    ctrl.reset()
    ego = EgoState(0.0, 0.0, 0.0, 0.0, 5.0)
    if slot == "lateral":
        out, dbg = ctrl.update(ego, Route(np.array([[0.0, 0.0], [10.0, 0.0]]), 5.0))
        assert isinstance(out, float)
    elif slot == "longitudinal":
        out, dbg = ctrl.update(ego, 6.0, 0.01)
        assert isinstance(out, float)
    elif slot == "decision":
        out, dbg = ctrl.update(ego, [], Route(np.array([[0.0, 0.0], [10.0, 0.0]]), 5.0))
        assert isinstance(out, interfaces.Decision)
    else:
        out, dbg = ctrl.update(ego, MotionCommand(0.0, 0.0),
                               [TrackedObject(1, "pedestrian", 0.0, 50.0, 20.0, 0.0, 0.0, 0.0, 0.5, 0.5)])
        assert isinstance(out, MotionCommand)
    assert isinstance(dbg, dict) and dbg
    assert all(isinstance(k, str) and type(v) is float for k, v in dbg.items())
    # params: an empty mapping is the defaults, an unknown key is refused by name
    assert make_controller(slot, name, needed.get(name, {})).params == ctrl.params
    if dataclasses.fields(ctrl.params):
        with pytest.raises(ValueError, match="no_such_key"):
            make_controller(slot, name, {**needed.get(name, {}), "no_such_key": 1.0})


def test_params_dict_reaches_the_controller():
    ctrl = make_controller("lateral", "pure_pursuit", {"lookahead_min_m": 3.0})
    assert ctrl.params.lookahead_min_m == 3.0
    filt = make_controller("safety", "hocbf_qp", {"min_distance_m": 3.0, "margin_m": 0.0})
    assert filt.params.min_distance_m == 3.0


def test_unknown_names_and_slots_are_reported_with_the_known_ones():
    with pytest.raises(ValueError) as err:
        make_controller("lateral", "stanley", None)
    msg = str(err.value)
    assert "lateral" in msg and "stanley" in msg and "pure_pursuit" in msg
    with pytest.raises(ValueError) as err:
        make_controller("safety", "cbf", None)
    assert "hocbf_qp" in str(err.value) and "none" in str(err.value)
    with pytest.raises(ValueError) as err:
        make_controller("planner", "ddqn", None)
    assert "planner" in str(err.value) and "decision" in str(err.value) and "lateral" in str(err.value)


def test_pass_through_returns_the_nominal_command_itself():
    filt = make_controller("safety", "none", None)
    nominal = MotionCommand(2.5, -0.3)
    ped_on_bonnet = [TrackedObject(1, "pedestrian", 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5)]
    out, dbg = filt.update(EgoState(0.0, 0.0, 0.0, 0.0, 10.0), nominal, ped_on_bonnet)
    assert out is nominal and dbg == {"intervened": 0.0, "fallback": 0.0}


def test_registry_imports_lazily():
    # in a fresh interpreter: the lateral controller does not pull in the QP filter, and the filter
    # pulls in OSQP (and scipy.sparse, 0.23 s of the ECU's start-up) only with solver = "osqp"
    import subprocess
    import sys
    code = ("import sys; from ecu.controllers import controller_class, make_controller; "
            "controller_class('lateral', 'pure_pursuit'); a = 'ecu.controllers.hocbf_filter' in sys.modules; "
            "make_controller('safety', 'hocbf_qp'); b = 'ecu.controllers.hocbf_filter' in sys.modules; "
            "c = 'osqp' in sys.modules; "
            "make_controller('safety', 'hocbf_qp', {'solver': 'osqp'}); print(a, b, c, 'osqp' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True", "False", "True"]


def test_decision_slot_defaults_to_following_the_route():
    import numpy as np
    from ecu.controllers import make_controller
    from ecu.interfaces import EgoState, Route, offset_route
    route = Route(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 10.0]]), 12.0)
    dec, dbg = make_controller("decision", "none").update(EgoState(0, 0, 0, 0, 5.0), [], route)
    assert dec.target_speed_mps == 12.0 and dec.lane_offset_m == 0.0 and not dec.stop
    left = offset_route(route, 3.5).waypoints_m
    assert np.allclose(left[0], [0.0, 3.5]) and np.allclose(left[-1], [20 - 3.5 / np.sqrt(2), 10 + 3.5 / np.sqrt(2)])
    assert offset_route(route, 0.0) is route
