r"""The report's HOCLF-HOCBF-QP on its 5-DOF linear single-track model (safety slot, "report_hoclf_hocbf_qp").

Seed sec. 4.2.1.2 (eq. 4.4-4.7), sec. 4.2.2.4 (eq. 4.27-4.37), table 4.3 and results 4.3.2
(figs. 4.15-4.19), as the report writes them. The rig's other controller of that name
(``hoclf_hocbf_qp``: a safety filter on the plant's nonlinear model, with acceleration as a second
input and a yaw-rate CLF) is a different design; this one steers only and tracks the route itself.

Model (eq. 4.7; front steering only, delta_r = 0, M_zd = 0). State xi = [beta, r, x, y, psi]
(side slip [rad], yaw rate [rad/s], CG position [m], yaw [rad]), input u = delta_f [rad]:

    beta' = A11 beta + A12 r + B1 delta_f,     r' = A21 beta + A22 r + B2 delta_f,
    x' = v cos(beta + psi),   y' = v sin(beta + psi),   psi' = r,                     xi' = f(xi) + g u

    A11 = -(C_f + C_r) / (m v),   A12 = -1 + (C_r l_r - C_f l_f) / (m v^2),   B1 = C_f / (m v),
    A21 = (C_r l_r - C_f l_f) / I_z,   A22 = -(C_f l_f^2 + C_r l_r^2) / (I_z v),   B2 = C_f l_f / I_z

with the vehicle's parameters (``plant.vehicle_params.VehicleParams``; its defaults are table 4.3:
m = 3000 kg, I_z = 5113 kg m^2, C_f = C_r = 3e5 N/rad, l_f = l_r = 2 m, |delta_f| <= 0.7 rad =
``steer_max_rad``). At v = 5 m/s: A11 = -40, A12 = -1, A21 = 0, A22 = -93.9 1/s, B1 = 20, B2 = 117.3.
v is the measured speed held at the speed the longitudinal slot keeps (the model has v constant);
its coefficients have 1/v, so v = max(``EgoState.speed_mps``, ``speed_min_mps`` = 1 m/s) [the same
v in the kinematic rows, so below 1 m/s, and reversing, the model sees 1 m/s forward].

Side slip. The ECU does not measure beta. It is estimated by the model's own beta row driven by
the measured yaw rate r_m and steering angle delta_m (``EgoState.steer_angle_rad``), an open-loop
observer that is exact on eq. 4.7 (up to the inputs' sampling) and stable with the model's pole
A11 (-40 1/s at 5 m/s):

    beta_qs = -(A12 r_m + B1 delta_m) / A11,       beta^_k = beta_qs + (beta^_{k-1} - beta_qs) exp(A11 dt)

(exact zero-order-hold step over dt = t_k - t_{k-1}, with r_m and delta_m held at their present
values; after ``reset``, on the first call and when dt is not in (0, 0.2] s, beta^ = beta_qs, the
quasi-steady slip). Why not beta_qs alone: beta lags it with the time constant 1/|A11| (25 ms at
5 m/s), longer than a tick, so after a steering step beta_qs is far off. Measured on eq. 4.7 in
the swerve round a pedestrian (tests/ecu/test_report_hoclf_hocbf_qp.py, fig. 4.16 case, |beta| up
to 0.31 rad): beta_qs up to 0.15 rad off, the observer 1.2e-3 rad; in the rig (fig4_17, the
plant's nonlinear tyres, beta = atan(v_y / v_x) up to 0.37 rad) the observer is 0.012 rad RMS and
0.043 rad at most off.

Tracking point (x_g, y_g). The point of the route (after the decision's lane offset, passed as
``route``) ahead of its closest point to the ego whose distance from the ego is the lookahead
L = T_g v (T_g = ``lookahead_time_s`` = 1 s; v the model speed, so L >= 1 m): the first crossing
of the circle of radius L round the ego with the route beyond the closest point (the route is
continued straight past its ends). When the ego is more than L off the route there is no crossing
and the point is L of arc length ahead of the closest point. Why the distance rather than arc
length: with the gains below the CLF's drift term vanishes on a straight route exactly when
|p - g| = T_g v (next paragraph), so the CLF asks for no steering when the ego is on the route and
aimed at the point.

HOCLF (eq. 4.27-4.31). With chi = beta + psi, d = [x - x_g, y - y_g] and S_V = 2 v (-(x - x_g) sin chi
+ (y - y_g) cos chi):

    V = (x - x_g)^2 + (y - y_g)^2                                                   (4.27)
    L_f V = 2 v cos(chi) (x - x_g) + 2 v sin(chi) (y - y_g),   L_g V = 0            (4.28)
    L_f^2 V = S_V (A11 beta + A12 r) + 2 v^2 + S_V r                                (4.29)
    L_g L_f V = S_V B1                                                               (4.30)
    L_f^2 V + L_g L_f V delta_f + a1 L_f V + a2 V <= s                               (4.31)

(the goal held fixed within a tick, as the report writes it). Gains a1 = 4/T_g = 4 1/s, a2 =
6/T_g^2 = 6 1/s^2. Why: with the goal at distance L = T_g v and bearing theta from the velocity
direction, (4.31) with s = 0 reads omega sin(theta) >= 1/T_g - a1 cos(theta) + a2 T_g / 2, omega
= chi' the turn rate of the velocity. These gains make the right-hand side a1 (1 - cos theta),
i.e. omega >= (a1/2) tan(theta/2) ~ (2 / T_g) theta: the turn rate of pure pursuit on the same
point (2 v sin(theta) / L), and no steering demand at theta = 0. On a straight route the lateral
error then obeys e'' + (2/T_g) e' + (2/T_g^2) e = 0: damping 0.71, omega_n = 1.41 rad/s.

HOCBF (eq. 4.32-4.36), one per object circle j (centre [x_o, y_o], velocity v_o = [v_ox, v_oy]
from ``TrackedObject``, moved on to the ego's time with ``TrackedObject.predicted`` for the list's
age), with S_h = 2 v (-(x - x_o) sin chi + (y - y_o) cos chi) and w = v [cos chi, sin chi] - v_o:

    h = (x - x_o)^2 + (y - y_o)^2 - r_o^2                                           (4.32)
    L_f h = 2 (x - x_o) (v cos chi - v_ox) + 2 (y - y_o) (v sin chi - v_oy)          (4.33)
    L_f^2 h = S_h (A11 beta + A12 r) + 2 |w|^2 + S_h r                              (4.34)
    L_g L_f h = S_h B1                                                               (4.35)
    L_f^2 h + L_g L_f h delta_f + a3 L_f h + a4 h >= 0                               (4.36)

For a standing object (v_o = 0, |w| = v) these are the report's eqs. 4.33-4.35 term by term; for
a moving one the object's constant velocity enters as the derivative of [x_o, y_o] (the report's
fig. 4.18 moves its obstacle; ``use_object_velocity = False`` gives the report's static form at the
object's present position). Gains a3 = 2 alpha, a4 = alpha^2, alpha = 2 1/s (psi_1 = h' + alpha h,
psi_2 = psi_1' + alpha psi_1 >= 0: the HOCBF of two equal linear class-K functions). Why 2: psi_1
>= 0 along a straight pass at closing speed u asks for a lateral centre distance Y >= sqrt(r_o^2 +
(u / alpha)^2) (the least of psi_1 over the pass); with r_o = 5.24 m at 5 m/s that is 7.2 m for
alpha = 1 and 5.8 m for alpha = 2. With alpha = 1 the rig's fig4_17 (three pedestrians, 5 m/s)
fails: the ego swerves past the pedestrians so widely that it leaves the route by more than the
rig's 10 m; with 2 it passes. Larger alpha steers later and harder: on eq. 4.7 with fig4_17's
pedestrians the largest steering angle is 0.67 rad for alpha = 2, full lock for 3. Head on at
5 m/s a pedestrian's row starts to bind 11.3 m from its centre.

r_o: the ego is one circle round the CG (the report's h is about the CG position [x, y]; several
ego circles would move with the yaw and need other Lie derivatives), radius r_e = half the
diagonal of ``ego_length_m`` x ``ego_width_m`` (2.58 m for 4.8 m x 1.9 m); each object is covered
by n_o = clamp(ceil(long / short), 1, ``max_object_circles`` = 3) circles of radius r_j along its
longer side, as in ``hocbf_filter`` (a pedestrian 0.5 m x 0.5 m: one of 0.35 m; a bicyclist
1.8 m x 0.6 m: three of 0.42 m). r_o = r_e + r_j + ``min_distance_m`` (2 m, the scenarios' pass
criterion) + ``margin_m`` (0.3 m, for the sampling and the model's error): 5.24 m for a pedestrian.
Circles lie round the footprints, so h >= 0 keeps the footprints at least min + margin apart; the
one ego circle is conservative to the side (the ego's side is 0.95 m from its axis, the circle
2.58 m), so the ego passes objects 1.6 m wider than it needs to.

QP (eq. 4.37), decision variables [delta_f, s] (every HOCBF row has the same variable, so the rows
are half-lines of delta_f and intersect, with the steering bounds, to one interval
[lower, upper]; ``QpRows``):

    minimise    (delta_f - u_ref)^2 + q s^2,     q = ``slack_weight`` = 1 (rad / (m^2/s^2))^2
    subject to  (4.31), (4.36) for every object circle, |delta_f| <= steer_max_rad, s >= 0

(s >= 0 changes nothing at the optimum: where (4.31) holds at s = 0, s = 0 is optimal). u_ref = 0
(``steer_ref = "zero"``), the report's choice for minimum control effort: with the CLF above the
QP is a complete route tracker, and the lateral slot's nominal steering (``steer_ref =
"nominal"``) would be a second tracker pulling towards its own lookahead point. q = 1: in the
CLF's units L_g L_f V ~ 10^3 theta per rad, so for bearings above ~1 mrad (4.31) is as good as
hard and the slack takes only what the HOCBF rows or the steering limit leave.
In z = [delta_f, sqrt(q) s] the cost is |z - [u_ref, 0]|^2 and the constraints four half-planes
(4.31, s >= 0, delta_f >= lower, delta_f <= upper), so the QP is the Euclidean projection onto a
convex polygon, solved exactly by ``ecu.controllers.qp2d`` (no iterations; its compiled form when
it builds, else numpy; both give the same point). The acceleration is the longitudinal slot's,
passed through unchanged.

Infeasible QP. The slack makes (4.31) always satisfiable; the QP is infeasible only when the
HOCBF rows (each a half-line of delta_f) and the steering bounds have no common point, e.g. an
object dead ahead (S_h = 0: steering cannot change its row) or objects on both sides. Then the
ECU brakes: ``MotionCommand(accel_min_mps2, delta_fb)`` with delta_fb the steering angle that
misses the rows' thresholds by the least angle (the middle of the largest lower and the smallest
upper threshold, clamped to the bounds: full lock away from an object on one side), ``fallback =
infeasible = 1``, counted in ``n_fallbacks``; if only rows that steering cannot change are
violated (an object dead ahead on the ego's velocity line) the tie is broken to the left, so that
the next tick has a side to steer to. It is decided again every tick (no latch): braking lowers
v, the rows relax and the QP becomes feasible again, or the ego stops. A non-finite input
gives the same braking with the nominal steering held (0 if it is not finite). Without a route
(``route=None``) the controller returns the nominal command unchanged with ``no_route = 1``.

Measured (tests/ecu/test_report_hoclf_hocbf_qp.py). On eq. 4.7 at 5 m/s: the single lane change of
fig. 4.15 (3.5 m over 60 m) tracked within 0.019 m; a pedestrian 0.6 m beside it (fig. 4.16)
passed at 5.35 m from its centre (r_o = 5.24 m, h >= 0 throughout), 4.9 m off the path at the
most and back within 0.02 m 30 m past it; two standing pedestrians and one crossing at 1.4 m/s
(figs. 4.17-4.19-like): 5.33 m at the least, no fallback. The QP's solution is cvxpy's to 2e-11 rad.
In the rig, lockstep: fig4_17 (three pedestrians, 5 m/s) passes, 4.14 m at the least, no
fallback, 5.9 m of largest lateral error; fig4_16 (a stopped bicyclist at 10 m/s) passes at
6.54 m, but the ego leaves its lane to the far side of the road (6.8 m off the route; the road
edge is 5.25 m). update() (Python and numpy) takes a median 0.10-0.17 ms of CPU without
objects, 0.3 ms with 3 pedestrians and 0.5 ms with 10 (p99 0.4-1.0 ms), measured over 5000 calls
on a 2-core machine under a load of 11-17; ``hocbf_qp`` on the same calls: 0.02, 0.24 and 0.34 ms.

Known limits. (1) The one ego circle (above) and the HOCBF's distance-rate rule make the
avoidance wide: 5.2-5.8 m of centre distance to a pedestrian at 5 m/s, more at speed, so on a
two-lane road it leaves the road. (2) Eq. 4.7 believes steering acts at once through beta' (B1 v
= C_f / m = 100 m/s^2 of lateral acceleration per rad, against v^2 / L = 6 m/s^2 per rad in the
steady state at 5 m/s) and leaves out the plant's steering actuator (0.05 s lag, 1 rad/s rate
limit) and the speed changes (it steers only; only the fallback brakes). (3) Exactly head on
(S_h = 0) steering cannot change the row: the QP is infeasible and the ECU brakes, turning left.
(4) The tracking point moves with the ego but is held fixed in (4.28)-(4.30), as in the report.

Debug keys (floats): ``intervened`` (1 when the HOCBF rows changed the steering from the CLF's
own optimum, or on a fallback), ``fallback``, ``infeasible``, ``no_route``, ``clf_V_m2``,
``clf_LfV``, ``clf_constraint`` (the left side of (4.31) less s, at the output), ``clf_slack``,
``clf_active``, ``h_min_m2``, ``min_distance_est_m`` (least circle-cover gap, as ``hocbf_qp``;
both capped at ``max_range_m`` without objects), ``psi1_min`` (least L_f h + alpha_1 h, alpha_1
the smaller root of s^2 - a3 s + a4: 2 1/s), ``n_objects``, ``n_rows`` (HOCBF rows),
``n_active`` (HOCBF rows binding), ``qp_candidates``,
``beta_est_rad``, ``speed_model_mps``, ``goal_x_m``, ``goal_y_m``, ``lookahead_m``,
``cross_track_error_m``, ``steer_ref_rad``, ``steer_rad``, ``accel_mps2``, ``n_fallbacks``,
``n_interventions`` (since ``reset``), ``update_time_us``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from ecu.controllers import check_finite_fields, params_from_dict, qp2d
from ecu.controllers.safety_filter import circle_cover, object_circle_covers, select_nearest_objects
from ecu.interfaces import EgoState, MotionCommand, Route, TrackedObject
from ecu.path.reference_path import clean_waypoints, closest_on_segments
from plant.vehicle_params import VehicleParams

_ROW_NORM_EPS = 1e-9   # HOCBF rows |L_g L_f h| below this cannot be steered: held or infeasible
_BETA_RESET_DT_S = 0.2  # a gap longer than this restarts the side-slip observer
_ACTIVE_TOL_RAD = 1e-9  # an HOCBF row this close to its threshold (in steering angle) is binding
_NO_CIRCLES = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
_NO_ROWS = (np.zeros(0),) * 4


@dataclass(frozen=True)
class ReportHoclfHocbfParams:
    """Configuration of :class:`ReportHoclfHocbfQp` (every choice explained in the module docstring)."""

    # HOCLF (4.31): tracking point L = lookahead_time_s * v ahead; a1 = 4 / T_g, a2 = 6 / T_g^2
    lookahead_time_s: float = 1.0
    alpha1_1ps: float = 4.0
    alpha2_1ps2: float = 6.0
    # HOCBF (4.36): a3 = 2 alpha, a4 = alpha^2 with alpha = 2 1/s
    alpha3_1ps: float = 4.0
    alpha4_1ps2: float = 4.0
    # QP (4.37): q, and u_ref: "zero" (the report's) or "nominal" (the lateral slot's steering)
    slack_weight: float = 1.0
    steer_ref: str = "zero"
    # safety distance and circle covers: r_o = r_ego + r_object + min_distance_m + margin_m
    min_distance_m: float = 2.0
    margin_m: float = 0.3
    ego_length_m: float = 4.8
    ego_width_m: float = 1.9
    max_object_circles: int = 3
    max_objects: int = 10
    max_range_m: float = 60.0
    # the obstacles' velocity in the HOCBF rows (False: the report's static-obstacle form)
    use_object_velocity: bool = True
    # model speed floor (A11.. have 1/v) and the fallback's braking
    speed_min_mps: float = 1.0
    accel_min_mps2: float = -8.0
    route_search_window_m: float = 25.0
    # qp2d: "c" (compiled), "numpy", or "auto" (c when it builds here)
    qp_backend: str = "auto"
    # overrides of plant.vehicle_params.VehicleParams fields (default: table 4.3)
    vehicle: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_finite_fields(self, positive=("lookahead_time_s", "alpha1_1ps", "alpha2_1ps2", "alpha3_1ps",
                                            "alpha4_1ps2", "slack_weight", "ego_length_m", "ego_width_m",
                                            "max_object_circles", "max_objects", "max_range_m", "speed_min_mps",
                                            "route_search_window_m"),
                            non_negative=("min_distance_m", "margin_m"))
        if self.accel_min_mps2 >= 0.0:
            raise ValueError("ReportHoclfHocbfParams.accel_min_mps2 must be < 0")
        if self.steer_ref not in ("zero", "nominal"):
            raise ValueError(f"ReportHoclfHocbfParams.steer_ref must be 'zero' or 'nominal', got {self.steer_ref!r}")
        if self.qp_backend not in ("auto", "c", "numpy"):
            raise ValueError("ReportHoclfHocbfParams.qp_backend must be 'auto', 'c' or 'numpy', "
                             f"got {self.qp_backend!r}")
        if not isinstance(self.vehicle, Mapping):
            raise ValueError("ReportHoclfHocbfParams.vehicle must be a mapping of VehicleParams fields")
        object.__setattr__(self, "vehicle", dict(self.vehicle))
        try:
            self.vehicle_params()
        except (TypeError, ValueError) as exc:
            raise ValueError(f"ReportHoclfHocbfParams.vehicle: {exc}") from exc

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> "ReportHoclfHocbfParams":
        return params_from_dict(cls, values)

    def vehicle_params(self) -> VehicleParams:
        """The model's vehicle: the plant's defaults (table 4.3) with ``vehicle`` applied."""
        return VehicleParams.from_dict({**VehicleParams().as_dict(), **self.vehicle})


# --- the model and its Lie derivatives (pure functions) -------------------------------------------

class Coefficients(NamedTuple):
    """A11, A12, A21, A22, B1, B2 of eq. 4.7 at speed v (units 1/s, 1, 1/s^2, 1/s, 1/s, 1/s^2)."""

    a11: float
    a12: float
    a21: float
    a22: float
    b1: float
    b2: float


def coefficients(vp: VehicleParams, v: float) -> Coefficients:
    """Eq. 4.7's coefficients for the vehicle ``vp`` at speed ``v`` > 0 [m/s]."""
    m, iz = vp.mass_kg, vp.yaw_inertia_kgm2
    cf, cr = vp.cornering_stiffness_front_Npr, vp.cornering_stiffness_rear_Npr
    lf, lr = vp.lf_m, vp.lr_m
    return Coefficients(a11=-(cf + cr) / (m * v), a12=-1.0 + (cr * lr - cf * lf) / (m * v * v),
                        a21=(cr * lr - cf * lf) / iz, a22=-(cf * lf * lf + cr * lr * lr) / (iz * v),
                        b1=cf / (m * v), b2=cf * lf / iz)


def quasi_steady_beta(c: Coefficients, r: float, delta: float) -> float:
    """The side slip at which beta' = 0 for yaw rate ``r`` and steering ``delta`` (eq. 4.7's first row)."""
    return -(c.a12 * r + c.b1 * delta) / c.a11


def clf_terms(xi: Sequence[float], goal: Sequence[float], c: Coefficients,
              v: float) -> tuple[float, float, float, float]:
    """V, L_f V, L_f^2 V, L_g L_f V (eq. 4.27-4.30) at xi = [beta, r, x, y, psi] for the goal [x_g, y_g]."""
    beta, r, x, y, psi = xi
    dx, dy = x - goal[0], y - goal[1]
    chi = beta + psi
    cs, sn = math.cos(chi), math.sin(chi)
    s_v = 2.0 * v * (-sn * dx + cs * dy)
    V = dx * dx + dy * dy
    lf_v = 2.0 * v * cs * dx + 2.0 * v * sn * dy
    lf2_v = s_v * (c.a11 * beta + c.a12 * r) + 2.0 * v * v + s_v * r
    return V, lf_v, lf2_v, s_v * c.b1


def cbf_terms(xi: Sequence[float], centres: np.ndarray, velocities: np.ndarray, r_o: np.ndarray,
              c: Coefficients, v: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """h, L_f h, L_f^2 h, L_g L_f h (eq. 4.32-4.35), each (M,), at xi = [beta, r, x, y, psi] for M
    circles: ``centres`` (M, 2) [m], ``velocities`` (M, 2) [m/s] (zeros: the report's static form),
    radii ``r_o`` (M,) [m]."""
    beta, r, x, y, psi = xi
    chi = beta + psi
    cs, sn = math.cos(chi), math.sin(chi)
    dx = x - centres[:, 0]
    dy = y - centres[:, 1]
    wx = v * cs - velocities[:, 0]
    wy = v * sn - velocities[:, 1]
    s_h = 2.0 * v * (-sn * dx + cs * dy)
    h = dx * dx + dy * dy - r_o * r_o
    lf_h = 2.0 * dx * wx + 2.0 * dy * wy
    lf2_h = s_h * (c.a11 * beta + c.a12 * r) + 2.0 * (wx * wx + wy * wy) + s_h * r
    return h, lf_h, lf2_h, s_h * c.b1


# --- the route's tracking point --------------------------------------------------------------------

class RouteGeometry:
    """A route's polyline (consecutive duplicates dropped), its closest point and tracking point.

    The first segment is continued backwards and the last one forwards without bound."""

    def __init__(self, waypoints_m: np.ndarray) -> None:
        self.points = clean_waypoints(waypoints_m)
        self.leg = np.diff(self.points, axis=0)                       # (n, 2)
        self.leg_len2 = np.einsum("ij,ij->i", self.leg, self.leg)     # (n,)
        self.leg_len = np.sqrt(self.leg_len2)
        self.s = np.concatenate(([0.0], np.cumsum(self.leg_len)))     # (n + 1,) arc length at each point
        self.n = len(self.leg)

    def closest(self, x: float, y: float, i0: int, i1: int) -> tuple[int, float, float]:
        """Closest point of (x, y) on segments i0..i1-1: (segment k, parameter t, signed offset
        [m], positive when (x, y) is left of the route)."""
        a = self.points[i0:i1]
        k, t, ex, ey = closest_on_segments(x, y, a[:, 0], a[:, 1], self.leg[i0:i1], self.leg_len2[i0:i1],
                                           i0 == 0, i1 == self.n)
        k += i0
        lx, ly = self.leg[k] / self.leg_len[k]
        return k, t, float(lx * ey - ly * ex)

    def tracking_point(self, x: float, y: float, k: int, t: float, lookahead_m: float) -> tuple[float, float]:
        """The first point beyond (segment k, parameter t) at distance ``lookahead_m`` from (x, y);
        if there is none (the ego is farther off the route), the point ``lookahead_m`` of arc
        length ahead."""
        L2 = lookahead_m * lookahead_m
        s_end = self.s[k] + t * self.leg_len[k] + lookahead_m
        t0 = t
        # a route point at distance L lies at most L of arc length ahead (chord <= arc)
        for j in range(k, self.n):
            if self.s[j] > s_end:
                break
            ax, ay = self.points[j]
            lx, ly = self.leg[j]
            ll2 = self.leg_len2[j]
            rx, ry = ax - x, ay - y
            p = rx * lx + ry * ly
            disc = p * p - ll2 * (rx * rx + ry * ry - L2)
            if disc >= 0.0:
                tj = (-p + math.sqrt(disc)) / ll2   # the root where the route leaves the circle
                if tj >= t0 and (tj <= 1.0 or j == self.n - 1):
                    return float(ax + tj * lx), float(ay + tj * ly)
            t0 = 0.0
        return self.point_at(s_end)

    def point_at(self, s_m: float) -> tuple[float, float]:
        """The point at arc length ``s_m`` (continued beyond both ends)."""
        k = min(max(int(np.searchsorted(self.s, s_m, side="right")) - 1, 0), self.n - 1)
        u = (s_m - self.s[k]) / self.leg_len[k]
        return float(self.points[k, 0] + u * self.leg[k, 0]), float(self.points[k, 1] + u * self.leg[k, 1])


# --- the controller --------------------------------------------------------------------------------

@dataclass(frozen=True)
class QpRows:
    """The QP (4.37) of one tick in z = [delta_f, sqrt(q) s]: minimise |z - z0|^2 subject to A z >= b.

    Each HOCBF row (4.36), g delta_f >= c with g = L_g L_f h (k,) and c = -(L_f^2 h + a3 L_f h +
    a4 h) (k,) (``cbf_g``, ``cbf_c``; k object circles), is a half-line of delta_f: delta_f >= c / g
    for g > 0, <= c / g for g < 0. Together with the steering bounds they are one interval
    [``lower``, ``upper``] (``cbf_lower`` / ``cbf_upper``: the largest lower and smallest upper
    threshold alone, -inf / inf when there is none). ``A`` (4, 2) unit rows and ``b`` (4,): row 0
    the HOCLF (4.31), c_V + b_V delta_f <= s (``clf`` = (b_V, c_V)), row 1 s >= 0, rows 2-3
    lower <= delta_f <= upper. ``z0`` (2,) = [u_ref, 0]. The QP is infeasible exactly when
    lower > upper or a row with g = 0 is violated (``unsteerable_violated``)."""

    A: np.ndarray
    b: np.ndarray
    z0: np.ndarray
    cbf_g: np.ndarray
    cbf_c: np.ndarray
    cbf_lower: float
    cbf_upper: float
    lower: float
    upper: float
    clf: tuple[float, float]
    unsteerable_violated: bool

    @property
    def feasible(self) -> bool:
        return not self.unsteerable_violated and self.lower <= self.upper


class ReportHoclfHocbfQp:
    """The report's HOCLF-HOCBF-QP (eq. 4.27-4.37) in the safety slot (see the module docstring)."""

    def __init__(self, params: ReportHoclfHocbfParams | Mapping[str, Any] | None = None) -> None:
        self.params = p = ReportHoclfHocbfParams.from_dict(params)
        self.vehicle = p.vehicle_params()
        self.steer_max_rad = self.vehicle.steer_max_rad
        _, self.ego_radius_m = circle_cover(p.ego_length_m, p.ego_width_m, 1)
        self._sqrt_q = math.sqrt(p.slack_weight)
        # psi_1 = L_f h + alpha_1 h, alpha_1 the smaller root of s^2 - a3 s + a4 (a3 / 2 if complex)
        self._alpha_1 = 0.5 * (p.alpha3_1ps - math.sqrt(max(p.alpha3_1ps ** 2 - 4.0 * p.alpha4_1ps2, 0.0)))
        self._project = self._qp_solver(p.qp_backend)
        self._route: Route | None = None
        self._geom: RouteGeometry | None = None
        self.reset()

    @staticmethod
    def _qp_solver(backend: str):
        """qp2d's projection: compiled (``"c"``, or ``"auto"`` when it builds here) or numpy."""
        if backend == "numpy" or (backend == "auto" and not qp2d.compiled_available()):
            return qp2d.project_onto_polygon
        try:
            qp2d.project_onto_polygon_compiled(np.zeros(2), np.array([[1.0, 0.0]]), np.zeros(1))
        except qp2d.CompiledQpError as exc:
            raise ValueError(f"ReportHoclfHocbfParams.qp_backend = 'c': {exc}") from exc
        return qp2d.project_onto_polygon_compiled

    def reset(self) -> None:
        self._beta = 0.0
        self._t_prev: float | None = None
        self._seg = 0
        self._full_search = True
        self.n_fallbacks = 0
        self.n_interventions = 0

    # --- state estimate and tracking point ---------------------------------------------------------
    def model_speed(self, ego: EgoState) -> float:
        """v of eq. 4.7: the measured speed, at least ``speed_min_mps``."""
        return max(ego.speed_mps, self.params.speed_min_mps)

    def estimate_beta(self, ego: EgoState, c: Coefficients) -> float:
        """The side slip from the model's beta row driven by the measured yaw rate and steering
        (module docstring, "Side slip"); advances the observer to ``ego.t_s``."""
        beta_qs = quasi_steady_beta(c, ego.yaw_rate_radps, ego.steer_angle_rad)
        dt = None if self._t_prev is None else ego.t_s - self._t_prev
        if dt is None or not 0.0 < dt <= _BETA_RESET_DT_S:
            beta = beta_qs
        else:
            beta = beta_qs + (self._beta - beta_qs) * math.exp(c.a11 * dt)
        self._beta, self._t_prev = beta, ego.t_s
        return beta

    def tracking_point(self, ego: EgoState, route: Route, v: float) -> tuple[float, float, float, float]:
        """(x_g, y_g, lookahead L [m], signed cross-track error [m]) on ``route``; the closest point
        is searched forward from the last one, ``route_search_window_m`` at a time."""
        if route is not self._route:
            self._route, self._geom = route, RouteGeometry(route.waypoints_m)
            self._seg, self._full_search = 0, True
        geom = self._geom
        if self._full_search:
            i0, i1 = 0, geom.n
            self._full_search = False
        else:
            i0 = self._seg
            s_ahead = geom.s[i0] + geom.leg_len[i0] + self.params.route_search_window_m
            i1 = min(max(int(np.searchsorted(geom.s, s_ahead, side="right")), i0 + 1), geom.n)
        k, t, offset = geom.closest(ego.x_m, ego.y_m, i0, i1)
        self._seg = k
        L = self.params.lookahead_time_s * v
        gx, gy = geom.tracking_point(ego.x_m, ego.y_m, k, t, L)
        return gx, gy, L, offset

    def object_circles(self, ego: EgoState, objects: Sequence[TrackedObject]) -> tuple[np.ndarray, ...]:
        """Centres (M, 2), velocities (M, 2), r_o (M,), gaps to the ego circle (M,) [m] of the object
        circles of the ``max_objects`` nearest objects within ``max_range_m``, predicted to
        ``ego.t_s``, and the number of those objects."""
        p = self.params
        if not objects:
            return _NO_CIRCLES + (0,)
        selected = select_nearest_objects(ego, objects, p.ego_length_m, p.ego_width_m, p.max_range_m, p.max_objects)
        centres, vels, radii, _ = object_circle_covers(selected, p.max_object_circles)
        if not p.use_object_velocity:
            vels = np.zeros_like(vels)
        gap = np.hypot(centres[:, 0] - ego.x_m, centres[:, 1] - ego.y_m) - self.ego_radius_m - radii
        return centres, vels, self.ego_radius_m + radii + p.min_distance_m + p.margin_m, gap, len(selected)

    # --- the QP ------------------------------------------------------------------------------------
    def qp_rows(self, clf: tuple[float, float, float, float], cbf: tuple[np.ndarray, ...],
                steer_ref: float) -> QpRows:
        """The QP (4.37) in z = [delta_f, sqrt(q) s] (see :class:`QpRows` for the rows and shapes).

        ``clf`` = (V, L_f V, L_f^2 V, L_g L_f V), ``cbf`` = (h, L_f h, L_f^2 h, L_g L_f h) (k,) each."""
        p = self.params
        V, lf_v, lf2_v, lg_lf_v = clf
        c_v = lf2_v + p.alpha1_1ps * lf_v + p.alpha2_1ps2 * V
        h, lf_h, lf2_h, g = cbf
        c_h = -(lf2_h + p.alpha3_1ps * lf_h + p.alpha4_1ps2 * h)
        cbf_lower, cbf_upper, unsteerable_violated = -math.inf, math.inf, False
        if len(g):
            steerable = np.abs(g) > _ROW_NORM_EPS
            thr = c_h[steerable] / g[steerable]
            up = g[steerable] > 0.0
            if np.any(up):
                cbf_lower = float(np.max(thr[up]))
            if not np.all(up):
                cbf_upper = float(np.min(thr[~up]))
            unsteerable_violated = bool(np.any(~steerable & (c_h > 0.0)))
        d_max = self.steer_max_rad
        lower, upper = max(cbf_lower, -d_max), min(cbf_upper, d_max)
        # (4.31): c_V + b_V delta <= s  <=>  -b_V delta + z_1 / sqrt(q) >= c_V
        inv_sq = 1.0 / self._sqrt_q
        norm = math.hypot(lg_lf_v, inv_sq)
        A = np.array([[-lg_lf_v / norm, inv_sq / norm], [0.0, 1.0], [1.0, 0.0], [-1.0, 0.0]])
        b = np.array([c_v / norm, 0.0, lower, -upper])
        return QpRows(A, b, np.array([steer_ref, 0.0]), g, c_h, cbf_lower, cbf_upper, lower, upper,
                      (lg_lf_v, c_v), unsteerable_violated)

    def clf_only_steer(self, rows: QpRows) -> float:
        """The QP's solution without the HOCBF rows (a one-dimensional convex piecewise quadratic):
        u_ref if (4.31) holds there with s = 0, else (u_ref - q b_V c_V) / (1 + q b_V^2), clamped."""
        b_v, c_v = rows.clf
        u = float(rows.z0[0])
        if c_v + b_v * u > 0.0:
            q = self.params.slack_weight
            u = (u - q * b_v * c_v) / (1.0 + q * b_v * b_v)
        return self.clamp_steer(u)

    def fallback_steer(self, rows: QpRows) -> float:
        """The angle that misses the HOCBF rows' thresholds by the least: the middle of the largest
        lower and the smallest upper threshold, clamped (full lock when all rows push one way; to
        the left when only rows that steering cannot change are violated)."""
        lo, hi, d_max = rows.cbf_lower, rows.cbf_upper, self.steer_max_rad
        if math.isinf(lo) and math.isinf(hi):
            mid = d_max
        elif math.isinf(lo):
            mid = -d_max
        elif math.isinf(hi):
            mid = d_max
        else:
            mid = 0.5 * (lo + hi)
        return self.clamp_steer(mid)

    # --- update ------------------------------------------------------------------------------------
    def update(self, ego: EgoState, nominal: MotionCommand, objects: Sequence[TrackedObject],
               route: Route | None = None) -> tuple[MotionCommand, dict]:
        t_start = time.perf_counter()
        p = self.params
        far = p.max_range_m
        debug = {"intervened": 0.0, "fallback": 0.0, "infeasible": 0.0, "no_route": 0.0, "clf_V_m2": 0.0,
                 "clf_LfV": 0.0, "clf_constraint": 0.0, "clf_slack": 0.0, "clf_active": 0.0,
                 "h_min_m2": far * far, "min_distance_est_m": far, "psi1_min": far * far, "n_objects": 0.0,
                 "n_rows": 0.0, "n_active": 0.0, "qp_candidates": 0.0, "beta_est_rad": 0.0,
                 "speed_model_mps": 0.0, "goal_x_m": 0.0, "goal_y_m": 0.0, "lookahead_m": 0.0,
                 "cross_track_error_m": 0.0, "steer_ref_rad": 0.0, "steer_rad": nominal.steer_rad,
                 "accel_mps2": nominal.accel_mps2, "n_fallbacks": float(self.n_fallbacks),
                 "n_interventions": float(self.n_interventions), "update_time_us": 0.0}
        finite = (all(math.isfinite(val) for val in (ego.t_s, ego.x_m, ego.y_m, ego.yaw_rad, ego.speed_mps,
                                                     ego.yaw_rate_radps, ego.steer_angle_rad,
                                                     nominal.accel_mps2, nominal.steer_rad))
                  and all(math.isfinite(val) for o in objects for val in (o.t_s, o.x_m, o.y_m, o.yaw_rad, o.vx_mps,
                                                                          o.vy_mps, o.length_m, o.width_m)))
        if not finite:
            steer = nominal.steer_rad if math.isfinite(nominal.steer_rad) else 0.0
            return self._fallback(steer, debug, t_start)
        if route is None:
            debug["no_route"] = 1.0
            debug["update_time_us"] = (time.perf_counter() - t_start) * 1e6
            return nominal, debug

        v = self.model_speed(ego)
        c = coefficients(self.vehicle, v)
        beta = self.estimate_beta(ego, c)
        gx, gy, L, offset = self.tracking_point(ego, route, v)
        xi = (beta, ego.yaw_rate_radps, ego.x_m, ego.y_m, ego.yaw_rad)
        clf = clf_terms(xi, (gx, gy), c, v)
        centres, vels, r_o, gap, n_obj = self.object_circles(ego, objects)
        cbf = cbf_terms(xi, centres, vels, r_o, c, v) if len(r_o) else _NO_ROWS
        steer_ref = self.clamp_steer(nominal.steer_rad) if p.steer_ref == "nominal" else 0.0
        rows = self.qp_rows(clf, cbf, steer_ref)
        debug.update(clf_V_m2=clf[0], clf_LfV=clf[1], n_objects=float(n_obj), n_rows=float(len(r_o)),
                     beta_est_rad=beta, speed_model_mps=v, goal_x_m=gx, goal_y_m=gy, lookahead_m=L,
                     cross_track_error_m=offset, steer_ref_rad=steer_ref)
        if len(r_o):
            h = cbf[0]
            debug.update(h_min_m2=float(np.min(h)), min_distance_est_m=float(np.min(gap)),
                         psi1_min=float(np.min(cbf[1] + self._alpha_1 * h)))

        if not rows.feasible:
            debug["infeasible"] = 1.0
            return self._fallback(self.fallback_steer(rows), debug, t_start)
        z, checked = self._project(rows.z0, rows.A, rows.b)
        debug["qp_candidates"] = float(checked)
        steer = min(max(float(z[0]), rows.lower), rows.upper)
        b_v, c_v = rows.clf
        clf_lhs = c_v + b_v * steer
        g = rows.cbf_g
        n_active = 0
        if len(g):
            steerable = np.abs(g) > _ROW_NORM_EPS
            margin_rad = (g[steerable] * steer - rows.cbf_c[steerable]) / np.abs(g[steerable])
            n_active = int(np.count_nonzero(margin_rad <= _ACTIVE_TOL_RAD))
        intervened = abs(steer - self.clf_only_steer(rows)) > 1e-9
        if intervened:
            self.n_interventions += 1
        debug.update(intervened=float(intervened), clf_constraint=clf_lhs, clf_slack=max(clf_lhs, 0.0),
                     clf_active=float(clf_lhs >= -1e-9), n_active=float(n_active), steer_rad=steer,
                     n_interventions=float(self.n_interventions))
        debug["update_time_us"] = (time.perf_counter() - t_start) * 1e6
        return MotionCommand(nominal.accel_mps2, steer), debug

    def clamp_steer(self, steer_rad: float) -> float:
        return min(max(steer_rad, -self.steer_max_rad), self.steer_max_rad)

    def _fallback(self, steer: float, debug: dict, t_start: float) -> tuple[MotionCommand, dict]:
        """Braking at ``accel_min_mps2`` with ``steer`` (clamped); counted in ``n_fallbacks``."""
        self.n_fallbacks += 1
        self.n_interventions += 1
        steer = self.clamp_steer(steer)
        debug.update(intervened=1.0, fallback=1.0, steer_rad=steer, accel_mps2=self.params.accel_min_mps2,
                     n_fallbacks=float(self.n_fallbacks), n_interventions=float(self.n_interventions))
        debug["update_time_us"] = (time.perf_counter() - t_start) * 1e6
        return MotionCommand(self.params.accel_min_mps2, steer), debug


__all__ = ["ReportHoclfHocbfParams", "ReportHoclfHocbfQp", "Coefficients", "coefficients", "quasi_steady_beta",
           "clf_terms", "cbf_terms", "RouteGeometry", "QpRows"]
