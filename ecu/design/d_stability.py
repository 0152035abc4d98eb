"""The D-stability region Gamma(V), the design spec and the delay-free PID closed loop of the
path-tracking design (seed eq. 3.2): closed-loop polynomial and poles, normalised gains, the
admissible (Kp, Ki) grid, the boundary of Gamma mapped into the (Kp, Ki) plane and the delay
margin. The design itself and the shipped gain table are in ``ecu.design.pid_parameter_space``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ecu.design.lateral_model import LateralVehicle, steer_to_preview_error_tf


# ---------------------------------------------------------------------------------------------
# D-stability region and closed loop
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DStabilityRegion:
    """Gamma(V) = {Re s <= -sigma(V)} and {damping >= zeta_min}, with
    sigma(V) = sigma_1ps min(1, V / full_decay_speed_mps): below that speed the required decay is
    one of distance (e^-1 per full_decay_speed_mps / sigma_1ps metres travelled), not of time."""

    sigma_1ps: float = 1.0
    zeta_min: float = 0.6
    full_decay_speed_mps: float = 10.0

    def sigma(self, speed_mps: float) -> float:
        return self.sigma_1ps * min(1.0, abs(float(speed_mps)) / self.full_decay_speed_mps)

    def contains(self, poles: np.ndarray, speed_mps: float, axis: int = -1) -> np.ndarray:
        """True where every pole along ``axis`` lies in Gamma(speed) (1e-9 relative tolerance)."""
        p = np.asarray(poles)
        re, im = p.real, np.abs(p.imag)
        tol = 1e-9 * np.maximum(1.0, np.abs(p))
        slope = math.tan(math.acos(self.zeta_min))
        inside = (re <= -self.sigma(speed_mps) + tol) & (im <= -re * slope + tol)
        return np.all(inside, axis=axis)

    def margin(self, poles: np.ndarray) -> tuple[float, float]:
        """(spectral abscissa max Re s, smallest damping) of ``poles``."""
        p = np.asarray(poles)
        zeta = -p.real / np.maximum(np.abs(p), 1e-300)
        return float(np.max(p.real)), float(np.min(zeta))


@dataclass(frozen=True)
class DesignSpec:
    """Everything the gain table depends on."""

    speeds_mps: tuple[float, ...] = (5.0, 7.5, 10.0, 12.5, 15.0, 17.5, 20.0, 22.5, 25.0, 30.0)
    preview_time_s: float = 0.5        # K in l_s = K V
    preview_min_m: float = 2.0
    derivative_filter_s: float = 0.05  # tau_d
    region: DStabilityRegion = field(default_factory=DStabilityRegion)
    kd_candidates: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0)  # normalised kd_n [s]
    gain_min: float = 0.1      # normalised gain grid (kp_n [1], ki_n [1/s]), see gain_scale
    gain_max: float = 300.0
    grid_points: int = 97
    margin: float = 0.1
    vehicle: LateralVehicle = field(default_factory=LateralVehicle)

    def preview_m(self, speed_mps: float) -> float:
        return max(self.preview_time_s * abs(float(speed_mps)), self.preview_min_m)


SPEC = DesignSpec()


def _loop_polys(speed_mps: float, spec: DesignSpec):
    """(P0, P1, P2, PKd) with p(s) = P0 + Kp P1 + Ki P2 + Kd PKd, all of degree 6 (7 coefficients)."""
    num, den = steer_to_preview_error_tf(speed_mps, spec.preview_m(speed_mps), spec.vehicle)
    tau = spec.derivative_filter_s

    def pad(p):
        p = np.atleast_1d(np.asarray(p, dtype=float))
        return np.concatenate((np.zeros(7 - len(p)), p))

    p0 = pad(np.polymul(den, [tau, 1.0, 0.0]))
    p1 = pad(np.polymul(num, [tau, 1.0, 0.0]))
    p2 = pad(np.polymul(num, [tau, 1.0]))
    pkd = pad(np.polymul(num, [1.0, 0.0, 0.0]))
    return p0, p1, p2, pkd


def closed_loop_polynomial(speed_mps: float, kp: float, ki: float, kd: float, spec: DesignSpec = SPEC) -> np.ndarray:
    """Coefficients (highest power first, degree 6) of the delay-free closed loop's p(s)."""
    p0, p1, p2, pkd = _loop_polys(speed_mps, spec)
    return p0 + kp * p1 + ki * p2 + kd * pkd


def closed_loop_poles(speed_mps: float, kp, ki, kd: float, spec: DesignSpec = SPEC) -> np.ndarray:
    """Poles of the delay-free closed loop; ``kp``, ``ki`` may be arrays of one shape (-> (..., 6))."""
    p0, p1, p2, pkd = _loop_polys(speed_mps, spec)
    kp_a, ki_a = np.broadcast_arrays(np.asarray(kp, dtype=float), np.asarray(ki, dtype=float))
    coeffs = p0 + kp_a[..., None] * p1 + ki_a[..., None] * p2 + kd * pkd
    coeffs = coeffs / coeffs[..., :1]
    comp = np.zeros(coeffs.shape[:-1] + (6, 6))
    comp[..., 0, :] = -coeffs[..., 1:]
    comp[..., np.arange(1, 6), np.arange(0, 5)] = 1.0
    return np.linalg.eigvals(comp)


def gain_scale(speed_mps: float, spec: DesignSpec = SPEC) -> float:
    """L / V^2 [s^2/m]: physical gain = normalised gain * L / V^2 (the loop gain of G(s) grows
    as V^2 / L, so the normalised gains of a D-stable design change slowly with speed)."""
    return spec.vehicle.wheelbase_m / float(speed_mps) ** 2


def gain_grid(spec: DesignSpec = SPEC) -> np.ndarray:
    return np.geomspace(spec.gain_min, spec.gain_max, spec.grid_points)


def admissible_mask(speed_mps: float, kd: float, spec: DesignSpec = SPEC,
                    kp_grid: np.ndarray | None = None, ki_grid: np.ndarray | None = None) -> np.ndarray:
    """Boolean (len(ki_grid), len(kp_grid)): the delay-free closed loop at ``speed_mps`` is D-stable."""
    kps = gain_grid(spec) if kp_grid is None else np.asarray(kp_grid, dtype=float)
    kis = gain_grid(spec) if ki_grid is None else np.asarray(ki_grid, dtype=float)
    kp_m, ki_m = np.meshgrid(kps, kis)
    return spec.region.contains(closed_loop_poles(speed_mps, kp_m, ki_m, kd, spec), speed_mps)


def boundary_curves(speed_mps: float, kd: float, spec: DesignSpec = SPEC, n: int = 400) -> dict[str, np.ndarray]:
    """The boundary of Gamma mapped into the (Kp, Ki) plane (parameter-space approach).

    Returns arrays of shape (n, 3) with columns (Kp, Ki, parameter): ``vertical`` for
    s = -sigma + j w, w in (0, w_c] (w_c where the line meets the sector), ``sector`` for
    s = rho (-zeta + j sqrt(1 - zeta^2)), rho in [sigma / zeta, 60 sigma / zeta], and
    ``real_root`` (n, 3) for the line P0(-sigma) + Kp P1(-sigma) + Ki P2(-sigma) = 0 (third
    column Kp again). At each complex point, p(s) = 0 is two real equations, linear in (Kp, Ki).
    """
    p0, p1, p2, pkd = _loop_polys(speed_mps, spec)
    base = p0 + kd * pkd
    sigma, zeta = spec.region.sigma(speed_mps), spec.region.zeta_min
    wc = sigma * math.tan(math.acos(zeta))

    def solve(s: np.ndarray) -> np.ndarray:
        a0, a1, a2 = np.polyval(base, s), np.polyval(p1, s), np.polyval(p2, s)
        det = a1.real * a2.imag - a2.real * a1.imag
        kp = (-a0.real * a2.imag + a2.real * a0.imag) / det
        ki = (-a1.real * a0.imag + a0.real * a1.imag) / det
        return np.column_stack((kp, ki))

    w = np.linspace(wc / n, wc, n)
    vertical = np.column_stack((solve(-sigma + 1j * w), w))
    rho = np.geomspace(sigma / zeta, 60.0 * sigma / zeta, n)
    sector = np.column_stack((solve(rho * complex(-zeta, math.sqrt(1.0 - zeta * zeta))), rho))
    b0, b1, b2 = np.polyval(base, -sigma), np.polyval(p1, -sigma), np.polyval(p2, -sigma)
    kp_line = np.geomspace(spec.gain_min, spec.gain_max, n)
    real_root = np.column_stack((kp_line, -(b0 + kp_line * b1) / b2, kp_line))
    return {"vertical": vertical, "sector": sector, "real_root": real_root}


def delay_margin_s(speed_mps: float, kp: float, ki: float, kd: float, spec: DesignSpec = SPEC) -> float:
    """Largest input delay the delay-free PID loop L = C G tolerates: min over the gain crossovers
    w_c of (phase margin at w_c) / w_c (frequency grid 1e-2..1e3 rad/s, refined by bisection)."""
    num, den = steer_to_preview_error_tf(speed_mps, spec.preview_m(speed_mps), spec.vehicle)
    tau = spec.derivative_filter_s

    def loop(w):
        s = 1j * np.asarray(w)
        return (kp + ki / s + kd * s / (tau * s + 1.0)) * np.polyval(num, s) / np.polyval(den, s)

    w = np.geomspace(1e-2, 1e3, 20000)
    mag = np.abs(loop(w)) - 1.0
    best = math.inf
    for i in np.nonzero(np.sign(mag[:-1]) != np.sign(mag[1:]))[0]:
        lo, hi = w[i], w[i + 1]
        for _ in range(60):
            mid = math.sqrt(lo * hi)
            if np.sign(abs(loop(mid)) - 1.0) == np.sign(mag[i]):
                lo = mid
            else:
                hi = mid
        wc = math.sqrt(lo * hi)
        pm = (math.pi + float(np.angle(loop(wc)))) % (2.0 * math.pi)
        best = min(best, pm / wc)
    return best


__all__ = ["DStabilityRegion", "DesignSpec", "SPEC", "closed_loop_polynomial", "closed_loop_poles", "gain_scale",
           "gain_grid", "admissible_mask", "boundary_curves", "delay_margin_s"]
