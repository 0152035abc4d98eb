r"""Elliptical barriers of the CLF-CBF-QP path follower (``ecu.controllers.clf_cbf_unicycle``,
seed eq. 4.22-4.25): the obstacle ellipse, the ellipse-to-ellipse distance function f(phi) and
the barrier h = min over phi of f(phi) - 1 with its gradient (envelope theorem). The derivation
is in the docstring of ``ecu.controllers.clf_cbf_unicycle``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

_GOLDEN = 0.5 * (math.sqrt(5.0) - 1.0)


@dataclass(frozen=True)
class EllipseObstacle:
    """An obstacle ellipse in the map frame, valid at ``t_s``: centre, yaw of the major axis,
    velocity and yaw rate (constant between updates), semi-axes (before ``margin_m``)."""

    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    yaw_rate_radps: float
    semi_major_m: float
    semi_minor_m: float

    def predicted(self, t_s: float) -> "EllipseObstacle":
        """Moved on at constant velocity and yaw rate to ``t_s``."""
        dt = t_s - self.t_s
        return EllipseObstacle(t_s, self.x_m + self.vx_mps * dt, self.y_m + self.vy_mps * dt,
                               self.yaw_rad + self.yaw_rate_radps * dt, self.vx_mps, self.vy_mps,
                               self.yaw_rate_radps, self.semi_major_m, self.semi_minor_m)


def ellipse_around_rectangle(length_m: float, width_m: float) -> tuple[float, float]:
    """Semi-axes of the least-area ellipse containing a length x width rectangle (L/sqrt2, W/sqrt2)."""
    return length_m / math.sqrt(2.0), width_m / math.sqrt(2.0)


# --------------------------------------------------------------------------------- barrier

@dataclass(frozen=True)
class EllipseBarrier:
    """h_j and its gradient (envelope theorem) for one obstacle: ``h`` [-], ``dh_dp`` (2,) [1/m],
    ``dh_dtheta`` [1/rad], ``dh_dt`` [1/s], minimising boundary angle ``phi_rad``."""

    h: float
    dh_dp: np.ndarray
    dh_dtheta: float
    dh_dt: float
    phi_rad: float


def _rot(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


_J = np.array([[0.0, -1.0], [1.0, 0.0]])


def obstacle_shape_matrix(obstacle: EllipseObstacle, margin_m: float = 0.0) -> np.ndarray:
    """M (2, 2) with (x - c)' M (x - c) = 1 on the obstacle ellipse inflated by ``margin_m``."""
    R = _rot(obstacle.yaw_rad)
    inv = np.diag([(obstacle.semi_major_m + margin_m) ** -2, (obstacle.semi_minor_m + margin_m) ** -2])
    return R @ inv @ R.T


def distance_function(phi: np.ndarray | float, pose: Sequence[float], ego_axes: tuple[float, float],
                      centre: np.ndarray, M: np.ndarray) -> np.ndarray:
    """f(phi) = (P(phi) - c)' M (P(phi) - c) for boundary angles ``phi`` (any shape) of the ego
    ellipse at ``pose`` = (x, y, theta) with semi-axes ``ego_axes``."""
    phi = np.asarray(phi, dtype=float)
    x, y, th = pose
    a, b = ego_axes
    lx, ly = a * np.cos(phi), b * np.sin(phi)
    c, s = math.cos(th), math.sin(th)
    dx = x + c * lx - s * ly - centre[0]
    dy = y + s * lx + c * ly - centre[1]
    return M[0, 0] * dx * dx + 2.0 * M[0, 1] * dx * dy + M[1, 1] * dy * dy


class _DistanceTerms:
    """f, df/dphi, d2f/dphi2 of one (ego pose, obstacle) pair at scalar phi (plain floats: the
    refinement runs a few dozen scalar evaluations, where numpy's call overhead would dominate)."""

    def __init__(self, pose: Sequence[float], ego_axes: tuple[float, float], centre: np.ndarray,
                 M: np.ndarray) -> None:
        self.wx, self.wy = pose[0] - centre[0], pose[1] - centre[1]
        self.c, self.s = math.cos(pose[2]), math.sin(pose[2])
        self.a, self.b = ego_axes
        self.m00, self.m01, self.m11 = float(M[0, 0]), float(M[0, 1]), float(M[1, 1])

    def __call__(self, phi: float) -> tuple[float, float, float]:
        cp, sp_ = math.cos(phi), math.sin(phi)
        c, s = self.c, self.s
        lx, ly = self.a * cp, self.b * sp_  # local boundary point
        tx, ty = -self.a * sp_, self.b * cp  # its phi-derivative
        rx, ry = c * lx - s * ly, s * lx + c * ly  # P - p
        dx, dy = self.wx + rx, self.wy + ry  # d = P - c_j
        d1x, d1y = c * tx - s * ty, s * tx + c * ty  # dP/dphi
        mdx = self.m00 * dx + self.m01 * dy
        mdy = self.m01 * dx + self.m11 * dy
        f = dx * mdx + dy * mdy
        f1 = 2.0 * (d1x * mdx + d1y * mdy)
        md1x = self.m00 * d1x + self.m01 * d1y
        md1y = self.m01 * d1x + self.m11 * d1y
        f2 = 2.0 * (d1x * md1x + d1y * md1y - (rx * mdx + ry * mdy))  # d2P/dphi2 = -(P - p)
        return f, f1, f2


def _refine(terms: _DistanceTerms, lo: float, hi: float, phi0: float, iters: int, tol: float) -> float:
    """Local minimiser of f in [lo, hi]: safeguarded Newton on f' = 0 when f'(lo) < 0 < f'(hi),
    otherwise golden-section search on f."""
    g_lo, g_hi = terms(lo)[1], terms(hi)[1]
    if g_lo < 0.0 < g_hi:
        x = phi0
        for _ in range(iters):
            _, g, gg = terms(x)
            if g < 0.0:
                lo = x
            else:
                hi = x
            x_new = x - g / gg if gg > 0.0 else 0.5 * (lo + hi)
            if not lo < x_new < hi:
                x_new = 0.5 * (lo + hi)  # Newton left the bracket: bisect
            if abs(x_new - x) <= tol:
                return x_new
            x = x_new
        return x
    # no sign change of f' across the bracket (a flat or degenerate minimum): golden section
    x1, x2 = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
    f1, f2 = terms(x1)[0], terms(x2)[0]
    while hi - lo > tol:
        if f1 <= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - _GOLDEN * (hi - lo)
            f1 = terms(x1)[0]
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + _GOLDEN * (hi - lo)
            f2 = terms(x2)[0]
    return 0.5 * (lo + hi)


def ellipse_barrier(pose: Sequence[float], ego_axes: tuple[float, float], obstacle: EllipseObstacle,
                    margin_m: float = 0.0, n_samples: int = 64, newton_iters: int = 30,
                    angle_tol_rad: float = 1e-11) -> EllipseBarrier:
    """h = min_phi f(phi) - 1 for the ego ellipse at ``pose`` = (x, y, theta) [m, m, rad] and
    ``obstacle`` (inflated by ``margin_m``), with its gradient (module docstring, eq. 4.22-4.25)."""
    centre = np.array([obstacle.x_m, obstacle.y_m])
    M = obstacle_shape_matrix(obstacle, margin_m)
    step = 2.0 * math.pi / n_samples
    phis = np.arange(n_samples) * step
    f = distance_function(phis, pose, ego_axes, centre, M)
    local = np.flatnonzero((f <= np.roll(f, 1)) & (f <= np.roll(f, -1)))
    candidates = local[np.argsort(f[local])[:2]] if len(local) else np.array([int(np.argmin(f))])
    terms = _DistanceTerms(pose, ego_axes, centre, M)
    best_phi, best_f = 0.0, math.inf
    for k in candidates:
        phi = _refine(terms, phis[k] - step, phis[k] + step, float(phis[k]), newton_iters, angle_tol_rad)
        fk = terms(phi)[0]
        if fk < best_f:
            best_phi, best_f = phi, fk
    # gradient with phi held at phi* (df/dphi = 0 there)
    x, y, th = pose
    a, b = ego_axes
    r = _rot(th) @ np.array([a * math.cos(best_phi), b * math.sin(best_phi)])  # P - p
    d = np.array([x, y]) + r - centre
    Md = M @ d
    v_o = np.array([obstacle.vx_mps, obstacle.vy_mps])
    M_dot = obstacle.yaw_rate_radps * (_J @ M - M @ _J)
    return EllipseBarrier(h=best_f - 1.0, dh_dp=2.0 * Md, dh_dtheta=float(2.0 * Md @ (_J @ r)),
                          dh_dt=float(-2.0 * Md @ v_o + d @ M_dot @ d),
                          phi_rad=float(math.remainder(best_phi, 2.0 * math.pi)))



def circling_obstacle(center_m: tuple[float, float], radius_m: float, angular_rate_radps: float,
                      phase_rad: float, semi_axes_m: tuple[float, float]) -> Callable[[float], list[EllipseObstacle]]:
    """An ellipse driving on a circle (polar angle phase + rate t about the centre), its major axis
    along its velocity, as a unicycle would (v_j = R |rate|, w_j = rate): the moving obstacle of
    both unicycle CLF-CBF-QPs' fig. 4.9 scenarios."""
    def at(t_s: float) -> list[EllipseObstacle]:
        a = phase_rad + angular_rate_radps * t_s
        c, s = math.cos(a), math.sin(a)
        vx, vy = -radius_m * angular_rate_radps * s, radius_m * angular_rate_radps * c
        yaw = a + math.copysign(0.5 * math.pi, angular_rate_radps)
        return [EllipseObstacle(t_s, center_m[0] + radius_m * c, center_m[1] + radius_m * s, yaw, vx, vy,
                                angular_rate_radps, semi_axes_m[0], semi_axes_m[1])]
    return at

__all__ = ["EllipseObstacle", "circling_obstacle", "ellipse_around_rectangle", "EllipseBarrier",
           "obstacle_shape_matrix", "distance_function", "ellipse_barrier"]
