"""Mapping of the ECU's motion command onto actuator commands (pure code, no I/O).

Longitudinal: the commanded acceleration ``a`` [m/s^2] becomes a total wheel torque through the
longitudinal force balance of the vehicle on a level road::

    F_aero = 1/2 * rho * CdA * v * |v|                      [N]
    F_roll = c_rr * m * g                                   [N]   (opposes motion)
    T_wheel = (m * a + F_aero + F_roll) * r_wheel           [N m]

``T_wheel > 0`` is sent as drive torque (clamped to ``[0, drive_torque_max_Nm]``) and
``T_wheel < 0`` as brake torque (clamped to ``[0, brake_torque_max_Nm]``); the two are never
non-zero together. At standstill (``|v| <= standstill_speed_mps``) a command ``a <= 0`` holds the
car with at least ``hold_brake_torque_Nm`` of brake, and no resistances are counted (they vanish
at rest, the brake carries the load), so the car neither creeps nor rolls away.

Lateral: the kinematic single-track relation between the front steering angle ``delta`` and the
yaw rate ``w`` of the unicycle model (seed eq. 4.1-4.3) at speed ``v`` with wheelbase ``L``::

    w = v * tan(delta) / L                                  [rad/s]
    delta = atan(w * L / v_reg)                             [rad]

where ``v_reg`` is ``v`` held away from zero (``|v_reg| >= min_speed_mps``, sign kept, zero counts
as forward), so that the inverse is defined at standstill; for ``|v| >= min_speed_mps`` the two
functions are exact inverses of each other.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from ecu.controllers import check_finite_fields, params_from_dict


@dataclass(frozen=True)
class ActuationParams:
    """Vehicle data for :func:`accel_to_torques` (defaults: the rig's 3 t test vehicle)."""

    mass_kg: float = 3000.0
    wheel_radius_m: float = 0.35
    air_density_kgpm3: float = 1.2
    drag_area_m2: float = 0.8  # c_d * A
    rolling_resistance_coeff: float = 0.015
    gravity_mps2: float = 9.81
    drive_torque_max_Nm: float = 4000.0  # total at the wheels
    brake_torque_max_Nm: float = 12000.0  # total at the wheels
    # Holds the 3 t car on about a 17 % grade; below the brake maximum so a hold is never a stop.
    hold_brake_torque_Nm: float = 3000.0
    standstill_speed_mps: float = 0.1

    def __post_init__(self) -> None:
        check_finite_fields(self, positive=("mass_kg", "wheel_radius_m", "gravity_mps2", "drive_torque_max_Nm",
                                            "brake_torque_max_Nm"),
                            non_negative=("air_density_kgpm3", "drag_area_m2", "rolling_resistance_coeff",
                                          "hold_brake_torque_Nm", "standstill_speed_mps"))
        if self.hold_brake_torque_Nm > self.brake_torque_max_Nm:
            raise ValueError("ActuationParams.hold_brake_torque_Nm must not exceed brake_torque_max_Nm")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> "ActuationParams":
        return params_from_dict(cls, values)


_DEFAULT_PARAMS = ActuationParams()   # built and checked once, not at every call (the ECU calls every frame)


def resistance_force_N(speed_mps: float, params: ActuationParams) -> float:
    """Aerodynamic drag plus rolling resistance [N], positive against forward motion."""
    p = params
    f_aero = 0.5 * p.air_density_kgpm3 * p.drag_area_m2 * speed_mps * abs(speed_mps)
    f_roll = math.copysign(p.rolling_resistance_coeff * p.mass_kg * p.gravity_mps2, speed_mps)
    return f_aero + f_roll


def accel_to_torques(accel_mps2: float, speed_mps: float,
                     params: ActuationParams | None = None) -> tuple[float, float]:
    """Total (drive_torque_Nm, brake_torque_Nm) at the wheels for ``accel_mps2`` at ``speed_mps``.

    Both are >= 0 and at most one is > 0. A non-finite ``accel_mps2`` or ``speed_mps`` maps to the
    maximum brake torque (the safe value).
    """
    p = params if params is not None else _DEFAULT_PARAMS
    if not (math.isfinite(accel_mps2) and math.isfinite(speed_mps)):
        return 0.0, p.brake_torque_max_Nm
    at_rest = abs(speed_mps) <= p.standstill_speed_mps
    if at_rest and accel_mps2 <= 0.0:
        brake = max(p.hold_brake_torque_Nm, -p.mass_kg * accel_mps2 * p.wheel_radius_m)
        return 0.0, min(brake, p.brake_torque_max_Nm)
    # Pulling away from rest the rolling resistance already acts in the direction of travel.
    resist_speed = p.standstill_speed_mps if at_rest else speed_mps
    force = p.mass_kg * accel_mps2 + resistance_force_N(resist_speed, p)
    torque = force * p.wheel_radius_m
    if torque >= 0.0:
        return min(torque, p.drive_torque_max_Nm), 0.0
    return 0.0, min(-torque, p.brake_torque_max_Nm)


def yaw_rate_from_steer(steer_rad: float, speed_mps: float, wheelbase_m: float) -> float:
    """Kinematic yaw rate ``w = v tan(delta) / L`` [rad/s]."""
    if wheelbase_m <= 0.0:
        raise ValueError(f"wheelbase_m must be > 0, got {wheelbase_m}")
    return speed_mps * math.tan(steer_rad) / wheelbase_m


def steer_from_yaw_rate(yaw_rate_radps: float, speed_mps: float, wheelbase_m: float,
                        min_speed_mps: float = 0.5) -> float:
    """Front steering angle [rad] that gives ``yaw_rate_radps`` at ``speed_mps`` (kinematic).

    Below ``min_speed_mps`` the speed is held at ``+-min_speed_mps`` (zero counts as forward), so
    the result is finite at standstill and continuous in the speed.
    """
    if wheelbase_m <= 0.0:
        raise ValueError(f"wheelbase_m must be > 0, got {wheelbase_m}")
    if min_speed_mps <= 0.0:
        raise ValueError(f"min_speed_mps must be > 0, got {min_speed_mps}")
    if abs(speed_mps) >= min_speed_mps:
        v_reg = speed_mps
    else:
        v_reg = min_speed_mps if speed_mps >= 0.0 else -min_speed_mps
    return math.atan(yaw_rate_radps * wheelbase_m / v_reg)
