r"""Lane-change task (seed ch. 4, DDQN): overtake slower vehicles on a straight 2- or 3-lane road.

Ids ``vve-rig/LaneChange2-v0`` (``n_lanes=2``) and ``vve-rig/LaneChange3-v0`` (``n_lanes=3``);
every :class:`LaneChangeConfig` field can be given to ``gymnasium.make`` (unknown keys raise
``ValueError``), e.g. ``gymnasium.make("vve-rig/LaneChange3-v0", safety=False)``.

Road and route. Lanes of ``lane_width_m`` along +x, lane i (0 = rightmost) centred on
y = i W. The route is lane 0's centre line at ``ego_speed_mps``; a decision's lane_offset_m is
the target lane's index times W (``Decision.lane_offset_m``, one lane = the lane width), so the
lateral controller follows ``offset_route(route, i W)`` as the ECU does.

Episode (seeded by ``reset(seed=...)``; everything random comes from ``self.np_random``). The
ego starts at x = 0 in a uniformly drawn lane at ``ego_speed_mps``. Obstacle vehicles
(4.5 m x 1.8 m, the rig's "vehicle") drive straight in their lanes at a common speed
v_o ~ U(obstacle_speed_min, obstacle_speed_max) plus U(+-obstacle_speed_spread) each. They come
in groups: the first group U(first_group_min, first_group_max) ahead of the ego, the next ones
U(group_gap_min, group_gap_max) further on, as long as the ego (at its speed) meets them before
the goal. A group holds 1 .. n_lanes - 1 vehicles in distinct lanes, within
+-group_x_jitter of the group's position, so one lane is always free where a group is.

Decisions at 5 Hz, low level at 100 Hz (``ecu.learning.low_level``: the plant's vehicle model,
pure_pursuit, speed_pi and, with ``safety=True``, the hocbf_qp safety filter; 20 frames per step).

Actions ``Discrete(3)``: 0 idle (keep the target lane), 1 left, 2 right: the lane left (right) of
the one the ego is in now, i.e. nearest to its lateral position (as highway-env does), so a second
"left" while a change is under way does not add a second lane (:func:`next_target_lane`). A change
beyond the road's edge, or to the lane already targeted, is ignored (counted as idle, no penalty),
and so is one into a lane without a free gap beside the ego (``gap_check``, the ECU's rule
:func:`~ecu.controllers.ddqn_decision.gap_is_free`: no car in that lane within 4.65 m + 2 m + 1 s
of closing speed ahead or behind). Without it the agent's one collision in 200 evaluation
episodes (and the next version's) was a cut-in just ahead of a slower car in the next lane, which
the CBF-QP could only answer by braking in front of it.

Observation ``Box(-1, 1, (5, 5), float32)`` (``ecu.observation``): rows ego and the 4
nearest vehicles within ``observation_range_m``, columns [presence, x, y, vx, vy] in the road
frame, objects relative to the ego; scales X = ``observation_range_m`` (100 m),
Y = n_lanes W (the road's width), V = ``speed_scale_mps`` (30 m/s). Ego row: [1, share of the way
to the goal still to go, y_e / Y (its lane: i / n_lanes at the centre), vx_e / V, vy_e / V].

Reward per step:  ``progress_reward_per_m`` * dx  (dx: the ego's advance along x in the step,
c = 0.05 1/m by default, 0.2 per step at 20 m/s)  +  ``lane_change_reward`` (-0.5) when the action
changed the target lane; on the step that ends the episode also ``goal_reward`` (+50) when the
ego reaches x >= ``goal_distance_m`` (terminated) or ``collision_reward`` (-100) when its
footprint touches a vehicle's (terminated; the world's SAT test). ``time_limit_s`` truncates.

Info (every step): ``success`` (goal reached without collision), ``collision``,
``goal_reached``, ``time_limit``, ``target_lane``, ``lane_changes``, ``distance_m``, ``time_s``,
``speed_mps``, ``min_distance_m`` (least footprint distance to any vehicle so far, sampled at
the end of every step for vehicles within 10 m; 0 after a collision), ``cbf_interventions`` /
``cbf_filter_calls`` / ``cbf_fallbacks`` (frames, episode totals), ``n_obstacles``.

Safety filter parameters. The ECU's default hocbf_qp (2 m VRU distance, alpha = 1.5 1/s, 3 ego
circles) keeps D = 4.7 m of circle-centre distance to a car: more than the lane width, so it
brakes for every car in the next lane and the ego can never overtake. Its distance-rate rule
(hocbf_filter known limit 1) also brakes while passing a car at closing speed u unless
Y^2 >= D^2 + 2 u^2 / (alpha_1 alpha_2) for the lateral centre distance Y. The task's defaults
(:data:`LANE_CHANGE_SAFETY_PARAMS`): min_distance 0.5 m (between vehicles), margin 0.3 m, 5 ego
circles (r_e = 1.06 m), alpha_1 = alpha_2 = 3 1/s: D = 3.03 m, so with W = 4 m a car in the next
lane may be passed at up to u = 3 sqrt((16 - 9.2) / 2) = 5.5 m/s without any braking, and at the
task's 5-8 m/s the filter only trims the ego's speed briefly (to about 18 m/s) while it rear-end
stops behind a car as before. ``safety_params`` is merged over these defaults.
``safety_controller`` picks another registered safety controller (e.g. "hoclf_hocbf_qp"; it is
then called on every frame and gets ``safety_params`` alone).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ecu.controllers import check_finite_fields, params_from_dict
from ecu.controllers.ddqn_decision import ACTION_NAMES, IDLE, LEFT, RIGHT, gap_is_free, next_target_lane  # noqa: F401
from ecu.interfaces import Decision, Route
from ecu.learning.low_level import Actors, LowLevel
from ecu.observation import kinematics_observation, road_frame

DECISION_TICKS = 20  # 5 Hz decisions over the 100 Hz low level
VEHICLE_LENGTH_M, VEHICLE_WIDTH_M = 4.5, 1.8

LANE_CHANGE_SAFETY_PARAMS: dict[str, Any] = {
    "min_distance_m": 0.5, "margin_m": 0.3, "ego_circles": 5, "alpha1_1ps": 3.0, "alpha2_1ps": 3.0,
}


@dataclass(frozen=True)
class LaneChangeConfig:
    """Settings of :class:`LaneChangeEnv` (see the module docstring for what each does)."""

    n_lanes: int = 3
    lane_width_m: float = 4.0
    ego_speed_mps: float = 20.0
    goal_distance_m: float = 600.0
    # 600 m at 20 m/s take 30 s; following a 13 m/s car makes 45 s. The shipped three-lane agent
    # was trained with 40 s (rig train --env time_limit_s=40), which following a car slower than
    # about 13.2 m/s does not make, so that it learnt to overtake; with 45 s it learnt to follow,
    # with 38 s (and no gap check) it reached only 66 %. It is evaluated with these 45 s.
    time_limit_s: float = 45.0
    obstacle_speed_min_mps: float = 12.0
    obstacle_speed_max_mps: float = 15.0
    obstacle_speed_spread_mps: float = 0.3
    first_group_min_m: float = 50.0
    first_group_max_m: float = 80.0
    group_gap_min_m: float = 40.0
    group_gap_max_m: float = 70.0
    group_x_jitter_m: float = 5.0
    goal_reward: float = 50.0
    collision_reward: float = -100.0
    progress_reward_per_m: float = 0.05
    lane_change_reward: float = -0.5
    observation_range_m: float = 100.0
    speed_scale_mps: float = 30.0
    safety: bool = True
    # a change is only made into a free gap (ddqn_decision.gap_is_free), as the ECU's decision slot
    # does; part of the decision layer, so it stays on with safety=False
    gap_check: bool = True
    safety_controller: str = "hocbf_qp"
    safety_params: Mapping[str, Any] | None = field(default=None, hash=False)
    vehicle_backend: str = "auto"

    def __post_init__(self) -> None:
        check_finite_fields(self, positive=("n_lanes", "lane_width_m", "ego_speed_mps", "goal_distance_m",
                                            "time_limit_s", "obstacle_speed_min_mps", "group_gap_min_m",
                                            "observation_range_m", "speed_scale_mps"),
                            non_negative=("obstacle_speed_spread_mps", "first_group_min_m", "group_x_jitter_m"))
        if self.n_lanes < 2:
            raise ValueError("LaneChangeConfig.n_lanes must be >= 2")
        for lo, hi in (("obstacle_speed_min_mps", "obstacle_speed_max_mps"), ("first_group_min_m", "first_group_max_m"),
                       ("group_gap_min_m", "group_gap_max_m")):
            if getattr(self, hi) < getattr(self, lo):
                raise ValueError(f"LaneChangeConfig.{hi} must be >= {lo}")
        if self.obstacle_speed_max_mps + self.obstacle_speed_spread_mps >= self.ego_speed_mps:
            raise ValueError("LaneChangeConfig: obstacles must be slower than the ego")

    def merged_safety_params(self) -> dict[str, Any]:
        """The safety slot's parameters: the task's hocbf_qp defaults under ``safety_params``
        (another controller gets ``safety_params`` alone)."""
        base = LANE_CHANGE_SAFETY_PARAMS if self.safety_controller == "hocbf_qp" else {}
        return {**base, **dict(self.safety_params or {})}


class LaneChangeEnv(gym.Env):
    """The lane-change task (module docstring)."""

    metadata = {"render_modes": [], "render_fps": 5}

    def __init__(self, **config: Any) -> None:
        self.config = c = params_from_dict(LaneChangeConfig, config)
        self.low = LowLevel(safety=c.safety, safety_params=c.merged_safety_params() if c.safety else None,
                            safety_name=c.safety_controller, vehicle_backend=c.vehicle_backend)
        self.route = Route(np.array([[-100.0, 0.0], [c.goal_distance_m + 1000.0, 0.0]]), c.ego_speed_mps)
        self.frame = road_frame((-100.0, 0.0), 0.0)
        self.action_space = spaces.Discrete(3)
        self.observation_space = spaces.Box(-1.0, 1.0, (5, 5), np.float32)
        self.max_steps = int(math.ceil(c.time_limit_s * 5.0 - 1e-9))
        self.actors = Actors.empty()
        self._ep: dict[str, Any] = {}

    # --- episode set-up -----------------------------------------------------------------------
    def _make_obstacles(self, rng: np.random.Generator) -> Actors:
        c = self.config
        v_o = rng.uniform(c.obstacle_speed_min_mps, c.obstacle_speed_max_mps)
        x_limit = (c.goal_distance_m - 30.0) * (1.0 - v_o / c.ego_speed_mps)
        xs, ys, vs = [], [], []
        x = rng.uniform(c.first_group_min_m, c.first_group_max_m)
        while x <= x_limit:
            k = int(rng.integers(1, c.n_lanes))
            for lane in rng.choice(c.n_lanes, size=k, replace=False):
                xs.append(x + rng.uniform(-c.group_x_jitter_m, c.group_x_jitter_m))
                ys.append(float(lane) * c.lane_width_m)
                vs.append(v_o + rng.uniform(-c.obstacle_speed_spread_mps, c.obstacle_speed_spread_mps))
            x += rng.uniform(c.group_gap_min_m, c.group_gap_max_m)
        m = len(xs)
        return Actors(xs, ys, np.zeros(m), vs, np.zeros(m), np.full(m, VEHICLE_LENGTH_M),
                      np.full(m, VEHICLE_WIDTH_M), ("vehicle",) * m)

    def set_situation(self, ego_lane: int, actors: Actors, ego_x_m: float = 0.0,
                      ego_speed_mps: float | None = None) -> np.ndarray:
        """Replace the episode's start by a hand-made one (after ``reset``): the ego in lane
        ``ego_lane`` at ``ego_x_m`` and ``ego_speed_mps`` (default the route speed), and ``actors``.
        Returns the observation."""
        c = self.config
        if not 0 <= ego_lane < c.n_lanes:
            raise ValueError(f"ego_lane must be in [0, {c.n_lanes - 1}], got {ego_lane}")
        v = c.ego_speed_mps if ego_speed_mps is None else float(ego_speed_mps)
        self.low.reset(ego_x_m, ego_lane * c.lane_width_m, 0.0, v)
        self.actors = actors
        self._ep = self._new_episode(ego_lane)
        self._ep["x0_m"] = ego_x_m
        return self._observation()

    def _new_episode(self, lane: int) -> dict[str, Any]:
        return {"target_lane": lane, "steps": 0, "lane_changes": 0, "collision": False, "goal": False,
                "min_distance_m": math.inf, "interventions": 0, "filter_calls": 0, "fallbacks": 0, "x0_m": 0.0}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        c = self.config
        lane = int(self.np_random.integers(0, c.n_lanes))
        self.low.reset(0.0, lane * c.lane_width_m, 0.0, c.ego_speed_mps)
        self.actors = self._make_obstacles(self.np_random)
        self._ep = self._new_episode(lane)
        return self._observation(), self._info()

    # --- observation and info -----------------------------------------------------------------
    def _observation(self) -> np.ndarray:
        c = self.config
        y = self.low.vehicle.y[0]
        ex, ey = float(y[0]), float(y[1])
        togo = min(max((c.goal_distance_m - ex) / c.goal_distance_m, -1.0), 1.0)
        a = self.actors
        return kinematics_observation((ex, ey), self.low.velocity_xy(), a.x_m, a.y_m, a.vx_mps, a.vy_mps, self.frame,
                                      c.observation_range_m, c.n_lanes * c.lane_width_m, c.speed_scale_mps, togo,
                                      range_m=c.observation_range_m)

    def _info(self, time_limit: bool = False) -> dict[str, Any]:
        ep = self._ep
        ego = self.low.ego()
        return {"success": bool(ep["goal"] and not ep["collision"]), "collision": bool(ep["collision"]),
                "goal_reached": bool(ep["goal"]), "time_limit": bool(time_limit),
                "target_lane": int(ep["target_lane"]), "lane_changes": int(ep["lane_changes"]),
                "distance_m": ego.x_m - ep["x0_m"], "time_s": self.low.t_s, "speed_mps": ego.speed_mps,
                "min_distance_m": float(ep["min_distance_m"]), "cbf_interventions": int(ep["interventions"]),
                "cbf_filter_calls": int(ep["filter_calls"]), "cbf_fallbacks": int(ep["fallbacks"]),
                "n_obstacles": len(self.actors)}

    # --- step ---------------------------------------------------------------------------------
    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"invalid action {action!r}; actions: {dict(enumerate(ACTION_NAMES))}")
        if not self._ep:
            raise RuntimeError("step() before reset()")
        c, ep, low, actors = self.config, self._ep, self.low, self.actors
        action = int(action)
        reward = 0.0
        y0 = low.vehicle.y[0]

        def free(lane: int) -> bool:
            return gap_is_free(float(y0[0]), self.low.velocity_xy()[0], lane * c.lane_width_m, c.lane_width_m,
                               actors.x_m, actors.y_m, actors.vx_mps)
        new_lane = next_target_lane(ep["target_lane"], float(y0[1]), action, c.n_lanes, c.lane_width_m,
                                    free if c.gap_check else None)
        if new_lane != ep["target_lane"]:
            ep["target_lane"] = new_lane
            ep["lane_changes"] += 1
            reward += c.lane_change_reward
        decision = Decision(c.ego_speed_mps, ep["target_lane"] * c.lane_width_m)
        x_before = float(low.vehicle.y[0][0])
        for _ in range(DECISION_TICKS):
            r = low.tick(self.route, decision, actors)
            actors.move(0.01)
            ep["interventions"] += r.intervened
            ep["filter_calls"] += r.filter_called
            ep["fallbacks"] += r.fallback
            if low.collision(actors) >= 0:
                ep["collision"] = True
                ep["min_distance_m"] = 0.0
                break
        ep["steps"] += 1
        _, dist = low.distances(actors, 10.0)
        if len(dist):
            ep["min_distance_m"] = min(ep["min_distance_m"], float(dist.min()))
        x_after = float(low.vehicle.y[0][0])
        reward += c.progress_reward_per_m * (x_after - x_before)
        terminated = False
        if ep["collision"]:
            reward += c.collision_reward
            terminated = True
        elif x_after >= c.goal_distance_m:
            ep["goal"] = True
            reward += c.goal_reward
            terminated = True
        truncated = not terminated and ep["steps"] >= self.max_steps
        return self._observation(), float(reward), terminated, truncated, self._info(truncated)
