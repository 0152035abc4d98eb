r"""HOCBF-QP safety filter (safety slot, "hocbf_qp") and the pass-through filter ("none").

The filter takes the nominal ``MotionCommand`` of the lateral and longitudinal controllers and
returns the command closest to it that keeps every tracked object at least
``min_distance_m + margin_m`` away from the ego footprint, in the sense of a high-order control
barrier function (HOCBF, seed ch. 4, eq. 4.27-4.37, here on the unicycle model 4.1-4.3).

Design model (unicycle at the ego reference point p = CG; state x = [p_x, p_y, psi, v]):

    p_x' = v cos(psi),   p_y' = v sin(psi),   psi' = w,   v' = a,        input u = [a, w]

with e = [cos psi, sin psi] (heading) and n = [-sin psi, cos psi] (left normal).

Circle covers. The ego footprint (``ego_length_m`` x ``ego_width_m``, centred on p) is covered by
n_e circles on its long axis, at offsets s_k = -L/2 + (k + 1/2) L/n_e, radius
r_e = sqrt((L / 2n_e)^2 + (W/2)^2) (n_e = 1: the circumscribed circle, r_e = half diagonal). Each
object footprint (length x width, yaw psi_o, predicted at constant velocity v_o to the ego's time
with ``TrackedObject.predicted``) is covered the same way along its longer side by
n_o = clamp(ceil(long / short), 1, ``max_object_circles``) circles of radius r_o at centres q_j.
Footprints lie inside their covers, so the distance between covers is a lower bound of the
footprint distance. For every pair (k, j), with c_k = p + s_k e and r = c_k - q_j:

    h     = r.r - D^2,            D = r_e + r_o + min_distance_m + margin_m
    h'    = 2 r.(c_k' - v_o),     c_k' = v e + s_k w_m n
    h''   = 2 |c_k' - v_o|^2 + 2 r.(a e + v w n) - 2 s_k w_m^2 (r.e)
    HOCBF:  h'' + (alpha_1 + alpha_2) h' + alpha_1 alpha_2 h >= 0

(psi_0 = h, psi_1 = h' + alpha_1 h, psi_2 = psi_1' + alpha_2 psi_1 >= 0, linear class-K
functions.) This is linear in u:

    [2 r.e,  2 v r.n] u  >=  -(2 |c_k' - v_o|^2 - 2 s_k w_m^2 r.e + (alpha_1 + alpha_2) h' + alpha_1 alpha_2 h)

Optional path sweep (``path_horizon_s`` = T_p > 0, default 0 = the plain circles above): each
object circle is replaced by the capsule it sweeps in the next T_p seconds, i.e. q_j is replaced by
the nearest point m = q_j + v_o tau* of its path, tau* = clamp((c_k - q_j).v_o / |v_o|^2, 0, T_p),
so the ego also keeps clear of where the object is about to be. At the two ends of the capsule m
moves with v_o and the equations above hold with r = c_k - m; along the side only the motion across
the path changes h, so there c_k' - v_o is replaced by its component normal to v_o,
(I - v_o v_o'/|v_o|^2)(c_k' - v_o), in h' and h''. The object's motion does not depend on u, so the
relative degree is unchanged.

Relative degree. For the centre circle (s_k = 0) the barrier has relative degree 2 in both a and
w, and the constraint above is exact. An offset circle (s_k != 0) moves with the yaw rate itself,
so strictly its barrier has relative degree 1 in w; here the measured yaw rate w_m
(``EgoState.yaw_rate_radps``) is taken as the present yaw rate in c_k' and the yaw acceleration
term 2 s_k w' (r.n) is dropped from h'', which keeps every constraint of the relative-degree-2 form
and linear in u. The dropped term vanishes at constant yaw rate and is small next to the margin at
the yaw rates the filter allows; ``ego_circles = 1`` gives the formally exact (but laterally
conservative, r_e = 2.58 m instead of 1.24 m) single-circle barrier.

QP (OSQP; n = 2 variables, m = 2 + max_objects * n_e * max_object_circles constraints):

    minimise    W_a (a - a_nom)^2 + W_w (w - w_nom)^2,      W_w = weight_yaw_rate + weight_lat_accel v^2
    subject to  a_min <= a <= a_max,  |w| <= w_max(v) = min(v tan(delta_max) / L, mu g / v),
                G_i u >= b_i  (one row per circle pair, rows scaled to unit norm)

OSQP solves it in the scaled variable z = S u, S = diag(1, sqrt(W_w / W_a)), where the cost is
isotropic: ``1/2 z'Pz + q'z`` with P = 2 W_a I_2 (2x2, upper triangle), q = -2 W_a S u_nom (2,),
A (m x 2) = [I_2; G S^-1] with a fixed dense pattern (barrier rows scaled to unit norm), l, u (m,)
(the bounds scaled by S); W_w is about 10^3 W_a at speed, and the scaling keeps ADMM from
crawling on the badly conditioned cost. The W_w schedule prices a change of lateral acceleration
(v dw) ``weight_lat_accel / weight_accel`` times as high as the same change of longitudinal
acceleration, so the filter brakes rather than swerves. The nominal yaw rate is
w_nom = v tan(delta_nom) / L. The solver is set up once; every tick only the data vectors change
(``update(Px, q, Ax, l, u)``); unused rows have zero coefficients and l = -inf. Warm starting is
on (from the previous solution; from the nominal after pass-through ticks).

Pass-through: if the nominal command satisfies every barrier row it is returned unchanged (the
same object) and no QP is solved. Otherwise the QP solution is saturated to the input bounds and
w is turned back into a steering angle (``steer_from_yaw_rate``; the nominal angle is kept when w
was not changed). Fallback: if the QP is infeasible, the solver fails or returns a point that
violates the rows, or an input is not finite, the output is maximum braking (``a_min``) with the
*nominal* steering angle held (clamped to ``steer_max_rad``, 0 if it is not finite), flagged
``fallback = 1``. This differs from ``hoclf_hocbf_qp``, which holds the *measured* angle: this
filter's unicycle model has no steering state and it reads no measured steering angle
(``ecu.controllers.safety_filter``; pinned by tests/ecu/test_safety_filter.py).

What the two safety filters share -- the common parameters (``SafetyFilterParams``), circle covers,
object selection, input check, acceleration bounds and the fallback command -- is defined once in
``ecu.controllers.safety_filter``.

Tuning (defaults). alpha_1 = alpha_2 = 1.5 1/s, margin_m = 0.3 m. Against a bicyclist
(1.8 m x 0.6 m, 5 m/s) crossing at right angles in front of the ego approaching at 10 m/s, the
closed loop (pure pursuit + speed PI + this filter on a kinematic single-track plant with 0.1 s
acceleration lag, tests/ecu/test_ecu_hocbf_closed_loop.py) starts braking when the bicyclist is
28 m away and keeps 4.2 m of footprint distance at a peak of 4.5 m/s^2 when the two would meet
exactly (without the filter they collide). Over bicyclist arrivals from 2 s early to 1.5 s late
(sweep without the lag) it keeps >= 3.2 m at <= 5.4 m/s^2, at 15 m/s >= 3.2 m at <= 6.4 m/s^2
(braking from about 37 m). A pedestrian standing in the lane is stopped for 2.85 m before it from
10 m/s (peak 3.8 m/s^2) and 15 m/s (peak 5.5 m/s^2). Larger gains brake later and harder
(2.0: about 6.6 m/s^2, 2.5: a_min reached, 3.0: infeasible ticks), smaller ones earlier
(1.0: from 40 m).

Known limits. (1) The barrier is a distance-rate rule, not a prediction: an object passed with
closing speed u at lateral centre distance Y makes the filter brake unless
Y^2 >= D^2 + 2 u^2 / (alpha_1 alpha_2) (about 6.2 m for u = 5 m/s with the defaults; parallel
objects at equal speed need only Y >= D, about 4 m for a bicyclist). (2) With braking-only
avoidance and no reversing, a crossing object that would arrive about 2 s after the ego has passed
(a lateness window about 0.5 s wide: 1.75-2.25 s at 10 m/s, 2.25-2.5 s at 15 m/s for the bicyclist
above) makes the filter brake the ego to a stop just short of the object's path, where the fallback
then holds it: the filter turns a clear pass into a conflict.
``path_horizon_s`` moves that window later (by T_p) but does not close it; the go / yield decision
belongs to the decision layer above this filter.

Debug keys (floats): ``intervened`` (1 when the command was changed: QP or fallback),
``fallback``, ``qp_status`` (0 no QP needed, OSQP ``status_val`` otherwise: 1 solved,
2 solved inaccurate, 3 primal infeasible, ...; -1 non-finite input, -2 a row no input can
satisfy), ``n_objects`` (objects considered), ``n_constraints`` (barrier rows in use),
``n_active`` (rows binding at the QP solution), ``min_h_m2``, ``min_distance_est_m`` (least
circle-cover distance, a lower bound of the footprint distance; both capped at ``max_range_m``
when no object is considered), ``solve_time_us`` (wall time of OSQP update + solve),
``yaw_rate_nom_radps``, ``yaw_rate_cmd_radps``, ``yaw_rate_max_radps``, ``accel_mps2``,
``steer_rad``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from ecu.actuation import steer_from_yaw_rate, yaw_rate_from_steer
from ecu.controllers import params_from_dict
from ecu.controllers.safety_filter import (ROW_NORM_EPS, STATUS_BAD_INPUT, STATUS_NO_QP, STATUS_UNSATISFIABLE_ROW,
                                           QpSafetyFilter, SafetyFilterParams, circle_cover, object_circle_covers,
                                           object_circle_lists)
from ecu.interfaces import EgoState, MotionCommand, Route, TrackedObject

_STATUS_EXACT_INFEASIBLE = -4.0  # solver "exact": no input meets every row


@dataclass(frozen=True)
class HocbfParams(SafetyFilterParams):
    """Configuration of :class:`HocbfSafetyFilter`: the fields both safety filters have
    (:class:`~ecu.controllers.safety_filter.SafetyFilterParams`: safety distance, gains, geometry,
    acceleration limits, W_a and the lateral-acceleration weight, OSQP settings) and its own below."""

    # T_p: each object circle is swept along its constant-velocity path for this long (0: plain circles)
    path_horizon_s: float = 0.0
    # vehicle and steering limits (unicycle: the yaw rate bound and w <-> steering angle)
    wheelbase_m: float = 4.0
    steer_max_rad: float = 0.7
    friction_coeff: float = 0.9
    gravity_mps2: float = 9.81
    steer_min_speed_mps: float = 0.5  # speed floor of the yaw rate -> steering conversion
    # cost: W_w = weight_yaw_rate + weight_lat_accel v^2
    weight_yaw_rate: float = 1.0
    # solver: "osqp" (ADMM, warm-started, data updated in place) or "exact" (ecu.controllers.qp2d:
    # the projection onto the constraint polygon, no iterations: no tail in the solve time)
    solver: str = "exact"
    # the exact solver's implementation: "c" (qp2d.c, compiled once), "numpy", or "auto" (c when
    # it can be compiled here, else numpy with a warning); both give the same solution
    exact_backend: str = "auto"

    def __post_init__(self) -> None:
        self._check(positive=("wheelbase_m", "steer_max_rad", "friction_coeff", "gravity_mps2", "steer_min_speed_mps"),
                    non_negative=("path_horizon_s", "weight_yaw_rate"))
        if self.steer_max_rad >= math.pi / 2:
            raise ValueError("HocbfParams.steer_max_rad must be < pi/2")
        if self.solver not in ("osqp", "exact"):
            raise ValueError(f"HocbfParams.solver must be 'osqp' or 'exact', got {self.solver!r}")
        if self.exact_backend not in ("auto", "c", "numpy"):
            raise ValueError(f"HocbfParams.exact_backend must be 'auto', 'c' or 'numpy', got {self.exact_backend!r}")
        if self.weight_yaw_rate == 0.0 and self.weight_lat_accel == 0.0:
            raise ValueError("HocbfParams: weight_yaw_rate and weight_lat_accel must not both be 0")


@dataclass(frozen=True)
class BarrierRows:
    """The HOCBF rows ``G u >= b`` of one tick, before scaling.

    Shapes (k = number of circle pairs in use): ``G`` (k, 2), ``b`` (k,), ``h`` (k,) barrier
    values [m^2], ``distance_m`` (k,) circle-to-circle distances [m], ``object_index`` (k,) index
    into the considered objects, ``n_objects`` objects considered.
    """

    G: np.ndarray
    b: np.ndarray
    h: np.ndarray
    distance_m: np.ndarray
    object_index: np.ndarray
    n_objects: int


class HocbfSafetyFilter(QpSafetyFilter):
    """HOCBF-QP safety filter solved with OSQP (see the module docstring for the formulation)."""

    def __init__(self, params: HocbfParams | Mapping[str, Any] | None = None) -> None:
        self.params = p = HocbfParams.from_dict(params)
        self.steer_max_rad = p.steer_max_rad
        self._ego_offsets, self._ego_radius = circle_cover(p.ego_length_m, p.ego_width_m, p.ego_circles)
        self._ego_offsets_m = self._ego_offsets.tolist()   # the same offsets as floats, for the per-circle loops
        self._two_s_pairs: dict[int, np.ndarray] = {}    # m -> 2 s_k per pair (barrier_rows)
        self._rows_per_object = p.ego_circles * p.max_object_circles
        self.n_rows = 2 + p.max_objects * self._rows_per_object
        self._setup_qp()
        self._exact_qp = None  # qp2d.FilterQp when the exact solver runs compiled
        if p.solver == "exact" and p.exact_backend != "numpy":
            from ecu.controllers import qp2d
            if p.exact_backend == "c" or qp2d.compiled_available():
                try:
                    self._exact_qp = qp2d.FilterQp(self.n_rows - 2)
                except qp2d.CompiledQpError as exc:
                    raise ValueError(f"HocbfParams.exact_backend = 'c': {exc}") from exc
        self.exact_backend = "c" if self._exact_qp is not None else "numpy"

    # --- QP structure -----------------------------------------------------------------------
    def _setup_qp(self) -> None:
        """Set OSQP up once with the fixed pattern: P (2x2 diagonal), A (m x 2) = [I_2; Gz] dense
        (Gz: the barrier rows in the scaled variable z, see ``_assemble``).

        CSC data order of A: column 0 = [1 (row 0), Gz[:, 0] (rows 2..m-1)], column 1 =
        [1 (row 1), Gz[:, 1] (rows 2..m-1)], so ``Ax = concat(1, Gz0, 1, Gz1)`` of length 2 (m - 1).
        The placeholders are ones so that no structural entry is dropped as an explicit zero.
        """
        m = self.n_rows
        k = m - 2
        self._Ax = np.zeros(2 * (k + 1))
        self._Ax[0] = 1.0
        self._Ax[k + 1] = 1.0
        self._l = np.full(m, -np.inf)
        self._u = np.full(m, np.inf)
        self._prob = None
        self._warm_from_nominal = True
        if self.params.solver != "osqp":
            return   # OSQP and scipy.sparse cost 0.23 s of the ECU's start-up; the exact solver needs neither
        import osqp
        import scipy.sparse as sp
        P = sp.csc_matrix((np.ones(2), np.array([0, 1]), np.array([0, 1, 2])), shape=(2, 2))
        rows = np.arange(2, m)
        indices = np.concatenate(([0], rows, [1], rows))
        indptr = np.array([0, k + 1, 2 * (k + 1)])
        A = sp.csc_matrix((np.ones(2 * (k + 1)), indices, indptr), shape=(m, 2))
        l0 = np.full(m, -np.inf)
        u0 = np.full(m, np.inf)
        self._prob = osqp.OSQP()
        p = self.params
        self._prob.setup(P, np.zeros(2), A, l0, u0, verbose=False, polishing=True, warm_starting=True,
                         eps_abs=p.eps_abs, eps_rel=p.eps_rel, max_iter=p.max_iter)
        self._osqp_solved = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)

    def reset(self) -> None:
        if self._prob is not None:
            self._prob.warm_start(x=np.zeros(2), y=np.zeros(self.n_rows))
        self._warm_from_nominal = True

    # --- model pieces -------------------------------------------------------------------------
    def input_bounds(self, speed_mps: float) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (2,) of u = [a, w] at ``speed_mps``."""
        w_max = self._yaw_rate_max(speed_mps)
        a_min, a_max = self.accel_bounds()
        return np.array([a_min, -w_max]), np.array([a_max, w_max])

    def _yaw_rate_max(self, speed_mps: float) -> float:
        """w_max(v) = min(v tan(delta_max) / L, mu g / v) [rad/s], the bound of |w|."""
        p = self.params
        v = abs(speed_mps)
        w_max = v * math.tan(p.steer_max_rad) / p.wheelbase_m
        if v > 0.0:
            w_max = min(w_max, p.friction_coeff * p.gravity_mps2 / v)
        return w_max

    def weights(self, speed_mps: float) -> np.ndarray:
        """Cost weights (2,) [W_a, W_w] at ``speed_mps``."""
        return np.array([self.params.weight_accel, self._yaw_rate_weight(speed_mps)])

    def _yaw_rate_weight(self, speed_mps: float) -> float:
        """W_w = W_yaw + W_lat v^2 (v^2 w^2 is the lateral acceleration's square)."""
        p = self.params
        return p.weight_yaw_rate + p.weight_lat_accel * speed_mps ** 2

    def cost(self, speed_mps: float, u_nom: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """OSQP cost data in the scaled variable z = S u, S = diag(1, sqrt(W_w / W_a)).

        Returns Px (2,) (the diagonal of P = 2 W_a I), q (2,) = -2 W_a S u_nom and the scaling
        diag(S) (2,). In z the cost is isotropic, which keeps ADMM well conditioned although W_w
        is about 10^3 W_a at speed."""
        w = self.weights(speed_mps)
        scale = self._z_scale(speed_mps)
        return np.full(2, 2.0 * w[0]), -2.0 * w[0] * scale * u_nom, scale

    def _z_scale(self, speed_mps: float) -> np.ndarray:
        """diag(S) (2,) = [1, sqrt(W_w / W_a)] (the exact solver needs only this part of the cost)."""
        return np.array([1.0, math.sqrt(self._yaw_rate_weight(speed_mps) / self.params.weight_accel)])

    def object_circles(self, objects: Sequence[TrackedObject]) -> tuple[np.ndarray, ...]:
        """Circle covers of ``objects`` (see :func:`object_circle_covers`)."""
        return object_circle_covers(objects, self.params.max_object_circles)

    def barrier_rows(self, ego: EgoState, objects: Sequence[TrackedObject]) -> BarrierRows:
        """HOCBF rows ``G u >= b`` for every (ego circle, object circle) pair of ``objects``
        (already predicted and selected); see the module docstring for the equations.

        Row order: ego circle major, object circles (in object order) minor, i.e. row
        k * M + j pairs ego circle k with object circle j.

        This runs every frame, so numpy's per-call cost counts: the per-circle numbers are floats,
        the per-pair ones array operations with the equations' elementwise order (the same bits as
        the plain array form), and the dot products stay numpy's einsum and matmul, whose
        summation (BLAS, FMA) a loop of floats would not repeat bit for bit."""
        p = self.params
        psi, v, w_m = ego.yaw_rad, ego.speed_mps, ego.yaw_rate_radps
        centres, vels, radii, obj_idx = object_circle_lists(objects, p.max_object_circles)
        n_e, m = len(self._ego_offsets), len(radii)
        if m == 0:
            z = np.zeros(0)
            return BarrierRows(np.zeros((0, 2)), z, z, z, np.zeros(0, dtype=int), 0)
        cos_psi, sin_psi = math.cos(psi), math.sin(psi)
        e = np.array([cos_psi, sin_psi])
        n = np.array([-sin_psi, cos_psi])
        # ego circles: centres c_k = p + s_k e and velocities c_k' = v e + s_k w_m n, flat [x_0, y_0, ...]
        c, c_dot = [], []
        for s_k in self._ego_offsets_m:
            c += (ego.x_m + s_k * cos_psi, ego.y_m + s_k * sin_psi)
            c_dot += (v * cos_psi + (s_k * w_m) * -sin_psi, v * sin_psi + (s_k * w_m) * cos_psi)
        # the pairs' r = c_k - q_j and dv = c_k' - v_o, stacked as A = [r, r, dv] and B = [r, dv, dv]
        # so that one subtraction each and one einsum give r.r, r.dv and dv.dv (3 k, 2)
        k = n_e * m
        pair_a = (np.array(c + c + c_dot).reshape(3, n_e, 1, 2)
                  - np.array(centres + centres + vels).reshape(3, 1, m, 2)).reshape(-1, 2)
        pair_b = (np.array(c + c_dot + c_dot).reshape(3, n_e, 1, 2)
                  - np.array(centres + vels + vels).reshape(3, 1, m, 2)).reshape(-1, 2)
        dots = np.einsum("ij,ij->i", pair_a, pair_b)
        r_now, dv = pair_a[:k], pair_b[k:2 * k]
        rr_now = dots[:k]
        r = r_now
        if p.path_horizon_s > 0.0:
            v_o = np.array(vels).reshape(-1, 2)
            v_pair = np.tile(v_o, (n_e, 1))
            # nearest point of each object circle's path q_j + v_o tau, tau in [0, T_p]
            speed2 = np.einsum("ij,ij->i", v_pair, v_pair)
            moving = speed2 > 1e-12
            tau = np.zeros(len(speed2))
            tau[moving] = np.clip(np.einsum("ij,ij->i", r_now[moving], v_pair[moving]) / speed2[moving],
                                  0.0, p.path_horizon_s)
            r = r_now - tau[:, None] * v_pair
            inner = (tau > 0.0) & (tau < p.path_horizon_s)
            # inside the swept segment only the motion across the path changes h
            dv[inner] -= (np.einsum("ij,ij->i", dv[inner], v_pair[inner]) / speed2[inner])[:, None] * v_pair[inner]
            rr, r_dv, dv_dv = (np.einsum("ij,ij->i", a, b) for a, b in ((r, r), (r, dv), (dv, dv)))
        else:
            rr, r_dv, dv_dv = rr_now, dots[k:2 * k], dots[2 * k:]
        # per object circle: D = r_e + r_o + min_distance + margin (left to right, as the array sum)
        d_sq = []
        for r_o in radii:
            d_m = self._ego_radius + r_o + p.min_distance_m + p.margin_m
            d_sq.append(d_m * d_m)
        r_e = r @ e
        h = rr - np.array(d_sq * n_e)  # the pairs' D^2, tiled over the ego circles
        h_dot = 2.0 * r_dv
        drift = 2.0 * dv_dv - self._two_s_pair(m) * w_m ** 2 * r_e
        a1, a2 = p.alpha1_1ps, p.alpha2_1ps
        G = np.empty((k, 2))
        np.multiply(2.0, r_e, out=G[:, 0])
        np.multiply(2.0 * v, r @ n, out=G[:, 1])
        b = -(drift + (a1 + a2) * h_dot + a1 * a2 * h)
        dist = np.sqrt(rr_now) - self._ego_radius - np.array(radii * n_e)
        return BarrierRows(G, b, h, dist, np.array(obj_idx * n_e), len(objects))

    def _two_s_pair(self, m: int) -> np.ndarray:
        """2 s_k of each pair's ego circle (n_e * m,), made once per number m of object circles."""
        two_s = self._two_s_pairs.get(m)
        if two_s is None:
            two_s = self._two_s_pairs[m] = 2.0 * np.repeat(self._ego_offsets, m)
        return two_s

    def _assemble(self, rows: BarrierRows, lo: np.ndarray, hi: np.ndarray, scale: np.ndarray) -> int:
        """Write the rows, in z = S u, into the fixed-pattern data Ax (2(m-1),), l (m,), u (m,);
        returns the number of rows in use. Barrier rows G S^-1 are scaled to unit norm; rows of
        (numerically) zero norm are left out (the caller has checked that they hold)."""
        k_max = self.n_rows - 2
        self._Ax[1:k_max + 1] = 0.0
        self._Ax[k_max + 2:] = 0.0
        self._l[:] = -np.inf
        self._u[:] = np.inf
        self._l[:2], self._u[:2] = lo * scale, hi * scale
        Gz = rows.G / scale
        norm = np.hypot(Gz[:, 0], Gz[:, 1])
        use = norm > ROW_NORM_EPS
        G = Gz[use] / norm[use, None]
        b = rows.b[use] / norm[use]
        k = len(b)
        self._Ax[1:k + 1] = G[:, 0]
        self._Ax[k_max + 2:k_max + 2 + k] = G[:, 1]
        self._l[2:2 + k] = b
        return k

    # --- the filter ---------------------------------------------------------------------------
    def update(self, ego: EgoState, nominal: MotionCommand, objects: Sequence[TrackedObject],
               route: Route | None = None) -> tuple[MotionCommand, dict]:
        """``route`` is not used (``ecu.interfaces.SafetyFilter``)."""
        p = self.params
        v = ego.speed_mps
        debug = {"intervened": 0.0, "fallback": 0.0, "qp_status": STATUS_NO_QP, "n_objects": 0.0,
                 "n_constraints": 0.0, "n_active": 0.0, "min_h_m2": p.max_range_m ** 2,
                 "min_distance_est_m": p.max_range_m, "solve_time_us": 0.0, "yaw_rate_nom_radps": 0.0,
                 "yaw_rate_cmd_radps": 0.0, "yaw_rate_max_radps": 0.0,
                 "accel_mps2": nominal.accel_mps2, "steer_rad": nominal.steer_rad}
        if not self.inputs_finite(ego, nominal, objects):
            return self._fallback(nominal, debug, STATUS_BAD_INPUT)
        selected = self.select_objects(ego, objects)
        w_nom = yaw_rate_from_steer(nominal.steer_rad, v, p.wheelbase_m)
        w_max = self._yaw_rate_max(v)
        debug.update(yaw_rate_nom_radps=w_nom, yaw_rate_cmd_radps=w_nom, yaw_rate_max_radps=w_max)
        if not selected:  # no barrier rows: the nominal command holds (the frame's most common case)
            return nominal, debug
        rows = self.barrier_rows(ego, selected)
        u_nom = np.array([nominal.accel_mps2, w_nom])
        debug.update(n_objects=float(rows.n_objects), n_constraints=float(len(rows.b)))
        debug["min_h_m2"] = float(rows.h.min())
        debug["min_distance_est_m"] = float(rows.distance_m.min())
        if (rows.G @ u_nom >= rows.b).all():
            return nominal, debug

        debug["intervened"] = 1.0
        norm = np.hypot(rows.G[:, 0], rows.G[:, 1])
        if ((norm <= ROW_NORM_EPS) & (rows.b > 0.0)).any():
            return self._fallback(nominal, debug, STATUS_UNSATISFIABLE_ROW)
        lo, hi = self.input_bounds(v)
        if p.solver == "exact":
            return self._finish_exact(rows, lo, hi, self._z_scale(v), u_nom, w_nom, v, nominal, debug)
        Px, q, scale = self.cost(v, u_nom)
        k = self._assemble(rows, lo, hi, scale)
        t0 = time.perf_counter()
        self._prob.update(Px=Px, q=q, Ax=self._Ax, l=self._l, u=self._u)
        if self._warm_from_nominal:
            self._prob.warm_start(x=np.clip(u_nom, lo, hi) * scale)
        res = self._prob.solve(raise_error=False)
        debug["solve_time_us"] = (time.perf_counter() - t0) * 1e6
        status = int(res.info.status_val)
        debug["qp_status"] = float(status)
        z = np.asarray(res.x, dtype=float)
        ok = status in self._osqp_solved \
            and z.shape == (2,) and bool(np.all(np.isfinite(z)))
        if ok:
            x = np.clip(z / scale, lo, hi)
            g = self._rows_view(k)
            slack = g @ (x * scale) - self._l[2:2 + k]
            ok = bool(np.all(slack >= -p.feasibility_tol))
        if not ok:
            self._warm_from_nominal = True
            return self._fallback(nominal, debug, float(status))
        self._warm_from_nominal = False
        return self._command(x, slack, w_nom, v, nominal, debug)

    def _finish_exact(self, rows: BarrierRows, lo: np.ndarray, hi: np.ndarray, scale: np.ndarray,
                      u_nom: np.ndarray, w_nom: float, v: float, nominal: MotionCommand,
                      debug: dict) -> tuple[MotionCommand, dict]:
        """The same QP solved exactly (``ecu.controllers.qp2d``): the input bounds become four
        more rows of the polygon; an empty polygon is the fallback (status -4)."""
        p = self.params
        if self._exact_qp is not None:  # the same steps, compiled (qp2d.c qp2d_filter_solve)
            t0 = time.perf_counter()
            res, out = self._exact_qp.solve(rows.G, rows.b, scale, lo, hi, u_nom, ROW_NORM_EPS, p.feasibility_tol)
            debug["solve_time_us"] = (time.perf_counter() - t0) * 1e6
            debug["qp_candidates"] = float(res if res >= 0 else -res - 1)
            if res < 0 or not out[3] >= -p.feasibility_tol:
                return self._fallback(nominal, debug, _STATUS_EXACT_INFEASIBLE)
            debug["qp_status"] = 1.0
            debug["n_active"] = out[2]
            return self._command(np.array((out[0], out[1])), None, w_nom, v, nominal, debug)
        from ecu.controllers.qp2d import project_onto_polygon
        Gz = rows.G / scale
        norm = np.hypot(Gz[:, 0], Gz[:, 1])
        use = norm > ROW_NORM_EPS
        G, b = Gz[use] / norm[use, None], rows.b[use] / norm[use]
        lo_z, hi_z = lo * scale, hi * scale
        A = np.vstack((G, [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]))
        c = np.concatenate((b, [lo_z[0], -hi_z[0], lo_z[1], -hi_z[1]]))
        t0 = time.perf_counter()
        z, checked = project_onto_polygon(u_nom * scale, A, c)
        debug["solve_time_us"] = (time.perf_counter() - t0) * 1e6
        debug["qp_candidates"] = float(checked)
        if z is None:
            return self._fallback(nominal, debug, _STATUS_EXACT_INFEASIBLE)
        debug["qp_status"] = 1.0
        x = np.clip(z / scale, lo, hi)
        slack = G @ (x * scale) - b
        if not np.all(slack >= -p.feasibility_tol):
            return self._fallback(nominal, debug, _STATUS_EXACT_INFEASIBLE)
        return self._command(x, slack, w_nom, v, nominal, debug)

    def _command(self, x: np.ndarray, slack: np.ndarray | None, w_nom: float, v: float, nominal: MotionCommand,
                 debug: dict) -> tuple[MotionCommand, dict]:
        """The solved u = [a, w] as a command: w back to a steering angle (the nominal angle kept
        when w was not changed), clamped; ``slack`` (rows' margins) counts the binding rows."""
        p = self.params
        if slack is not None:  # else the caller has counted them
            debug["n_active"] = float(np.count_nonzero(slack <= 10.0 * p.feasibility_tol))
        a_cmd, w_cmd = float(x[0]), float(x[1])
        if abs(w_cmd - w_nom) <= 1e-6 * (1.0 + abs(w_nom)):
            steer = nominal.steer_rad
        else:
            steer = steer_from_yaw_rate(w_cmd, v, p.wheelbase_m, p.steer_min_speed_mps)
        steer = self.clamp_steer(steer)
        debug.update(yaw_rate_cmd_radps=w_cmd, accel_mps2=a_cmd, steer_rad=steer)
        return MotionCommand(a_cmd, steer), debug

    def _rows_view(self, k: int) -> np.ndarray:
        """The first k scaled barrier rows (k, 2) as written into Ax."""
        k_max = self.n_rows - 2
        return np.column_stack((self._Ax[1:k + 1], self._Ax[k_max + 2:k_max + 2 + k]))

    def _fallback(self, nominal: MotionCommand, debug: dict, status: float) -> tuple[MotionCommand, dict]:
        """Maximum braking with the *nominal* steering angle held (clamped; 0 if not finite): the
        unicycle model has no steering state and the filter reads no measured angle
        (``ecu.controllers.safety_filter``, "Fallback")."""
        return self.fallback_command(nominal.steer_rad, debug, status)


@dataclass(frozen=True)
class PassThroughParams:
    """The pass-through filter has no parameters."""

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> "PassThroughParams":
        return params_from_dict(cls, values)


class PassThroughSafetyFilter:
    """Safety slot "none": returns the nominal command unchanged (for baselines and A/B runs)."""

    def __init__(self, params: PassThroughParams | Mapping[str, Any] | None = None) -> None:
        self.params = PassThroughParams.from_dict(params)

    def reset(self) -> None:
        pass

    def update(self, ego: EgoState, nominal: MotionCommand, objects: Sequence[TrackedObject],
               route: Route | None = None) -> tuple[MotionCommand, dict]:
        return nominal, {"intervened": 0.0, "fallback": 0.0}
