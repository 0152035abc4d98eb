r"""A desired braking profile for a stop at a point: the seed report's crosswalk stop (sec. 5.3.1, fig. 5.12).

The report's emergency-brake agent "maintains the set speed of 15 m/s and gradually decelerates to
follow the desired braking profile which is decreasing its speed smoothly from 15 m/s to 0 m/s",
coming to a stop before the crosswalk; it does not give the profile's form. The rig's choice,
``"constant_decel"``: the speed for a constant, comfortable deceleration ``a`` to the stop point,
as a function of the distance ``d`` the ego's front still has to go to it,

    v_des(d) = min(v_0, sqrt(2 a max(d, 0)))          a_des(d) = -a where 0 < sqrt(2 a d) < v_0, else 0

so the ego keeps ``v_0`` (its speed when the stop was decided, normally the set speed) until
``d = v_0^2 / (2 a)``, then its speed falls linearly in time, from ``v_0`` to 0 in ``v_0 / a``
seconds, and it stands with its front at the stop point. Why this form:

* it is the report's sentence read literally: the set speed, then a smooth descent to 0 (a straight
  line in time, as the desired speed of a speed-tracking plot);
* among all profiles that stop from ``v_0`` within a distance ``D``, constant deceleration has the
  lowest peak deceleration (``v_0^2 / (2 D)``; any other shape must exceed that mean somewhere), so
  the one parameter ``a`` is both the comfort setting and the bound on the profile's deceleration;
* it arrives in finite time. A profile whose deceleration fades to zero at the stop point (a cosine
  in ``v^2``, say) has ``v`` proportional to ``d`` near the end and only creeps up to the point;
* its one corner, the jump of the desired deceleration from 0 to ``-a`` at the knee, is rounded by
  the speed loop's jerk limit (``speed_pi``: 5 m/s^3, 0.4 s for 2 m/s^2), so the command is smooth.

A profile is anchored when the stop is decided (:meth:`StopProfile.start`): ``v_0`` is the ego's
speed then, so the desired speed starts where the ego is and never asks it to speed up, and ``a``
is ``max(decel_mps2, v_0^2 / (2 d_0))`` for the distance ``d_0`` left then: a stop decided late
(closer than the comfortable braking distance) brakes harder, exactly as much as it must, rather
than overshoot; ``StopProfile.start`` returns None when the front is already at or past the stop
point (the caller then falls back to a plain target of 0). The stop point is ``margin_m`` before
the near edge of the crosswalk (road frame of a straight route, as ``ecu.observation`` has it).

How it is followed. ``Decision.speed_reference`` (``ecu.interfaces``) gives the longitudinal slot
``(v_des, a_des)`` every 10 ms frame from the ego's present position; with a reference
acceleration the speed PI tracks the reference (``ecu/controllers/speed_control.py``: full-error
proportional path and ``a_des`` fed forward), since its I-P form alone lags a ramp by ``a k_p /
k_i`` (3.3 s times ``a``: 6.7 m/s at 2 m/s^2). The safety layer below still filters every command.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

STOP_PROFILES = ("none", "constant_decel")   # "none": a stop is a step of the target speed to 0


def constant_decel_speed_mps(distance_m: float, start_speed_mps: float, decel_mps2: float) -> float:
    """``v_des(d) = min(v_0, sqrt(2 a max(d, 0)))``: the desired speed ``distance_m`` before the stop point."""
    return min(start_speed_mps, math.sqrt(2.0 * decel_mps2 * max(distance_m, 0.0)))


def constant_decel_accel_mps2(distance_m: float, start_speed_mps: float, decel_mps2: float) -> float:
    """The profile's deceleration at ``distance_m``: ``-decel_mps2`` on its descending part, else 0."""
    v = math.sqrt(2.0 * decel_mps2 * max(distance_m, 0.0))
    return -decel_mps2 if 0.0 < v < start_speed_mps else 0.0


@dataclass(frozen=True)
class StopProfile:
    """One stop's constant-deceleration profile (module docstring), in the road frame of a straight
    route: origin ``origin_m``, unit direction ``(cos, sin)``; ``stop_s_m`` is the stop point's
    coordinate along the road and ``front_offset_m`` the ego's front ahead of its reference point."""

    origin_m: tuple[float, float]
    cos: float
    sin: float
    stop_s_m: float
    front_offset_m: float
    start_speed_mps: float
    decel_mps2: float

    @classmethod
    def start(cls, origin_m: tuple[float, float], cos: float, sin: float, stop_s_m: float, front_offset_m: float,
              x_m: float, y_m: float, speed_mps: float, decel_mps2: float) -> "StopProfile | None":
        """The profile of a stop decided now, with the ego at ``(x_m, y_m)`` going ``speed_mps``;
        None if its front is already at or past the stop point."""
        p = cls(origin_m, cos, sin, stop_s_m, front_offset_m, max(speed_mps, 0.0), decel_mps2)
        d0 = p.distance_m(x_m, y_m)
        if not d0 > 0.0:
            return None
        need = p.start_speed_mps ** 2 / (2.0 * d0)
        return p if need <= decel_mps2 else cls(origin_m, cos, sin, stop_s_m, front_offset_m, p.start_speed_mps, need)

    def distance_m(self, x_m: float, y_m: float) -> float:
        """How far the front of an ego at ``(x_m, y_m)`` still has to go to the stop point (< 0: past it)."""
        ox, oy = self.origin_m
        return self.stop_s_m - (self.cos * (x_m - ox) + self.sin * (y_m - oy) + self.front_offset_m)

    def reference(self, x_m: float, y_m: float) -> tuple[float, float]:
        """``(v_des, a_des)`` for an ego at ``(x_m, y_m)``."""
        d = self.distance_m(x_m, y_m)
        return (constant_decel_speed_mps(d, self.start_speed_mps, self.decel_mps2),
                constant_decel_accel_mps2(d, self.start_speed_mps, self.decel_mps2))


__all__ = ["STOP_PROFILES", "StopProfile", "constant_decel_speed_mps", "constant_decel_accel_mps2"]
