"""The ECU's controller slots and the registry of controllers that can fill them.

The ECU loop holds one controller per slot and never names a controller class itself:

=============  ===============================================  ==============================
slot           ``update`` signature (``ecu.interfaces``)        output
=============  ===============================================  ==============================
lateral        ``update(ego, route)``                           ``steer_rad`` (float)
longitudinal   ``update(ego, target_speed_mps, dt_s,``          ``accel_mps2`` (float)
               ``target_accel_mps2=None)``
safety         ``update(ego, nominal, objects, route=None)``    ``MotionCommand``
decision       ``update(ego, objects, route)`` at 5 Hz          ``Decision``
=============  ===============================================  ==============================

Every controller is built as ``Class(params)`` where ``params`` is its params dataclass, a mapping
of that dataclass's field names (unknown keys raise ``ValueError``) or ``None`` for the defaults;
it has ``reset()`` and ``update(...) -> (output, debug)`` with ``debug`` a flat ``dict[str, float]``.

:data:`REGISTRY` is the one place that maps names to controllers. Entries are ``"module:Class"``
strings, imported only when a controller is made (so the lateral slot does not import OSQP).
A new controller is added by one line here; the loop is not touched.
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Mapping

SLOTS: tuple[str, ...] = ("decision", "lateral", "longitudinal", "safety")

REGISTRY: dict[str, dict[str, str]] = {
    "decision": {
        "none": "ecu.controllers.decision:FollowRouteDecision",
        "ddqn_lane_change": "ecu.controllers.ddqn_decision:DdqnLaneChangeDecision",
        "ddqn_crosswalk": "ecu.controllers.ddqn_decision:DdqnCrosswalkDecision",
    },
    "lateral": {
        "pure_pursuit": "ecu.controllers.route_following:PurePursuitController",
        "pid": "ecu.controllers.path_tracking:PidPathTracker",
        "cdob_pid": "ecu.controllers.path_tracking:CdobPidPathTracker",
    },
    "longitudinal": {
        "speed_pi": "ecu.controllers.speed_control:SpeedPIController",
    },
    "safety": {
        "hocbf_qp": "ecu.controllers.hocbf_filter:HocbfSafetyFilter",
        "hoclf_hocbf_qp": "ecu.controllers.hoclf_hocbf_qp:HoclfHocbfQp",
        "report_hoclf_hocbf_qp": "ecu.controllers.report_hoclf_hocbf_qp:ReportHoclfHocbfQp",
        "none": "ecu.controllers.hocbf_filter:PassThroughSafetyFilter",
    },
}


def known_controllers(slot: str) -> list[str]:
    """Names registered for ``slot`` (sorted); ``ValueError`` for an unknown slot."""
    if slot not in REGISTRY:
        raise ValueError(f"unknown controller slot {slot!r}; known slots: {list(SLOTS)}")
    return sorted(REGISTRY[slot])


def controller_class(slot: str, name: str) -> type:
    """The class registered as ``name`` in ``slot``, imported on first use."""
    names = known_controllers(slot)
    if name not in REGISTRY[slot]:
        raise ValueError(f"unknown {slot} controller {name!r}; known {slot} controllers: {names}")
    module_name, _, class_name = REGISTRY[slot][name].partition(":")
    return getattr(importlib.import_module(module_name), class_name)


def make_controller(slot: str, name: str, params: Mapping[str, Any] | None = None):
    """Build the controller ``name`` for ``slot`` with ``params`` (a mapping, or ``None``)."""
    return controller_class(slot, name)(params)


def params_from_dict(cls, values: Any):
    """``cls`` (a params dataclass) from ``values``: ``None`` -> defaults, an instance -> itself,
    a mapping -> ``cls(**values)``; unknown keys raise ``ValueError`` naming them and the known ones."""
    if values is None:
        return cls()
    if isinstance(values, cls):
        return values
    if not isinstance(values, Mapping):
        raise ValueError(f"{cls.__name__}: expected a mapping of parameters, got {type(values).__name__}")
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown parameter(s) {unknown}; known: {known}")
    return cls(**dict(values))


def check_finite_fields(obj: Any, positive: tuple[str, ...] = (), non_negative: tuple[str, ...] = ()) -> None:
    """Normalise a frozen params dataclass's numeric fields to float and check them.

    Every int/float field must be finite; names in ``positive`` must be > 0, in ``non_negative`` >= 0.
    Bool and int fields whose default is an int stay ints (counts).
    """
    cls_name = type(obj).__name__
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(f.default, bool):
            if not isinstance(value, bool):
                raise ValueError(f"{cls_name}.{f.name} must be a bool, got {value!r}")
            continue
        if isinstance(f.default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{cls_name}.{f.name} must be an int, got {value!r}")
            continue
        if isinstance(f.default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value \
                    or value in (float("inf"), float("-inf")):
                raise ValueError(f"{cls_name}.{f.name} must be a finite number, got {value!r}")
            object.__setattr__(obj, f.name, float(value))
    for name in positive:
        if getattr(obj, name) <= 0:
            raise ValueError(f"{cls_name}.{name} must be > 0, got {getattr(obj, name)}")
    for name in non_negative:
        if getattr(obj, name) < 0:
            raise ValueError(f"{cls_name}.{name} must be >= 0, got {getattr(obj, name)}")


__all__ = ["SLOTS", "REGISTRY", "known_controllers", "controller_class", "make_controller",
           "params_from_dict", "check_finite_fields"]
