"""Speed control: PI with setpoint weighting, anti-windup and limits (longitudinal slot, "speed_pi").

Control law (v: ego speed, v_ref: target speed, e = v_ref - v, all in m/s; dt: loop step)::

    u     = k_p (b v_ref - v) + I                               unsaturated command [m/s^2]
    u_sat = clamp(u, a_min, a_max)                              acceleration limits
    a     = clamp(u_sat, a_prev - j_max dt, a_prev + j_max dt)  jerk limit
    I    <- I + dt (k_i e + k_aw (a - u))                       back-calculation anti-windup

Feed-forward is zero: the reference enters the proportional path only with the setpoint weight b
(default 0, the "I-P" form). For the plant v' = a this gives the closed loop
``v / v_ref = (b k_p s + k_i) / (s^2 + k_p s + k_i)``; with b = 0 the reference path has no zero,
so with ``k_p = 2 w_n``, ``k_i = w_n^2`` (critically damped) a target step is followed without
overshoot and with a smooth acceleration that starts from zero (peak ``w_n dv / e`` for a step dv,
jerk at most ``w_n^2 dv``), while disturbances (drag, grade, torque errors) are still rejected
with the full PI. The back-calculation term keeps ``u`` within about ``k_i |e| / k_aw`` of the
applied command while the output is limited (by the clamp or the jerk limit), so the integrator
does not wind up.

Standstill: when both the target and the speed are at most ``standstill_speed_mps`` the command is
``standstill_accel_mps2`` (< 0, so the actuation holds the brake) and the integrator is cleared,
so the car does not creep from a residual integral and pulls away from zero.

The first call after construction or ``reset()`` sets the integrator so that the command starts
at zero (bumpless: with b = 0 an empty integrator would command ``-k_p v``).

Tracking a profile. With ``target_accel_mps2`` (a_ref, the reference's own acceleration, as a
desired braking profile gives it: ``ecu.braking_profile``) the law is the tracking form

    u     = k_p (v_ref - v) + I + a_ref                         (b = 1, a_ref fed forward)

which follows a reference with ``v_ref' = a_ref`` without lag on the plant v' = a (the error obeys
e'' + k_p e' + k_i e = 0), where the I-P form trails a ramp by ``a k_p / k_i`` (3.3 s times the
deceleration at the default gains). Switching between the two forms is bumpless: the integrator is
shifted by ``k_p (1 - b) v_ref`` (at the entering frame's reference, and at the last tracked
reference when leaving), so the command is continuous and a reference step at the switch enters as
the I-P form lets it (not at all with b = 0). ``target_accel_mps2=None`` (the default) is the law
above, unchanged. Debug key ``reference_accel_mps2`` (only while tracking).

Output: ``accel_mps2``. Debug keys: ``speed_error_mps``, ``p_term_mps2``, ``i_term_mps2``,
``accel_unsat_mps2``, ``limited`` (1.0 when the clamp or the jerk limit changed the command),
``standstill_hold``, ``valid`` (0.0 when an input was not finite; the output is then ``a_min``
and the state is kept).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from ecu.controllers import check_finite_fields, params_from_dict
from ecu.interfaces import EgoState


@dataclass(frozen=True)
class SpeedPIParams:
    # w_n = 0.6 rad/s, critically damped: a 10 m/s step peaks at 2.2 m/s^2 and settles in ~8 s.
    kp_1ps: float = 1.2
    ki_1ps2: float = 0.36
    setpoint_weight: float = 0.0  # b
    kaw_1ps: float = 2.0  # back-calculation gain
    accel_min_mps2: float = -8.0
    accel_max_mps2: float = 3.0
    jerk_max_mps3: float = 5.0
    standstill_speed_mps: float = 0.1
    standstill_accel_mps2: float = -0.5

    def __post_init__(self) -> None:
        check_finite_fields(self, positive=("jerk_max_mps3", "accel_max_mps2"),
                            non_negative=("kp_1ps", "ki_1ps2", "kaw_1ps", "setpoint_weight",
                                          "standstill_speed_mps"))
        if self.accel_min_mps2 >= 0.0:
            raise ValueError("SpeedPIParams.accel_min_mps2 must be < 0")
        if not self.accel_min_mps2 <= self.standstill_accel_mps2 < 0.0:
            raise ValueError("SpeedPIParams.standstill_accel_mps2 must be in [accel_min_mps2, 0)")
        if self.setpoint_weight > 1.0:
            raise ValueError("SpeedPIParams.setpoint_weight must be in [0, 1]")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> "SpeedPIParams":
        return params_from_dict(cls, values)


class SpeedPIController:
    """PI speed controller (see the module docstring for the equations)."""

    def __init__(self, params: SpeedPIParams | Mapping[str, Any] | None = None) -> None:
        self.params = SpeedPIParams.from_dict(params)
        self._integral = 0.0
        self._prev_accel: float | None = None
        self._tracking = False       # the last call had a reference acceleration
        self._tracked_ref_mps = 0.0  # ... and this reference speed

    def reset(self) -> None:
        self._integral = 0.0
        self._prev_accel = None
        self._tracking = False
        self._tracked_ref_mps = 0.0

    @property
    def integral_mps2(self) -> float:
        return self._integral

    def update(self, ego: EgoState, target_speed_mps: float, dt_s: float,
               target_accel_mps2: float | None = None) -> tuple[float, dict]:
        p = self.params
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be finite and > 0, got {dt_s}")
        v = ego.speed_mps
        tracking = target_accel_mps2 is not None
        if not (math.isfinite(v) and math.isfinite(target_speed_mps)
                and (not tracking or math.isfinite(target_accel_mps2))):
            return p.accel_min_mps2, {"speed_error_mps": 0.0, "p_term_mps2": 0.0, "i_term_mps2": self._integral,
                                      "accel_unsat_mps2": p.accel_min_mps2, "limited": 1.0,
                                      "standstill_hold": 0.0, "valid": 0.0}
        if tracking != self._tracking and self._prev_accel is not None:
            # bumpless switch between the I-P and the tracking form (module docstring)
            ref = target_speed_mps if tracking else self._tracked_ref_mps
            self._integral += (-1.0 if tracking else 1.0) * p.kp_1ps * (1.0 - p.setpoint_weight) * ref
        self._tracking = tracking
        if tracking:
            self._tracked_ref_mps = target_speed_mps
        error = target_speed_mps - v
        hold = target_speed_mps <= p.standstill_speed_mps and abs(v) <= p.standstill_speed_mps
        if hold:
            self._integral = 0.0
            p_term = 0.0
            u = p.standstill_accel_mps2
        else:
            p_term = p.kp_1ps * ((1.0 if tracking else p.setpoint_weight) * target_speed_mps - v)
            if self._prev_accel is None:
                # Bumpless start: begin from a = 0 (hold the present speed), not from -k_p v.
                self._integral = -p_term
            u = p_term + self._integral + (target_accel_mps2 if tracking else 0.0)
        accel = min(max(u, p.accel_min_mps2), p.accel_max_mps2)
        if self._prev_accel is not None:
            step = p.jerk_max_mps3 * dt_s
            accel = min(max(accel, self._prev_accel - step), self._prev_accel + step)
        if not hold:
            self._integral += dt_s * (p.ki_1ps2 * error + p.kaw_1ps * (accel - u))
        self._prev_accel = accel
        dbg = {"speed_error_mps": error, "p_term_mps2": p_term, "i_term_mps2": self._integral,
               "accel_unsat_mps2": u, "limited": 1.0 if accel != u else 0.0,
               "standstill_hold": 1.0 if hold else 0.0, "valid": 1.0}
        if tracking:
            dbg["reference_accel_mps2"] = float(target_accel_mps2)
        return accel, dbg
