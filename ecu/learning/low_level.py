r"""The ECU's 100 Hz low level on the plant's vehicle model, for the training environments.

One :meth:`LowLevel.tick` is one frame of ``ecu/main.py``'s loop without the I/O:

    ego          = EgoState from the vehicle outputs (speed = sign(vx) hypot(vx, vy), as the ECU
                   builds it from the CAN frames)
    steer_nom    = lateral.update(ego, offset_route(route, decision.lane_offset_m))    "pure_pursuit"
    accel_nom    = longitudinal.update(ego, *decision.speed_reference(ego), 0.01 s)     "speed_pi"
                   (go: the target speed; stop: 0, or the decision's braking profile, as the ECU does)
    cmd          = safety.update(ego, (accel_nom, steer_nom), objects)                 "hocbf_qp" / "none"
    (non-finite cmd -> safe brake, as the ECU does)
    drive, brake = ecu.actuation.accel_to_torques(cmd.accel, ego.speed)
    vehicle      <- (cmd.steer, drive, brake) for 10 ms                                 VehicleBatch

The controllers are the ECU's own, built by name through ``ecu.controllers.make_controller``;
the vehicle is the plant's model (``ecu.learning.vehicle_batch``, the FMU's C code). Differences
from the rig, on purpose: objects are the world's ground truth at the ego's time (no sensor
range, field of view, rate or latency), signals are not quantised to CAN resolution, and a
command acts on the vehicle in the same 10 ms frame (no transport delay).

Skipping the safety filter (speed). On most frames no object is near and the HOCBF filter passes
the nominal command through unchanged, after building its barrier rows. :meth:`tick` first checks
a cheap sufficient condition for that pass-through and calls the filter only when the condition
fails, so the result is the filter's own on every frame. In the filter's notation
(hocbf_filter.py) the row of ego circle k and object circle j holds at the nominal input u iff

    L_kj = 2 r.(a e + v w n) + 2 |dv|^2 - 2 s_k w_m^2 (r.e) + (a1 + a2) 2 r.dv + a1 a2 (r.r - D_j^2) >= 0

with r = c_k - q_j, dv = c_k' - v_j = u0 + s_k w_m n, u0 = v e - v_j. Per object, with
r0 = p - o_j (centre to centre, rho0 = |r0|), |r - r0| <= delta_j = s_max + o_max,j (the
largest ego and object circle offsets) and |dv - u0| <= s_max |w_m|, every pair of the object has

    L_kj >= a1 a2 ((rho0 - delta_j)_+^2 - D_j^2)
            + 2 (a1 + a2) (r0.u0 - rho0 s_max |w_m| - delta_j (|u0| + s_max |w_m|))
            + 2 ((|u0| - s_max |w_m|)_+)^2
            - 2 (rho0 + delta_j) (hypot(a, v w) + s_max w_m^2),

D_j = r_e + r_o,j + min_distance + margin, (a, w) the nominal acceleration and yaw rate. If this
bound is positive (above 1e-3 m^2/s^2 plus 1e-9 of a1 a2 rho0^2, for rounding) for every object,
every row holds and the filter would return the nominal command unchanged: the call is skipped
(tests/ecu/learning/test_low_level.py checks runs with and without the skip frame for frame).
With ``path_horizon_s > 0`` the filter is always called.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ecu.actuation import ActuationParams, accel_to_torques, yaw_rate_from_steer
from ecu.controllers import make_controller
from ecu.controllers.hocbf_filter import HocbfSafetyFilter, circle_cover
from ecu.crosswalk_guard import CrosswalkGuard
from ecu.interfaces import Decision, EgoState, MotionCommand, Route, TrackedObject, offset_route
from ecu.learning.vehicle_batch import DT_S, VehicleBatch, Y
from plant.vehicle_params import VehicleParams
from virtual_env.geometry import Footprint, footprint_distance_many_m, footprints_intersect

SAFE_BRAKE_MPS2 = -6.0  # ecu.main's replacement for a non-finite command
EGO_LENGTH_M = 4.8      # the rig's ego footprint (runtime.scenario defaults)
EGO_WIDTH_M = 1.9

_YX, _YY, _YPSI = Y["x_m"], Y["y_m"], Y["yaw_rad"]
_YVX, _YVY, _YR, _YAX, _YSTEER = Y["vx_mps"], Y["vy_mps"], Y["yaw_rate_radps"], Y["ax_mps2"], Y["steer_angle_rad"]


@dataclass(eq=False)
class Actors:
    """The other road users, one entry per actor, in the map frame (arrays of shape (m,)).

    Positions are the footprint centres [m], ``yaw_rad`` the heading, ``vx_mps``/``vy_mps`` the
    velocity; ``length_m`` x ``width_m`` the footprint; ``kind`` the TrackedObject kind.
    """

    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    vx_mps: np.ndarray
    vy_mps: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    kind: tuple[str, ...]
    ids: tuple[int, ...] = ()

    @classmethod
    def empty(cls) -> "Actors":
        z = np.zeros(0)
        return cls(z, z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), ())

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "length_m", "width_m"):
            setattr(self, name, np.array(getattr(self, name), dtype=float).reshape(-1))
        if not self.ids:
            self.ids = tuple(range(1, len(self.x_m) + 1))
        n = len(self.x_m)
        if len(self.kind) != n or len(self.ids) != n:
            raise ValueError("Actors: every field needs one entry per actor")
        self._geometry: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.x_m)

    def copy(self) -> "Actors":
        return Actors(self.x_m.copy(), self.y_m.copy(), self.yaw_rad.copy(), self.vx_mps.copy(), self.vy_mps.copy(),
                      self.length_m.copy(), self.width_m.copy(), self.kind, self.ids)

    def move(self, dt_s: float) -> None:
        """Constant velocity for ``dt_s``."""
        self.x_m += self.vx_mps * dt_s
        self.y_m += self.vy_mps * dt_s

    def footprints(self) -> np.ndarray:
        """(m, 5) rows [x, y, yaw, length, width] (virtual_env.geometry's array form)."""
        return np.column_stack((self.x_m, self.y_m, self.yaw_rad, self.length_m, self.width_m))

    def circle_geometry(self, max_object_circles: int) -> tuple[np.ndarray, np.ndarray]:
        """Per actor: (circle radius r_o, largest circle offset o_max) of the HOCBF filter's circle
        cover (hocbf_filter.HocbfSafetyFilter.object_circles); cached, sizes do not change."""
        cached = self._geometry.get(max_object_circles)
        if cached is None:
            r_o, o_max = np.zeros(len(self)), np.zeros(len(self))
            for i in range(len(self)):
                long_m = max(self.length_m[i], self.width_m[i])
                short_m = min(self.length_m[i], self.width_m[i])
                n_o = min(max_object_circles, max(1, math.ceil(long_m / max(short_m, 1e-6) - 1e-9)))
                offs, r_o[i] = circle_cover(long_m, short_m, n_o)
                o_max[i] = float(np.max(np.abs(offs)))
            cached = self._geometry[max_object_circles] = (r_o, o_max)
        return cached

    def tracked(self, t_s: float) -> list[TrackedObject]:
        return [TrackedObject(self.ids[i], self.kind[i], t_s, float(self.x_m[i]), float(self.y_m[i]),
                              float(self.yaw_rad[i]), float(self.vx_mps[i]), float(self.vy_mps[i]),
                              float(self.length_m[i]), float(self.width_m[i]))
                 for i in range(len(self.x_m))]


@dataclass
class TickResult:
    """What one frame did: the command sent, whether the filter was called and changed it."""

    accel_mps2: float
    steer_rad: float
    intervened: bool
    fallback: bool
    filter_called: bool


@dataclass
class LowLevelStats:
    """Counters of one episode."""

    ticks: int = 0
    filter_calls: int = 0
    interventions: int = 0
    fallbacks: int = 0
    nonfinite_commands: int = 0
    min_accel_mps2: float = 0.0


class LowLevel:
    """Vehicle plus the ECU's lateral, longitudinal and safety slots (see the module docstring).

    ``safety=False`` fills the safety slot with "none" (the pass-through), for runs without the
    CBF layer. ``*_params`` are the controllers' parameter mappings (``None``: their defaults).
    ``skip_pass_through=False`` calls the filter on every frame (to check that skipping it where
    it would pass the command through changes nothing).
    """

    def __init__(self, safety: bool = True, safety_params: Mapping[str, Any] | None = None,
                 lateral: str = "pure_pursuit", lateral_params: Mapping[str, Any] | None = None,
                 longitudinal: str = "speed_pi", longitudinal_params: Mapping[str, Any] | None = None,
                 safety_name: str = "hocbf_qp", vehicle_params: VehicleParams | None = None,
                 vehicle_backend: str = "auto", skip_pass_through: bool = True,
                 crosswalk_guard: CrosswalkGuard | None = None) -> None:
        self.vehicle = VehicleBatch(1, vehicle_params, backend=vehicle_backend)
        self.lateral = make_controller("lateral", lateral, lateral_params)
        self.longitudinal = make_controller("longitudinal", longitudinal, longitudinal_params)
        self.safety_enabled = bool(safety)
        # the ECU's crosswalk rule (ecu.crosswalk_guard), part of the safety layer as in the ECU
        self.crosswalk_guard = crosswalk_guard if safety and safety_name != "none" else None
        self.safety = make_controller("safety", safety_name, safety_params) if safety \
            else make_controller("safety", "none")
        self._skip_ok = skip_pass_through and isinstance(self.safety, HocbfSafetyFilter) \
            and self.safety.params.path_horizon_s == 0.0
        if isinstance(self.safety, HocbfSafetyFilter):
            sp = self.safety.params
            offsets, self._r_ego = circle_cover(sp.ego_length_m, sp.ego_width_m, sp.ego_circles)
            self._s_max = float(np.max(np.abs(offsets)))
            self._a12 = sp.alpha1_1ps + sp.alpha2_1ps
            self._a1a2 = sp.alpha1_1ps * sp.alpha2_1ps
            self._wheelbase = sp.wheelbase_m
        else:
            self._wheelbase = 4.0
        self._actuation = ActuationParams()  # built once: its checks cost more than the mapping
        self._routes: dict[float, Route] = {}
        self._base_route: Route | None = None
        self.ticks = 0
        self.t_s = 0.0
        self.stats = LowLevelStats()
        self._ego_fp_half_diag = 0.5 * math.hypot(EGO_LENGTH_M, EGO_WIDTH_M)

    # --- state ---------------------------------------------------------------------------------
    def reset(self, x_m: float, y_m: float, yaw_rad: float, speed_mps: float) -> None:
        """Vehicle at a pose and speed (wheels rolling, steering straight), controllers reset, t = 0."""
        self.vehicle.reset(0, x_m, y_m, yaw_rad, speed_mps)
        self.lateral.reset()
        self.longitudinal.reset()
        self.safety.reset()
        self.ticks = 0
        self.t_s = 0.0
        self.stats = LowLevelStats()

    def ego(self) -> EgoState:
        """The ego state as the ECU builds it from the plant's frames."""
        y = self.vehicle.y[0]
        vx, vy = float(y[_YVX]), float(y[_YVY])
        return EgoState(t_s=self.t_s, x_m=float(y[_YX]), y_m=float(y[_YY]), yaw_rad=float(y[_YPSI]),
                        speed_mps=math.copysign(math.hypot(vx, vy), vx), yaw_rate_radps=float(y[_YR]),
                        ax_mps2=float(y[_YAX]), steer_angle_rad=float(y[_YSTEER]))

    def velocity_xy(self) -> tuple[float, float]:
        """Velocity of the CG in the map frame [m/s]."""
        y = self.vehicle.y[0]
        c, s = math.cos(y[_YPSI]), math.sin(y[_YPSI])
        return float(y[_YVX] * c - y[_YVY] * s), float(y[_YVX] * s + y[_YVY] * c)

    def route_for(self, route: Route, lane_offset_m: float) -> Route:
        """``offset_route(route, lane_offset_m)``, made once per offset (the ECU's cache)."""
        if route is not self._base_route:
            self._base_route, self._routes = route, {0.0: route}
        r = self._routes.get(lane_offset_m)
        if r is None:
            r = self._routes[lane_offset_m] = offset_route(route, lane_offset_m)
        return r

    # --- the safety filter's pass-through test --------------------------------------------------
    def filter_needed(self, ego: EgoState, nominal: MotionCommand, actors: Actors) -> bool:
        """False only when the filter is sure to pass ``nominal`` through (module docstring)."""
        if len(actors) == 0:
            return False
        if not self._skip_ok:
            return True
        v, psi, w_m = ego.speed_mps, ego.yaw_rad, ego.yaw_rate_radps
        vals = (ego.x_m, ego.y_m, psi, v, w_m, nominal.accel_mps2, nominal.steer_rad)
        if not all(math.isfinite(val) for val in vals):
            return True
        sp = self.safety.params
        r_o, o_max = actors.circle_geometry(sp.max_object_circles)
        w_nom = yaw_rate_from_steer(nominal.steer_rad, v, self._wheelbase)
        c, s = math.cos(psi), math.sin(psi)
        s_max, aw = self._s_max, abs(w_m)
        r0x, r0y = ego.x_m - actors.x_m, ego.y_m - actors.y_m  # r0 = p - o
        u0x, u0y = v * c - actors.vx_mps, v * s - actors.vy_mps  # u0 = v e - v_o
        rho0 = np.hypot(r0x, r0y)
        u0 = np.hypot(u0x, u0y)
        delta = s_max + o_max
        D = self._r_ego + r_o + (sp.min_distance_m + sp.margin_m)
        bound = (self._a1a2 * (np.maximum(rho0 - delta, 0.0) ** 2 - D * D)
                 + 2.0 * self._a12 * (r0x * u0x + r0y * u0y - rho0 * s_max * aw - delta * (u0 + s_max * aw))
                 + 2.0 * np.maximum(u0 - s_max * aw, 0.0) ** 2
                 - 2.0 * (rho0 + delta) * (math.hypot(nominal.accel_mps2, v * w_nom) + s_max * w_m * w_m))
        return bool(np.any(bound <= 1e-3 + 1e-9 * self._a1a2 * rho0 * rho0))

    # --- one frame -----------------------------------------------------------------------------
    def tick(self, route: Route, decision: Decision, actors: Actors) -> TickResult:
        """One 10 ms frame: controllers on the present state, then the vehicle moves (actors not)."""
        ego = self.ego()
        steer_nom, _ = self.lateral.update(ego, self.route_for(route, decision.lane_offset_m))
        target, target_accel = decision.speed_reference(ego)
        accel_nom, _ = self.longitudinal.update(ego, target, DT_S, target_accel_mps2=target_accel)
        nominal = MotionCommand(accel_nom, steer_nom)
        st = self.stats
        intervened = fallback = called = False
        cmd = nominal
        guard = []
        if self.crosswalk_guard is not None and self.safety_enabled:
            peds = [(float(x), float(y)) for x, y, k in zip(actors.x_m, actors.y_m, actors.kind) if k == "pedestrian"]
            guard = self.crosswalk_guard.objects(ego, peds)
        if self.safety_enabled and (guard or self.filter_needed(ego, nominal, actors)):
            called = True
            st.filter_calls += 1
            cmd, dbg = self.safety.update(ego, nominal, actors.tracked(self.t_s) + guard)
            intervened, fallback = bool(dbg.get("intervened", 0.0)), bool(dbg.get("fallback", 0.0))
        if not (math.isfinite(cmd.accel_mps2) and math.isfinite(cmd.steer_rad)):
            st.nonfinite_commands += 1
            steer = ego.steer_angle_rad if math.isfinite(ego.steer_angle_rad) else 0.0
            cmd = MotionCommand(SAFE_BRAKE_MPS2, steer)
        st.ticks += 1
        st.interventions += intervened
        st.fallbacks += fallback
        st.min_accel_mps2 = min(st.min_accel_mps2, cmd.accel_mps2)
        drive, brake = accel_to_torques(cmd.accel_mps2, ego.speed_mps, self._actuation)
        u = self.vehicle.u[0]
        u[0], u[1], u[2] = cmd.steer_rad, drive, brake
        self.vehicle.step()
        self.ticks += 1
        self.t_s = self.ticks * DT_S  # t = k dt, not a running sum
        return TickResult(cmd.accel_mps2, cmd.steer_rad, intervened, fallback, called)

    # --- contact -------------------------------------------------------------------------------
    def ego_footprint(self) -> Footprint:
        y = self.vehicle.y[0]
        return Footprint(float(y[_YX]), float(y[_YY]), float(y[_YPSI]), EGO_LENGTH_M, EGO_WIDTH_M)

    def near(self, actors: Actors, within_m: float = 0.0) -> np.ndarray:
        """Indices of actors whose bounding circle comes within ``within_m`` of the ego's."""
        if len(actors) == 0:
            return np.zeros(0, dtype=int)
        y = self.vehicle.y[0]
        d = np.hypot(actors.x_m - y[_YX], actors.y_m - y[_YY]) - self._ego_fp_half_diag \
            - 0.5 * np.hypot(actors.length_m, actors.width_m)
        return np.flatnonzero(d <= within_m)

    def collision(self, actors: Actors) -> int:
        """Index of the first actor whose footprint touches the ego's (the world's SAT test,
        ``virtual_env.geometry.footprints_intersect``), or -1. Only actors whose bounding circle
        meets the ego's are tested."""
        idx = self.near(actors)
        if len(idx) == 0:
            return -1
        ego = self.ego_footprint()
        for i in idx:
            other = Footprint(float(actors.x_m[i]), float(actors.y_m[i]), float(actors.yaw_rad[i]),
                              float(actors.length_m[i]), float(actors.width_m[i]))
            if footprints_intersect(ego, other):
                return int(i)
        return -1

    def distances(self, actors: Actors, within_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(indices, footprint distances [m]) of the actors within ``within_m`` (bounding circles)."""
        idx = self.near(actors, within_m)
        if len(idx) == 0:
            return idx, np.zeros(0)
        return idx, footprint_distance_many_m(self.ego_footprint(), actors.footprints()[idx])


def run_decision(low: LowLevel, route: Route, decision: Decision, actors: Actors, n_ticks: int,
                 move_actors=None) -> dict:
    """``n_ticks`` frames of one decision; ``move_actors(dt)`` moves the actors after each frame
    (default: constant velocity). Stops at the first contact. Returns counters of the step."""
    move = move_actors if move_actors is not None else actors.move
    out = {"ticks": 0, "collision_index": -1, "interventions": 0, "fallbacks": 0, "filter_calls": 0}
    for _ in range(n_ticks):
        r = low.tick(route, decision, actors)
        move(DT_S)
        out["ticks"] += 1
        out["interventions"] += r.intervened
        out["fallbacks"] += r.fallback
        out["filter_calls"] += r.filter_called
        hit = low.collision(actors)
        if hit >= 0:
            out["collision_index"] = hit
            break
    return out


__all__ = ["Actors", "LowLevel", "LowLevelStats", "TickResult", "run_decision", "EGO_LENGTH_M", "EGO_WIDTH_M",
           "SAFE_BRAKE_MPS2"]
