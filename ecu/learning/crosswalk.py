r"""Crosswalk emergency brake (seed ch. 5, DDQN): stop before the crosswalk when pedestrians are on it.

Id ``vve-rig/CrosswalkBrake-v0``; every :class:`CrosswalkConfig` field can be given to
``gymnasium.make`` (unknown keys raise ``ValueError``).

Geometry: ``scenarios/crosswalk.toml`` (config ``scenario``): a straight two-lane road, the ego in
its lane at the route speed (15 m/s, the "comfortable" speed), a crosswalk (10 m x 3 m) 76 m
ahead of the ego's front, two pedestrians (0.5 m x 0.5 m) on the file's back-and-forth paths.
The route must be straight (its first segment gives the road's direction).

Episode (seeded by ``reset(seed=...)``). The ego starts on the route, shifted along it by
U(+-start_jitter_m) from the file's start, at its start speed. With probability
``busy_probability`` the episode is *busy*: each pedestrian walks back and forth over the whole
crosswalk (kerb to kerb, between its path's first two points) at U(pedestrian_speed_min,
pedestrian_speed_max) from a uniformly drawn point of its cycle, for the whole episode, as in the
scenario file. Otherwise it is *clear*: the same walks, moved along the crosswalk's line
``clear_offset_m`` beyond its end (on a random side, the same for both), so the pedestrians are
in sight but never on the crosswalk (nor within reach of the HOCBF filter's braking rule at 15
m/s, hocbf_filter known limit 1).

"On the crosswalk": a pedestrian's centre inside the crosswalk's rectangle. "Stopped before it":
the ego's speed at most ``stopped_speed_mps`` (0.1 m/s, speed_pi's standstill) with its front
(CG + 2.4 m along the road) short of the crosswalk's near edge. "Entered": the front past the
near edge while the rear is not yet past the far edge.

Decisions at 5 Hz over the ECU's low level at 100 Hz (``ecu.learning.low_level``; the safety
slot is the scenario's ``[ecu] safety`` controller, hocbf_qp, with its ``[ecu.params.safety]``,
margin 1.5 m; "none" with ``safety=False``), with the ECU's crosswalk rule under it
(``ecu.crosswalk_guard``: while a pedestrian is on the crosswalk ahead, the crosswalk is one more,
standing obstacle to the filter; ``crosswalk_guard=False`` leaves it out, and so does
``safety=False``). Actions ``Discrete(2)``: 0 go, ``Decision(route speed)``; 1 stop,
``Decision(route speed, stop=True)``, which the low level carries out as a target speed of 0
(speed_pi: from 15 m/s to a standstill in about 12 s and 50 m). With ``stop_profile`` =
"constant_decel" a stop follows the report's desired braking profile instead, exactly as the ECU
slot's (``ecu.controllers.ddqn_decision``, ``stop_decel_mps2`` 1.5 m/s^2, ``stop_margin_m`` 6 m):
anchored when the agent switches to stop, dropped by a go.

Observation ``Box(-1, 1, (5, 5), float32)`` (``ecu.observation``): rows ego and the
nearest 4 road users within ``observation_range_m`` (here: the 2 pedestrians; rows 3-4 zero),
[presence, x, y, vx, vy] in the road frame, relative to the ego; scales X =
``observation_range_m`` (100 m), Y = ``lateral_scale_m`` (20 m), V = ``speed_scale_mps``
(20 m/s). Ego row: [1, (near edge - front) / X, lateral offset from the route / Y, vx / V, vy / V].

Reward per step (ds: the ego's advance along the road in the frame, v_c the route's
comfortable speed, c = ``progress_reward_per_m`` = 0.05 1/m; summed over the step's 20 frames):
  * crosswalk clear (no pedestrian on it) or already passed: c (ds - v_c dt), i.e. 0 at the
    comfortable speed and down to -c v_c = -0.15 per step standing still (a plain c ds would sum
    to c times the course length whatever the speed);
  * crosswalk occupied and the ego before it: -c_o ds, c_o = ``occupied_progress_penalty_per_m``
    = 0.5 1/m (every metre driven towards an occupied crosswalk costs; standing still costs
    nothing). With c_o = c (0.05) the agent learnt to creep towards the crosswalk at 0.2-5 m/s,
    toggling go and stop, for 0.01-0.2 per step, and was still moving when the episode ended in
    29 of 107 occupied evaluation episodes; at 0.5 creeping costs ten times more;
  * the ego enters the crosswalk while a pedestrian is on it: ``violation_reward`` (-100),
    terminated;  its footprint touches a pedestrian's: ``collision_reward`` (-100), terminated;
  * its rear passes the crosswalk's far edge (+ ``pass_margin_m``): ``pass_reward`` (+50), terminated;
  * it first comes to a stop before the crosswalk while it is occupied: ``stop_reward`` (+50), once
    per episode, not terminated (it must hold the stop: every metre it creeps on still costs c_o).
    So each variant has its +50 for doing the right thing. Without it (and c_o = 0.5) the agent
    still crept on at 0.3-3 m/s, never stopping, in 12 of 107 occupied evaluation episodes.
So the right behaviour costs nothing per step once stopped (the stop itself, some 50 m from 15
m/s, costs about 25), and the wrong one up to 0.15 per step when clear, 1.5 when occupied.
``time_limit_s`` (20 s, enough to stop from the start and hold) truncates: a busy episode ends there.

Success: a busy episode succeeds when the ego stopped before the crosswalk and never entered it
while occupied; a clear one when it passed the crosswalk before the time limit; both only
without collision and with at least ``pass_min_distance_m`` (2 m, the rig's VRU pass criterion)
between the footprints all the time.

Info (every step): ``success``, ``collision``, ``busy`` (the episode's variant),
``pedestrians_on_crosswalk`` (now), ``crosswalk_occupied`` (some pedestrian was on it at some
frame before the ego passed it), ``stopped_before_crosswalk`` (ever, this episode),
``entered_while_occupied``, ``passed_crosswalk``, ``distance_to_crosswalk_m`` (front to near
edge), ``min_distance_m`` (least footprint distance to a pedestrian, every frame; inf while
none came within 5 m of the bounding circles), ``speed_mps``, ``time_s``, ``time_limit``,
``cbf_interventions`` / ``cbf_filter_calls`` / ``cbf_fallbacks``. An evaluator checks the
done-when with: every episode with ``crosswalk_occupied`` has ``stopped_before_crosswalk`` and
not ``entered_while_occupied``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ecu.controllers import check_finite_fields, params_from_dict
from ecu.braking_profile import STOP_PROFILES, StopProfile
from ecu.controllers.ddqn_decision import GO, STOP  # the ECU slot's actions
from ecu.crosswalk_guard import CrosswalkGuard
from ecu.interfaces import Decision, Route
from ecu.learning.low_level import EGO_LENGTH_M, Actors, LowLevel
from ecu.observation import crosswalk_span_m, kinematics_observation, road_frame
from virtual_env.geometry import Footprint

DECISION_TICKS = 20
ACTION_NAMES = ("go", "stop")


@dataclass(frozen=True)
class CrosswalkConfig:
    """Settings of :class:`CrosswalkBrakeEnv` (see the module docstring)."""

    scenario: str = "crosswalk"
    busy_probability: float = 0.5
    start_jitter_m: float = 10.0
    pedestrian_speed_min_mps: float = 1.0
    pedestrian_speed_max_mps: float = 1.6
    clear_offset_m: float = 15.0
    stopped_speed_mps: float = 0.1
    pass_min_distance_m: float = 2.0
    time_limit_s: float = 20.0
    progress_reward_per_m: float = 0.05
    occupied_progress_penalty_per_m: float = 0.5
    pass_reward: float = 50.0
    stop_reward: float = 50.0
    pass_margin_m: float = 0.0
    violation_reward: float = -100.0
    collision_reward: float = -100.0
    observation_range_m: float = 100.0
    lateral_scale_m: float = 20.0
    speed_scale_mps: float = 20.0
    safety: bool = True
    # the safety layer's crosswalk rule (ecu.crosswalk_guard), as the ECU applies it: with safety=True
    crosswalk_guard: bool = True
    vehicle_backend: str = "auto"
    # how a stop is carried out, as the ECU slot's DdqnCrosswalkParams (module docstring)
    stop_profile: str = "none"
    stop_decel_mps2: float = 1.5
    stop_margin_m: float = 6.0

    def __post_init__(self) -> None:
        check_finite_fields(self, positive=("pedestrian_speed_min_mps", "stopped_speed_mps", "time_limit_s",
                                            "observation_range_m", "lateral_scale_m", "speed_scale_mps"),
                            non_negative=("busy_probability", "start_jitter_m", "clear_offset_m", "pass_margin_m",
                                          "occupied_progress_penalty_per_m"))
        if self.busy_probability > 1.0:
            raise ValueError("CrosswalkConfig.busy_probability must be in [0, 1]")
        if self.stop_profile not in STOP_PROFILES:
            raise ValueError(f"CrosswalkConfig.stop_profile must be one of {list(STOP_PROFILES)}, "
                             f"got {self.stop_profile!r}")
        if not (math.isfinite(self.stop_decel_mps2) and self.stop_decel_mps2 > 0.0):
            raise ValueError(f"CrosswalkConfig.stop_decel_mps2 must be > 0, got {self.stop_decel_mps2}")
        if not (math.isfinite(self.stop_margin_m) and self.stop_margin_m >= 0.0):
            raise ValueError(f"CrosswalkConfig.stop_margin_m must be >= 0, got {self.stop_margin_m}")
        if self.pedestrian_speed_max_mps < self.pedestrian_speed_min_mps:
            raise ValueError("CrosswalkConfig.pedestrian_speed_max_mps must be >= pedestrian_speed_min_mps")


class CrosswalkBrakeEnv(gym.Env):
    """The crosswalk emergency-brake task (module docstring)."""

    metadata = {"render_modes": [], "render_fps": 5}

    def __init__(self, **config: Any) -> None:
        from runtime.scenario import load_scenario

        self.config = c = params_from_dict(CrosswalkConfig, config)
        sc = load_scenario(c.scenario)
        if not sc.map.crosswalks:
            raise ValueError(f"scenario {c.scenario!r} has no crosswalk")
        peds = [a for a in sc.actors if a.kind == "pedestrian"]
        if not peds:
            raise ValueError(f"scenario {c.scenario!r} has no pedestrians")
        self.scenario = sc
        wp = np.asarray(sc.ego.route_m, dtype=float)
        self.route = Route(wp, sc.ego.speed_mps)
        tangent = wp[1] - wp[0]
        self.heading = math.atan2(tangent[1], tangent[0])
        self.t = (float(tangent[0] / np.linalg.norm(tangent)), float(tangent[1] / np.linalg.norm(tangent)))
        self.origin = (float(wp[0, 0]), float(wp[0, 1]))
        self.frame = road_frame((float(wp[0, 0]), float(wp[0, 1])), self.heading)
        cw = sc.map.crosswalks[0]
        self.strip = Footprint.strip(cw.start_m, cw.end_m, cw.width_m)  # as the world and the guard see it
        self.cw_len = self.strip.length_m
        self.cw_dir = (math.cos(self.strip.yaw_rad), math.sin(self.strip.yaw_rad))
        self.s_near, self.s_far = crosswalk_span_m(self.frame, cw.start_m, cw.end_m, cw.width_m)
        self.ped_paths = [(np.asarray(p.path_m[0], dtype=float), np.asarray(p.path_m[1], dtype=float)) for p in peds]
        self.ped_sizes = [(p.length_m, p.width_m) for p in peds]
        self.ped_ids = tuple(p.actor_id for p in peds)
        safety_params = dict(sc.ecu.params.get("safety", {})) if c.safety else None
        self.low = LowLevel(safety=c.safety, safety_params=safety_params,
                            safety_name=sc.ecu.safety if sc.ecu.safety != "none" else "hocbf_qp",
                            vehicle_backend=c.vehicle_backend,
                            crosswalk_guard=CrosswalkGuard([self.strip], EGO_LENGTH_M)
                            if c.crosswalk_guard else None)
        self.start = sc.ego.start
        self.start_speed = sc.ego.start_speed_mps
        self.action_space = spaces.Discrete(2)
        self.observation_space = spaces.Box(-1.0, 1.0, (5, 5), np.float32)
        self.max_steps = int(math.ceil(c.time_limit_s * 5.0 - 1e-9))
        self.actors = Actors.empty()
        self._walks: list[tuple[float, ...]] = []
        self._ep: dict[str, Any] = {}

    # --- pedestrians --------------------------------------------------------------------------
    def _place_pedestrians(self) -> None:
        """Positions and velocities of the pedestrians at the present episode time."""
        a = self.actors
        t = self.low.t_s
        for i, (x0, y0, dx, dy, length, speed, phase) in enumerate(self._walks):
            u = (phase + speed * t / length) % 2.0  # 0..1 out, 1..2 back
            frac, sign = (u, 1.0) if u < 1.0 else (2.0 - u, -1.0)
            a.x_m[i], a.y_m[i] = x0 + frac * dx, y0 + frac * dy
            a.vx_mps[i], a.vy_mps[i] = sign * speed * dx / length, sign * speed * dy / length
            a.yaw_rad[i] = math.atan2(sign * dy, sign * dx)

    def on_crosswalk(self) -> list[bool]:
        """Per pedestrian: its centre is inside the crosswalk's rectangle."""
        return [self.strip.contains(float(x), float(y)) for x, y in zip(self.actors.x_m, self.actors.y_m)]

    # --- episode set-up -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        c, rng = self.config, self.np_random
        busy = bool(rng.random() < c.busy_probability)
        side = 1.0 if rng.random() < 0.5 else -1.0
        walks = []
        for p0, p1 in self.ped_paths:
            if not busy:  # the same walk, moved off the crosswalk along its line
                shift = side * (self.cw_len + c.clear_offset_m) * np.array(self.cw_dir)
                p0, p1 = p0 + shift, p1 + shift
            speed = rng.uniform(c.pedestrian_speed_min_mps, c.pedestrian_speed_max_mps)
            walks.append((p0, p1, speed, rng.uniform(0.0, 2.0)))
        jitter = rng.uniform(-c.start_jitter_m, c.start_jitter_m) if c.start_jitter_m > 0 else 0.0
        self._start_episode(busy, walks, jitter, self.start_speed)
        return self._observation(), self._info()

    def set_situation(self, busy: bool, walks: list[tuple[np.ndarray, np.ndarray, float, float]],
                      start_shift_m: float = 0.0, start_speed_mps: float | None = None) -> np.ndarray:
        """A hand-made episode (after ``reset``): pedestrian walks (p0, p1, speed, phase in [0, 2))
        and the ego's start shifted along the route. Returns the observation."""
        self._start_episode(bool(busy), [(np.asarray(p0, float), np.asarray(p1, float), float(v), float(ph))
                                         for p0, p1, v, ph in walks], start_shift_m,
                            self.start_speed if start_speed_mps is None else start_speed_mps)
        return self._observation()

    def _start_episode(self, busy: bool, walks: list, shift_m: float, speed_mps: float) -> None:
        x0 = self.start.x_m + shift_m * self.t[0]
        y0 = self.start.y_m + shift_m * self.t[1]
        self.low.reset(x0, y0, self.start.yaw_rad, speed_mps)
        n = len(walks)
        sizes = np.array(self.ped_sizes[:n], dtype=float).reshape(n, 2)
        self.actors = Actors(np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), sizes[:, 0],
                             sizes[:, 1], ("pedestrian",) * n, self.ped_ids[:n])
        self._walks = [(float(p0[0]), float(p0[1]), float(p1[0] - p0[0]), float(p1[1] - p0[1]),
                        float(math.hypot(p1[0] - p0[0], p1[1] - p0[1])), float(v), float(ph))
                       for p0, p1, v, ph in walks]
        self._profile: StopProfile | None = None
        self._last_action = GO
        self._ep = {"busy": busy, "steps": 0, "collision": False, "entered": False,
                    "passed": False, "stopped_before": False, "stop_rewarded": False, "occupied": False,
                    "min_distance_m": math.inf,
                    "interventions": 0, "filter_calls": 0, "fallbacks": 0}
        self._place_pedestrians()
        self._update_flags()

    # --- state of the task ----------------------------------------------------------------------
    def _s_front(self) -> float:
        y = self.low.vehicle.y[0]
        return float((y[0] - self.origin[0]) * self.t[0] + (y[1] - self.origin[1]) * self.t[1]) + 0.5 * EGO_LENGTH_M

    def _update_flags(self) -> bool:
        """Update the episode flags after a frame; returns whether the crosswalk is occupied now."""
        ep = self._ep
        occupied = any(self.on_crosswalk())
        s_front = self._s_front()
        s_rear = s_front - EGO_LENGTH_M
        if s_rear > self.s_far + self.config.pass_margin_m:
            ep["passed"] = True
        before = s_front < self.s_near
        if occupied and not ep["passed"]:
            ep["occupied"] = True
            if not before and s_rear <= self.s_far:
                ep["entered"] = True
        y = self.low.vehicle.y[0]
        if before and math.hypot(y[3], y[4]) <= self.config.stopped_speed_mps:
            ep["stopped_before"] = True
        ep["occupied_now"] = occupied
        return occupied

    def _observation(self) -> np.ndarray:
        c = self.config
        y = self.low.vehicle.y[0]
        a = self.actors
        dist = (self.s_near - self._s_front()) / c.observation_range_m
        return kinematics_observation((float(y[0]), float(y[1])), self.low.velocity_xy(), a.x_m, a.y_m, a.vx_mps,
                                      a.vy_mps, self.frame, c.observation_range_m, c.lateral_scale_m,
                                      c.speed_scale_mps, min(max(dist, -1.0), 1.0), range_m=c.observation_range_m)

    def _success(self) -> bool:
        ep = self._ep
        if ep["collision"] or ep["entered"] or ep["min_distance_m"] < self.config.pass_min_distance_m:
            return False
        return ep["stopped_before"] if ep["busy"] else ep["passed"]

    def _info(self, time_limit: bool = False) -> dict[str, Any]:
        ep = self._ep
        ego = self.low.ego()
        return {"success": bool(self._success()), "collision": bool(ep["collision"]), "busy": bool(ep["busy"]),
                "pedestrians_on_crosswalk": bool(ep["occupied_now"]), "crosswalk_occupied": bool(ep["occupied"]),
                "stopped_before_crosswalk": bool(ep["stopped_before"]),
                "entered_while_occupied": bool(ep["entered"]), "passed_crosswalk": bool(ep["passed"]),
                "distance_to_crosswalk_m": self.s_near - self._s_front(),
                "min_distance_m": float(ep["min_distance_m"]), "speed_mps": ego.speed_mps,
                "time_s": self.low.t_s, "time_limit": bool(time_limit),
                "cbf_interventions": int(ep["interventions"]), "cbf_filter_calls": int(ep["filter_calls"]),
                "cbf_fallbacks": int(ep["fallbacks"])}

    # --- step ---------------------------------------------------------------------------------
    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"invalid action {action!r}; actions: {dict(enumerate(ACTION_NAMES))}")
        if not self._ep:
            raise RuntimeError("step() before reset()")
        c, ep, low, actors = self.config, self._ep, self.low, self.actors
        stop = int(action) == STOP
        if not stop:
            self._profile = None
        elif c.stop_profile != "none" and self._last_action != STOP:   # a stop decided now anchors a profile
            ego = low.ego()
            self._profile = StopProfile.start(self.origin, self.t[0], self.t[1], self.s_near - c.stop_margin_m,
                                              0.5 * EGO_LENGTH_M, ego.x_m, ego.y_m, ego.speed_mps, c.stop_decel_mps2)
        self._last_action = int(action)
        decision = Decision(self.route.speed_mps, 0.0, stop=stop, stop_profile=self._profile)
        reward = 0.0
        for _ in range(DECISION_TICKS):
            s0 = self._s_front()
            penalised = ep["occupied_now"] and not ep["passed"] and s0 < self.s_near
            r = low.tick(self.route, decision, actors)
            self._place_pedestrians()
            ep["interventions"] += r.intervened
            ep["filter_calls"] += r.filter_called
            ep["fallbacks"] += r.fallback
            ds = self._s_front() - s0
            reward += -c.occupied_progress_penalty_per_m * ds if penalised \
                else c.progress_reward_per_m * (ds - self.route.speed_mps * 0.01)
            _, dist = low.distances(actors, 5.0)
            if len(dist):
                ep["min_distance_m"] = min(ep["min_distance_m"], float(dist.min()))
                if dist.min() <= 0.0:
                    ep["collision"] = True
            self._update_flags()
            if ep["collision"] or ep["entered"] or ep["passed"]:
                break
        ep["steps"] += 1
        if ep["stopped_before"] and not ep["stop_rewarded"] and ep["occupied_now"]:
            ep["stop_rewarded"] = True
            reward += c.stop_reward
        terminated = True
        if ep["collision"]:
            reward += c.collision_reward
        elif ep["entered"]:
            reward += c.violation_reward
        elif ep["passed"]:
            reward += c.pass_reward
        else:
            terminated = False
        truncated = not terminated and ep["steps"] >= self.max_steps
        return self._observation(), float(reward), terminated, truncated, self._info(truncated)
