r"""The report's CLF-CBF-QP for the unicycle (sec. 4.2.2.3, eqs. 4.18-4.26; figs. 4.9-4.10), as written.

Not registered in ``ecu.controllers.REGISTRY`` (its plant is the unicycle, not the rig's
single-track model). It sits beside ``ecu.controllers.clf_cbf_unicycle``, the rig's earlier
reconstruction of the same controller, which is kept as it is; the differences are listed at the
end of this docstring.

Model. Unicycle (eq. 4.1) with state (x, y, theta) [m, m, rad] and input u = [v, w] [m/s, rad/s];
the tracked point is the offset point p = c + d [cos theta, sin theta] a distance d ahead of the
centre c (eqs. 4.2-4.3), whose velocity is

    p' = G(theta) u,    G(theta) = [[cos theta, -d sin theta], [sin theta, d cos theta]]

Path (sec. 4.2.2.3, fig. 4.9). p_d(gamma) is a cubic B-spline interpolating the waypoints
(``BSplinePath.from_waypoints``: ``scipy.interpolate.make_interp_spline``, k = 3, natural end
conditions), parametrised by the cumulative chord length of the waypoints, so gamma is roughly
the arc length in metres (|dp_d/dgamma| stays close to 1 for waypoints a few metres apart on
gentle curves: within 0.3 % on fig. 4.9's path; ``BSplinePath.speed_range`` gives it). gamma is held in
[0, gamma_end]: at the end of the path p_d stops, gamma' = 0, and the vehicle comes to rest there.

CLF (eqs. 4.18-4.21), with the path parameter's own dynamics (eq. 4.20):

    e = p - p_d(gamma),    V = 1/2 |e|^2                                             (4.18)
    V' = e' (G(theta) u - dp_d/dgamma gamma')                                         (4.19)
    gamma' = gamma_d + g(e),    g(e) = -gamma_d |e|^4 / (|e|^4 + e_0^4)               (4.20)
    e' G u - e' dp_d/dgamma gamma' + alpha/2 |e|^2 <= epsilon                         (4.21)

so gamma' = gamma_d e_0^4 / (|e|^4 + e_0^4), in (0, gamma_d]. The report leaves g open ("used to
slow down the tracking point when the path tracking error is too large"); this one is smooth,
never makes gamma' negative (the tracking point never runs backwards), halves the path speed at
|e| = e_0 and goes to 0 as |e| grows, while leaving it within 1 % of gamma_d below |e| = 0.3 e_0.
The fourth power (not the square) keeps g out of the way of the steady lag of the CLF (below):
with |e|^2 and the same e_0 the vehicle would run 9 % slow on a free path. gamma' depends on the
state only, so the CLF row stays linear in u. The controller integrates gamma (gamma <- gamma +
gamma' dt after each step); after ``reset()`` it starts at the point of the path nearest to the
offset point (or at ``reset(path_gamma_m)``).

Elliptical barrier (eqs. 4.22-4.25). Ego ellipse i: centre c (the unicycle's centre), yaw theta,
semi-axes (a_i, b_i); obstacle ellipse j: centre c_j, yaw psi_j, semi-axes (a_j, b_j).

    h_i(delta) = 1/2 (delta - c)' H (delta - c) - 1/2,  H = R(theta) diag(a_i^-2, b_i^-2) R(theta)'   (4.22)
    E_j(rho)   = c_j + R(psi_j) [a_j cos rho, b_j sin rho]                                             (4.23)
    h_ij       = min over rho of h_i(E_j(rho))                                                         (4.24)

h_ij >= 0 says no boundary point of the obstacle lies inside the ego ellipse (h_ij < 0 when the
boundaries cross). h_i(E_j(rho)) is a trigonometric polynomial of degree 2 in rho:
C0 + B cos rho + C sin rho + D cos 2rho + E sin 2rho. Its stationary points are the unit-circle
roots of a polynomial of degree 4 in z = exp(i rho) (z^2 times the derivative), so the minimum is
found exactly (``ellipse_barrier``): the arguments of the four roots (``numpy.roots``) are
polished by up to three guarded Newton steps on dh/drho = 0 and the lowest value is kept (no
sampling grid; within 5e-11 of a 400,000-point dense sample, tests). At the minimiser rho*
dh/drho = 0, so (envelope theorem), with r = E_j(rho*) - c and J the rotation by +90 deg,

    dh/dc = -H r,   dh/dtheta = -(J r)' H r,   dh/dc_j = H r,   dh/dpsi_j = (H r)' J (E_j(rho*) - c_j)

CBF (eq. 4.25), g_c the unicycle's input matrix of the ellipse centre (c' = v [cos, sin],
theta' = w) for the ego and the obstacle's known motion u_j = (velocity v_j, yaw rate w_j):

    [dh/dc . [cos theta, sin theta],  dh/dtheta] u  +  dh/dc_j . v_j + dh/dpsi_j w_j  +  beta h_ij  >=  0

one row per obstacle given (the report: "for j = 1..N"; no range selection).

QP (eq. 4.26), variables (v, w, epsilon):

    u*, epsilon* = argmin |u|^2 + q epsilon^2   s.t. the CLF row (4.21), the CBF rows (4.25)

no reference input and no input bounds in the QP. Its cost is strictly convex and its rows
linear, so its KKT point is unique; it is found exactly (``solve_qp_exact``): active sets are
tried in order of size (the empty set, then single rows, pairs, triples; at most 3 rows with
independent normals are active in 3 variables), each in closed form, and the first one with
multipliers lambda >= 0 that satisfies every other row is the optimum. In y = P^(1/2) x the QP
is the projection of the origin onto the polyhedron, so for an active set S, y is the least-norm
solution of A_S y = b_S and lambda = -(A_S A_S')^-1 b_S, both from one QR factorisation of A_S'
(rows scaled to unit norm, tolerance 1e-9 on them; no normal equations, which lose accuracy on
the nearly parallel rows that occur). The CLF row is always satisfiable (epsilon), so the QP is infeasible only when the
CBF rows contradict each other (e.g. two obstacles from opposite sides, or a row with a zero
input part and a positive right-hand side). Then the least-violating input is used: the same QP
with one extra variable sigma >= 0 that relaxes every CBF row (a_j' u + sigma >= b_j) at cost
``infeasible_relax_weight`` sigma^2, always feasible, solved the same way; debug ``fallback`` = 1,
``cbf_relaxation`` = sigma; ``update`` never raises on a state (a non-finite input: a stop, v = w = 0,
``fallback`` = 1, ``qp_status`` = -1).

Saturation after the QP (the report: "our method solves the CLF-CBF-QP problem without input
constraints and applies saturation directly during the execution of the calculated optimal
input"): v is clipped to [``speed_min_mps``, ``speed_max_mps``] and w to +-``yaw_rate_max_radps``
after the solve. The QP's own values are in debug (``qp_speed_mps``, ``qp_yaw_rate_radps``), with
``saturated`` and ``cbf_violated_after_saturation`` (1 when the clipped input no longer meets
every CBF row: the report's scheme gives no guarantee there).

Values the report leaves open (defaults of :class:`ReportClfCbfUnicycleParams`; "measured" =
the fig. 4.9 scenario below, or the runs named):

* d = ``offset_m`` = 1.0 m: a point ahead of the centre makes G(theta) invertible (the centre
  itself cannot move sideways); with 1 m the centre runs about d^2 / (2 R) inside a curve of
  radius R (under 1 cm on fig. 4.9's path, R >= 61 m) and w d (the offset point's sideways speed
  from turning) is priced like v in |u|^2.
* alpha = ``clf_rate_1ps`` = 2.0 1/s and q = ``slack_weight`` = 10. With the report's plain
  slack and no reference input, u = 0 is optimal whenever e = 0: the vehicle is pulled along by e
  itself and lags behind p_d. On a straight path the CLF row's KKT solution in steady state
  (v = gamma') gives alpha q L^3 / 2 = gamma', i.e. the lag L = (2 gamma' / (alpha q))^(1/3) along
  the path: 0.79 m here (measured 0.791 m; the centre itself stays within about 1 cm of the path,
  measured 9 mm).
  q is kept small on purpose: while a CBF row is active the QP either meets the CLF row as well
  (at the intersection of two nearly parallel rows, an input far beyond the saturation limits,
  which the clipping then spoils) or pays q epsilon^2; a large q makes it choose the former.
  Measured with a static 2 m x 1 m obstacle 0.5 m beside a straight path at 5 m/s: q = 10 keeps
  h >= 0.04; q = 1000 asks for |v| up to 1.5e3 m/s, the clipped input violates the row and the
  ellipses overlap (h = -0.48). alpha = 2 (rather than 1: lag 0.99 m)
  shortens the lag; 4 with q = 20 (lag 0.50 m) lets a later obstacle (top at 12-13 s) make the
  clipped input break the barrier row in about 120 steps and cut the least h to 0.24.
* gamma_d = ``path_speed_mps`` = 5.0 m/s (the rig's unicycle speed, table 4.3's V; gamma is a
  chord length, |dp_d/dgamma| within 0.3 % of 1 on fig. 4.9's path, so it is the speed along it).
* g(e) with e_0 = ``slowdown_error_m`` = 2.5 m (form above): about the lateral room the avoidance
  takes (2 m in fig. 4.9), so the tracking point waits while the vehicle is pushed aside (measured:
  gamma' down to 3.3 m/s) and not while it tracks (4.95 m/s at the 0.79 m lag).
* beta = ``cbf_rate_1ps`` = 0.5 1/s: h may decay no faster than exp(-t / 2 s). The barrier
  starts acting earlier (about 20 m before the obstacle in fig. 4.9) and needs less of the
  inputs; 1.0 lets the vehicle come closer and is not robust to the obstacle's timing (measured:
  top at 14 s instead of 11 s: the ellipses overlap, h = -0.49; with 0.5, h >= 0.75 for tops from
  8 s to 14 s).
* Ego ellipse ``ego_semi_major_m`` x ``ego_semi_minor_m`` = 3.4 m x 1.35 m, the least-area
  ellipse around a 4.8 m x 1.9 m car (L/sqrt2 x W/sqrt2), the same as ``clf_cbf_unicycle``'s;
  obstacle ellipses come with their own axes (fig. 4.9's "red circle": a circle of radius 1.5 m).
  No margin: the report's barrier has none.
* Saturation: v in [0, 10] m/s (forward only, as a car; twice gamma_d), |w| <= 1.0 rad/s
  (|delta_f| <= 0.7 rad, table 4.3, at 5 m/s with a 4 m wheelbase gives 1.05 rad/s).
* Infeasible QP: the least-violating input (above), sigma priced at 1e8; a stop would leave the
  vehicle standing in the way of a moving obstacle.

Differences from ``ecu.controllers.clf_cbf_unicycle`` (the reconstruction):

* path: a B-spline through waypoints (the report's "B-Spline fitting") instead of an analytic
  line or circle;
* path parameter: the report's law gamma' = gamma_d + g(e) instead of a third QP input v_s priced
  against v_d;
* CLF: the report's offset point d ahead of the centre (the reconstruction's look-ahead l, the
  same thing) and its plain slack epsilon instead of |e| delta, hence the 0.79 m steady lag
  (above), which the reconstruction avoids;
* barrier: the report's h = 1/2 f - 1/2 with the obstacle's boundary in the ego's metric
  (h_i(E_j(rho)), eq. 4.24 as written) instead of f - 1 with the ego's boundary in the
  obstacle's metric; minimised exactly instead of by sampling and Newton; no margin;
* cost: |u|^2 + q epsilon^2 (no u_ref: the vehicle moves only because the CLF pulls it) instead
  of (u - u_ref)' W (u - u_ref) + p delta^2;
* input bounds: none in the QP, saturation afterwards (the report's); the reconstruction puts them
  in the QP by default, so its command always meets its CBF rows, where here saturation can break
  them (debug ``cbf_violated_after_saturation``);
* solver: exact active-set enumeration (3 variables) instead of OSQP (ADMM to 1e-6);
* obstacles: every obstacle given has a row (the report's j = 1..N) instead of the nearest
  ``max_obstacles`` within ``max_range_m``;
* infeasibility: the least-violating input instead of a stop.

Where the reconstruction is better: its bounds inside the QP keep the executed command inside
its safety guarantee, where this one's clipped input may violate a CBF row when the QP asks for
more than the limits (e.g. reverse, or more than 1 rad/s; in fig. 4.9 with a later obstacle,
top at 12-13 s: about 10 such steps, h still >= 0.9); its |e|-scaled slack leaves no steady lag;
its reference input makes it drive at v_d rather than be pulled by its tracking error.

Known limits. An obstacle standing symmetrically on a straight path stops the vehicle in front of
it (measured: h -> 0, v -> 0; no row breaks the symmetry), the usual CBF deadlock. The barrier
is instantaneous and the inputs are clipped after the QP: an obstacle that closes in fast from
the side or later than in fig. 4.9 (top at 14 s with beta = 1.0) can ask for more than the limits,
and then the ellipses may overlap (the tests pin the fig. 4.9 case, h >= 0 at every step).

Debug keys (floats): ``fallback``, ``qp_status`` (1 solved, 2 infeasible -> least-violating,
-1 non-finite input), ``n_obstacles``, ``n_active``, ``active_clf``, ``min_h`` (least h_ij;
1e6 with none), ``barrier_angle_rad`` (its rho*), ``clf_value_m2`` (V), ``tracking_error_m``
(|e|), ``path_gamma_m`` (gamma before the step), ``path_rate_mps`` (gamma'), ``slack`` (epsilon),
``cbf_relaxation`` (sigma), ``qp_speed_mps``, ``qp_yaw_rate_radps``, ``speed_mps``,
``yaw_rate_radps`` (applied), ``saturated``, ``cbf_violated_after_saturation``, ``solve_time_us``.

``simulate_report_unicycle`` runs the closed loop on the exact unicycle flow (``unicycle_step``);
``report_fig_4_9_scenario`` is the fig. 4.9 set-up (waypoints of a curved path, an obstacle
circling across it at its top).
"""
from __future__ import annotations

import bisect
import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy.interpolate import BSpline, PPoly, make_interp_spline

from ecu.controllers import check_finite_fields, params_from_dict
from ecu.controllers.ellipse_barrier import EllipseObstacle, circling_obstacle
from ecu.controllers.unicycle_model import UnicycleCommand, unicycle_step
from ecu.interfaces import EgoState

_NO_OBSTACLE_H = 1e6
_ROW_NORM_EPS = 1e-12
_J = np.array([[0.0, -1.0], [1.0, 0.0]])
STATUS_SOLVED = 1.0
STATUS_RELAXED = 2.0
STATUS_BAD_INPUT = -1.0


def _rot(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


# ------------------------------------------------------------------------------------------ path

class BSplinePath:
    """p_d(gamma): a B-spline of degree ``degree`` (cubic by default, natural end conditions)
    interpolating the waypoints (``scipy.interpolate.make_interp_spline``), gamma the cumulative
    chord length of the waypoints [m], held in [0, ``gamma_end_m``]. ``spline`` is scipy's
    BSpline; it is evaluated through its exact piecewise-polynomial form (``PPoly.from_spline``,
    Horner in plain floats: a few us instead of scipy's ~40 us per call)."""

    def __init__(self, waypoints_m: Sequence[Sequence[float]], degree: int = 3) -> None:
        w = np.asarray(waypoints_m, dtype=float)
        if w.ndim != 2 or w.shape[1] != 2 or len(w) < degree + 1 or not np.all(np.isfinite(w)):
            raise ValueError(f"BSplinePath needs >= {degree + 1} finite (x, y) waypoints, got shape {w.shape}")
        chord = np.linalg.norm(np.diff(w, axis=0), axis=1)
        if np.any(chord <= 0.0):
            raise ValueError("BSplinePath: consecutive waypoints must differ")
        self.waypoints_m = w
        self.knots_gamma_m = np.concatenate(([0.0], np.cumsum(chord)))
        self.gamma_end_m = float(self.knots_gamma_m[-1])
        self.degree = degree
        bc = ([(2, np.zeros(2))], [(2, np.zeros(2))]) if degree == 3 else None
        self.spline = make_interp_spline(self.knots_gamma_m, w, k=degree, bc_type=bc)
        pps = [PPoly.from_spline(BSpline(self.spline.t, self.spline.c[:, i], degree)) for i in range(2)]
        brk = np.asarray(pps[0].x)                            # coefficients (k + 1, len(brk) - 1)
        use = np.flatnonzero(np.diff(brk) > 0.0)              # drop the zero-length end intervals
        self._brk = [float(brk[i]) for i in use]
        self._cx = [[float(pps[0].c[j, i]) for j in range(degree + 1)] for i in use]
        self._cy = [[float(pps[1].c[j, i]) for j in range(degree + 1)] for i in use]
        # table for the projection
        self._table_gamma = np.linspace(0.0, self.gamma_end_m, max(int(self.gamma_end_m / 0.05), 200))
        self._table_xy = self.spline(self._table_gamma)

    @classmethod
    def from_waypoints(cls, waypoints_m: Sequence[Sequence[float]]) -> "BSplinePath":
        return cls(waypoints_m)

    def clip(self, gamma: float) -> float:
        return min(max(gamma, 0.0), self.gamma_end_m)

    def _eval(self, gamma: float, nu: int) -> tuple[float, float]:
        """The nu-th derivative (0, 1, 2) at gamma (clipped), by Horner on its polynomial piece."""
        g = self.clip(gamma)
        i = min(max(bisect.bisect_right(self._brk, g) - 1, 0), len(self._brk) - 1)
        t = g - self._brk[i]
        k = self.degree
        out = []
        for c in (self._cx[i], self._cy[i]):
            acc = 0.0
            for j in range(k + 1 - nu):  # d^nu/dt^nu of sum_j c[j] t^(k - j)
                power = k - j
                f = 1.0
                for q in range(nu):
                    f *= power - q
                acc = acc * t + f * c[j]
            out.append(acc)
        return out[0], out[1]

    def point(self, gamma: float) -> np.ndarray:
        """p_d(gamma) (2,)."""
        return np.array(self._eval(gamma, 0))

    def derivative(self, gamma: float) -> np.ndarray:
        """dp_d/dgamma (2,) (not unit)."""
        return np.array(self._eval(gamma, 1))

    def second_derivative(self, gamma: float) -> np.ndarray:
        return np.array(self._eval(gamma, 2))

    def heading(self, gamma: float) -> float:
        """Direction of the path at gamma [rad]."""
        dx, dy = self._eval(gamma, 1)
        return math.atan2(dy, dx)

    def curvature(self, gamma: float) -> float:
        """kappa [1/m], left turn positive."""
        (ax, ay), (bx, by) = self._eval(gamma, 1), self._eval(gamma, 2)
        return (ax * by - ay * bx) / max(math.hypot(ax, ay), 1e-12) ** 3

    def speed_range(self, n: int = 2000) -> tuple[float, float]:
        """min and max of |dp_d/dgamma| over the path."""
        s = np.linalg.norm(self.spline.derivative(1)(np.linspace(0.0, self.gamma_end_m, n)), axis=1)
        return float(s.min()), float(s.max())

    def project(self, p: Sequence[float], hint: float | None = None, window_m: float = 10.0) -> float:
        """gamma of the path point nearest to p: the nearest table point (5 cm apart; within
        ``window_m`` of ``hint`` if given), then a few Newton steps on (p_d - p) . dp_d/dgamma = 0
        inside the neighbouring table interval."""
        p = np.asarray(p, dtype=float)
        tab_g, tab = self._table_gamma, self._table_xy
        lo_k, hi_k = 0, len(tab_g)
        if hint is not None:
            lo_k = max(int(np.searchsorted(tab_g, hint - window_m)), 0)
            hi_k = min(int(np.searchsorted(tab_g, hint + window_m)) + 1, len(tab_g))
        d2 = (tab[lo_k:hi_k, 0] - p[0]) ** 2 + (tab[lo_k:hi_k, 1] - p[1]) ** 2
        k = lo_k + int(np.argmin(d2))
        lo, hi = float(tab_g[max(k - 1, 0)]), float(tab_g[min(k + 1, len(tab_g) - 1)])
        g = float(tab_g[k])
        px, py = float(p[0]), float(p[1])
        for _ in range(4):
            (x, y), (ax, ay), (bx, by) = self._eval(g, 0), self._eval(g, 1), self._eval(g, 2)
            rx, ry = x - px, y - py
            f1, f2 = rx * ax + ry * ay, ax * ax + ay * ay + rx * bx + ry * by
            if f2 <= 0.0:
                break
            g_new = min(max(g - f1 / f2, lo), hi)
            if abs(g_new - g) < 1e-12:
                break
            g = g_new
        return g

    def distance(self, p: Sequence[float]) -> float:
        """Distance of p to the path (to its nearest point)."""
        return float(np.linalg.norm(np.asarray(p, dtype=float) - self.point(self.project(p))))


# ------------------------------------------------------------------------------------------ barrier

@dataclass(frozen=True)
class ReportEllipseBarrier:
    """h_ij (eq. 4.24) and its gradient: ``dh_dc`` (2,) and ``dh_dtheta`` of the ego, ``dh_dcj``
    (2,) and ``dh_dpsij`` of the obstacle, ``h_rate_obstacle`` = dh/dc_j . v_j + dh/dpsi_j w_j
    [1/s], the minimising boundary angle ``rho_rad`` of the obstacle's ellipse."""

    h: float
    dh_dc: np.ndarray
    dh_dtheta: float
    dh_dcj: np.ndarray
    dh_dpsij: float
    h_rate_obstacle: float
    rho_rad: float


def ego_shape_matrix(theta: float, axes_m: tuple[float, float]) -> np.ndarray:
    """H = R(theta) diag(1/a^2, 1/b^2) R(theta)' (eq. 4.22)."""
    R = _rot(theta)
    return R @ np.diag([axes_m[0] ** -2, axes_m[1] ** -2]) @ R.T


def barrier_on_boundary(rho: np.ndarray | float, ego_pose: Sequence[float], ego_axes_m: tuple[float, float],
                        obstacle: EllipseObstacle) -> np.ndarray:
    """h_i(E_j(rho)) (eqs. 4.22-4.23) for boundary angles ``rho`` (any shape) of the obstacle."""
    rho = np.asarray(rho, dtype=float)
    H = ego_shape_matrix(ego_pose[2], ego_axes_m)
    c, s = math.cos(obstacle.yaw_rad), math.sin(obstacle.yaw_rad)
    lx, ly = obstacle.semi_major_m * np.cos(rho), obstacle.semi_minor_m * np.sin(rho)
    dx = obstacle.x_m + c * lx - s * ly - ego_pose[0]
    dy = obstacle.y_m + s * lx + c * ly - ego_pose[1]
    return 0.5 * (H[0, 0] * dx * dx + 2.0 * H[0, 1] * dx * dy + H[1, 1] * dy * dy) - 0.5


def _trig_coefficients(ego_pose: Sequence[float], ego_axes_m: tuple[float, float],
                       obstacle: EllipseObstacle) -> tuple[float, float, float, float, float]:
    """(C0, B, C, D, E) with f(rho) = r'Hr = C0 + B cos rho + C sin rho + D cos 2rho + E sin 2rho."""
    H = ego_shape_matrix(ego_pose[2], ego_axes_m)
    Rj = _rot(obstacle.yaw_rad)
    w = np.array([obstacle.x_m - ego_pose[0], obstacle.y_m - ego_pose[1]])
    K = Rj.T @ H @ Rj
    m = Rj.T @ H @ w
    a, b = obstacle.semi_major_m, obstacle.semi_minor_m
    c0 = float(w @ H @ w) + 0.5 * (K[0, 0] * a * a + K[1, 1] * b * b)
    return (c0, 2.0 * m[0] * a, 2.0 * m[1] * b, 0.5 * (K[0, 0] * a * a - K[1, 1] * b * b), K[0, 1] * a * b)


def ellipse_barrier(ego_pose: Sequence[float], ego_axes_m: tuple[float, float],
                    obstacle: EllipseObstacle) -> ReportEllipseBarrier:
    """h_ij = min over rho of h_i(E_j(rho)) (eq. 4.24), exactly (module docstring), with its gradient."""
    c0, B, C, D, E = _trig_coefficients(ego_pose, ego_axes_m, obstacle)

    def f(r: float) -> float:
        return c0 + B * math.cos(r) + C * math.sin(r) + D * math.cos(2 * r) + E * math.sin(2 * r)

    def f12(r: float) -> tuple[float, float]:
        cr, sr, c2, s2 = math.cos(r), math.sin(r), math.cos(2 * r), math.sin(2 * r)
        return (-B * sr + C * cr - 2 * D * s2 + 2 * E * c2, -B * cr - C * sr - 4 * D * c2 - 4 * E * s2)

    coeffs = np.array([E + 1j * D, 0.5 * (C + 1j * B), 0.0, 0.5 * (C - 1j * B), E - 1j * D])
    scale = max(abs(B), abs(C), abs(D), abs(E))
    roots = np.roots(coeffs / scale) if scale > 1e-300 else np.zeros(0)
    cands = [float(np.angle(z)) for z in roots if np.isfinite(z)]
    if not cands:  # f constant (concentric circles) or degenerate: any angle
        cands = [0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi]
    best_r, best_f = 0.0, math.inf
    for r in cands:
        fr = f(r)
        for _ in range(3):  # guarded Newton on f' = 0 (polishes a root's argument)
            g1, g2 = f12(r)
            if g2 <= 0.0 or g1 == 0.0:
                break
            r_new = r - g1 / g2
            f_new = f(r_new)
            if f_new > fr:
                break
            r, fr = r_new, f_new
        if fr < best_f:
            best_r, best_f = r, fr
    # gradient with rho held at rho* (envelope theorem)
    H = ego_shape_matrix(ego_pose[2], ego_axes_m)
    Rj = _rot(obstacle.yaw_rad)
    lj = Rj @ np.array([obstacle.semi_major_m * math.cos(best_r), obstacle.semi_minor_m * math.sin(best_r)])
    r_vec = np.array([obstacle.x_m - ego_pose[0], obstacle.y_m - ego_pose[1]]) + lj
    Hr = H @ r_vec
    h = 0.5 * float(r_vec @ Hr) - 0.5
    dh_dpsij = float(Hr @ (_J @ lj))
    dh_dcj = Hr
    rate = float(dh_dcj @ np.array([obstacle.vx_mps, obstacle.vy_mps])) + dh_dpsij * obstacle.yaw_rate_radps
    return ReportEllipseBarrier(h=h, dh_dc=-Hr, dh_dtheta=float(-(_J @ r_vec) @ Hr), dh_dcj=dh_dcj,
                                dh_dpsij=dh_dpsij, h_rate_obstacle=rate,
                                rho_rad=float(math.remainder(best_r, 2.0 * math.pi)))


# ------------------------------------------------------------------------------------------ the QP

@dataclass(frozen=True)
class ExactQpSolution:
    """min 1/2 x' diag(P) x s.t. A x <= b: ``x``, ``feasible``, ``active`` (row indices)."""

    x: np.ndarray
    feasible: bool
    active: tuple[int, ...]


def solve_qp_exact(p_diag: np.ndarray, A: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> ExactQpSolution:
    """Exact solution of min 1/2 x' diag(p_diag) x s.t. A x <= b (p_diag > 0, no linear term).

    In y = sqrt(p_diag) x the problem is the projection of the origin onto the polyhedron
    {A' y <= b}, A' = A diag(p_diag)^-1/2 with unit-norm rows. Active sets S are tried in order
    of size (none, single rows, pairs, ...; at most n rows with independent normals): y is the
    least-norm solution of A'_S y = b_S and lambda = -(A'_S A'_S^T)^-1 b_S, both from one QR of
    A'_S^T (no normal equations, so near-parallel rows cost sqrt of the condition number only);
    the first S with lambda >= -tol and every other row within tol is the optimum (the KKT
    point of a strictly convex QP is unique). Rows of zero norm are dropped when they hold
    (b >= 0); else, and when no S passes, ``feasible`` is False and ``x`` zeros."""
    p_diag = np.asarray(p_diag, dtype=float)
    A = np.atleast_2d(np.asarray(A, dtype=float))
    b = np.asarray(b, dtype=float)
    n = len(p_diag)
    if len(b) == 0:
        return ExactQpSolution(np.zeros(n), True, ())
    As = A / np.sqrt(p_diag)
    norm = np.linalg.norm(As, axis=1)
    zero = norm <= _ROW_NORM_EPS
    if np.any(zero & (b < -tol)):
        return ExactQpSolution(np.zeros(n), False, ())
    keep = np.flatnonzero(~zero)
    An = As[keep] / norm[keep, None]
    bn = b[keep] / norm[keep]
    m = len(bn)
    for k in range(min(n, m) + 1):
        for S in itertools.combinations(range(m), k):
            if k == 0:
                y = np.zeros(n)
            elif k == 1:                                # projection onto one hyperplane
                i = S[0]
                if bn[i] > tol * (1.0 + abs(bn[i])):
                    continue                            # lambda = -b_i < 0
                y = bn[i] * An[i]
            else:
                idx = list(S)
                Q, R = np.linalg.qr(An[idx].T)          # An_S' = Q R, R (k, k)
                if np.abs(np.diag(R)).min() <= 1e-10:
                    continue                            # dependent normals
                z = np.linalg.solve(R.T, bn[idx])        # R' z = b_S
                lam = -np.linalg.solve(R, z)             # (R'R) lambda = -b_S
                if np.any(lam < -tol * (1.0 + np.abs(bn[idx]).max())):
                    continue
                y = Q @ z
            others = np.ones(m, dtype=bool)
            others[list(S)] = False
            if np.all(An[others] @ y <= bn[others] + tol * (1.0 + np.abs(bn[others]))):
                return ExactQpSolution(y / np.sqrt(p_diag), True, tuple(int(keep[i]) for i in S))
    return ExactQpSolution(np.zeros(n), False, ())


# ------------------------------------------------------------------------------------------ params

@dataclass(frozen=True)
class ReportClfCbfUnicycleParams:
    """Configuration of :class:`ReportClfCbfUnicycleController`; every value is one the report
    leaves open (module docstring says why each default)."""

    offset_m: float = 1.0               # d of eq. 4.19
    clf_rate_1ps: float = 2.0           # alpha of eq. 4.21
    slack_weight: float = 10.0          # q of eq. 4.26
    path_speed_mps: float = 5.0         # gamma_d of eq. 4.20
    slowdown_error_m: float = 2.5       # e_0 of g(e)
    cbf_rate_1ps: float = 0.5           # beta of eq. 4.25
    barriers_enabled: bool = True       # False: no CBF rows (baseline runs)
    ego_semi_major_m: float = 3.4       # a_i
    ego_semi_minor_m: float = 1.35      # b_i
    # saturation after the QP
    speed_min_mps: float = 0.0
    speed_max_mps: float = 10.0
    yaw_rate_max_radps: float = 1.0
    # numerics
    qp_tol: float = 1e-9                # on the unit-norm rows
    infeasible_relax_weight: float = 1e8

    def __post_init__(self) -> None:
        check_finite_fields(
            self,
            positive=("offset_m", "clf_rate_1ps", "slack_weight", "path_speed_mps", "slowdown_error_m",
                      "cbf_rate_1ps", "ego_semi_major_m", "ego_semi_minor_m", "speed_max_mps",
                      "yaw_rate_max_radps", "qp_tol", "infeasible_relax_weight"))
        if self.speed_min_mps > self.speed_max_mps:
            raise ValueError("ReportClfCbfUnicycleParams.speed_min_mps must not exceed speed_max_mps")
        if self.ego_semi_minor_m > self.ego_semi_major_m:
            raise ValueError("ReportClfCbfUnicycleParams.ego_semi_minor_m must not exceed ego_semi_major_m")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> "ReportClfCbfUnicycleParams":
        return params_from_dict(cls, values)


# ------------------------------------------------------------------------------------------ controller

@dataclass(frozen=True)
class ReportQp:
    """One step's QP in x = [v, w, epsilon]: minimise 1/2 x' diag(``p_diag``) x s.t. ``A`` x <= ``b``
    (row 0 the CLF row 4.21, row 1 + j the CBF row 4.25 of obstacle j, as <=), with the values it
    was built from."""

    p_diag: np.ndarray
    A: np.ndarray
    b: np.ndarray
    barriers: tuple[ReportEllipseBarrier, ...]
    error_m: np.ndarray
    path_rate_mps: float

    @property
    def clf_value_m2(self) -> float:
        return 0.5 * float(self.error_m @ self.error_m)


class ReportClfCbfUnicycleController:
    """The report's CLF-CBF-QP for the unicycle (module docstring), exact QP, saturation after it."""

    def __init__(self, params: ReportClfCbfUnicycleParams | Mapping[str, Any] | None = None) -> None:
        self.params = ReportClfCbfUnicycleParams.from_dict(params)
        self._gamma: float | None = None

    def reset(self, path_gamma_m: float | None = None) -> None:
        """Forget gamma; the next update starts it at ``path_gamma_m`` or, if None, at the path
        point nearest to the offset point."""
        self._gamma = None if path_gamma_m is None else float(path_gamma_m)

    @property
    def path_gamma_m(self) -> float | None:
        """The path parameter gamma (None before the first update after ``reset()``)."""
        return self._gamma

    # --- model pieces -----------------------------------------------------------------------
    def offset_point(self, ego: EgoState) -> np.ndarray:
        d = self.params.offset_m
        return np.array([ego.x_m + d * math.cos(ego.yaw_rad), ego.y_m + d * math.sin(ego.yaw_rad)])

    def input_matrix(self, theta: float) -> np.ndarray:
        """G(theta) of eq. 4.19."""
        d = self.params.offset_m
        c, s = math.cos(theta), math.sin(theta)
        return np.array([[c, -d * s], [s, d * c]])

    def path_rate(self, error_norm_m: float, path: BSplinePath, gamma: float) -> float:
        """gamma' = gamma_d + g(e) (eq. 4.20, g module docstring); 0 at the end of the path."""
        p = self.params
        if gamma >= path.gamma_end_m:
            return 0.0
        e4 = error_norm_m ** 4
        return p.path_speed_mps - p.path_speed_mps * e4 / (e4 + p.slowdown_error_m ** 4)

    def barrier(self, ego: EgoState, obstacle: EllipseObstacle) -> ReportEllipseBarrier:
        p = self.params
        return ellipse_barrier((ego.x_m, ego.y_m, ego.yaw_rad), (p.ego_semi_major_m, p.ego_semi_minor_m), obstacle)

    def qp(self, ego: EgoState, path: BSplinePath, gamma: float, obstacles: Sequence[EllipseObstacle]) -> ReportQp:
        """The QP of eq. 4.26 at state (ego, gamma) with the obstacles (predicted to ego.t_s)."""
        p = self.params
        e = self.offset_point(ego) - path.point(gamma)
        rate = self.path_rate(float(np.linalg.norm(e)), path, gamma)
        G = self.input_matrix(ego.yaw_rad)
        rows = [np.array([*(e @ G), -1.0])]
        rhs = [float(e @ path.derivative(gamma)) * rate - 0.5 * p.clf_rate_1ps * float(e @ e)]
        barriers = tuple(self.barrier(ego, o) for o in obstacles)
        if p.barriers_enabled:
            et = np.array([math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)])
            for bar in barriers:
                # a . u + rate_j + beta h >= 0  <=>  -a . u <= rate_j + beta h
                rows.append(np.array([-(bar.dh_dc @ et), -bar.dh_dtheta, 0.0]))
                rhs.append(bar.h_rate_obstacle + p.cbf_rate_1ps * bar.h)
        return ReportQp(np.array([2.0, 2.0, 2.0 * p.slack_weight]), np.array(rows), np.array(rhs), barriers, e, rate)

    def solve(self, qp: ReportQp) -> tuple[np.ndarray, float, float, tuple[int, ...]]:
        """(x = [v, w, epsilon], status, sigma, active rows): the exact optimum, or, when the CBF
        rows contradict each other, the least-violating input (sigma > 0, status 2)."""
        p = self.params
        sol = solve_qp_exact(qp.p_diag, qp.A, qp.b, p.qp_tol)
        if sol.feasible:
            return sol.x, STATUS_SOLVED, 0.0, sol.active
        # relax every CBF row by one sigma >= 0: [A | -1 on the CBF rows], plus -sigma <= 0
        m = len(qp.b)
        A = np.zeros((m + 1, 4))
        A[:m, :3] = qp.A
        A[1:m, 3] = -1.0
        A[m, 3] = -1.0
        b = np.append(qp.b, 0.0)
        relaxed = solve_qp_exact(np.append(qp.p_diag, 2.0 * p.infeasible_relax_weight), A, b, p.qp_tol)
        x = relaxed.x if relaxed.feasible else np.zeros(4)
        return x[:3], STATUS_RELAXED, float(x[3]), relaxed.active

    def saturate(self, v: float, w: float) -> tuple[float, float]:
        p = self.params
        return (min(max(v, p.speed_min_mps), p.speed_max_mps),
                min(max(w, -p.yaw_rate_max_radps), p.yaw_rate_max_radps))

    # --- the controller ---------------------------------------------------------------------
    def update(self, ego: EgoState, path: BSplinePath, obstacles: Sequence[EllipseObstacle],
               dt_s: float) -> tuple[UnicycleCommand, dict]:
        """One control step: the saturated command for the next ``dt_s`` [s]; advances gamma by
        gamma' dt. Obstacles are predicted (constant velocity and yaw rate) to ``ego.t_s``."""
        p = self.params
        debug = {"fallback": 0.0, "qp_status": 0.0, "n_obstacles": float(len(obstacles)), "n_active": 0.0,
                 "active_clf": 0.0, "min_h": _NO_OBSTACLE_H, "barrier_angle_rad": 0.0, "clf_value_m2": 0.0,
                 "tracking_error_m": 0.0, "path_gamma_m": self._gamma if self._gamma is not None else 0.0,
                 "path_rate_mps": 0.0, "slack": 0.0, "cbf_relaxation": 0.0, "qp_speed_mps": 0.0,
                 "qp_yaw_rate_radps": 0.0, "speed_mps": 0.0, "yaw_rate_radps": 0.0, "saturated": 0.0,
                 "cbf_violated_after_saturation": 0.0, "solve_time_us": 0.0}
        values = [dt_s, ego.t_s, ego.x_m, ego.y_m, ego.yaw_rad]
        for o in obstacles:
            values += [o.t_s, o.x_m, o.y_m, o.yaw_rad, o.vx_mps, o.vy_mps, o.yaw_rate_radps, o.semi_major_m,
                       o.semi_minor_m]
        if not all(math.isfinite(v) for v in values) or dt_s <= 0.0 or \
                any(o.semi_major_m <= 0.0 or o.semi_minor_m <= 0.0 for o in obstacles):
            debug.update(fallback=1.0, qp_status=STATUS_BAD_INPUT)
            return UnicycleCommand(0.0, 0.0), debug
        if self._gamma is None:
            self._gamma = path.project(self.offset_point(ego))
        gamma = self._gamma
        predicted = [o.predicted(ego.t_s) for o in obstacles]
        t0 = time.perf_counter()
        qp = self.qp(ego, path, gamma, predicted)
        x, status, sigma, active = self.solve(qp)
        debug["solve_time_us"] = (time.perf_counter() - t0) * 1e6
        if qp.barriers:
            j = int(np.argmin([b.h for b in qp.barriers]))
            debug.update(min_h=qp.barriers[j].h, barrier_angle_rad=qp.barriers[j].rho_rad)
        v, w = self.saturate(float(x[0]), float(x[1]))
        saturated = v != float(x[0]) or w != float(x[1])
        cbf_rows = qp.A[1:, :2]
        violated = bool(np.any(cbf_rows @ np.array([v, w]) > qp.b[1:] + 1e-9 * (1.0 + np.abs(qp.b[1:])))) \
            if len(cbf_rows) else False
        debug.update(fallback=float(status != STATUS_SOLVED), qp_status=status, n_active=float(len(active)),
                     active_clf=float(0 in active), clf_value_m2=qp.clf_value_m2,
                     tracking_error_m=float(np.linalg.norm(qp.error_m)), path_gamma_m=gamma,
                     path_rate_mps=qp.path_rate_mps, slack=float(x[2]), cbf_relaxation=sigma,
                     qp_speed_mps=float(x[0]), qp_yaw_rate_radps=float(x[1]), speed_mps=v, yaw_rate_radps=w,
                     saturated=float(saturated), cbf_violated_after_saturation=float(violated and saturated))
        self._gamma = path.clip(gamma + qp.path_rate_mps * dt_s)
        return UnicycleCommand(v, w), debug


# ------------------------------------------------------------------------------------------ closed loop

@dataclass
class ReportUnicycleSimulation:
    """Closed-loop record, one entry per control step k (state at the start of the step):
    ``t_s`` (n,), ``state`` (n, 3) [x, y, theta], ``path_gamma_m`` (n,), ``command`` (n, 2) [v, w]
    applied, ``qp_command`` (n, 2) the QP's before saturation, ``min_h`` (n,), ``tracking_error_m``
    (n,) (|e| of the CLF, offset point), ``cross_track_m`` (n,) (distance of the centre to the
    B-spline), ``path_heading_rad`` (n,) (the path's direction at the point nearest to the
    centre), ``fallback`` (n,), ``debug`` (n dicts), ``obstacles`` (n lists, at t_s)."""

    t_s: np.ndarray
    state: np.ndarray
    path_gamma_m: np.ndarray
    command: np.ndarray
    qp_command: np.ndarray
    min_h: np.ndarray
    tracking_error_m: np.ndarray
    cross_track_m: np.ndarray
    path_heading_rad: np.ndarray
    fallback: np.ndarray
    debug: list = field(repr=False)
    obstacles: list = field(repr=False)


def simulate_report_unicycle(controller: ReportClfCbfUnicycleController, path: BSplinePath,
                             obstacles_at: Callable[[float], Sequence[EllipseObstacle]], x0: Sequence[float],
                             t_end_s: float, dt_s: float = 0.01) -> ReportUnicycleSimulation:
    """Run ``controller`` (reset first) on the exact unicycle flow from ``x0`` = (x, y, theta) for
    ``t_end_s`` at the control period ``dt_s`` (zero-order hold); ``obstacles_at(t)`` gives the
    obstacle list."""
    if not (dt_s > 0.0 and t_end_s > 0.0):
        raise ValueError("dt_s and t_end_s must be > 0")
    controller.reset()
    n = int(round(t_end_s / dt_s))
    t = np.arange(n) * dt_s
    state, cmd, qp_cmd = np.zeros((n, 3)), np.zeros((n, 2)), np.zeros((n, 2))
    gamma, min_h, err, cross, head, fb = (np.zeros(n) for _ in range(6))
    debug, obs_rec = [], []
    x = np.asarray(x0, dtype=float)
    for k in range(n):
        state[k] = x
        obs = list(obstacles_at(t[k]))
        c, dbg = controller.update(EgoState(t[k], x[0], x[1], x[2], 0.0), path, obs, dt_s)
        gamma[k], cmd[k], qp_cmd[k] = dbg["path_gamma_m"], (c.speed_mps, c.yaw_rate_radps), \
            (dbg["qp_speed_mps"], dbg["qp_yaw_rate_radps"])
        min_h[k], err[k], fb[k] = dbg["min_h"], dbg["tracking_error_m"], dbg["fallback"]
        g_near = path.project(x[:2], hint=None if k == 0 else g_near)
        cross[k] = float(np.linalg.norm(x[:2] - path.point(g_near)))
        head[k] = path.heading(g_near)
        debug.append(dbg)
        obs_rec.append(obs)
        x = unicycle_step(x, c, dt_s)
    return ReportUnicycleSimulation(t, state, gamma, cmd, qp_cmd, min_h, err, cross, head, fb, debug, obs_rec)



@dataclass(frozen=True)
class ReportUnicycleScenario:
    """A closed-loop set-up for :func:`simulate_report_unicycle`."""

    waypoints_m: np.ndarray
    path: BSplinePath
    obstacles_at: Callable[[float], Sequence[EllipseObstacle]]
    x0: tuple[float, float, float]
    t_end_s: float
    obstacle_center_m: tuple[float, float]
    obstacle_radius_m: float


# fig. 4.9's path (the report gives no waypoints): a 120 m arc that rises 12 m and comes back
# down, y = 12 sin^2(pi x / 120), sampled every 10 m (13 waypoints); heading 0 -> +17.4 deg -> 0
# -> -17.4 deg -> 0, least radius of curvature 61 m at the crest (x = 60 m).
FIG_4_9_WAYPOINTS_M: tuple[tuple[float, float], ...] = tuple(
    (10.0 * k, round(12.0 * math.sin(math.pi * k / 12.0) ** 2, 12)) for k in range(13))


def report_fig_4_9_scenario(obstacle: bool = True, top_time_s: float = 11.0, angular_rate_radps: float = -0.4,
                            circle_radius_m: float = 6.0, obstacle_radius_m: float = 1.5,
                            t_end_s: float = 24.0) -> ReportUnicycleScenario:
    """Fig. 4.9 as set up here (the report gives no geometry, speeds or timing): the B-spline
    through ``FIG_4_9_WAYPOINTS_M``, the unicycle starting at its first waypoint heading along it
(2.8 deg: the natural spline's end slope), and a
    circular obstacle (radius ``obstacle_radius_m`` = 1.5 m, a = b) driving on a circle of radius
    ``circle_radius_m`` = 6 m centred 6 m below the path's crest (60, 12) m, so that "when the
    obstacle moves to the top" of its circle it sits on the path, "blocks a section of the
    pre-planned trajectory" (about 9 m of it within the two ellipses' reach) and moves away again.
    It circles clockwise at ``angular_rate_radps`` = -0.4 rad/s (2.4 m/s; at the top it moves
    along the path, the way the vehicle goes) and is at the top at ``top_time_s`` = 11 s, when
    the vehicle (5 m/s) is about 10 m short of the crest: it has to deviate to the outside of the
    curve and come back (measured: module tests and ``rig reproduce 4.9``). ``obstacle`` False:
    the same path without it."""
    path = BSplinePath(FIG_4_9_WAYPOINTS_M)
    crest = (60.0, 12.0)
    centre = (crest[0], crest[1] - circle_radius_m)
    phase = 0.5 * math.pi - angular_rate_radps * top_time_s
    moving = circling_obstacle(centre, circle_radius_m, angular_rate_radps, phase,
                               (obstacle_radius_m, obstacle_radius_m))
    return ReportUnicycleScenario(np.array(FIG_4_9_WAYPOINTS_M), path, moving if obstacle else (lambda t: []),
                                  (0.0, 0.0, path.heading(0.0)), t_end_s, centre, circle_radius_m)


__all__ = ["BSplinePath", "ReportEllipseBarrier", "ego_shape_matrix", "barrier_on_boundary", "ellipse_barrier",
           "ExactQpSolution", "solve_qp_exact", "ReportClfCbfUnicycleParams", "ReportQp",
           "ReportClfCbfUnicycleController", "ReportUnicycleSimulation", "simulate_report_unicycle",
           "circling_obstacle", "ReportUnicycleScenario", "report_fig_4_9_scenario", "FIG_4_9_WAYPOINTS_M"]
