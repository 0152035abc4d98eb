"""The virtual world (pure, no I/O): scripted actors, the virtual sensor, collisions and VRU metrics.

Each :meth:`World.step` takes the ego pose the ECU last reported, fires the actors' triggers,
moves the actors, checks the ego's footprint against every actor's, updates the per-VRU metrics
(minimum distance, time to collision, time-to-zone) and, at the sensor's rate, returns the
detections for the object list. The world ends the scenario on a collision (when the scenario
says so) or when the ego has travelled the scenario's route distance.

Crosswalks (the map's): on every frame a crosswalk is *occupied* when a pedestrian's centre is on
its strip, and the ego is *on* it when their footprints overlap. The world records, per crosswalk,
how long it was occupied, whether the ego came to a stop (speed <= 0.1 m/s) short of it while it
was occupied, and when the ego was first on it while it was occupied (event
``entered_occupied_crosswalk``; the pass criterion ``yield_at_crosswalks`` fails the run on it).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from runtime.scenario import Scenario
from transport.udp_codec import ObjectRecord
from virtual_env.actors import Polyline, ScriptedActor, make_actor
from virtual_env.geometry import Footprint, footprints_intersect
from virtual_env.lidar import LidarScan, Prism, VirtualLidar, prism_of_footprint, prism_of_polygon
from virtual_env.metrics import DiscZone, RunMetrics
from virtual_env.occlusion import Occluder
from virtual_env.sensor import PHANTOM_ID_BASE, VirtualSensor

VRU_KINDS = ("pedestrian", "bicyclist")
STOPPED_SPEED_MPS = 0.1  # the ego "stopped" (speed_pi's standstill)


@dataclass
class CrosswalkWatch:
    """One crosswalk's strip as a footprint and what happened at it (module docstring)."""

    index: int
    strip: Footprint
    occupied_s: float = 0.0
    stopped_before: bool = False
    entered_occupied_t_s: float | None = None

    def summary(self) -> dict:
        return {"index": self.index, "occupied_s": round(self.occupied_s, 3), "stopped_before": self.stopped_before,
                "entered_while_occupied": self.entered_occupied_t_s is not None,
                "entered_occupied_t_s": self.entered_occupied_t_s}


@dataclass(frozen=True)
class EgoPose:
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float


@dataclass
class WorldStep:
    detections: list[ObjectRecord] | None   # the object list; None on ticks without a sensor frame
    scan: LidarScan | None = None           # the LiDAR's scan (sensor kind "lidar"); None on ticks without one
    events: list[tuple[str, dict]] = field(default_factory=list)
    done: bool = False


class World:
    def __init__(self, scenario: Scenario, dt_s: float = 0.01, seed: int = 0) -> None:
        self.sc = scenario
        self.dt_s = dt_s
        self.route = Polyline(scenario.ego.route_m)
        self.actors = [make_actor(a, self.route) for a in scenario.actors]
        s = scenario.sensor
        # occlusion on: the map's occluders and the other actors hide what is behind them
        occluders = [Occluder(o.name, np.array(o.polygon_m)) for o in scenario.map.occluders] if s.occlusion else []
        self.sensor = VirtualSensor(range_m=s.range_m, fov_deg=s.fov_deg, mount_x_m=s.mount_x_m,
                                    rng=np.random.default_rng(seed), occluders=occluders,
                                    actors_occlude=s.occlusion, min_visible_fraction=s.min_visible_fraction,
                                    detection_probability=s.detection_probability,
                                    position_noise_std_m=s.position_noise_std_m,
                                    velocity_noise_std_mps=s.velocity_noise_std_mps,
                                    misclassification_probability=s.misclassification_probability,
                                    false_positives_per_s=s.false_positives_per_s, frame_period_s=1.0 / s.rate_hz)
        # detection latency: frames wait here (release time, detections), in order; the jitter has its
        # own generator, so switching it on does not change what the sensor draws
        self.latency_s, self.latency_jitter_s = s.latency_s, s.latency_jitter_s
        self._latency_rng = np.random.default_rng([seed, 1])
        self._pending: deque[tuple[float, list[ObjectRecord]]] = deque()
        # actor id -> when and how far away it first entered the object list, how many spells in it
        # (seen, hidden, seen again) and when the last spell began
        self.first_detected: dict[int, dict] = {}
        self.sensor_every = int(round(1.0 / (s.rate_hz * dt_s)))
        # sensor kind "lidar": the virtual LiDAR scans the actors and the occluders (its own generator,
        # so the object sensor's draws are the same either way); the object sensor is then not used
        self.lidar: VirtualLidar | None = None
        if s.kind == "lidar":
            self.lidar = VirtualLidar(s.lidar, rng=np.random.default_rng([seed, 2]))
            self.lidar_every = int(round(1.0 / (s.lidar.rate_hz * dt_s)))
            # the occluders never move: their solids are made once (labels -2, -3, ...: not actor ids)
            self._static_prisms: list[Prism] = [prism_of_polygon(np.array(o.polygon_m), o.height_m, -2 - i)
                                                for i, o in enumerate(scenario.map.occluders)]
            self.scans = 0
        # each VRU's conflict zone (its path's crossing with the ego's route) never moves: made (and
        # checked) once here, not every tick; None for the other actors
        self._zones: list[DiscZone | None] = [
            DiscZone(*a.conflict_point_m, a.spec.conflict_radius_m) if a.spec.kind in VRU_KINDS else None
            for a in self.actors]
        self.metrics = RunMetrics(pass_min_distance_m=scenario.pass_criteria.min_distance_m)
        st = scenario.ego.start
        self.ego = EgoPose(st.x_m, st.y_m, st.yaw_rad, scenario.ego.start_speed_mps)
        self.ego_known = False
        self.start_progress_m = self.route.project(st.x_m, st.y_m)
        self.progress_m = 0.0
        self.lateral_error_m = 0.0
        self.max_abs_lateral_error_m = 0.0
        self._lat_sq_sum = 0.0
        self._lat_n = 0
        self.diverged = False
        self.collision_with: int | None = None
        self.collision_t_s: float | None = None
        self.finished = False
        self.done = False
        self.crosswalks = []
        for i, cw in enumerate(scenario.map.crosswalks):
            self.crosswalks.append(CrosswalkWatch(i, Footprint.strip(cw.start_m, cw.end_m, cw.width_m)))

    def ego_footprint(self) -> Footprint:
        e = self.ego
        return Footprint(e.x_m, e.y_m, e.yaw_rad, self.sc.ego.length_m, self.sc.ego.width_m)

    def set_ego(self, pose: EgoPose) -> None:
        self.ego = pose
        self.ego_known = True

    def actor_footprint(self, a: ScriptedActor) -> Footprint:
        x, y, yaw = a.pose()
        return Footprint(x, y, yaw, a.spec.length_m, a.spec.width_m)

    def step(self, frame: int, t_s: float, frames_elapsed: int = 1) -> WorldStep:
        out = WorldStep(detections=None)
        e = self.ego
        for a in self.actors:
            if a.check_trigger(t_s, e.x_m, e.y_m, e.speed_mps):
                out.events.append(("actor_triggered", {"actor_id": a.spec.actor_id, "t_s": t_s}))
            for _ in range(frames_elapsed):
                a.step(self.dt_s)
        ego_fp = self.ego_footprint()
        ego_v = (e.speed_mps * math.cos(e.yaw_rad), e.speed_mps * math.sin(e.yaw_rad))
        # the actors have moved: each one's footprint once this tick, for the metrics, the collision
        # check and the sensor (footprints are immutable)
        actor_fps = [self.actor_footprint(a) for a in self.actors]
        if self.ego_known:
            vrus = []
            for a, fp, zone in zip(self.actors, actor_fps, self._zones):
                if zone is not None:   # a VRU
                    vx, vy = a.velocity()
                    vrus.append((a.spec.actor_id, a.spec.kind, fp, vx, vy, zone))
                elif self.collision_with is None and footprints_intersect(ego_fp, fp):
                    self._collide(a.spec.actor_id, t_s, out)
            self.metrics.update(t_s, ego_fp, ego_v, vrus)
            if self.crosswalks:
                self._watch_crosswalks(t_s, ego_fp, frames_elapsed, out)
            if self.collision_with is None:
                for vid, m in self.metrics.vrus.items():
                    if m.collision:
                        self._collide(vid, m.collision_t_s, out)
                        break
            s_m, lat = self.route.project_signed(e.x_m, e.y_m)
            self.progress_m = s_m - self.start_progress_m
            self.lateral_error_m = lat
            self.max_abs_lateral_error_m = max(self.max_abs_lateral_error_m, abs(lat))
            self._lat_sq_sum += lat * lat
            self._lat_n += 1
            if abs(lat) > self.sc.end.diverged_lateral_error_m and not self.diverged:
                self.diverged = True
                out.events.append(("diverged", {"t_s": t_s, "lateral_error_m": lat}))
            goal = self.sc.end.ego_route_progress_m
            if goal is not None and self.progress_m >= goal and not self.finished:
                self.finished = True
                out.events.append(("ego_finished", {"t_s": t_s, "progress_m": self.progress_m}))
        if self.lidar is not None:
            if frame % self.lidar_every == 0 and self.ego_known:   # no pose to scan from before the first
                prisms = self._static_prisms + [prism_of_footprint(fp, a.spec.height_m, a.spec.actor_id)
                                                for a, fp in zip(self.actors, actor_fps)]
                out.scan = self.lidar.scan(ego_fp, prisms)
                self.scans += 1
        elif frame % self.sensor_every == 0:
            measured = self.sensor.detect(
                ego_fp, [(a.spec.actor_id, a.spec.kind, fp, *a.velocity()) for a, fp in zip(self.actors, actor_fps)])
            if self.latency_s > 0.0 or self.latency_jitter_s > 0.0:
                delay = self.latency_s + (self._latency_rng.uniform(0.0, self.latency_jitter_s)
                                          if self.latency_jitter_s > 0.0 else 0.0)
                release = max(t_s + delay, self._pending[-1][0] if self._pending else -math.inf)   # in order
                self._pending.append((release, measured))
            else:
                out.detections = measured
        while self._pending and self._pending[0][0] <= t_s + 1e-9:   # the newest frame that is due
            out.detections = self._pending.popleft()[1]
        if out.detections is not None:
            period_s = self.sensor_every * self.dt_s
            for d in out.detections:
                if d.object_id >= PHANTOM_ID_BASE:   # a false positive: counted by the sensor, not tracked here
                    continue
                dist = math.hypot(d.x_m - ego_fp.x_m, d.y_m - ego_fp.y_m)
                seen = self.first_detected.get(d.object_id)
                if seen is None:
                    seen = self.first_detected[d.object_id] = {
                        "t_s": t_s, "distance_m": dist, "ego_speed_mps": self.ego.speed_mps, "spells": 0}
                if seen["spells"] == 0 or t_s - seen["last_t_s"] > 1.5 * period_s:   # in sight again
                    seen.update(spells=seen["spells"] + 1, since_t_s=t_s, since_distance_m=dist)
                seen["last_t_s"] = t_s
        self.done = (self.finished or self.diverged
                     or (self.collision_with is not None and self.sc.end.stop_on_collision))
        out.done = self.done
        return out

    def _watch_crosswalks(self, t_s: float, ego_fp: Footprint, frames: int, out: WorldStep) -> None:
        peds = [a.pose()[:2] for a in self.actors if a.spec.kind == "pedestrian" and a.active]
        for cw in self.crosswalks:
            if not any(cw.strip.contains(x, y) for x, y in peds):
                continue
            cw.occupied_s += frames * self.dt_s
            if footprints_intersect(ego_fp, cw.strip):
                if cw.entered_occupied_t_s is None:
                    cw.entered_occupied_t_s = t_s
                    out.events.append(("entered_occupied_crosswalk", {"crosswalk": cw.index, "t_s": t_s}))
            elif self.ego.speed_mps <= STOPPED_SPEED_MPS and not cw.stopped_before \
                    and self._before(cw.strip):
                cw.stopped_before = True

    def _before(self, strip: Footprint) -> bool:
        """Whether the strip's centre lies ahead of the ego (along its heading)."""
        e = self.ego
        return (strip.x_m - e.x_m) * math.cos(e.yaw_rad) + (strip.y_m - e.y_m) * math.sin(e.yaw_rad) > 0.0

    def _collide(self, actor_id: int, t_s: float, out: WorldStep) -> None:
        self.collision_with, self.collision_t_s = actor_id, t_s
        out.events.append(("collision", {"actor_id": actor_id, "t_s": t_s}))

    def actor_states(self) -> list[dict]:
        rows = []
        for a in self.actors:
            x, y, yaw = a.pose()
            rows.append({"actor_id": a.spec.actor_id, "kind": a.spec.kind, "x_m": x, "y_m": y, "yaw_rad": yaw,
                         "speed_mps": a.speed_mps, "length_m": a.spec.length_m, "width_m": a.spec.width_m,
                         "active": a.active})
        return rows

    def min_distance_m(self) -> float | None:
        d = min((m.min_distance_m for m in self.metrics.vrus.values()), default=math.inf)
        return d if math.isfinite(d) else None

    def summary(self) -> dict:
        m = self.metrics.summary()
        return {"collision": self.collision_with is not None, "collision_with": self.collision_with,
                "collision_t_s": self.collision_t_s, "min_distance_m": m["min_distance_m"],
                "finished": self.finished, "ego_progress_m": self.progress_m,
                "crosswalks": [cw.summary() for cw in self.crosswalks],
                "lateral": {"max_abs_error_m": self.max_abs_lateral_error_m,
                            "rms_error_m": math.sqrt(self._lat_sq_sum / self._lat_n) if self._lat_n else None,
                            "diverged": self.diverged},
                "vru": {str(v["actor_id"]): {**v, "min_time_to_zone_gap_s": v["min_ttz_gap_s"],
                                             "first_detected": self.first_detected.get(v["actor_id"])}
                        for v in m["vrus"]},
                "occlusion": self.sensor.actors_occlude, "occluders": len(self.sensor.occluders),
                "false_positives": self.sensor.false_positives, "sensor_kind": self.sc.sensor.kind,
                **({"lidar_scans": self.scans} if self.lidar is not None else {})}
