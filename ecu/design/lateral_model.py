"""The vehicle and the linear path-tracking model of the PID design (seed eq. 3.1).

States [beta, r, dpsi, y_s], input delta_f, disturbance rho_ref; the equations, units and the
transfer function G(s) = y_s / delta_f are described in ``ecu.design.pid_parameter_space``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


# ---------------------------------------------------------------------------------------------
# vehicle and model (eq. 3.1)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LateralVehicle:
    """Seed table 3.2 (stiffnesses per axle) and the steering limit of table 4.3."""

    mass_kg: float = 3000.0
    yaw_inertia_kgm2: float = 5113.0
    cornering_stiffness_front_Npr: float = 3.0e5
    cornering_stiffness_rear_Npr: float = 3.0e5
    lf_m: float = 2.0
    lr_m: float = 2.0
    steer_max_rad: float = 0.7

    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    @property
    def understeer_gradient_rads2pm(self) -> float:
        """K_us in delta = L rho + K_us V^2 rho (rad per m/s^2); 0 for the seed's neutral-steer data."""
        return self.mass_kg / self.wheelbase_m * (self.lr_m / self.cornering_stiffness_front_Npr
                                                  - self.lf_m / self.cornering_stiffness_rear_Npr)


VEHICLE = LateralVehicle()


def path_tracking_model(speed_mps: float, preview_m: float, vehicle: LateralVehicle = VEHICLE):
    """(A (4, 4), B (4,), E (4,)) of eq. 3.1 with states [beta, r, dpsi, y_s], input delta_f and
    disturbance rho_ref; the output y_s is the last state. ``speed_mps`` must be > 0."""
    v = float(speed_mps)
    if not v > 0.0:
        raise ValueError(f"the path-tracking model needs a speed > 0, got {speed_mps}")
    m, iz = vehicle.mass_kg, vehicle.yaw_inertia_kgm2
    cf, cr = vehicle.cornering_stiffness_front_Npr, vehicle.cornering_stiffness_rear_Npr
    lf, lr, ls = vehicle.lf_m, vehicle.lr_m, float(preview_m)
    a = np.array([
        [-(cf + cr) / (m * v), -1.0 + (cr * lr - cf * lf) / (m * v * v), 0.0, 0.0],
        [(cr * lr - cf * lf) / iz, -(cf * lf * lf + cr * lr * lr) / (iz * v), 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [v, ls, v, 0.0],
    ])
    b = np.array([cf / (m * v), cf * lf / iz, 0.0, 0.0])
    e = np.array([0.0, 0.0, -v, -ls * v])
    return a, b, e


def _chassis(speed_mps: float, vehicle: LateralVehicle):
    a, b, _ = path_tracking_model(speed_mps, 0.0, vehicle)
    return a[:2, :2], b[:2]


def steer_to_yaw_rate_tf(speed_mps: float, vehicle: LateralVehicle = VEHICLE):
    """(num, den) of G_r(s) = r / delta_f (numpy polynomial coefficients, highest power first):
    relative degree 1, zero at -(a21 b1 - a11 b2) / b2 < 0."""
    a, b = _chassis(speed_mps, vehicle)
    den = np.array([1.0, -(a[0, 0] + a[1, 1]), a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]])
    num = np.array([b[1], a[1, 0] * b[0] - a[0, 0] * b[1]])
    return num, den


def sideslip_per_curvature_m(speed_mps: float, vehicle: LateralVehicle = VEHICLE) -> float:
    """beta_ss / rho [m]: the CG side slip on a steady circle of curvature rho at ``speed_mps``
    (lr - m lf V^2 / (Cr L) for the single-track model), from eq. 3.1's chassis rows."""
    a, b = _chassis(speed_mps, vehicle)
    n_beta0 = a[0, 1] * b[1] - a[1, 1] * b[0]   # beta / delta at DC times D(0)
    n_r0 = a[1, 0] * b[0] - a[0, 0] * b[1]      # r / delta at DC times D(0)
    return float(n_beta0 / n_r0) * float(speed_mps)


def steer_to_preview_error_tf(speed_mps: float, preview_m: float, vehicle: LateralVehicle = VEHICLE):
    """(num, den) of G(s) = y_s / delta_f = N(s) / (s^2 D(s)): num of degree 2, den of degree 4."""
    a, b = _chassis(speed_mps, vehicle)
    v, ls = float(speed_mps), float(preview_m)
    d = np.array([1.0, -(a[0, 0] + a[1, 1]), a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]])
    # beta / delta and r / delta over D(s)
    n_beta = np.array([b[0], a[0, 1] * b[1] - a[1, 1] * b[0]])
    n_r = np.array([b[1], a[1, 0] * b[0] - a[0, 0] * b[1]])
    # s^2 y_s = V s beta + (l_s s + V) r
    num = np.polyadd(np.polymul([v, 0.0], n_beta), np.polymul([ls, v], n_r))
    den = np.polymul(d, [1.0, 0.0, 0.0])
    return num, den


__all__ = ["LateralVehicle", "VEHICLE", "path_tracking_model", "steer_to_yaw_rate_tf", "sideslip_per_curvature_m",
           "steer_to_preview_error_tf"]
