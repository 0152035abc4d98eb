r"""CLF-CBF-QP path following for the unicycle with elliptical barriers (report ch. 4, eqs. 4.1-4.3, 4.18-4.26).

Not registered in ``ecu.controllers.REGISTRY``: its plant is the unicycle, not the rig's
single-track model. It was written before the report's text was at hand, from the equation list of
the design (unicycle, path-parameter dynamics, CLF with slack, ellipse-to-ellipse barriers
minimised over the boundary angle, OSQP) and the standard CLF-CBF-QP of Ames et al.; where this
docstring says "seed" it means that reconstruction. Against the report (sec. 4.2.2.3) it differs
in its path, its path-speed law (the report's eq. 4.20 is gamma' = gamma_d + g(e)), its cost and
where saturation happens: docs/report_fidelity.md lists each.

Model (first order; the report's unicycle is eqs. 4.1-4.3, its path parameter eq. 4.20). State x = [p_x, p_y, theta, s] [m, m, rad, m], input
u = [v, w, v_s] [m/s, rad/s, m/s]:

    p_x' = v cos(theta),   p_y' = v sin(theta),   theta' = w,   s' = v_s

s is the arc length of the reference point r(s) on the path (``StraightPath``, ``CircularPath``)
and v_s its speed, a virtual input chosen by the QP together with v and w (the path-parameter
dynamics: the reference waits when the vehicle has to slow down). The controller integrates s
itself (s <- s + v_s dt after every solve; after ``reset()`` it starts at the projection of the
look-ahead point). e_t = [cos theta, sin theta], n_t = [-sin theta, cos theta].

CLF (eq. 4.21). The tracked point is the look-ahead point q = p + l e_t (l = ``lookahead_m``),
whose velocity q' = v e_t + l w n_t is fully actuated by (v, w) (p itself is not: p' has no w),
so the CLF has relative degree 1 in both inputs:

    e = q - r(s),    V = 1/2 e.e  [m^2],    V' = e.(v e_t + l w n_t) - e.t(s) v_s
    CLF row:  [e.e_t,  l e.n_t,  -e.t(s)] u - |e| delta <= -lambda V         (slack delta [m/s])

The slack enters scaled by |e|. With the plain V' <= -lambda V + delta, meeting the CLF costs
about W (lambda |e| / 2)^2 but relaxing it only p_delta (lambda V)^2 ~ e^4, so the QP relaxes it
more and more as e -> 0 and convergence stalls below |e| ~ sqrt(W / p_delta) (10 cm with the
default weights; measured: 3 cm left 15 s after a 2.4 m offset start). With |e| delta both
prices scale like e^2, V decays exponentially, and the row vanishes on the path (e = 0: 0 <= 0).
On a straight path q -> r(s) brings p onto it with the heading aligned (forward motion, v > 0);
on a circle of radius R the CG runs about l^2 / (2R) inside.

Elliptical barriers (eq. 4.22-4.25). Ego ellipse: centre p, semi-axes (a_e, b_e) along e_t and
n_t; boundary point P(phi) = p + R(theta) [a_e cos phi, b_e sin phi] for the boundary angle phi.
Obstacle j: centre c_j, semi-axes (a_j + m, b_j + m) (``margin_m`` added to both) at yaw psi_j,
M_j = R(psi_j) diag((a_j + m)^-2, (b_j + m)^-2) R(psi_j)'. The ellipse-to-ellipse "distance"
function and the barrier are

    f_j(phi; x, t) = (P(phi) - c_j)' M_j (P(phi) - c_j)      (> 1 where P is outside the obstacle)
    h_j(x, t)      = min over phi of f_j(phi; x, t)  -  1     (>= 0: no ego boundary point inside)

f_j(phi) is a trigonometric polynomial of degree 2 in phi (up to two local minima), so h_j is found
numerically: f_j on ``barrier_angle_samples`` equally spaced angles, then each of the (at most) two
lowest sampled local minima refined by a safeguarded Newton iteration on df/dphi = 0 inside the
bracket of its neighbouring samples (golden-section search where the bracket has no sign change),
the lower one kept. At the minimiser phi*, df/dphi = 0, so (envelope theorem) the gradient of h_j
is the partial gradient of f_j with phi held at phi*: with d = P(phi*) - c_j and J the rotation by
+90 deg,

    dh/dp = 2 M_j d,   dh/dtheta = 2 d' M_j J (P(phi*) - p),
    dh/dt = -2 d' M_j v_j + d' M_j' d,    M_j' = w_j (J M_j - M_j J)

(obstacle velocity v_j, yaw rate w_j, both known and constant over a step). CBF row (eq. 4.25,
relative degree 1, linear class-K function gamma h):

    [dh/dp . e_t,  dh/dtheta,  0] u  >=  -gamma h_j - dh/dt          (one row per obstacle)

h_j >= 0 also holds when the obstacle lies wholly inside the ego ellipse; that configuration
cannot be reached from a separated one without h_j crossing 0, so the barrier keeps the
separated configurations invariant. The margin inflates the semi-axes, which is not a uniform
distance (an ellipse's offset curve is not an ellipse).

QP (OSQP; variables xi = [v, w, v_s, delta], n = 4; m = 1 + max_obstacles + 3 rows):

    minimise    (u - u_ref)' H (u - u_ref) + p_delta delta^2,   H = diag(W_v, W_w, W_s)
    subject to  CLF row;  one CBF row per obstacle (rows scaled to unit norm);
                v_min <= v <= v_max,  |w| <= w_max,  0 <= v_s <= v_s,max   (``input_bounds_in_qp``)

u_ref = [v_d, kappa(s) v_d, v_d] (desired speed ``speed_ref_mps``, path curvature feed-forward):
the seed's cost u'Hu measured from the reference, since with u_ref = 0 the vehicle would not
move. OSQP is set up once: P = 2 diag(W_v, W_w, W_s, p_delta) is constant, A has a fixed pattern
(CLF row dense, CBF rows in columns v, w, identity rows for the bounds), and every step only
q, A's data, l and u change (``update`` in place); unused CBF rows have zero coefficients and
l = -inf. Warm starting is on (from u_ref after a fallback or ``reset()``). Polishing is off:
OSQP 1.1 prints a line to stdout on every solve whose polish finds no active constraint
(osqp/osqp#785, not silenced by ``verbose=False``), which is most solves away from obstacles;
ADMM runs to eps 1e-6 instead (inputs within about 2e-4 of the exact solution in the fig. 4.9
runs, 50-60 us per solve).

Saturation after the solve (the seed's): v, w, v_s are clipped to their bounds. With the bounds
in the QP (default) this only removes solver tolerance; with ``input_bounds_in_qp = False`` (the
seed's form) the QP is unbounded in u and the clip can cut the solution (debug ``saturated``).
Infeasible or failed solve (OSQP not solved, a row no input can satisfy, a solution that violates
a CBF row by more than ``feasibility_tol``, or non-finite input): the command is a stop, v = w = 0
and v_s = 0 (s held), flagged ``fallback = 1``.

Known limit. The barrier is instantaneous and the fallback a stop. An obstacle that closes in
on the side or the rear of the vehicle can make h fall faster than any admissible input raises
it at that instant: driving on (v <= ``speed_max_mps``) may even lower h, because f measures
distance in the obstacle's own, elongated metric, and turning is bounded by
``yaw_rate_max_radps``; the QP becomes infeasible and the stopped vehicle is hit. In
``fig_4_9_scenario`` this happens when the obstacle comes 2-3 s late, i.e. it would cross well
behind a unicycle that kept going (without the barriers the two stay clear): the barrier turns a
clear pass into a conflict, as the HOCBF filter's braking does (``hocbf_filter``, known limit 2).
The go / yield choice belongs to a planner above this controller.

Debug keys (floats): ``fallback``, ``qp_status`` (OSQP ``status_val``: 1 solved, 2 solved
inaccurate, 3 primal infeasible, ...; -1 non-finite input, -2 a row no input can satisfy),
``n_obstacles``, ``n_active_cbf``, ``min_h`` (least barrier value over the obstacles given, also
when ``barriers_enabled`` is off; 1e6 with none), ``barrier_angle_rad`` (its phi*), ``clf_value_m2`` (V),
``tracking_error_m`` (|e|), ``path_s_m`` (s before the step), ``slack`` (delta),
``speed_mps``, ``yaw_rate_radps``, ``path_speed_mps`` (the saturated command), ``saturated``,
``solve_time_us``.

``simulate_unicycle`` runs the closed loop on the exact unicycle flow; ``fig_4_9_scenario`` is
the seed's fig. 4.9 set-up (straight or circular path, an obstacle driving on a circle across it).

The unicycle model and the paths live in ``ecu.controllers.unicycle_model``, the obstacle
ellipses and the barrier numerics in ``ecu.controllers.ellipse_barrier``; their public names are
re-exported here.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import osqp
import scipy.sparse as sp

from ecu.controllers import check_finite_fields, params_from_dict
from ecu.controllers.ellipse_barrier import (EllipseBarrier, EllipseObstacle, circling_obstacle, distance_function,
                                             ellipse_around_rectangle, ellipse_barrier, obstacle_shape_matrix)
from ecu.controllers.unicycle_model import CircularPath, StraightPath, UnicycleCommand, UnicyclePath, unicycle_step
from ecu.interfaces import EgoState

_STATUS_BAD_INPUT = -1.0
_STATUS_UNSATISFIABLE_ROW = -2.0
_ROW_NORM_EPS = 1e-9
_NO_OBSTACLE_H = 1e6


# --------------------------------------------------------------------------------- configuration

@dataclass(frozen=True)
class ClfCbfUnicycleParams:
    """Configuration of :class:`ClfCbfUnicycleController`: geometry, CLF/CBF gains, weights,
    input limits, barrier numerics and solver settings (defaults: V = 5 m/s, the speed of table 4.3,
    which is the single-track model's table; the report gives no unicycle values)."""

    # reference
    speed_ref_mps: float = 5.0  # v_d
    lookahead_m: float = 1.0  # l: the CLF tracks p + l e_t
    # CLF V' <= -lambda V + delta
    clf_rate_1ps: float = 1.0
    # CBF h' >= -gamma h
    cbf_rate_1ps: float = 1.0
    barriers_enabled: bool = True  # False: no CBF rows (baseline runs)
    # ego ellipse (default: the least-area ellipse around the 4.8 m x 1.9 m footprint, L/sqrt2 x W/sqrt2)
    ego_semi_major_m: float = 3.4
    ego_semi_minor_m: float = 1.35
    margin_m: float = 0.3  # added to both semi-axes of every obstacle ellipse
    max_obstacles: int = 8
    max_range_m: float = 60.0  # obstacles whose bounding circles are farther apart are ignored
    # cost (u - u_ref)' diag(W_v, W_w, W_s) (u - u_ref) + p_delta delta^2
    weight_speed: float = 1.0
    weight_yaw_rate: float = 1.0
    weight_path_speed: float = 1.0
    weight_slack: float = 100.0
    # input limits (|delta_f| <= 0.7 rad at 5 m/s with L = 4 m gives |w| <= 1.05 rad/s)
    speed_min_mps: float = 0.0
    speed_max_mps: float = 10.0
    yaw_rate_max_radps: float = 1.0
    path_speed_max_mps: float = 10.0
    input_bounds_in_qp: bool = True
    # barrier numerics
    barrier_angle_samples: int = 64
    barrier_newton_iters: int = 30
    barrier_angle_tol_rad: float = 1e-11
    # solver
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    max_iter: int = 4000
    feasibility_tol: float = 1e-4  # accepted violation of a unit-norm CBF row

    def __post_init__(self) -> None:
        check_finite_fields(
            self,
            positive=("speed_ref_mps", "lookahead_m", "clf_rate_1ps", "cbf_rate_1ps", "ego_semi_major_m",
                      "ego_semi_minor_m", "max_obstacles", "max_range_m", "weight_speed", "weight_yaw_rate",
                      "weight_path_speed", "weight_slack", "speed_max_mps", "yaw_rate_max_radps",
                      "path_speed_max_mps", "barrier_newton_iters", "barrier_angle_tol_rad", "eps_abs",
                      "max_iter", "feasibility_tol"),
            non_negative=("margin_m", "eps_rel"))
        if self.speed_min_mps > self.speed_max_mps:
            raise ValueError("ClfCbfUnicycleParams.speed_min_mps must not exceed speed_max_mps")
        if self.ego_semi_minor_m > self.ego_semi_major_m:
            raise ValueError("ClfCbfUnicycleParams.ego_semi_minor_m must not exceed ego_semi_major_m")
        if self.barrier_angle_samples < 8:
            raise ValueError("ClfCbfUnicycleParams.barrier_angle_samples must be >= 8")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> "ClfCbfUnicycleParams":
        return params_from_dict(cls, values)


# --------------------------------------------------------------------------------- controller

@dataclass(frozen=True)
class QpRows:
    """The constraint rows of one step, before scaling, in xi = [v, w, v_s, delta].

    ``clf`` (4,) and ``clf_upper`` (the CLF row is clf . xi <= clf_upper); ``cbf`` (k, 2) over
    [v, w] and ``cbf_lower`` (k,) (cbf . [v, w] >= cbf_lower), k = 0 when ``barriers_enabled`` is
    off; ``barriers`` the barriers of all obstacles given (also when off, for the record)."""

    clf: np.ndarray
    clf_upper: float
    cbf: np.ndarray
    cbf_lower: np.ndarray
    barriers: tuple[EllipseBarrier, ...]
    clf_value_m2: float
    tracking_error_m: float


class ClfCbfUnicycleController:
    """CLF-CBF-QP path follower for the unicycle, solved with OSQP (module docstring)."""

    def __init__(self, params: ClfCbfUnicycleParams | Mapping[str, Any] | None = None) -> None:
        self.params = ClfCbfUnicycleParams.from_dict(params)
        self.n_vars = 4
        self.n_rows = 1 + self.params.max_obstacles + 3
        self._setup_qp()
        self._s: float | None = None

    # --- QP structure ----------------------------------------------------------------------
    def _setup_qp(self) -> None:
        """Set OSQP up once. P (4, 4) = 2 diag(W_v, W_w, W_s, p_delta), constant. A (m, 4) with
        the fixed pattern: row 0 (CLF) all four columns; rows 1..N (CBF) columns v, w; rows
        N+1..N+3 the identity on v, w, v_s. ``self._nz_rows``/``_nz_cols`` (nnz,) give the (row,
        column) of every CSC data entry, so ``Ax = A_dense[_nz_rows, _nz_cols]``."""
        p = self.params
        n_cbf = p.max_obstacles
        pattern = np.zeros((self.n_rows, self.n_vars), dtype=bool)
        pattern[0, :] = True
        pattern[1:1 + n_cbf, :2] = True
        pattern[1 + n_cbf:, :3] = np.eye(3, dtype=bool)
        A = sp.csc_matrix(pattern.astype(float))  # every structural entry is 1: none dropped
        self._nz_rows = A.indices.copy()
        self._nz_cols = np.repeat(np.arange(self.n_vars), np.diff(A.indptr))
        P = sp.csc_matrix(np.diag(self.cost_diagonal()))
        self._prob = osqp.OSQP()
        self._prob.setup(P, np.zeros(self.n_vars), A, np.full(self.n_rows, -np.inf), np.full(self.n_rows, np.inf),
                         verbose=False, polishing=False, warm_starting=True, eps_abs=p.eps_abs,
                         eps_rel=p.eps_rel, max_iter=p.max_iter)
        self._warm_from_reference = True

    def reset(self) -> None:
        self._s = None
        self._prob.warm_start(x=np.zeros(self.n_vars), y=np.zeros(self.n_rows))
        self._warm_from_reference = True

    @property
    def path_s_m(self) -> float | None:
        """The path parameter s (None before the first update after ``reset()``)."""
        return self._s

    # --- model pieces (the CLF-CBF problem, apart from the solver) ---------------------------
    def cost_diagonal(self) -> np.ndarray:
        """Diagonal (4,) of P = 2 diag(W_v, W_w, W_s, p_delta)."""
        p = self.params
        return 2.0 * np.array([p.weight_speed, p.weight_yaw_rate, p.weight_path_speed, p.weight_slack])

    def reference_input(self, path: UnicyclePath, s: float) -> np.ndarray:
        """u_ref (3,) = [v_d, kappa(s) v_d, v_d], the yaw rate clipped to its bound."""
        p = self.params
        w_ff = min(max(path.curvature(s) * p.speed_ref_mps, -p.yaw_rate_max_radps), p.yaw_rate_max_radps)
        return np.array([p.speed_ref_mps, w_ff, p.speed_ref_mps])

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (3,) of u = [v, w, v_s]."""
        p = self.params
        return (np.array([p.speed_min_mps, -p.yaw_rate_max_radps, 0.0]),
                np.array([p.speed_max_mps, p.yaw_rate_max_radps, p.path_speed_max_mps]))

    def select_obstacles(self, ego: EgoState, obstacles: Sequence[EllipseObstacle]) -> list[EllipseObstacle]:
        """Obstacles predicted to ``ego.t_s`` whose bounding circle lies within ``max_range_m`` of
        the ego's, nearest ``max_obstacles`` first."""
        p = self.params
        ranked = []
        for obs in obstacles:
            o = obs.predicted(ego.t_s)
            gap = math.hypot(o.x_m - ego.x_m, o.y_m - ego.y_m) - p.ego_semi_major_m - o.semi_major_m - p.margin_m
            if gap <= p.max_range_m:
                ranked.append((gap, o))
        ranked.sort(key=lambda item: item[0])
        return [o for _, o in ranked[:p.max_obstacles]]

    def barrier(self, ego: EgoState, obstacle: EllipseObstacle) -> EllipseBarrier:
        """h_j and its gradient for the ego pose and one (already predicted) obstacle."""
        p = self.params
        return ellipse_barrier((ego.x_m, ego.y_m, ego.yaw_rad), (p.ego_semi_major_m, p.ego_semi_minor_m),
                               obstacle, p.margin_m, p.barrier_angle_samples, p.barrier_newton_iters,
                               p.barrier_angle_tol_rad)

    def qp_rows(self, ego: EgoState, path: UnicyclePath, s: float,
                obstacles: Sequence[EllipseObstacle]) -> QpRows:
        """CLF row and one CBF row per obstacle (selected and predicted) at state (ego, s)."""
        p = self.params
        th = ego.yaw_rad
        e_t = np.array([math.cos(th), math.sin(th)])
        n_t = np.array([-e_t[1], e_t[0]])
        e = np.array([ego.x_m, ego.y_m]) + p.lookahead_m * e_t - path.point(s)
        V = 0.5 * float(e @ e)
        clf = np.array([e @ e_t, p.lookahead_m * (e @ n_t), -(e @ path.tangent(s)), -math.sqrt(2.0 * V)])
        barriers = tuple(self.barrier(ego, o) for o in obstacles)
        rowed = barriers if p.barriers_enabled else ()
        cbf = np.array([[b.dh_dp @ e_t, b.dh_dtheta] for b in rowed]).reshape(-1, 2)
        lower = np.array([-p.cbf_rate_1ps * b.h - b.dh_dt for b in rowed])
        return QpRows(clf, -p.clf_rate_1ps * V, cbf, lower, barriers, V, math.sqrt(2.0 * V))

    def qp_matrices(self, rows: QpRows, u_ref: np.ndarray) -> tuple[np.ndarray, ...]:
        """The QP in OSQP form, 1/2 xi'P xi + q'xi s.t. l <= A xi <= u: q (4,), A (m, 4) dense,
        l (m,), u (m,) (P from :meth:`cost_diagonal`). Row 0 is the CLF row, row 1 + j the CBF
        row of obstacle j, the last three the input bounds. The CLF row and the CBF rows are
        scaled to unit norm; a CBF row of (numerically) zero norm is left unused (the caller
        checks that it holds); unused rows have zero coefficients and l = -inf."""
        p = self.params
        n_cbf = p.max_obstacles
        q = np.zeros(self.n_vars)
        q[:3] = -self.cost_diagonal()[:3] * u_ref
        A = np.zeros((self.n_rows, self.n_vars))
        A[1 + n_cbf:, :3] = np.eye(3)
        lo = np.full(self.n_rows, -np.inf)
        hi = np.full(self.n_rows, np.inf)
        clf_norm = float(np.linalg.norm(rows.clf))
        if clf_norm > _ROW_NORM_EPS:  # else on the path: 0 <= 0, the row is left unused
            A[0, :] = rows.clf / clf_norm
            hi[0] = rows.clf_upper / clf_norm
        if len(rows.cbf_lower) > n_cbf:
            raise ValueError(f"{len(rows.cbf_lower)} CBF rows > max_obstacles {n_cbf}")
        norm = np.hypot(rows.cbf[:, 0], rows.cbf[:, 1])
        use = np.flatnonzero(norm > _ROW_NORM_EPS)
        A[1 + use, :2] = rows.cbf[use] / norm[use, None]
        lo[1 + use] = rows.cbf_lower[use] / norm[use]
        if p.input_bounds_in_qp:
            lo[1 + n_cbf:], hi[1 + n_cbf:] = self.input_bounds()
        return q, A, lo, hi

    # --- the controller ------------------------------------------------------------------------
    def update(self, ego: EgoState, path: UnicyclePath, obstacles: Sequence[EllipseObstacle],
               dt_s: float) -> tuple[UnicycleCommand, dict]:
        """One control step: the command for the next ``dt_s`` [s]; advances s by v_s dt."""
        p = self.params
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be finite and > 0, got {dt_s}")
        debug = {"fallback": 0.0, "qp_status": 0.0, "n_obstacles": 0.0, "n_active_cbf": 0.0,
                 "min_h": _NO_OBSTACLE_H, "barrier_angle_rad": 0.0, "clf_value_m2": 0.0,
                 "tracking_error_m": 0.0, "path_s_m": self._s if self._s is not None else 0.0, "slack": 0.0,
                 "speed_mps": 0.0, "yaw_rate_radps": 0.0, "path_speed_mps": 0.0, "saturated": 0.0,
                 "solve_time_us": 0.0}
        pose = (ego.t_s, ego.x_m, ego.y_m, ego.yaw_rad)
        if not all(math.isfinite(v) for v in pose):
            return self._fallback(debug, _STATUS_BAD_INPUT)
        for o in obstacles:
            if not all(math.isfinite(v) for v in (o.t_s, o.x_m, o.y_m, o.yaw_rad, o.vx_mps, o.vy_mps,
                                                  o.yaw_rate_radps, o.semi_major_m, o.semi_minor_m)) \
                    or o.semi_major_m <= 0.0 or o.semi_minor_m <= 0.0:
                return self._fallback(debug, _STATUS_BAD_INPUT)
        if self._s is None:
            th = ego.yaw_rad
            self._s = path.project(np.array([ego.x_m + p.lookahead_m * math.cos(th),
                                             ego.y_m + p.lookahead_m * math.sin(th)]))
        s = self._s
        selected = self.select_obstacles(ego, obstacles)
        rows = self.qp_rows(ego, path, s, selected)
        debug.update(path_s_m=s, n_obstacles=float(len(selected)), clf_value_m2=rows.clf_value_m2,
                     tracking_error_m=rows.tracking_error_m)
        if rows.barriers:
            j = int(np.argmin([b.h for b in rows.barriers]))
            debug.update(min_h=rows.barriers[j].h, barrier_angle_rad=rows.barriers[j].phi_rad)
        norm = np.hypot(rows.cbf[:, 0], rows.cbf[:, 1])
        if np.any((norm <= _ROW_NORM_EPS) & (rows.cbf_lower > 0.0)):
            return self._fallback(debug, _STATUS_UNSATISFIABLE_ROW)
        u_ref = self.reference_input(path, s)
        q, A, lo, hi = self.qp_matrices(rows, u_ref)
        Ax = A[self._nz_rows, self._nz_cols]
        t0 = time.perf_counter()
        self._prob.update(q=q, Ax=Ax, l=lo, u=hi)
        if self._warm_from_reference:
            self._prob.warm_start(x=np.append(u_ref, 0.0))
        res = self._prob.solve(raise_error=False)
        debug["solve_time_us"] = (time.perf_counter() - t0) * 1e6
        status = int(res.info.status_val)
        debug["qp_status"] = float(status)
        xi = np.asarray(res.x, dtype=float)
        ok = status in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE) \
            and xi.shape == (self.n_vars,) and bool(np.all(np.isfinite(xi)))
        if ok:
            u_lo, u_hi = self.input_bounds()
            u = np.clip(xi[:3], u_lo, u_hi)
            in_use = np.isfinite(lo[1:1 + p.max_obstacles])
            slack = A[1:1 + p.max_obstacles, :2][in_use] @ u[:2] - lo[1:1 + p.max_obstacles][in_use]
            ok = bool(np.all(slack >= -p.feasibility_tol))  # checked on the saturated command
        if not ok:
            return self._fallback(debug, float(status))
        self._warm_from_reference = False
        saturated = bool(np.any(np.abs(u - xi[:3]) > 1e-6 * (1.0 + np.abs(xi[:3]))))
        debug.update(n_active_cbf=float(np.count_nonzero(slack <= 10.0 * p.feasibility_tol)), slack=float(xi[3]),
                     speed_mps=float(u[0]), yaw_rate_radps=float(u[1]), path_speed_mps=float(u[2]),
                     saturated=float(saturated))
        self._s = s + float(u[2]) * dt_s
        return UnicycleCommand(float(u[0]), float(u[1])), debug

    def _fallback(self, debug: dict, status: float) -> tuple[UnicycleCommand, dict]:
        """Stop: v = w = 0, s held; the next solve warm starts from u_ref."""
        self._warm_from_reference = True
        debug.update(fallback=1.0, qp_status=status, speed_mps=0.0, yaw_rate_radps=0.0, path_speed_mps=0.0)
        return UnicycleCommand(0.0, 0.0), debug


# --------------------------------------------------------------------------------- closed loop

@dataclass
class UnicycleSimulation:
    """Closed-loop record, one entry per control step k (state at the start of the step):
    ``t_s`` (n,), ``state`` (n, 3) [x, y, theta], ``path_s_m`` (n,), ``command`` (n, 2) [v, w],
    ``min_h`` (n,), ``tracking_error_m`` (n,) (|e| of the CLF), ``cross_track_m`` (n,) (distance
    of the CG to the path point nearest to it), ``fallback`` (n,), ``debug`` (n dicts) and
    ``obstacles`` (n lists of the obstacles the controller was given)."""

    t_s: np.ndarray
    state: np.ndarray
    path_s_m: np.ndarray
    command: np.ndarray
    min_h: np.ndarray
    tracking_error_m: np.ndarray
    cross_track_m: np.ndarray
    fallback: np.ndarray
    debug: list = field(repr=False)
    obstacles: list = field(repr=False)


def simulate_unicycle(controller: ClfCbfUnicycleController, path: UnicyclePath,
                      obstacles_at: Callable[[float], Sequence[EllipseObstacle]], x0: Sequence[float],
                      t_end_s: float, dt_s: float = 0.01) -> UnicycleSimulation:
    """Run ``controller`` (reset first) on the exact unicycle flow from ``x0`` = (x, y, theta)
    for ``t_end_s`` at the control period ``dt_s``; ``obstacles_at(t)`` gives the obstacle list."""
    if not (dt_s > 0.0 and t_end_s > 0.0):
        raise ValueError("dt_s and t_end_s must be > 0")
    controller.reset()
    n = int(round(t_end_s / dt_s))
    t = np.arange(n) * dt_s
    state = np.zeros((n, 3))
    s_rec, cmd_rec = np.zeros(n), np.zeros((n, 2))
    min_h, err, cross, fb = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    debug, obs_rec = [], []
    x = np.asarray(x0, dtype=float)
    for k in range(n):
        state[k] = x
        obs = list(obstacles_at(t[k]))
        cmd, dbg = controller.update(EgoState(t[k], x[0], x[1], x[2], 0.0), path, obs, dt_s)
        s_rec[k], cmd_rec[k] = dbg["path_s_m"], (cmd.speed_mps, cmd.yaw_rate_radps)
        min_h[k], err[k], fb[k] = dbg["min_h"], dbg["tracking_error_m"], dbg["fallback"]
        cross[k] = float(np.linalg.norm(x[:2] - path.point(path.project(x[:2]))))
        debug.append(dbg)
        obs_rec.append(obs)
        x = unicycle_step(x, cmd, dt_s)
    return UnicycleSimulation(t, state, s_rec, cmd_rec, min_h, err, cross, fb, debug, obs_rec)



@dataclass(frozen=True)
class UnicycleScenario:
    """A closed-loop set-up for :func:`simulate_unicycle`."""

    path: UnicyclePath
    obstacles_at: Callable[[float], Sequence[EllipseObstacle]]
    x0: tuple[float, float, float]
    t_end_s: float


def fig_4_9_scenario(kind: str = "straight", speed_mps: float = 5.0, meet_ahead_m: float = 25.0,
                     lateness_s: float = 0.0, ccw: bool = False) -> UnicycleScenario:
    """Seed fig. 4.9: the unicycle starts at the origin heading +x and follows a straight path
    (along +x) or a circle of radius 30 m (clockwise about (0, -30), or counter-clockwise about
    (0, 30) if ``ccw``) at ``speed_mps`` while an obstacle ellipse (semi-axes 2.0 m x 1.0 m,
    car-sized) drives clockwise at 0.4 rad/s on a circle through the path points r(meet_ahead_m)
    and r(meet_ahead_m - 16 m), centred on r(meet_ahead_m - 8 m) (radius 8 m, 3.2 m/s on the
    straight path). Coming from ahead on the left, it crosses the path at the first point, from
    left to right, when the unicycle would reach it (plus ``lateness_s``) and moves off behind
    the unicycle; its other crossing lies behind the unicycle, 7.9 s earlier."""
    rate = -0.4  # rad/s, clockwise
    if kind == "straight":
        path: UnicyclePath = StraightPath((0.0, 0.0), 0.0)
    elif kind == "circle":
        path = CircularPath((0.0, 30.0), 30.0, -0.5 * math.pi, True) if ccw else \
            CircularPath((0.0, -30.0), 30.0, 0.5 * math.pi, False)
    else:
        raise ValueError(f"unknown fig. 4.9 scenario {kind!r}; known: 'straight', 'circle'")
    meet = path.point(meet_ahead_m)
    centre = path.point(meet_ahead_m - 8.0)
    radius = float(np.linalg.norm(meet - centre))
    phase_meet = math.atan2(meet[1] - centre[1], meet[0] - centre[0])
    t_meet = meet_ahead_m / speed_mps + lateness_s
    obstacles = circling_obstacle((float(centre[0]), float(centre[1])), radius, rate, phase_meet - rate * t_meet,
                                  (2.0, 1.0))
    return UnicycleScenario(path, obstacles, (0.0, 0.0, 0.0), t_meet + 12.0)


# with the names re-exported from ecu.controllers.unicycle_model and ecu.controllers.ellipse_barrier
__all__ = ["ClfCbfUnicycleParams", "ClfCbfUnicycleController", "EllipseObstacle", "EllipseBarrier",
           "UnicycleCommand", "StraightPath", "CircularPath", "QpRows", "ellipse_barrier",
           "ellipse_around_rectangle", "distance_function", "obstacle_shape_matrix", "unicycle_step",
           "simulate_unicycle", "UnicycleSimulation", "circling_obstacle", "fig_4_9_scenario",
           "UnicycleScenario"]
