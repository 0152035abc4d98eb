"""The vehicle model's signal names, units and descriptions: the FMU's interface.

Apart from the model (``plant.vehicle_model``, CasADi) so that what only talks to the FMU (the
plant process, ``plant.fmu_vehicle``) does not build the symbolic model at import (about 0.27 s of
every run's start-up).
"""
from __future__ import annotations

from plant.vehicle_params import VehicleParams

STATE_NAMES: tuple[str, ...] = (
    "x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps",
    "omega_front_radps", "omega_rear_radps", "steer_angle_rad",
)
INPUT_NAMES: tuple[str, ...] = ("steer_cmd_rad", "drive_torque_cmd_Nm", "brake_torque_cmd_Nm")
OUTPUT_NAMES: tuple[str, ...] = (
    "x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps", "ax_mps2", "ay_mps2",
    "steer_angle_rad", "omega_front_radps", "omega_rear_radps", "speed_mps",
)
PARAM_NAMES: tuple[str, ...] = VehicleParams.field_names()
# Initial conditions: FMU parameters, settable before initialisation (not part of p).
INITIAL_CONDITION_NAMES: tuple[str, ...] = ("x0_m", "y0_m", "yaw0_rad", "vx0_mps")

VARIABLE_UNITS: dict[str, str] = {
    "x_m": "m", "y_m": "m", "yaw_rad": "rad", "vx_mps": "m/s", "vy_mps": "m/s",
    "yaw_rate_radps": "rad/s", "ax_mps2": "m/s2", "ay_mps2": "m/s2", "steer_angle_rad": "rad",
    "omega_front_radps": "rad/s", "omega_rear_radps": "rad/s", "speed_mps": "m/s",
    "steer_cmd_rad": "rad", "drive_torque_cmd_Nm": "N.m", "brake_torque_cmd_Nm": "N.m",
    "x0_m": "m", "y0_m": "m", "yaw0_rad": "rad", "vx0_mps": "m/s",
    **VehicleParams.units(),
}
VARIABLE_DESCRIPTIONS: dict[str, str] = {
    "x_m": "x position of the centre of gravity (world frame)",
    "y_m": "y position of the centre of gravity (world frame)",
    "yaw_rad": "yaw angle (world frame, counter-clockwise from x)",
    "vx_mps": "longitudinal velocity of the centre of gravity (body frame)",
    "vy_mps": "lateral velocity of the centre of gravity (body frame, to the left)",
    "yaw_rate_radps": "yaw rate",
    "ax_mps2": "longitudinal acceleration at the centre of gravity (body frame, as an IMU measures it)",
    "ay_mps2": "lateral acceleration at the centre of gravity (body frame, as an IMU measures it)",
    "steer_angle_rad": "road-wheel steering angle (actuator output)",
    "omega_front_radps": "spin speed of the front wheels",
    "omega_rear_radps": "spin speed of the rear wheels",
    "speed_mps": "magnitude of the velocity of the centre of gravity",
    "steer_cmd_rad": "commanded road-wheel steering angle (clamped to +-steer_max_rad)",
    "drive_torque_cmd_Nm": "commanded total drive torque at the wheels (clamped to [0, drive_torque_max_Nm])",
    "brake_torque_cmd_Nm": "commanded total brake torque at the wheels (clamped to [0, brake_torque_max_Nm])",
    "x0_m": "initial x position",
    "y0_m": "initial y position",
    "yaw0_rad": "initial yaw angle",
    "vx0_mps": "initial longitudinal speed (wheels start rolling freely)",
    **VehicleParams.descriptions(),
}
