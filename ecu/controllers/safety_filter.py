"""What the safety slot's two QP filters share: ``hocbf_qp`` (:mod:`ecu.controllers.hocbf_filter`)
and ``hoclf_hocbf_qp`` (:mod:`ecu.controllers.hoclf_hocbf_qp`).

* :class:`SafetyFilterParams`: the parameters both have, with their one default each (safety
  distance, HOCBF gains, circle-cover geometry and object selection, acceleration limits, the
  acceleration and lateral-acceleration weights, OSQP settings). Each filter's params dataclass
  derives from it and adds its own fields; a scenario's ``[ecu.params.safety]`` names the fields
  as before (``params_from_dict``).
* The circle covers of ego and objects (:func:`circle_cover`, :func:`object_circle_covers`) and
  the object selection (:func:`select_nearest_objects`).
* :class:`QpSafetyFilter`: the behaviour both have: the input check (every input finite), the
  object selection, the acceleration bounds and steering clamp, and the fallback command.
* The ``qp_status`` codes both report below 0 and the row-norm threshold.

Fallback. Both filters answer an input they cannot use or a QP without an acceptable solution
with maximum braking, ``MotionCommand(accel_min_mps2, held steering)``, ``fallback = 1``
(:meth:`QpSafetyFilter.fallback_command`). The steering they hold differs, on purpose:

* ``hocbf_qp`` holds the *nominal* steering angle (the lateral controller's command of this
  tick). Its unicycle design model has no steering state (its input is the yaw rate) and it
  reads no measured steering angle at all.
* ``hoclf_hocbf_qp`` holds the *measured* steering angle ``EgoState.steer_angle_rad``: its
  single-track model is linearised about that angle (its rows are exact there), and it checks
  that angle as one of its inputs.

Either is clamped to the filter's steering limit, and 0 is held when the angle is not finite.
tests/ecu/test_safety_filter.py pins both.
"""
from __future__ import annotations

import functools
import math
import operator
from dataclasses import dataclass
from itertools import chain
from typing import Any, Callable, ClassVar, Mapping, Self, Sequence

import numpy as np

from ecu.controllers import check_finite_fields, params_from_dict
from ecu.interfaces import EgoState, MotionCommand, TrackedObject

# qp_status codes (debug key) besides the solvers' own (OSQP status_val >= 1)
STATUS_NO_QP = 0.0
STATUS_BAD_INPUT = -1.0  # a non-finite input (or, hoclf_hocbf_qp, model output)
STATUS_UNSATISFIABLE_ROW = -2.0  # a barrier row that no input (within the bounds) satisfies
ROW_NORM_EPS = 1e-9  # rows of smaller norm are left out of the QP

_POSITIVE = ("alpha1_1ps", "alpha2_1ps", "ego_length_m", "ego_width_m", "ego_circles", "max_object_circles",
             "max_objects", "max_range_m", "accel_max_mps2", "weight_accel", "eps_abs", "max_iter",
             "feasibility_tol")
_NON_NEGATIVE = ("min_distance_m", "margin_m", "weight_lat_accel", "eps_rel")


@dataclass(frozen=True)
class SafetyFilterParams:
    """The parameters both QP safety filters have (each filter's params dataclass derives from it)."""

    # safety requirement: footprint distance kept
    min_distance_m: float = 2.0
    margin_m: float = 0.3
    # HOCBF gains of psi_1 = h' + alpha_1 h, psi_2 = psi_1' + alpha_2 psi_1 (linear class K)
    alpha1_1ps: float = 1.5
    alpha2_1ps: float = 1.5
    # geometry: circle covers of the ego and of each object, and the objects considered
    ego_length_m: float = 4.8
    ego_width_m: float = 1.9
    ego_circles: int = 3
    max_object_circles: int = 3
    max_objects: int = 10
    max_range_m: float = 100.0  # objects whose circle-cover distance is beyond this are ignored
    # acceleration limits (the steering limit is each filter's own)
    accel_min_mps2: float = -8.0
    accel_max_mps2: float = 3.0
    # cost: W_a, and the price of lateral acceleration against longitudinal (brake rather than swerve)
    weight_accel: float = 1.0
    weight_lat_accel: float = 10.0
    # OSQP: ADMM tolerances; polishing then returns the exact active-set solution (1e-5 and below
    # let some near-degenerate ticks of the crossing scenario run into max_iter)
    eps_abs: float = 1e-4
    eps_rel: float = 1e-4
    max_iter: int = 1000  # bounds the worst case (about 1 ms); MAX_ITER_REACHED -> fallback
    feasibility_tol: float = 1e-3  # accepted violation of a unit-norm row [m/s^2-like units]

    def __post_init__(self) -> None:
        self._check()

    def _check(self, positive: tuple[str, ...] = (), non_negative: tuple[str, ...] = ()) -> None:
        """Check the shared fields and a subclass's ``positive`` / ``non_negative`` ones (numbers
        finite, normalised to float), then that braking is possible (``accel_min_mps2 < 0``)."""
        check_finite_fields(self, positive=_POSITIVE + positive, non_negative=_NON_NEGATIVE + non_negative)
        if self.accel_min_mps2 >= 0.0:
            raise ValueError(f"{type(self).__name__}.accel_min_mps2 must be < 0")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> Self:
        return params_from_dict(cls, values)


def circle_cover(length_m: float, width_m: float, n: int) -> tuple[np.ndarray, float]:
    """Offsets (n,) along the long axis and radius of n equal circles covering a rectangle.

    ``length_m`` is the side the circles are spread along (it should be the longer one).
    """
    offsets, radius_m = _circle_cover_m(length_m, width_m, n)
    return np.array(offsets), radius_m


def _circle_cover_m(length_m: float, width_m: float, n: int) -> tuple[list[float], float]:
    """:func:`circle_cover` in floats (the same operations elementwise, so the same bits), for the
    per-frame object covers, where numpy's per-call cost is most of the work."""
    seg = length_m / n
    return [-0.5 * length_m + (k + 0.5) * seg for k in range(n)], math.hypot(0.5 * seg, 0.5 * width_m)


def select_nearest_objects(ego: EgoState, objects: Sequence[TrackedObject], ego_length_m: float,
                           ego_width_m: float, max_range_m: float, max_objects: int) -> list[TrackedObject]:
    """Objects predicted to ``ego.t_s`` whose gap to the ego (centre distance less both half
    diagonals) is at most ``max_range_m``, the nearest ``max_objects`` first."""
    half_diag_ego = 0.5 * math.hypot(ego_length_m, ego_width_m)
    ranked = []
    for obj in objects:
        o = obj.predicted(ego.t_s)
        gap = math.hypot(o.x_m - ego.x_m, o.y_m - ego.y_m) - half_diag_ego - 0.5 * math.hypot(o.length_m, o.width_m)
        if gap <= max_range_m:
            ranked.append((gap, o))
    ranked.sort(key=lambda item: item[0])
    return [o for _, o in ranked[:max_objects]]


def object_circle_lists(objects: Sequence[TrackedObject], max_object_circles: int) -> tuple[list, ...]:
    """:func:`object_circle_covers` as plain lists, for callers that go on with floats (the same
    numbers, bit for bit): centres [x_0, y_0, x_1, y_1, ...] (2M,), velocities [vx_0, vy_0, ...]
    (2M,), radii (M,) and object index (M,)."""
    centres, vels, radii, index = [], [], [], []
    for i, o in enumerate(objects):
        long_m, short_m, axis_yaw = o.length_m, o.width_m, o.yaw_rad
        if short_m > long_m:
            long_m, short_m, axis_yaw = short_m, long_m, axis_yaw + 0.5 * math.pi
        n_o = min(max_object_circles, max(1, math.ceil(long_m / max(short_m, 1e-6) - 1e-9)))
        offsets, r_o = _circle_cover_m(long_m, short_m, n_o)
        cx, cy = math.cos(axis_yaw), math.sin(axis_yaw)
        for off in offsets:
            centres += (o.x_m + off * cx, o.y_m + off * cy)
            vels += (o.vx_mps, o.vy_mps)
            radii.append(r_o)
            index.append(i)
    return centres, vels, radii, index


def object_circle_covers(objects: Sequence[TrackedObject], max_object_circles: int) -> tuple[np.ndarray, ...]:
    """Circle covers of ``objects``: centres (M, 2), velocities (M, 2), radii (M,) and object
    index (M,) of all M object circles, each object covered along its longer side by
    n_o = clamp(ceil(long / short), 1, ``max_object_circles``) circles (:func:`circle_cover`)."""
    centres, vels, radii, index = object_circle_lists(objects, max_object_circles)
    return (np.array(centres, dtype=float).reshape(-1, 2), np.array(vels, dtype=float).reshape(-1, 2),
            np.array(radii, dtype=float), np.array(index, dtype=int))


@functools.lru_cache(maxsize=None)
def _fields_getter(names: tuple[str, ...]) -> Callable[[Any], tuple]:
    """A function returning the tuple of the fields ``names`` of its argument (one attrgetter
    call per object instead of a getattr per field: the input check runs every frame)."""
    if len(names) == 1:
        get_one = operator.attrgetter(names[0])
        return lambda obj: (get_one(obj),)
    return operator.attrgetter(*names)


class QpSafetyFilter:
    """Base of the two QP safety filters: the behaviour they share (module docstring).

    A subclass sets ``params`` (a :class:`SafetyFilterParams`) and ``steer_max_rad`` (its steering
    limit [rad]) in ``__init__``, and names in :attr:`EGO_INPUTS` the ``EgoState`` fields it reads.
    """

    EGO_INPUTS: ClassVar[tuple[str, ...]] = ("t_s", "x_m", "y_m", "yaw_rad", "speed_mps", "yaw_rate_radps")
    OBJECT_INPUTS: ClassVar[tuple[str, ...]] = ("t_s", "x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps",
                                                "length_m", "width_m")
    params: SafetyFilterParams
    steer_max_rad: float

    def inputs_finite(self, ego: EgoState, nominal: MotionCommand, objects: Sequence[TrackedObject]) -> bool:
        """True if every ego field the filter reads, the nominal command and every object's numbers
        are finite (else the caller falls back with ``STATUS_BAD_INPUT``)."""
        isfinite = math.isfinite
        object_fields = _fields_getter(self.OBJECT_INPUTS)
        # the objects' fields as one chained stream: one all() instead of one per object
        return (all(map(isfinite, _fields_getter(self.EGO_INPUTS)(ego)))
                and isfinite(nominal.accel_mps2) and isfinite(nominal.steer_rad)
                and all(map(isfinite, chain.from_iterable(map(object_fields, objects)))))

    def select_objects(self, ego: EgoState, objects: Sequence[TrackedObject]) -> list[TrackedObject]:
        """Objects predicted to ``ego.t_s``, within ``max_range_m``, nearest ``max_objects`` first."""
        p = self.params
        return select_nearest_objects(ego, objects, p.ego_length_m, p.ego_width_m, p.max_range_m, p.max_objects)

    def accel_bounds(self) -> tuple[float, float]:
        """Lower and upper bound of the commanded acceleration [m/s^2]."""
        return self.params.accel_min_mps2, self.params.accel_max_mps2

    def clamp_steer(self, steer_rad: float) -> float:
        """``steer_rad`` clamped to +-``steer_max_rad``."""
        return min(max(steer_rad, -self.steer_max_rad), self.steer_max_rad)

    def fallback_command(self, held_steer_rad: float, debug: dict, status: float) -> tuple[MotionCommand, dict]:
        """Maximum braking with ``held_steer_rad`` (clamped; 0 if not finite): the fallback of both
        filters; which steering angle each holds is its own (module docstring). ``debug`` gets
        ``intervened = fallback = 1``, ``qp_status = status`` and the command."""
        steer = self.clamp_steer(held_steer_rad if math.isfinite(held_steer_rad) else 0.0)
        accel = self.params.accel_min_mps2
        debug.update(intervened=1.0, fallback=1.0, qp_status=status, accel_mps2=accel, steer_rad=steer)
        return MotionCommand(accel, steer), debug


__all__ = ["SafetyFilterParams", "QpSafetyFilter", "circle_cover", "select_nearest_objects",
           "object_circle_covers", "object_circle_lists", "STATUS_NO_QP", "STATUS_BAD_INPUT",
           "STATUS_UNSATISFIABLE_ROW", "ROW_NORM_EPS"]
