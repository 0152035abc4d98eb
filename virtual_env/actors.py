"""Scripted actors (VRUs and vehicles) that follow a path with a speed profile once triggered.

An actor waits until its trigger fires (at a time, or when the ego comes within a distance or a
time of arrival of a point: by default the actor's conflict point, where its path crosses the
ego's route), then accelerates at ``accel_mps2`` from ``start_speed_mps`` to ``speed_mps`` along
its path and stops at the path's end.
"""
from __future__ import annotations

import bisect
import math

import numpy as np

from runtime.scenario import ActorSpec


class Polyline:
    """Arc-length parametrised polyline: position and heading at a distance along it."""

    # Up to this many segments :meth:`project_signed` loops in plain floats: a few microseconds, where
    # numpy's per-call overhead on tiny arrays is ~15 us (the world projects the ego every tick).
    SCALAR_MAX_SEGMENTS = 32

    def __init__(self, points) -> None:
        self.p = np.asarray(points, dtype=float)
        seg = np.diff(self.p, axis=0)
        self.seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.heading = np.arctan2(seg[:, 1], seg[:, 0])
        self.length_m = float(self.s[-1])
        # The same values as Python floats for the scalar paths, which compute what the array code
        # does with the same operations in the same order. They divide by the segment lengths, so a
        # polyline with a zero-length segment (a recorded trace may repeat a point) keeps the array
        # code, whose 0/0 gives NaN where plain floats would raise.
        self._scalar = bool(np.all(self.seg_len * self.seg_len > 0.0))
        self._s = self.s.tolist()
        self._seg_len = self.seg_len.tolist()
        self._heading = self.heading.tolist()
        pts = self.p.tolist()
        # per segment: start (ax, ay), vector to its end (abx, aby), squared length
        self._segs = [(ax, ay, bx - ax, by - ay, ln * ln)
                      for (ax, ay), (bx, by), ln in zip(pts[:-1], pts[1:], self._seg_len)]

    def at(self, s_m: float) -> tuple[float, float, float]:
        s_m = min(max(s_m, 0.0), self.length_m)
        if not self._scalar:
            return self._at_array(s_m)
        # bisect_right is searchsorted(side="right") on the sorted arc lengths
        i = min(bisect.bisect_right(self._s, s_m) - 1, len(self._seg_len) - 1)
        f = (s_m - self._s[i]) / self._seg_len[i]
        ax, ay, abx, aby, _ = self._segs[i]
        return float(ax + f * abx), float(ay + f * aby), self._heading[i]

    def _at_array(self, s_m: float) -> tuple[float, float, float]:
        i = int(min(np.searchsorted(self.s, s_m, side="right") - 1, len(self.seg_len) - 1))
        f = (s_m - self.s[i]) / self.seg_len[i]
        x, y = self.p[i] + f * (self.p[i + 1] - self.p[i])
        return float(x), float(y), float(self.heading[i])

    def project(self, x: float, y: float) -> float:
        """Arc length of the point on the polyline closest to (x, y)."""
        return self.project_signed(x, y)[0]

    def project_signed(self, x: float, y: float) -> tuple[float, float]:
        """(arc length of the closest point, signed distance to it: left of the direction positive)."""
        if not self._scalar or len(self._segs) > self.SCALAR_MAX_SEGMENTS:
            return self._project_signed_array(x, y)
        # the array code below, one segment at a time: the first closest segment wins (argmin),
        # and a NaN distance is taken at once (argmin returns the first NaN)
        best_i, best_t, best_d2 = 0, 0.0, math.inf
        for i, (ax, ay, abx, aby, len2) in enumerate(self._segs):
            t = ((x - ax) * abx + (y - ay) * aby) / len2
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)   # np.clip (NaN stays NaN)
            dx, dy = ax + t * abx - x, ay + t * aby - y
            d2 = dx * dx + dy * dy
            if d2 < best_d2 or i == 0 or d2 != d2:
                best_i, best_t, best_d2 = i, t, d2
                if d2 != d2:
                    break
        ax, ay, abx, aby, _ = self._segs[best_i]
        side = abx * (y - ay) - aby * (x - ax)
        return (float(self._s[best_i] + best_t * self._seg_len[best_i]),
                float(math.copysign(math.sqrt(best_d2), side)))

    def _project_signed_array(self, x: float, y: float) -> tuple[float, float]:
        a, b = self.p[:-1], self.p[1:]
        ab = b - a
        t = np.clip(((x - a[:, 0]) * ab[:, 0] + (y - a[:, 1]) * ab[:, 1]) / self.seg_len ** 2, 0.0, 1.0)
        cx, cy = a[:, 0] + t * ab[:, 0], a[:, 1] + t * ab[:, 1]
        d2 = (cx - x) ** 2 + (cy - y) ** 2
        i = int(np.argmin(d2))
        side = ab[i, 0] * (y - a[i, 1]) - ab[i, 1] * (x - a[i, 0])
        return float(self.s[i] + t[i] * self.seg_len[i]), float(math.copysign(math.sqrt(d2[i]), side))


def crossing_point(path: Polyline, route: Polyline) -> tuple[float, float]:
    """First point where ``path`` crosses ``route``; without a crossing, the path's closest point to it."""
    for i in range(len(path.seg_len)):
        p, r = path.p[i], path.p[i + 1] - path.p[i]
        for j in range(len(route.seg_len)):
            q, s = route.p[j], route.p[j + 1] - route.p[j]
            denom = r[0] * s[1] - r[1] * s[0]
            if abs(denom) < 1e-12:
                continue
            qp = q - p
            t = (qp[0] * s[1] - qp[1] * s[0]) / denom
            u = (qp[0] * r[1] - qp[1] * r[0]) / denom
            if 0.0 <= t <= 1.0 and 0.0 <= u <= 1.0:
                x, y = p + t * r
                return float(x), float(y)
    best, best_d = None, math.inf
    for s_m in np.linspace(0.0, path.length_m, 200):
        x, y, _ = path.at(s_m)
        rx, ry, _ = route.at(route.project(x, y))
        d = math.hypot(x - rx, y - ry)
        if d < best_d:
            best, best_d = (x, y), d
    return best


class ScriptedActor:
    def __init__(self, spec: ActorSpec, ego_route: Polyline) -> None:
        self.spec = spec
        self.path = Polyline(spec.path_m)
        self.conflict_point_m = crossing_point(self.path, ego_route)
        self.trigger_point_m = spec.trigger.point_m or self.conflict_point_m
        self.active = False
        self.triggered_t_s: float | None = None
        self.s_m = 0.0
        self.speed_mps = 0.0
        self._pose_at: float | None = None   # s_m of the cached pose (the world asks several times a tick)
        self._pose = (0.0, 0.0, 0.0)

    def check_trigger(self, t_s: float, ego_x_m: float, ego_y_m: float, ego_speed_mps: float) -> bool:
        """Fires the trigger once its condition holds; True on the tick it fires."""
        if self.active:
            return False
        trig = self.spec.trigger
        px, py = self.trigger_point_m
        dist = math.hypot(px - ego_x_m, py - ego_y_m)
        if trig.kind == "time":
            fire = t_s >= trig.value
        elif trig.kind == "ego_distance_to_point":
            fire = dist <= trig.value
        else:  # ego_time_to_point
            fire = ego_speed_mps > 0.1 and dist / ego_speed_mps <= trig.value
        if fire:
            self.active, self.triggered_t_s = True, t_s
            self.speed_mps = self.spec.start_speed_mps
        return fire

    def step(self, dt_s: float) -> None:
        if not self.active:
            return
        if self.s_m >= self.path.length_m:
            self.speed_mps = 0.0
            return
        target = self.spec.speed_mps
        dv = target - self.speed_mps
        self.speed_mps += math.copysign(min(abs(dv), self.spec.accel_mps2 * dt_s), dv)
        self.s_m = min(self.s_m + self.speed_mps * dt_s, self.path.length_m)

    def pose(self) -> tuple[float, float, float]:
        if self._pose_at != self.s_m:
            self._pose, self._pose_at = self.path.at(self.s_m), self.s_m
        return self._pose

    def velocity(self) -> tuple[float, float]:
        _, _, yaw = self.pose()
        return self.speed_mps * math.cos(yaw), self.speed_mps * math.sin(yaw)


class RecordedActor(ScriptedActor):
    """An actor that replays a recording (VVE ``--vru-trace``): once triggered it is, at time tau
    after the trigger, where the recording was at ``path_times_s`` = tau (linear between points);
    its yaw is the direction it moves in (held while it stands), its speed the recording's."""

    MIN_MOVE_M = 0.05  # below this between two points the yaw is held (GNSS noise while standing)

    def __init__(self, spec: ActorSpec, ego_route: Polyline) -> None:
        super().__init__(spec, ego_route)
        self.t_rec = np.asarray(spec.path_times_s, dtype=float)
        self.xy = np.asarray(spec.path_m, dtype=float)
        if len(self.t_rec) != len(self.xy) or len(self.t_rec) < 2 or np.any(np.diff(self.t_rec) <= 0):
            raise ValueError(f"actor {spec.actor_id}: path_times_s must rise and match the path's points")
        step = np.diff(self.xy, axis=0)
        yaws = np.arctan2(step[:, 1], step[:, 0])
        moving = np.hypot(step[:, 0], step[:, 1]) >= self.MIN_MOVE_M
        first = int(np.argmax(moving)) if moving.any() else 0
        held = yaws[first]
        self.seg_yaw = np.empty(len(yaws))
        for i, (y, m) in enumerate(zip(yaws, moving)):
            held = y if m else held
            self.seg_yaw[i] = held
        self.seg_speed = np.hypot(step[:, 0], step[:, 1]) / np.diff(self.t_rec)
        self.tau_s = 0.0

    def check_trigger(self, t_s: float, ego_x_m: float, ego_y_m: float, ego_speed_mps: float) -> bool:
        fired = super().check_trigger(t_s, ego_x_m, ego_y_m, ego_speed_mps)
        if fired:
            self.speed_mps = float(self.seg_speed[0])
        return fired

    def step(self, dt_s: float) -> None:
        if self.active:
            self.tau_s += dt_s
            i = min(int(np.searchsorted(self.t_rec, self.tau_s, side="right")) - 1, len(self.seg_speed) - 1)
            self.speed_mps = float(self.seg_speed[i]) if self.tau_s < self.t_rec[-1] else 0.0

    def pose(self) -> tuple[float, float, float]:
        if self._pose_at != self.tau_s:   # the pose of the current tau_s, once (see ScriptedActor.pose)
            self._pose, self._pose_at = self._pose_of(self.tau_s), self.tau_s
        return self._pose

    def _pose_of(self, tau_s: float) -> tuple[float, float, float]:
        tau = min(max(tau_s, self.t_rec[0]), self.t_rec[-1])
        i = min(int(np.searchsorted(self.t_rec, tau, side="right")) - 1, len(self.seg_yaw) - 1)
        f = (tau - self.t_rec[i]) / (self.t_rec[i + 1] - self.t_rec[i])
        x, y = self.xy[i] + f * (self.xy[i + 1] - self.xy[i])
        return float(x), float(y), float(self.seg_yaw[i])


def make_actor(spec: ActorSpec, ego_route: Polyline) -> ScriptedActor:
    """A scripted actor, or a recorded one when the spec has ``path_times_s``."""
    return RecordedActor(spec, ego_route) if spec.path_times_s is not None else ScriptedActor(spec, ego_route)
