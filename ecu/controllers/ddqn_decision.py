"""DDQN lane-change decisions for the ECU's 5 Hz ``decision`` slot ("ddqn_lane_change").

The trained agent of the lane-change task (``ecu/learning/lane_change.py``, trained with
``rig train lane3``) runs here on the rig's own inputs: the ego state from the plant's CAN frames
and the world's object list. Each decision builds the task's 5 x 5 observation with the same
function (``ecu.learning.observation.kinematics_observation``, road frame from the route's first
segment, the same scales), asks the exported policy for its greedy action in numpy (``NumpyPolicy``:
microseconds, no torch in the ECU loop) and turns idle / left / right into the target lane, i.e.
``Decision(route speed, lane index * lane width)``. The safety slot below filters every command
the decision leads to, exactly as in training.

The task's geometry must match the scenario: lanes ``lane_width_m`` apart to the left of the
route (the route is the rightmost lane's centre line), ``n_lanes`` of them, and the goal
``goal_distance_m`` along the route from its first waypoint (the observation carries the share of
the way still to go).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ecu.controllers import check_finite_fields, params_from_dict
from ecu.interfaces import Decision, EgoState, Route, TrackedObject

POLICY_DIR = Path(__file__).resolve().parents[1] / "policies"
IDLE, LEFT, RIGHT = 0, 1, 2


@dataclass(frozen=True)
class DdqnLaneChangeParams:
    policy: str = str(POLICY_DIR / "lane3" / "policy.npz")  # an exported policy (rig train ... policy.npz)
    n_lanes: int = 3
    lane_width_m: float = 4.0
    goal_distance_m: float = 600.0
    observation_range_m: float = 100.0
    speed_scale_mps: float = 30.0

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
        from ecu.learning.agents import NumpyPolicy
        self.params = p = DdqnLaneChangeParams.from_dict(params)
        path = Path(p.policy)
        if not path.is_file():
            raise ValueError(f"DdqnLaneChangeParams.policy: no policy file {path} (train one with `rig train lane3`)")
        self.policy = NumpyPolicy.load(path)
        self.target_lane: int | None = None
        self.lane_changes = 0

    def reset(self) -> None:
        self.target_lane = None
        self.lane_changes = 0

    def observation(self, ego: EgoState, objects: Sequence[TrackedObject], route: Route) -> np.ndarray:
        from ecu.learning.observation import kinematics_observation, road_frame
        p = self.params
        pts = np.asarray(route.waypoints_m, dtype=float)
        heading = math.atan2(pts[1, 1] - pts[0, 1], pts[1, 0] - pts[0, 0])
        frame = road_frame((pts[0, 0], pts[0, 1]), heading)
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
        lane = self.target_lane + (1 if action == LEFT else -1 if action == RIGHT else 0)
        if 0 <= lane < p.n_lanes and lane != self.target_lane:
            self.target_lane = lane
            self.lane_changes += 1
        return (Decision(route.speed_mps, self.target_lane * p.lane_width_m),
                {"action": float(action), "target_lane": float(self.target_lane),
                 "lane_offset_m": self.target_lane * p.lane_width_m, "target_speed_mps": route.speed_mps,
                 "lane_changes": float(self.lane_changes)})
