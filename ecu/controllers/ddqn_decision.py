"""DDQN decisions for the ECU's 5 Hz ``decision`` slot: "ddqn_lane_change" and "ddqn_crosswalk".

The trained agent of the lane-change task (``ecu/learning/lane_change.py``, trained with
``rig train lane3``) runs here on the rig's own inputs: the ego state from the plant's CAN frames
and the world's object list. Each decision builds the task's 5 x 5 observation with the same
function (``ecu.observation.kinematics_observation``, road frame from the route's first
segment, the same scales), asks the exported policy for its greedy action in numpy (``NumpyPolicy``:
microseconds, no torch in the ECU loop) and turns idle / left / right into the target lane, i.e.
``Decision(route speed, lane index * lane width)``. The safety slot below filters every command
the decision leads to, exactly as in training.

The task's geometry must match the scenario: lanes ``lane_width_m`` apart to the left of the
route (the route is the rightmost lane's centre line), ``n_lanes`` of them, and the goal
``goal_distance_m`` along the route from its first waypoint (the observation carries the share of
the way still to go).

"ddqn_crosswalk" (:class:`DdqnCrosswalkDecision`) is the crosswalk emergency-brake agent
(``ecu/learning/crosswalk.py``, ``rig train crosswalk``): go (the route speed) or stop
(``Decision(stop=True)``, which the low level brakes to a standstill). Its ego row carries the
distance from the ego's front (centre + ``ego_length_m`` / 2 along the road) to the crosswalk's
near edge, so the crosswalk is a parameter (``crosswalk_start_m``, ``crosswalk_end_m``,
``crosswalk_width_m``, as the scenario's ``[map] crosswalks`` entry), on a straight route.

How a stop is carried out (``stop_profile``, ``[ecu.params.decision]``):

* ``"none"`` (the default, the shipped runs and the training task): ``Decision(stop=True)``, a
  step of the speed target to 0; the speed PI's step response is the braking (from 15 m/s to a
  standstill in about 12 s and 50 m, wherever that ends);
* ``"constant_decel"``: the seed report's "desired braking profile" (sec. 5.3.1, fig. 5.12;
  ``ecu.braking_profile``). When the agent switches to stop, a profile is anchored at the ego's
  speed then: keep it, then brake at ``stop_decel_mps2`` (or harder, just as much as needed, if
  the stop comes too late for that) so that the front stands ``stop_margin_m`` before the
  crosswalk's near edge. The decision carries it (``Decision.stop_profile``) and the ECU loop
  evaluates it every 10 ms frame, with its deceleration fed forward to the speed PI. While the
  agent keeps saying stop the profile stays; a go drops it, and the next stop anchors a new one.
  A stop decided with the front already at or past the stop point is a plain target of 0.
  Debug key ``stop_profile_decel_mps2`` (the anchored profile's deceleration, 0 without one).
  The agent was trained with ``"none"``: with a profile it sees speeds and distances it did not
  meet in training (it keeps 15 m/s longer), which is a test of the agent, not of the profile.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ecu.braking_profile import STOP_PROFILES, StopProfile
from ecu.controllers import check_finite_fields, params_from_dict
from ecu.interfaces import Decision, EgoState, Route, TrackedObject
from ecu.observation import crosswalk_span_m, kinematics_observation, road_frame
from ecu.policy import NumpyPolicy

POLICY_DIR = Path(__file__).resolve().parents[1] / "policies"
IDLE, LEFT, RIGHT = 0, 1, 2  # the lane-change task's actions (ecu/learning/lane_change.py)
ACTION_NAMES = ("idle", "left", "right")


def load_policy(value: str, owner: str, task: str):
    """The ``NumpyPolicy`` named by a params ``policy`` value: a file (an exported policy.npz) or
    the name of a shipped one (``ecu/policies/NAME/policy.npz``, e.g. "lane2")."""
    path = Path(value)
    if not path.is_file() and (POLICY_DIR / value / "policy.npz").is_file():
        path = POLICY_DIR / value / "policy.npz"
    if not path.is_file():
        shipped = sorted(d.name for d in POLICY_DIR.iterdir() if (d / "policy.npz").is_file())
        raise ValueError(f"{owner}.policy: no policy file {value!r} and no shipped policy of that name "
                         f"(shipped: {shipped}; train one with `rig train {task}`)")
    return NumpyPolicy.load(path)


GAP_MARGIN_M = 2.0   # lane-change gap check: bumper-to-bumper room kept beyond the two half lengths
GAP_TIME_S = 1.0     # ... plus this much time at the closing speed
GAP_HALF_LENGTHS_M = 0.5 * (4.8 + 4.5)  # the ego's and a car's half lengths


def gap_is_free(ego_x_m: float, ego_vx_mps: float, lane_y_m: float, lane_width_m: float, obj_x_m: np.ndarray,
                obj_y_m: np.ndarray, obj_vx_mps: np.ndarray) -> bool:
    """Whether the lane centred on ``lane_y_m`` has room for the ego beside it (road frame: x
    along the road): no object in that lane within GAP_HALF_LENGTHS_M + GAP_MARGIN_M + GAP_TIME_S
    times the closing speed ahead of or behind the ego (a slower car ahead, a faster one behind)."""
    for x, y, vx in zip(obj_x_m, obj_y_m, obj_vx_mps):
        if abs(y - lane_y_m) >= 0.5 * lane_width_m:
            continue
        dx = x - ego_x_m
        closing = ego_vx_mps - vx if dx >= 0.0 else vx - ego_vx_mps
        if abs(dx) < GAP_HALF_LENGTHS_M + GAP_MARGIN_M + GAP_TIME_S * max(closing, 0.0):
            return False
    return True


def next_target_lane(target_lane: int, lateral_m: float, action: int, n_lanes: int, lane_width_m: float,
                     lane_is_free=None) -> int:
    """The target lane after ``action``: idle keeps ``target_lane``; left / right pick the lane
    next to the one the ego is in (nearest to its lateral offset ``lateral_m`` from lane 0's
    centre), within the road, if ``lane_is_free(lane)`` (the gap check) says it has room; else
    the target stays."""
    if action not in (LEFT, RIGHT):
        return target_lane
    current = int(min(max(round(lateral_m / lane_width_m), 0), n_lanes - 1))
    lane = current + (1 if action == LEFT else -1)
    if not 0 <= lane < n_lanes or lane == target_lane:
        return target_lane
    return lane if lane_is_free is None or lane_is_free(lane) else target_lane


def route_frame(route: Route):
    """The road frame of a straight route (origin its first waypoint, x along its first segment),
    as ``ecu.observation.road_frame`` gives it: ((ox, oy), cos, sin)."""
    pts = np.asarray(route.waypoints_m, dtype=float)
    return road_frame((pts[0, 0], pts[0, 1]), math.atan2(pts[1, 1] - pts[0, 1], pts[1, 0] - pts[0, 0]))


@dataclass(frozen=True)
class DdqnLaneChangeParams:
    policy: str = "lane3"  # a shipped policy's name (ecu/policies/NAME) or a policy.npz file (rig train)
    n_lanes: int = 3
    lane_width_m: float = 4.0
    goal_distance_m: float = 600.0
    observation_range_m: float = 100.0
    speed_scale_mps: float = 30.0
    gap_check: bool = True  # a lane change only into a free gap (gap_is_free), as in training

    def __post_init__(self) -> None:
        check_finite_fields(self, positive=("n_lanes", "lane_width_m", "goal_distance_m", "observation_range_m",
                                            "speed_scale_mps"))
        if self.n_lanes < 2:
            raise ValueError("DdqnLaneChangeParams.n_lanes must be >= 2")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> "DdqnLaneChangeParams":
        return params_from_dict(cls, values)


class DdqnLaneChangeDecision:
    """The trained lane-change policy as the ECU's decision maker (see the module docstring)."""

    def __init__(self, params: DdqnLaneChangeParams | Mapping[str, Any] | None = None) -> None:
        self.params = p = DdqnLaneChangeParams.from_dict(params)
        self.policy = load_policy(p.policy, "DdqnLaneChangeParams", f"lane{p.n_lanes}")
        if self.policy.obs_dim != 25 or self.policy.n_actions != 3:
            raise ValueError(f"DdqnLaneChangeParams.policy {p.policy!r}: not a lane-change policy "
                             f"({self.policy.obs_shape} -> {self.policy.n_actions} actions)")
        self.target_lane: int | None = None
        self.lane_changes = 0

    def reset(self) -> None:
        self.target_lane = None
        self.lane_changes = 0

    def observation(self, ego: EgoState, objects: Sequence[TrackedObject], route: Route) -> np.ndarray:
        p = self.params
        frame = route_frame(route)
        (ox, oy), c, s = frame
        along = c * (ego.x_m - ox) + s * (ego.y_m - oy)
        togo = min(max((p.goal_distance_m - along) / p.goal_distance_m, -1.0), 1.0)
        v = (ego.speed_mps * math.cos(ego.yaw_rad), ego.speed_mps * math.sin(ego.yaw_rad))
        obj = np.array([(o.x_m, o.y_m, o.vx_mps, o.vy_mps) for o in objects], dtype=float).reshape(-1, 4)
        return kinematics_observation((ego.x_m, ego.y_m), v, obj[:, 0], obj[:, 1], obj[:, 2], obj[:, 3], frame,
                                      p.observation_range_m, p.n_lanes * p.lane_width_m, p.speed_scale_mps, togo,
                                      range_m=p.observation_range_m)

    def update(self, ego: EgoState, objects: Sequence[TrackedObject], route: Route) -> tuple[Decision, dict]:
        p = self.params
        obs = self.observation(ego, objects, route)
        if self.target_lane is None:  # start in the lane the ego is in
            self.target_lane = int(min(max(round(float(obs[0, 2]) * p.n_lanes), 0), p.n_lanes - 1))
        action = self.policy.act(obs)
        free = None
        if p.gap_check:
            (ox, oy), c, s_ = route_frame(route)
            ex, ey = ego.x_m - ox, ego.y_m - oy
            ox_ = np.array([c * (o.x_m - ox) + s_ * (o.y_m - oy) for o in objects])
            oy_ = np.array([-s_ * (o.x_m - ox) + c * (o.y_m - oy) for o in objects])
            ovx = np.array([c * o.vx_mps + s_ * o.vy_mps for o in objects])
            evx = ego.speed_mps * (math.cos(ego.yaw_rad) * c + math.sin(ego.yaw_rad) * s_)

            def free(lane: int) -> bool:
                return gap_is_free(c * ex + s_ * ey, evx, lane * p.lane_width_m, p.lane_width_m, ox_, oy_, ovx)
        lane = next_target_lane(self.target_lane, float(obs[0, 2]) * p.n_lanes * p.lane_width_m, action, p.n_lanes,
                                p.lane_width_m, free)
        if lane != self.target_lane:
            self.target_lane = lane
            self.lane_changes += 1
        return (Decision(route.speed_mps, self.target_lane * p.lane_width_m),
                {"action": float(action), "target_lane": float(self.target_lane),
                 "lane_offset_m": self.target_lane * p.lane_width_m, "target_speed_mps": route.speed_mps,
                 "lane_changes": float(self.lane_changes)})


MAX_STOP_DECEL_MPS2 = 9.81  # DdqnCrosswalkParams.stop_decel_mps2: 1 g at most


@dataclass(frozen=True)
class DdqnCrosswalkParams:
    policy: str = "crosswalk"  # as DdqnLaneChangeParams.policy
    crosswalk_start_m: tuple[float, float] | None = None  # the crosswalk's centre line, as in the map
    crosswalk_end_m: tuple[float, float] | None = None
    crosswalk_width_m: float = 3.0
    ego_length_m: float = 4.8
    observation_range_m: float = 100.0
    lateral_scale_m: float = 20.0
    speed_scale_mps: float = 20.0
    # how a stop is carried out (module docstring): "none" a target of 0, "constant_decel" the profile
    stop_profile: str = "none"
    stop_decel_mps2: float = 1.5  # the profile's comfortable deceleration (harder only if the stop comes late)
    stop_margin_m: float = 6.0    # the profile's stop point: the ego's front this far before the near edge

    def __post_init__(self) -> None:
        check_finite_fields(self, positive=("crosswalk_width_m", "ego_length_m", "observation_range_m",
                                            "lateral_scale_m", "speed_scale_mps", "stop_decel_mps2"),
                            non_negative=("stop_margin_m",))
        if not isinstance(self.stop_profile, str) or self.stop_profile not in STOP_PROFILES:
            raise ValueError(f"DdqnCrosswalkParams.stop_profile must be one of {list(STOP_PROFILES)}, "
                             f"got {self.stop_profile!r}")
        if self.stop_decel_mps2 > MAX_STOP_DECEL_MPS2:
            raise ValueError(f"DdqnCrosswalkParams.stop_decel_mps2 must be at most {MAX_STOP_DECEL_MPS2} m/s^2 "
                             f"(about 1 g, beyond any comfortable stop), got {self.stop_decel_mps2}")
        for name in ("crosswalk_start_m", "crosswalk_end_m"):
            v = getattr(self, name)
            if v is None:
                raise ValueError(f"DdqnCrosswalkParams.{name} is required: the crosswalk's centre line end, [x, y]")
            try:
                xy = (float(v[0]), float(v[1]))
            except (TypeError, ValueError, IndexError):
                raise ValueError(f"DdqnCrosswalkParams.{name} must be [x, y] in metres, got {v!r}") from None
            if len(v) != 2 or not all(math.isfinite(c) for c in xy):
                raise ValueError(f"DdqnCrosswalkParams.{name} must be [x, y] in metres, got {v!r}")
            object.__setattr__(self, name, xy)
        if self.crosswalk_start_m == self.crosswalk_end_m:
            raise ValueError("DdqnCrosswalkParams: crosswalk_start_m and crosswalk_end_m are the same point")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> "DdqnCrosswalkParams":
        return params_from_dict(cls, values)


GO, STOP = 0, 1  # the crosswalk task's actions (ecu/learning/crosswalk.py)


class DdqnCrosswalkDecision:
    """The trained crosswalk emergency-brake policy as the ECU's decision maker (module docstring)."""

    def __init__(self, params: DdqnCrosswalkParams | Mapping[str, Any] | None = None) -> None:
        self.params = p = DdqnCrosswalkParams.from_dict(params)
        self.policy = load_policy(p.policy, "DdqnCrosswalkParams", "crosswalk")
        if self.policy.obs_dim != 25 or self.policy.n_actions != 2:
            raise ValueError(f"DdqnCrosswalkParams.policy {p.policy!r}: not a crosswalk policy "
                             f"({self.policy.obs_shape} -> {self.policy.n_actions} actions)")
        self.stops = 0
        self._last: int | None = None
        self._profile: StopProfile | None = None

    def reset(self) -> None:
        self.stops = 0
        self._last = None
        self._profile = None

    def _start_profile(self, ego: EgoState, route: Route) -> StopProfile | None:
        """The braking profile of a stop decided now (module docstring), None if not wanted or too late."""
        p = self.params
        (ox, oy), c, s = route_frame(route)
        near, _ = crosswalk_span_m(((ox, oy), c, s), p.crosswalk_start_m, p.crosswalk_end_m, p.crosswalk_width_m)
        return StopProfile.start((ox, oy), c, s, near - p.stop_margin_m, 0.5 * p.ego_length_m, ego.x_m, ego.y_m,
                                 ego.speed_mps, p.stop_decel_mps2)

    def observation(self, ego: EgoState, objects: Sequence[TrackedObject], route: Route) -> np.ndarray:
        p = self.params
        frame = route_frame(route)
        (ox, oy), c, s = frame
        near, _ = crosswalk_span_m(frame, p.crosswalk_start_m, p.crosswalk_end_m, p.crosswalk_width_m)
        front = c * (ego.x_m - ox) + s * (ego.y_m - oy) + 0.5 * p.ego_length_m
        dist = min(max((near - front) / p.observation_range_m, -1.0), 1.0)
        v = (ego.speed_mps * math.cos(ego.yaw_rad), ego.speed_mps * math.sin(ego.yaw_rad))
        obj = np.array([(o.x_m, o.y_m, o.vx_mps, o.vy_mps) for o in objects], dtype=float).reshape(-1, 4)
        return kinematics_observation((ego.x_m, ego.y_m), v, obj[:, 0], obj[:, 1], obj[:, 2], obj[:, 3], frame,
                                      p.observation_range_m, p.lateral_scale_m, p.speed_scale_mps, dist,
                                      range_m=p.observation_range_m)

    def update(self, ego: EgoState, objects: Sequence[TrackedObject], route: Route) -> tuple[Decision, dict]:
        obs = self.observation(ego, objects, route)
        action = self.policy.act(obs)
        if action == STOP and self._last != STOP:
            self.stops += 1
            if self.params.stop_profile != "none":
                self._profile = self._start_profile(ego, route)
        if action != STOP:
            self._profile = None
        self._last = action
        dbg = {"action": float(action), "stop": float(action == STOP), "target_speed_mps": route.speed_mps,
               "distance_to_crosswalk_m": float(obs[0, 1]) * self.params.observation_range_m,
               "stop_decisions": float(self.stops)}
        if self.params.stop_profile != "none":
            dbg["stop_profile_decel_mps2"] = 0.0 if self._profile is None else self._profile.decel_mps2
        return Decision(route.speed_mps, 0.0, stop=action == STOP, stop_profile=self._profile), dbg
