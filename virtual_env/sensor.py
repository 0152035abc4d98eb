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
when the standard deviation is above 0). Yaw, velocity and size are reported exactly. The generator
is seeded, so a run with the same seed and inputs reports the same detections.

Known limits of the rule: no occlusion between actors; a long actor whose side crosses the field
of view while all five test points lie outside it is missed (for pedestrians and bicyclists, which
are small against a 60 m, 120 deg sensor, this does not arise in practice).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from runtime.angles import wrap_angle
from transport.udp_codec import ObjectRecord
from virtual_env.geometry import Footprint, footprints_as_array

__all__ = ["VirtualSensor"]


class VirtualSensor:
    """Range and field-of-view object sensor mounted on the ego (see the module docstring)."""

    def __init__(self, range_m: float = 60.0, fov_deg: float = 120.0, mount_x_m: float = 2.4,
                 mount_y_m: float = 0.0, mount_yaw_rad: float = 0.0,
                 position_noise_std_m: float = 0.0, detection_probability: float = 1.0,
                 seed: int = 0, rng: np.random.Generator | None = None) -> None:
        """``rng`` overrides ``seed``; without either the sensor is still deterministic (seed 0)."""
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

    def detect(self, ego: Footprint,
               actors: Sequence[tuple[int, str, Footprint, float, float]]) -> list[ObjectRecord]:
        """Detections of ``actors`` given as ``(actor_id, kind, footprint, vx_mps, vy_mps)``, as the
        object list's records (``transport.udp_codec.ObjectRecord``, ``object_id`` = the actor id,
        map frame), which the world sends as they are.

        The output keeps the input order. Draws from the sensor's generator as the module
        docstring says (none at all with the default noise 0 and probability 1).
        """
        if not actors:
            return []
        visible = self.visible_mask(ego, [a[2] for a in actors])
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
        return out
