"""Virtual object sensor of the virtual world: which actors the ego's sensor reports (pure code).

The sensor is a point at ``(mount_x_m, mount_y_m)`` in the ego frame (x forward, y left, origin at
the ego footprint's reference point), looking along the ego heading turned by ``mount_yaw_rad``.
Its pose in the map frame (ENU, yaw counter-clockwise from +x) is

    x_s = x + cos(yaw) mount_x - sin(yaw) mount_y,   y_s = y + sin(yaw) mount_x + cos(yaw) mount_y,
    yaw_s = yaw + mount_yaw.

Detection rule (geometric, no occlusion): an actor is *visible* if at least one of its five test
points -- the four footprint corners and the footprint centre -- has

    range    |p - s| <= range_m                                  (edge inclusive), and
    bearing  |wrap(atan2(p_y - s_y, p_x - s_x) - yaw_s)| <= fov_deg / 2   (edge inclusive),

or lies exactly at the sensor origin. A visible actor is then *reported* with probability
``detection_probability`` (one uniform draw per visible actor, in input order, only when the
probability is below 1), and its reported centre gets isotropic Gaussian noise of standard
deviation ``position_noise_std_m`` on x and y (one (n, 2) normal draw for the reported actors, only
when the standard deviation is above 0). Then, each only when its setting is above 0 and in this
order: the reported velocity gets Gaussian noise of ``velocity_noise_std_mps`` on vx and vy (one
(n, 2) draw); each report's kind is, with probability ``misclassification_probability`` (one
uniform draw per report), another of :data:`CLASSIFIED_KINDS` (one integer draw); and
``false_positives_per_s`` adds phantom objects: a Poisson number with mean rate x
``frame_period_s`` per frame, each uniform in range (2 m to ``range_m``) and bearing (the field of
view) from the sensor, standing, of a uniformly drawn kind and that kind's typical size, with ids
from :data:`PHANTOM_ID_BASE` on (never an actor's). Yaw and size of real actors are reported
exactly. The generator is seeded, so a run with the same seed and inputs reports the same
detections, and with every setting at its default nothing is drawn at all.

Occlusion (``occluders`` given, or ``actors_occlude``; ``virtual_env.occlusion``): an actor that
passes the range and field-of-view rule is only *visible* if at least ``min_visible_fraction`` of
its silhouette, seen from the sensor origin, is not hidden by the static occluders (parked cars,
buildings, walls) or, with ``actors_occlude``, by the other actors' footprints. Without either the
sensor is the ideal one above.

Known limits of the rule: without occlusion none between actors; a long actor whose side crosses the field
of view while all five test points lie outside it is missed (for pedestrians and bicyclists, which
are small against a 60 m, 120 deg sensor, this does not arise in practice).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from runtime.angles import wrap_angle
from transport.udp_codec import ObjectRecord
from virtual_env.geometry import Footprint, footprints_as_array
from virtual_env.occlusion import DEFAULT_MIN_VISIBLE_FRACTION, Occluder, visible_fractions

__all__ = ["VirtualSensor", "CLASSIFIED_KINDS", "PHANTOM_ID_BASE"]

CLASSIFIED_KINDS = ("pedestrian", "bicyclist", "vehicle")   # what a misclassification may turn a report into
PHANTOM_ID_BASE = 1_000_000                                 # ids of false positives: above any scenario's actors
PHANTOM_SIZE_M = {"pedestrian": (0.5, 0.5), "bicyclist": (1.8, 0.6), "vehicle": (4.5, 1.8)}


class VirtualSensor:
    """Range and field-of-view object sensor mounted on the ego (see the module docstring)."""

    def __init__(self, range_m: float = 60.0, fov_deg: float = 120.0, mount_x_m: float = 2.4,
                 mount_y_m: float = 0.0, mount_yaw_rad: float = 0.0,
                 position_noise_std_m: float = 0.0, detection_probability: float = 1.0,
                 seed: int = 0, rng: np.random.Generator | None = None,
                 occluders: Sequence[Occluder] = (), actors_occlude: bool = False,
                 min_visible_fraction: float = DEFAULT_MIN_VISIBLE_FRACTION,
                 velocity_noise_std_mps: float = 0.0, misclassification_probability: float = 0.0,
                 false_positives_per_s: float = 0.0, frame_period_s: float = 0.05) -> None:
        """``rng`` overrides ``seed``; without either the sensor is still deterministic (seed 0)."""
        for name, v in (("velocity_noise_std_mps", velocity_noise_std_mps),
                        ("false_positives_per_s", false_positives_per_s), ("frame_period_s", frame_period_s)):
            if not (math.isfinite(float(v)) and float(v) >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if not 0.0 <= misclassification_probability <= 1.0:
            raise ValueError(f"misclassification_probability must be in [0, 1], got {misclassification_probability!r}")
        self.velocity_noise_std_mps = float(velocity_noise_std_mps)
        self.misclassification_probability = float(misclassification_probability)
        self.false_positives_per_s = float(false_positives_per_s)
        self.frame_period_s = float(frame_period_s)
        self._phantoms = 0
        self.occluders = tuple(occluders)
        self.actors_occlude = bool(actors_occlude)
        self.min_visible_fraction = float(min_visible_fraction)
        if not 0.0 < self.min_visible_fraction <= 1.0:
            raise ValueError(f"min_visible_fraction must be in (0, 1], got {min_visible_fraction!r}")
        self.range_m = float(range_m)
        self.fov_deg = float(fov_deg)
        self.mount_x_m = float(mount_x_m)
        self.mount_y_m = float(mount_y_m)
        self.mount_yaw_rad = float(mount_yaw_rad)
        self.position_noise_std_m = float(position_noise_std_m)
        self.detection_probability = float(detection_probability)
        if not (self.range_m > 0.0 and math.isfinite(self.range_m)):
            raise ValueError(f"range_m must be finite and > 0, got {range_m!r}")
        if not 0.0 < self.fov_deg <= 360.0:
            raise ValueError(f"fov_deg must be in (0, 360], got {fov_deg!r}")
        for name in ("mount_x_m", "mount_y_m", "mount_yaw_rad"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        if not (self.position_noise_std_m >= 0.0 and math.isfinite(self.position_noise_std_m)):
            raise ValueError(f"position_noise_std_m must be finite and >= 0, got {position_noise_std_m!r}")
        if not 0.0 <= self.detection_probability <= 1.0:
            raise ValueError(f"detection_probability must be in [0, 1], got {detection_probability!r}")
        self._half_fov_rad = math.radians(self.fov_deg) / 2.0
        self._rng = rng if rng is not None else np.random.default_rng(seed)

    def sensor_pose(self, ego: Footprint) -> tuple[float, float, float]:
        """Sensor origin and boresight ``(x_m, y_m, yaw_rad)`` in the map frame."""
        c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
        return (ego.x_m + c * self.mount_x_m - s * self.mount_y_m,
                ego.y_m + s * self.mount_x_m + c * self.mount_y_m,
                wrap_angle(ego.yaw_rad + self.mount_yaw_rad))

    def _sees(self, ego: Footprint, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        sx, sy, syaw = self.sensor_pose(ego)
        dx, dy = px - sx, py - sy
        rng = np.hypot(dx, dy)
        in_range = rng <= self.range_m
        if self.fov_deg >= 360.0:
            return in_range
        bearing = wrap_angle(np.arctan2(dy, dx) - syaw)
        return in_range & ((np.abs(bearing) <= self._half_fov_rad) | (rng == 0.0))

    def sees_point(self, ego: Footprint, x_m: float, y_m: float) -> bool:
        """True if the map point lies within range and field of view (the per-point rule)."""
        return bool(self._sees(ego, np.array([float(x_m)]), np.array([float(y_m)]))[0])

    def visible_mask(self, ego: Footprint, footprints: Sequence[Footprint] | np.ndarray) -> np.ndarray:
        """Bool array (N,): geometric visibility of each footprint (any corner or the centre seen)."""
        arr = footprints_as_array(footprints)
        if arr.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        c, s = np.cos(arr[:, 2]), np.sin(arr[:, 2])
        hl, hw = 0.5 * arr[:, 3:4], 0.5 * arr[:, 4:5]
        sl = np.array([0.0, 1.0, -1.0, -1.0, 1.0])  # centre, then corners as Footprint.corners()
        sw = np.array([0.0, 1.0, 1.0, -1.0, -1.0])
        px = arr[:, 0:1] + sl * hl * c[:, None] - sw * hw * s[:, None]
        py = arr[:, 1:2] + sl * hl * s[:, None] + sw * hw * c[:, None]
        return np.any(self._sees(ego, px, py), axis=1)

    @property
    def false_positives(self) -> int:
        """Phantom objects reported so far."""
        return self._phantoms

    def visible_fractions(self, ego: Footprint, footprints: Sequence[Footprint]) -> np.ndarray:
        """Float array (N,): the share of each footprint's silhouette the occluders (and, with
        ``actors_occlude``, the other footprints) leave in sight of the sensor origin."""
        sx, sy, _ = self.sensor_pose(ego)
        return visible_fractions((sx, sy), list(footprints), self.occluders, actors_occlude=self.actors_occlude)

    def unoccluded_mask(self, ego: Footprint, footprints: Sequence[Footprint]) -> np.ndarray:
        """Bool array (N,): at least ``min_visible_fraction`` of each footprint in sight."""
        return self.visible_fractions(ego, footprints) >= self.min_visible_fraction

    def detect(self, ego: Footprint,
               actors: Sequence[tuple[int, str, Footprint, float, float]]) -> list[ObjectRecord]:
        """Detections of ``actors`` given as ``(actor_id, kind, footprint, vx_mps, vy_mps)``, as the
        object list's records (``transport.udp_codec.ObjectRecord``, ``object_id`` = the actor id,
        map frame), which the world sends as they are.

        The output keeps the input order. Draws from the sensor's generator as the module
        docstring says (none at all with the default noise 0 and probability 1).
        """
        if not actors:
            return self._detection_errors(ego, [])   # false positives need no actor
        feet = [a[2] for a in actors]
        visible = self.visible_mask(ego, feet)
        if (self.occluders or self.actors_occlude) and visible.any():
            visible &= self.unoccluded_mask(ego, feet)
        idx = np.flatnonzero(visible)
        if self.detection_probability < 1.0 and idx.size:
            idx = idx[self._rng.random(idx.size) < self.detection_probability]
        noise = None
        if self.position_noise_std_m > 0.0 and idx.size:
            noise = self._rng.normal(0.0, self.position_noise_std_m, size=(idx.size, 2))
        out = []
        for k, i in enumerate(idx.tolist()):
            actor_id, kind, f, vx, vy = actors[i]
            x, y = f.x_m, f.y_m
            if noise is not None:
                x += float(noise[k, 0])
                y += float(noise[k, 1])
            out.append(ObjectRecord(int(actor_id), str(kind), x, y, f.yaw_rad, float(vx), float(vy),
                                    f.length_m, f.width_m))
        return self._detection_errors(ego, out)

    def _detection_errors(self, ego: Footprint, out: list[ObjectRecord]) -> list[ObjectRecord]:
        """Velocity noise, misclassifications and false positives (module docstring), in that order."""
        if self.velocity_noise_std_mps > 0.0 and out:
            dv = self._rng.normal(0.0, self.velocity_noise_std_mps, size=(len(out), 2))
            out = [dataclasses.replace(o, vx_mps=o.vx_mps + float(d[0]), vy_mps=o.vy_mps + float(d[1]))
                   for o, d in zip(out, dv)]
        if self.misclassification_probability > 0.0 and out:
            wrong = self._rng.random(len(out)) < self.misclassification_probability
            for k in np.flatnonzero(wrong).tolist():
                others = [c for c in CLASSIFIED_KINDS if c != out[k].kind]
                out[k] = dataclasses.replace(out[k], kind=others[int(self._rng.integers(len(others)))])
        if self.false_positives_per_s > 0.0:
            n = int(self._rng.poisson(self.false_positives_per_s * self.frame_period_s))
            if n:
                sx, sy, syaw = self.sensor_pose(ego)
                r = self._rng.uniform(min(2.0, self.range_m), self.range_m, n)
                half = math.pi if self.fov_deg >= 360.0 else self._half_fov_rad
                b = syaw + self._rng.uniform(-half, half, n)
                kinds = self._rng.integers(len(CLASSIFIED_KINDS), size=n)
                for rr, bb, kk in zip(r.tolist(), b.tolist(), kinds.tolist()):
                    kind = CLASSIFIED_KINDS[kk]
                    length, width = PHANTOM_SIZE_M[kind]
                    out.append(ObjectRecord(PHANTOM_ID_BASE + self._phantoms, kind, sx + rr * math.cos(bb),
                                            sy + rr * math.sin(bb), float(bb), 0.0, 0.0, length, width))
                    self._phantoms += 1
        return out
