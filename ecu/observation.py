r"""The 5 x 5 kinematics observation of the lane-change and crosswalk tasks (pure code).

Rows: the ego, then the ``n_rows - 1`` nearest other road users (Euclidean distance of the
centres, nearest first; rows of absent objects are all zero). Columns [presence, x, y, vx, vy]:

    ego row      [1, ego_x_feature, y_e / Y,       vx_e / V,         vy_e / V]
    object row   [1, (x_o - x_e) / X, (y_o - y_e) / Y, (vx_o - vx_e) / V, (vy_o - vy_e) / V]

in the road frame: x along the road's direction (the route's heading), y to its left, origin the
route's first waypoint (so y_e is the ego's lateral offset from the route). Velocities are
ground-speed components in that frame. X, Y, V are the task's scales; every entry is clipped to
[-1, 1]. ``ego_x_feature`` is task-specific (lane change: the share of the way to the goal still
to go; crosswalk: the distance from the ego's front to the crosswalk over X), so the ego row
carries what the task's decision needs and the object rows are the same in every task.

Objects farther than ``range_m`` (centre distance) are left out, as a sensor would.
"""
from __future__ import annotations

import math

import numpy as np

FEATURES = ("presence", "x", "y", "vx", "vy")


def road_frame(origin_xy: tuple[float, float], heading_rad: float):
    """(origin, cos, sin) of the road frame for :func:`kinematics_observation`."""
    return (float(origin_xy[0]), float(origin_xy[1])), math.cos(heading_rad), math.sin(heading_rad)


def kinematics_observation(ego_xy: tuple[float, float], ego_v_xy: tuple[float, float],
                           obj_x: np.ndarray, obj_y: np.ndarray, obj_vx: np.ndarray, obj_vy: np.ndarray,
                           frame, scale_x_m: float, scale_y_m: float, scale_v_mps: float,
                           ego_x_feature: float, range_m: float = math.inf, n_rows: int = 5) -> np.ndarray:
    """The (n_rows, 5) float32 observation (see the module docstring); map-frame inputs."""
    (ox, oy), c, s = frame
    obs = np.zeros((n_rows, 5), dtype=np.float32)
    ex, ey = ego_xy[0] - ox, ego_xy[1] - oy
    ey_road = -s * ex + c * ey
    evx = c * ego_v_xy[0] + s * ego_v_xy[1]
    evy = -s * ego_v_xy[0] + c * ego_v_xy[1]
    obs[0] = (1.0, ego_x_feature, ey_road / scale_y_m, evx / scale_v_mps, evy / scale_v_mps)
    if len(obj_x):
        dxm, dym = obj_x - ego_xy[0], obj_y - ego_xy[1]
        # in range (a NaN distance never is), nearest first, ties in list order: the stable argsort's
        # order, on floats rather than numpy scalars one by one
        dist = np.hypot(dxm, dym).tolist()
        order = sorted([i for i, d in enumerate(dist) if d <= range_m], key=dist.__getitem__)[:n_rows - 1]
        if order:
            idx = np.asarray(order)
            dx = c * dxm[idx] + s * dym[idx]
            dy = -s * dxm[idx] + c * dym[idx]
            vx = c * obj_vx[idx] + s * obj_vy[idx] - evx
            vy = -s * obj_vx[idx] + c * obj_vy[idx] - evy
            k = len(idx)
            obs[1:1 + k, 0] = 1.0
            obs[1:1 + k, 1] = dx / scale_x_m
            obs[1:1 + k, 2] = dy / scale_y_m
            obs[1:1 + k, 3] = vx / scale_v_mps
            obs[1:1 + k, 4] = vy / scale_v_mps
    np.clip(obs, -1.0, 1.0, out=obs)
    return obs


def crosswalk_span_m(frame, start_m: tuple[float, float], end_m: tuple[float, float],
                     width_m: float) -> tuple[float, float]:
    """(near, far): where a crosswalk strip (centre line ``start_m`` -> ``end_m``, ``width_m``
    wide) begins and ends along the road frame's x (its four corners projected)."""
    (ox, oy), c, s = frame
    ax, ay = start_m
    bx, by = end_m
    length = math.hypot(bx - ax, by - ay)
    nx, ny = -(by - ay) / length * 0.5 * width_m, (bx - ax) / length * 0.5 * width_m
    along = [c * (px - ox) + s * (py - oy)
             for px, py in ((ax + nx, ay + ny), (ax - nx, ay - ny), (bx + nx, by + ny), (bx - nx, by - ny))]
    return min(along), max(along)


__all__ = ["FEATURES", "road_frame", "kinematics_observation", "crosswalk_span_m"]
