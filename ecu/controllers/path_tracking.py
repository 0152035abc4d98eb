"""Delay-tolerant path tracking (seed ch. 3): speed-scheduled PID ("pid") and the PID inside a
modified communication disturbance observer ("cdob_pid"), for the ECU's lateral slot.

Both controllers follow the route through a :class:`~ecu.path.ReferencePath` fitted to the route's
waypoints (built on the first call and whenever a different ``Route`` object arrives) and output
the front road-wheel steering command delta_f [rad], saturated to +-``steer_max_rad``.

Measured path errors (map frame, left of the path positive; s = arc length of the CG's closest
path point, psi_p(s) path heading, rho(s) path curvature):

    e       lateral error of the CG                                   [m]
    dpsi    = wrap(psi - psi_p(s))                                    [rad]
    l_s     = max(K V, l_min)   preview distance (K, l_min: the design table's spec)  [m]
    y_geo   lateral error of the preview point (x + l_s cos psi, y + l_s sin psi)     [m]
    y_tan   = e + l_s sin(dpsi): deviation of the preview point from the path tangent, the
              y_s of the linear model (eq. 3.1, ``ecu.design.lateral_model``)         [m]
    y_c     = y_geo + o(rho(s)),  o(rho) = (l_s^2 / 2 + l_s beta_rho(V)) rho: the controlled
              preview error. A car running exactly on a circle of curvature rho sees
              y_geo = -o(rho): its preview point lies outside the circle (l_s^2 rho / 2) and, as
              it points along its heading, not its velocity, it is turned in by the side slip
              beta = beta_rho rho (beta_rho = lr - m lf V^2 / (Cr L), eq. 3.1 in steady state).
              The integrator would turn that offset into a steady CG error on every circle; with
              o, y_c is 0 on path on any circle and still anticipates curvature *changes*.

PID (eq. 3.2), "pid": u = -(Kp z_k + I_k + Kd D_k) + delta_ff on the error z_k = y_c (for
"cdob_pid", z_k = y_fb below), with
    I_{k+1} = I_k + Ki dt z_k            (integral term in rad, so gain changes are bumpless)
    D_k = ((2 tau - dt) D_{k-1} + 2 (z_k - z_{k-1})) / (2 tau + dt)    (Tustin of s / (tau s + 1))
    delta_ff = (L + K_us V^2) rho(s + a)  (steady-state steer for the path curvature; a = 0 here)
(Kp, Ki, Kd)(V) from :func:`ecu.design.pid_parameter_space.gains_at` (normalised gains
interpolated in speed); tau = the table's derivative filter. Anti-windup: the integral is not
advanced in a step whose command saturates in the direction the error drives it.

Modified CDOB, "cdob_pid" (fig. 3.4-3.6 as reconstructed from Natori and Ohnishi's CDOB and
Wang/Guvenc's delay-tolerant path following; see docs/path_tracking.md). The command u reaches
the vehicle as u e^{-sT} (delay T unknown, packets may be lost); CDOB treats the difference as a
"communication disturbance" d = u - u e^{-sT} acting at the plant input.

* Nominal delay-free model (the "virtual vehicle"): x^ = [beta^, r^, dpsi^, y^_tan] of eq. 3.1 at
  the current V, zero-order-hold exact (x^_{k+1} = Phi x^_k + G_u u_k + G_rho rho_eff,k), driven by
  the command u_k and by the known path curvature ("curvature added back", fig. 3.6): rho_eff =
  (psi_p(s_{k+1} + a_{k+1}) - psi_p(s_k + a_k)) / (V dt), the heading increment of the model's
  path point, so a change of the advance a moves the model consistently along the path.
  Its dpsi^ and y^_tan relax to the measured ones at ``anchor_radps`` (so modelling error cannot
  drift the open integrators of the model).
* Time-delay compensation loop (the CDOB output feedback, in the equivalent form
  y_fb = y + G_n d^ = y + Q (y^ - y) that needs no inverse of G_n):
      y^_c = y^_tan + b(s + a) + o(rho(s + a)),  b(sigma) = y_geo - y_tan of a car on the path
                                                 at sigma pointing along it (the path's bend),
      c    = W(s) Q(s) (y^_c - y_c),      y_fb = y_c + c,
  Q(s) = (w_q / (s + w_q))^2, unity DC gain, relative degree 2 = that of G_n = y_s / delta_f, so
  Q / G_n is proper; W(s) = s / (s + w_w) washes the compensation out at DC, which hands the
  steady state back to the measured error (CDOB with an integrating G_n alone cannot reject a
  constant output disturbance). The PID of eq. 3.2 acts on y_fb.
* Time-delay estimation loop (Natori's estimate, on the yaw-rate channel G_r = r / delta_f,
  relative degree 1, so Q / G_r is strictly proper):
      d^ = Q u - (Q / G_r) r_meas,       u^_a = Q u - d^ = (Q / G_r) r_meas
  (u^_a: the Q-filtered steer that actually reached the wheels). The delay value T^ is the lag
  that best aligns u^_a with the Q-filtered command history: exponentially weighted squared error
  (``delay_forgetting_s``) of the high-passed signals for every lag 0..``delay_max_s``; accepted
  when the steering was excited (RMS above ``delay_excitation_rad``) and the best lag explains
  the signal (residual <= ``delay_fit_ratio`` of its energy), low-passed (``delay_smoothing_s``).
  Before the first accepted estimate T^ = ``delay_prior_s`` (the seed's table 3.2 delay, 0.3 s).
* Preview advance: the model runs on the path a = V T^ ahead of the CG, so the loop that behaves
  like the delay-free one steers for where the car will be when the command arrives; the
  curvature feed-forward delta_ff uses rho(s + a) too.

Debug keys (both): lateral_error_m, heading_error_rad, preview_error_m, control_error_m,
curvature_1pm, path_s_m, preview_m, kp_radpm, ki_radpms, kd_rads_pm, integral_rad,
steer_feedforward_rad, steer_unclamped_rad, saturated, past_end, low_speed, route_fade_m, valid.
"cdob_pid" adds
disturbance_estimate_rad (d^), applied_steer_estimate_rad (u^_a), compensation_m (c),
model_error_m (y^_c - y_c), feedback_error_m (y_fb), delay_estimate_s (T^), advance_m (a),
delay_fit (residual / energy of the best lag, 1 before any excitation).

Route switches (e.g. the decision slot's lane offsets): a different ``Route`` object is a new
path (the last few paths are cached). The PID's integral and the delay estimate are kept, the
CDOB model restarts from the measurements, and the jump J of the control error between the old
and the new path is subtracted and faded out *along the new path*: J 0.5 (1 + cos(pi (s - s0) / D))
over D = V ``route_change_fade_s`` from the preview point s0 at the switch (debug
``route_fade_m``), as if the new path blended in from the old one. The measured error uses the
fade at the preview point, the CDOB model at its advanced preview point, so the blend is
previewed like the path. A 3.5 m lane offset becomes a smooth lane change instead of a saturated
steering step. ``reset()`` restarts everything.

Below ``min_speed_mps`` (and when driving backwards) the model is singular: the controller holds
its last command and freezes its states, and the CDOB restarts from the measurements when the car
is moving again. A non-finite ego state gives 0.0 with valid = 0 and leaves the states untouched.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from scipy.linalg import expm
from scipy.signal import cont2discrete, tf2ss

from runtime.angles import wrap_angle
from ecu.controllers import check_finite_fields, params_from_dict
from ecu.design import lateral_model
from ecu.design import pid_parameter_space as design
from ecu.design.d_stability import DesignSpec
from ecu.interfaces import EgoState, Route
from ecu.path import ReferencePath


# ---------------------------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PidPathTrackerParams:
    dt_s: float = 0.01
    steer_max_rad: float = 0.7
    curvature_feedforward: bool = True
    min_speed_mps: float = 1.0
    search_window_m: float = 20.0      # arc length searched around the previous closest point
    path_segment_length_m: float = 10.0
    path_degree: int = 4
    route_change_fade_s: float = 3.0   # an error jump at a route switch fades out over V * this

    def __post_init__(self) -> None:
        check_finite_fields(self, positive=("dt_s", "steer_max_rad", "min_speed_mps", "search_window_m",
                                            "path_segment_length_m"), non_negative=("route_change_fade_s",))
        if not 3 <= self.path_degree <= 5:
            raise ValueError(f"{type(self).__name__}.path_degree must be in 3..5, got {self.path_degree}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None):
        return params_from_dict(cls, values)


@dataclass(frozen=True)
class CdobPidPathTrackerParams(PidPathTrackerParams):
    q_bandwidth_radps: float = 30.0    # w_q of Q(s) = (w_q / (s + w_q))^2
    washout_radps: float = 0.5         # w_w of W(s) = s / (s + w_w); 0 = textbook CDOB
    anchor_radps: float = 0.5          # model path errors relax to the measured ones; 0 = off
    preview_advance: bool = True       # run the model V * T^ ahead on the path
    delay_estimation: bool = True
    delay_prior_s: float = 0.3         # T^ before the first estimate (seed table 3.2)
    delay_max_s: float = 1.0
    delay_forgetting_s: float = 2.0
    delay_smoothing_s: float = 0.1
    delay_highpass_radps: float = 1.0
    delay_excitation_rad: float = 0.0002
    delay_fit_ratio: float = 0.2

    def __post_init__(self) -> None:
        super().__post_init__()
        check_finite_fields(self, positive=("q_bandwidth_radps", "delay_max_s", "delay_forgetting_s",
                                            "delay_smoothing_s", "delay_highpass_radps", "delay_excitation_rad",
                                            "delay_fit_ratio"),
                            non_negative=("washout_radps", "anchor_radps", "delay_prior_s"))
        if self.q_bandwidth_radps * self.dt_s > 1.0:
            raise ValueError("CdobPidPathTrackerParams.q_bandwidth_radps must be <= 1 / dt_s")
        if self.delay_prior_s > self.delay_max_s:
            raise ValueError("CdobPidPathTrackerParams.delay_prior_s must be <= delay_max_s")


# ---------------------------------------------------------------------------------------------
# building blocks
# ---------------------------------------------------------------------------------------------
class LowPassQ:
    """Q(s) = (w / (s + w))^2 as two cascaded first-order lags, each zero-order-hold exact:
    y_{k+1} = a y_k + (1 - a) x_k with a = exp(-w dt); DC gain exactly 1."""

    order = 2

    def __init__(self, bandwidth_radps: float, dt_s: float) -> None:
        self.bandwidth_radps = float(bandwidth_radps)
        self.a = math.exp(-self.bandwidth_radps * dt_s)
        self.state = np.zeros(self.order)

    def reset(self, value: float = 0.0) -> None:
        self.state[:] = value

    @property
    def output(self) -> float:
        return float(self.state[-1])

    def step(self, x: float) -> float:
        """Advance one sample with input ``x``; returns the output after the step."""
        v = x
        for i in range(self.order):
            self.state[i] = self.a * self.state[i] + (1.0 - self.a) * v
            v = self.state[i]
        return float(v)

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """(num, den) of the continuous Q(s)."""
        w = self.bandwidth_radps
        return np.array([w * w]), np.polymul([1.0, w], [1.0, w])


class Washout:
    """W(s) = s / (s + w) (x minus a ZOH-exact first-order lag of x); w = 0 passes x through."""

    def __init__(self, corner_radps: float, dt_s: float) -> None:
        self.a = math.exp(-corner_radps * dt_s) if corner_radps > 0 else 1.0
        self.enabled = corner_radps > 0
        self.lag = 0.0

    def reset(self) -> None:
        self.lag = 0.0

    def step(self, x: float) -> float:
        if not self.enabled:
            return x
        out = x - self.lag
        self.lag = self.a * self.lag + (1.0 - self.a) * x
        return out


def q_over_yaw_rate_plant(bandwidth_radps: float, speed_mps: float, vehicle=lateral_model.VEHICLE):
    """(num, den) of Q(s) / G_r(s) = w^2 D_r(s) / ((s + w)^2 N_r(s)) (strictly proper)."""
    num_r, den_r = lateral_model.steer_to_yaw_rate_tf(speed_mps, vehicle)
    w = float(bandwidth_radps)
    return np.polymul([w * w], den_r), np.polymul(np.polymul([1.0, w], [1.0, w]), num_r)


class _Geometry:
    """The route's reference path and the per-step path errors."""

    cache_size = 8

    def __init__(self, params: PidPathTrackerParams) -> None:
        self.p = params
        self.route: Route | None = None
        self.path: ReferencePath | None = None
        self.s_hint: float | None = None
        self._paths: dict[int, tuple[Route, ReferencePath]] = {}  # by id(route); the route kept alive

    def use(self, route: Route) -> bool:
        """Bind ``route``; its path is fitted the first time the object is seen (the last few are
        cached, so switching between a few routes, e.g. lanes, does not refit). True when the
        route object changed."""
        if route is self.route:
            return False
        hit = self._paths.get(id(route))
        if hit is None or hit[0] is not route:
            path = ReferencePath.from_waypoints(route.waypoints_m, segment_length_m=self.p.path_segment_length_m,
                                                degree=self.p.path_degree)
            if len(self._paths) >= self.cache_size:
                self._paths.pop(next(iter(self._paths)))
            self._paths[id(route)] = (route, path)
        else:
            path = hit[1]
        self.path = path
        self.route = route
        self.s_hint = None
        return True

    def bend(self, sigma: float, preview_m: float) -> float:
        """b(sigma): preview error of a car on the path at sigma pointing along it (about -l_s^2 rho / 2)."""
        path = self.path
        x, y = path.position(sigma)
        return path.lateral_error(x, y, path.heading(sigma), preview_m, s_hint=sigma + preview_m,
                                  window_m=self.p.search_window_m)

    def measure(self, ego: EgoState, preview_m: float, offset_per_curvature_m: float) -> dict:
        path = self.path
        proj = path.closest(ego.x_m, ego.y_m, self.s_hint, self.p.search_window_m)
        self.s_hint = proj.s_m
        dpsi = wrap_angle(ego.yaw_rad - proj.heading_rad)
        y_geo = path.lateral_error(ego.x_m, ego.y_m, ego.yaw_rad, preview_m, s_hint=proj.s_m + preview_m,
                                   window_m=self.p.search_window_m)
        return {"s": proj.s_m, "e": proj.lateral_error_m, "dpsi": dpsi, "rho": proj.curvature_1pm,
                "y_tan": proj.lateral_error_m + preview_m * math.sin(dpsi), "y_geo": y_geo,
                "y_c": y_geo + offset_per_curvature_m * proj.curvature_1pm,
                "past_end": 1.0 if proj.s_m > path.length_m else 0.0}


class _Pid:
    """Eq. 3.2 with scheduled gains, Tustin-filtered derivative and conditional integration."""

    def __init__(self, params: PidPathTrackerParams, tau_s: float) -> None:
        self.p = params
        self.tau = float(tau_s)
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.deriv = 0.0
        self.prev_error: float | None = None

    def step(self, error: float, gains: tuple[float, float, float], feedforward: float) -> tuple[float, float, bool]:
        """(saturated command, unsaturated command, saturated?) for ``error`` [m]."""
        kp, ki, kd = gains
        dt, tau = self.p.dt_s, self.tau
        if self.prev_error is None:
            self.prev_error = error
        self.deriv = ((2.0 * tau - dt) * self.deriv + 2.0 * (error - self.prev_error)) / (2.0 * tau + dt)
        self.prev_error = error
        u_raw = -(kp * error + self.integral + kd * self.deriv) + feedforward
        limit = self.p.steer_max_rad
        u = min(max(u_raw, -limit), limit)
        saturated = u != u_raw
        # integrate unless the command is saturated and the error pushes it further out
        if not (saturated and (-error) * u_raw > 0.0):
            self.integral += ki * dt * error
        return u, u_raw, saturated


class _NominalModel:
    """Eq. 3.1 at the current speed, discretised exactly (ZOH) and cached per 0.05 m/s."""

    def __init__(self, spec: DesignSpec, dt_s: float) -> None:
        self.spec = spec
        self.dt = dt_s
        self.v_key: float | None = None
        self.phi = self.g_u = self.g_rho = None
        self.beta_per_r = 0.0

    def update_speed(self, speed_mps: float) -> None:
        key = round(speed_mps / 0.05) * 0.05
        if key == self.v_key:
            return
        self.v_key = key
        v = max(key, 0.05)
        a, b, e = lateral_model.path_tracking_model(v, self.spec.preview_m(v), self.spec.vehicle)
        aug = np.zeros((6, 6))
        aug[:4, :4], aug[:4, 4], aug[:4, 5] = a, b, e
        m = expm(aug * self.dt)
        self.phi, self.g_u, self.g_rho = m[:4, :4], m[:4, 4].copy(), m[:4, 5].copy()
        # steady-state side slip per yaw rate of the chassis (to start the model consistently)
        num_r, _ = lateral_model.steer_to_yaw_rate_tf(v, self.spec.vehicle)
        n_beta0 = a[0, 1] * b[1] - a[1, 1] * b[0]
        self.beta_per_r = float(n_beta0 / num_r[-1])


class _YawRateEstimator:
    """u^_a = (Q / G_r) r_meas, discretised (Tustin) at the current speed, cached per 0.1 m/s."""

    def __init__(self, bandwidth_radps: float, dt_s: float) -> None:
        self.w = bandwidth_radps
        self.dt = dt_s
        self.v_key: float | None = None
        self.x: np.ndarray | None = None

    def reset(self) -> None:
        self.x = None

    def step(self, speed_mps: float, yaw_rate: float) -> float:
        key = round(speed_mps / 0.1) * 0.1
        if key != self.v_key:
            num, den = q_over_yaw_rate_plant(self.w, max(key, 0.1))
            a, b, c, d = tf2ss(num, den)
            self.ad, self.bd, self.cd, self.dd, _ = cont2discrete((a, b, c, d), self.dt, method="bilinear")
            self.bd = self.bd[:, 0]
            self.cd = self.cd[0]
            self.dd = float(self.dd[0, 0])
            if self.x is None or self.x.shape != (a.shape[0],):
                self.x = np.zeros(a.shape[0])
            self.v_key = key
        if self.x is None:
            self.x = np.zeros(self.ad.shape[0])
        out = float(self.cd @ self.x + self.dd * yaw_rate)
        self.x = self.ad @ self.x + self.bd * yaw_rate
        return out


class _DelayEstimator:
    """T^: the lag that best aligns the estimated applied steer with the command history."""

    def __init__(self, p: CdobPidPathTrackerParams) -> None:
        self.p = p
        self.n = int(round(p.delay_max_s / p.dt_s)) + 1
        self.f = math.exp(-p.dt_s / p.delay_forgetting_s)
        self.g = 1.0 - math.exp(-p.dt_s / p.delay_smoothing_s)
        self.hp_a = math.exp(-p.delay_highpass_radps * p.dt_s)
        self.energy_min = p.delay_excitation_rad ** 2 / (1.0 - self.f)
        self.lags = np.arange(self.n)
        self.reset()

    def reset(self) -> None:
        self.hist = np.zeros(self.n)
        self.head = 0
        self.cost = np.zeros(self.n)
        self.energy = 0.0
        self.prev_cmd = self.prev_app = None
        self.hp_cmd = self.hp_app = 0.0
        self.estimate = float(self.p.delay_prior_s)
        self.fit = 1.0

    def step(self, q_cmd: float, q_applied: float) -> float:
        if self.prev_cmd is None:
            self.prev_cmd, self.prev_app = q_cmd, q_applied
        # first-order high-pass of both signals (steering offsets and model gain errors cancel)
        self.hp_cmd = self.hp_a * (self.hp_cmd + q_cmd - self.prev_cmd)
        self.hp_app = self.hp_a * (self.hp_app + q_applied - self.prev_app)
        self.prev_cmd, self.prev_app = q_cmd, q_applied
        self.head = (self.head + 1) % self.n
        self.hist[self.head] = self.hp_cmd
        lagged = self.hist[(self.head - self.lags) % self.n]
        self.cost = self.f * self.cost + (self.hp_app - lagged) ** 2
        self.energy = self.f * self.energy + self.hp_app ** 2
        j = int(np.argmin(self.cost))
        self.fit = float(self.cost[j] / self.energy) if self.energy > 0 else 1.0
        if self.energy >= self.energy_min and self.fit <= self.p.delay_fit_ratio:
            lag = float(j)
            if 0 < j < self.n - 1:  # parabola through the three costs around the minimum
                c0, c1, c2 = self.cost[j - 1], self.cost[j], self.cost[j + 1]
                den = c0 - 2.0 * c1 + c2
                if den > 0:
                    lag += 0.5 * (c0 - c2) / den
            self.estimate += self.g * (lag * self.p.dt_s - self.estimate)
        return self.estimate


# ---------------------------------------------------------------------------------------------
# controllers
# ---------------------------------------------------------------------------------------------
class PidPathTracker:
    """Speed-scheduled parameter-space PID on the preview error ("pid"; module docstring)."""

    params_class = PidPathTrackerParams

    def __init__(self, params: PidPathTrackerParams | Mapping[str, Any] | None = None) -> None:
        self.params = self.params_class.from_dict(params)
        self.table = design.GAIN_TABLE
        self.spec = design.spec_from_table(self.table)
        self.vehicle = self.spec.vehicle
        self._geo = _Geometry(self.params)
        self._pid = _Pid(self.params, self.spec.derivative_filter_s)
        self._last_cmd = 0.0
        self._last_error: float | None = None  # the error the PID saw last (after the fade)
        self._fade_m = self._fade_s0 = self._fade_len = 0.0
        self._reset_extra()

    # subclasses add their states here
    def _reset_extra(self) -> None:
        pass

    def _new_route(self) -> None:
        """A different route object: restart what refers to the old path, keep the rest."""
        pass

    def reset(self) -> None:
        self._pid.reset()
        self._geo.s_hint = None
        self._last_cmd = 0.0
        self._last_error = None
        self._fade_m = self._fade_s0 = self._fade_len = 0.0
        self._reset_extra()

    def _start_fade(self, meas: dict, speed: float, preview: float) -> None:
        """At a route switch: the jump of the control error, to be faded out along the new path."""
        if self._last_error is None or self.params.route_change_fade_s <= 0.0:
            return
        self._fade_m = meas["y_c"] - self._last_error
        self._fade_s0 = meas["s"] + preview
        self._fade_len = max(abs(speed) * self.params.route_change_fade_s, 5.0)

    def _fade_at(self, s_m: float) -> float:
        """Part of the error jump still subtracted at arc length ``s_m`` of the new path:
        0.5 (1 + cos(pi (s - s0) / L)) over L = V T_fade from the switch's preview point s0."""
        if self._fade_m == 0.0:
            return 0.0
        f = min(max((s_m - self._fade_s0) / self._fade_len, 0.0), 1.0)
        return self._fade_m * 0.5 * (1.0 + math.cos(math.pi * f))

    def _offset_per_curvature(self, speed: float, preview: float) -> float:
        """o / rho = l_s^2 / 2 + l_s beta_rho(V) [m^2]: the steady-state preview error per curvature."""
        return 0.5 * preview * preview + preview * lateral_model.sideslip_per_curvature_m(speed, self.vehicle)

    def _feedforward(self, speed: float, rho: float) -> float:
        if not self.params.curvature_feedforward:
            return 0.0
        return (self.vehicle.wheelbase_m + self.vehicle.understeer_gradient_rads2pm * speed * speed) * rho

    def _debug(self, meas: dict | None, **extra: float) -> dict:
        keys = ("lateral_error_m", "heading_error_rad", "preview_error_m", "control_error_m", "curvature_1pm",
                "path_s_m", "preview_m", "kp_radpm", "ki_radpms", "kd_rads_pm", "integral_rad",
                "steer_feedforward_rad", "steer_unclamped_rad", "saturated", "past_end", "low_speed",
                "route_fade_m", "valid")
        dbg = {k: 0.0 for k in keys}
        dbg["integral_rad"] = self._pid.integral
        if meas is not None:
            dbg.update(lateral_error_m=meas["e"], heading_error_rad=meas["dpsi"], preview_error_m=meas["y_geo"],
                       control_error_m=meas["y_c"], curvature_1pm=meas["rho"], path_s_m=meas["s"],
                       past_end=meas["past_end"])
        dbg.update(extra)
        return {k: float(v) for k, v in dbg.items()}

    def _error_and_ff(self, ego: EgoState, meas: dict, speed: float, preview: float) -> tuple[float, float, dict]:
        """(error for the PID, feed-forward steer, extra debug) -- the plain PID uses y_c."""
        return meas["y_c"], self._feedforward(speed, meas["rho"]), {}

    def _after_command(self, u: float) -> None:
        pass

    def _low_speed(self) -> None:
        pass

    def update(self, ego: EgoState, route: Route) -> tuple[float, dict]:
        first = self._geo.route is None
        changed = self._geo.use(route)
        if changed and not first:
            self._pid.prev_error = None
            self._new_route()
        if not all(math.isfinite(v) for v in (ego.x_m, ego.y_m, ego.yaw_rad, ego.speed_mps, ego.yaw_rate_radps)):
            return 0.0, self._debug(None, valid=0.0)
        speed = ego.speed_mps
        preview = self.spec.preview_m(max(speed, self.params.min_speed_mps))
        offset = self._offset_per_curvature(max(speed, self.params.min_speed_mps), preview)
        meas = self._geo.measure(ego, preview, offset)
        if changed and not first:
            self._start_fade(meas, speed, preview)
        fade = self._fade_at(meas["s"] + preview)
        if fade == 0.0:
            self._fade_m = 0.0
        meas["y_c"] -= fade
        self._last_error = meas["y_c"]
        if speed < self.params.min_speed_mps:
            self._pid.prev_error = None
            self._low_speed()
            return float(self._last_cmd), self._debug(meas, low_speed=1.0, valid=1.0, preview_m=preview,
                                                      steer_unclamped_rad=self._last_cmd, route_fade_m=fade)
        gains = design.gains_at(speed, self.table)
        error, ff, extra = self._error_and_ff(ego, meas, speed, preview)
        u, u_raw, saturated = self._pid.step(error, gains, ff)
        self._after_command(u)
        self._last_cmd = u
        return float(u), self._debug(meas, preview_m=preview, kp_radpm=gains[0], ki_radpms=gains[1],
                                     kd_rads_pm=gains[2], integral_rad=self._pid.integral, steer_feedforward_rad=ff,
                                     steer_unclamped_rad=u_raw, saturated=float(saturated), valid=1.0,
                                     route_fade_m=fade, **extra)


class CdobPidPathTracker(PidPathTracker):
    """The PID of :class:`PidPathTracker` inside the modified CDOB ("cdob_pid"; module docstring)."""

    params_class = CdobPidPathTrackerParams

    def _reset_extra(self) -> None:
        p = self.params
        self._model = getattr(self, "_model", None) or _NominalModel(self.spec, p.dt_s)
        self._x: np.ndarray | None = None
        self._sigma = 0.0
        self._u_prev = 0.0
        self._q_comp = LowPassQ(p.q_bandwidth_radps, p.dt_s)
        self._washout = Washout(p.washout_radps, p.dt_s)
        self._q_cmd = LowPassQ(p.q_bandwidth_radps, p.dt_s)
        self._yaw_est = _YawRateEstimator(p.q_bandwidth_radps, p.dt_s)
        self._delay = _DelayEstimator(p)
        self._anchor_gain = 1.0 - math.exp(-p.anchor_radps * p.dt_s)

    def _new_route(self) -> None:
        # the model's path errors refer to the old path: restart it from the measurements; the
        # delay estimate and the PID's integral stay
        self._low_speed()

    def _low_speed(self) -> None:
        # the model is singular at standstill: restart the CDOB from the measurements later,
        # keep the delay estimate (a property of the link, not of the manoeuvre)
        self._x = None
        self._q_comp.reset()
        self._washout.reset()
        self._q_cmd.reset(self._last_cmd)
        self._yaw_est.reset()

    @property
    def delay_estimate_s(self) -> float:
        return self._delay.estimate

    def _error_and_ff(self, ego: EgoState, meas: dict, speed: float, preview: float) -> tuple[float, float, dict]:
        p, geo, model = self.params, self._geo, self._model
        model.update_speed(speed)
        advance = speed * self._delay.estimate if p.preview_advance else 0.0
        sigma = meas["s"] + advance
        x_meas = np.array([model.beta_per_r * ego.yaw_rate_radps, ego.yaw_rate_radps, meas["dpsi"], meas["y_tan"]])
        if self._x is None:
            self._x = x_meas.copy()
            self._q_cmd.reset(self._u_prev)
        else:
            rho_eff = (geo.path.heading(sigma) - geo.path.heading(self._sigma)) / (speed * p.dt_s)
            self._x = model.phi @ self._x + model.g_u * self._u_prev + model.g_rho * rho_eff
            self._x[2:] += self._anchor_gain * (x_meas[2:] - self._x[2:])
        self._sigma = sigma
        # time-delay compensation loop
        rho_adv = geo.path.curvature(sigma)
        y_model = (self._x[3] + geo.bend(sigma, preview) + self._offset_per_curvature(speed, preview) * rho_adv
                   - self._fade_at(sigma + preview))
        model_error = y_model - meas["y_c"]
        comp = self._washout.step(self._q_comp.step(model_error))
        y_fb = meas["y_c"] + comp
        # time-delay estimation loop: Q u (commands up to the previous step) vs (Q / G_r) r
        q_cmd = self._q_cmd.step(self._u_prev)
        applied = self._yaw_est.step(speed, ego.yaw_rate_radps)
        d_hat = q_cmd - applied
        if p.delay_estimation:
            self._delay.step(q_cmd, applied)
        ff = self._feedforward(speed, rho_adv)
        extra = {"disturbance_estimate_rad": d_hat, "applied_steer_estimate_rad": applied, "compensation_m": comp,
                 "model_error_m": model_error, "feedback_error_m": y_fb, "delay_estimate_s": self._delay.estimate,
                 "advance_m": advance, "delay_fit": self._delay.fit}
        return y_fb, ff, extra

    def _debug(self, meas: dict | None, **extra: float) -> dict:
        base = {"disturbance_estimate_rad": 0.0, "applied_steer_estimate_rad": 0.0, "compensation_m": 0.0,
                "model_error_m": 0.0, "feedback_error_m": 0.0, "delay_estimate_s": self._delay.estimate,
                "advance_m": 0.0, "delay_fit": self._delay.fit}
        base.update(extra)
        return super()._debug(meas, **base)

    def _after_command(self, u: float) -> None:
        self._u_prev = u


__all__ = ["PidPathTracker", "PidPathTrackerParams", "CdobPidPathTracker", "CdobPidPathTrackerParams",
           "LowPassQ", "Washout", "q_over_yaw_rate_plant", "wrap_angle"]
