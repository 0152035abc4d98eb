"""An RTK receiver on the simulated car (VVE closed loop; pure code, no I/O).

In the closed-loop VVE variant the plant plays the real car: its motion is observed by a model of
an RTK GNSS receiver and streamed as NMEA like the real one, so that the ECU and the world get the
car only through the same GNSS path as in a replay.

Model (defaults: a dual-frequency RTK-fixed rover, single antenna at the reference point):

* rate ``rate_hz`` (10 Hz), epochs on multiples of the period;
* position error per axis (east, north): white noise ``sigma_h_m`` (1.5 cm) plus a first-order
  Gauss-Markov (multipath-like) bias with std ``bias_sigma_m`` (1 cm) and correlation time
  ``bias_tau_s`` (10 s); up: 2x the horizontal values;
* velocity (Doppler) noise ``sigma_v_mps`` (2 cm/s) per axis; course over ground from the noisy
  velocity, speed its norm; no true heading (a single antenna);
* latency ``latency_s`` (50 ms): the epoch of time t goes out at t + latency (rounded up to the
  plant's frame), carrying its own time t, so receivers see its age;
* quality RTK_FIXED throughout.

The noise is seeded per run (``seed``), so a lockstep run is reproducible.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from transport.gnss_fix import FixQuality, GnssFix, TimeBase
from virtual_env.frame_transform import FrameTransform


@dataclass(frozen=True)
class RtkNoiseModel:
    rate_hz: float = 10.0
    latency_s: float = 0.05
    sigma_h_m: float = 0.015
    bias_sigma_m: float = 0.01
    bias_tau_s: float = 10.0
    sigma_v_mps: float = 0.02

    def __post_init__(self) -> None:
        for name in ("rate_hz", "bias_tau_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RtkNoiseModel.{name} must be > 0")
        for name in ("latency_s", "sigma_h_m", "bias_sigma_m", "sigma_v_mps"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"RtkNoiseModel.{name} must be >= 0")


class RtkReceiver:
    """Feed it the car's true motion every plant frame; it returns the epochs due for sending."""

    def __init__(self, transform: FrameTransform, utc_tod_at_start_s: float, model: RtkNoiseModel,
                 seed: int) -> None:
        self.transform, self.t0_tod_s, self.model = transform, utc_tod_at_start_s, model
        self.rng = np.random.default_rng([seed, 0x47_4E_53_53])  # "GNSS"
        self.period_s = 1.0 / model.rate_hz
        self._next_epoch = 0
        self._bias = np.zeros(3)
        self._bias_t = 0.0
        self._queue: deque[tuple[float, GnssFix]] = deque()
        self.epochs = 0

    def _bias_at(self, t_s: float) -> np.ndarray:
        m = self.model
        dt = t_s - self._bias_t
        if dt > 0:
            a = math.exp(-dt / m.bias_tau_s)
            scale = np.array([1.0, 1.0, 2.0]) * m.bias_sigma_m * math.sqrt(1.0 - a * a)
            self._bias = a * self._bias + scale * self.rng.standard_normal(3)
            self._bias_t = t_s
        return self._bias

    def observe(self, t_s: float, x_m: float, y_m: float, z_m: float, vx_map_mps: float,
                vy_map_mps: float) -> None:
        """The car's reference point at run time ``t_s`` in the map frame, and its velocity."""
        m = self.model
        while self._next_epoch * self.period_s <= t_s + 1e-9:
            te = self._next_epoch * self.period_s
            self._next_epoch += 1
            # the epoch at te: the car's pose now is within one plant frame of it
            bias = self._bias_at(te)
            e, n, _ = self.transform.map_to_enu(x_m, y_m, 0.0)
            noise = bias + np.array([1.0, 1.0, 2.0]) * m.sigma_h_m * self.rng.standard_normal(3)
            c, s = math.cos(self.transform.rotation_rad), math.sin(self.transform.rotation_rad)
            ve, vn = c * vx_map_mps + s * vy_map_mps, -s * vx_map_mps + c * vy_map_mps
            ve += m.sigma_v_mps * self.rng.standard_normal()
            vn += m.sigma_v_mps * self.rng.standard_normal()
            from virtual_env.frame_transform import enu_to_geodetic
            lat, lon, h = enu_to_geodetic(e + noise[0], n + noise[1], z_m + noise[2], self.transform.datum_lat_deg,
                                          self.transform.datum_lon_deg, self.transform.datum_h_m)
            speed = math.hypot(ve, vn)
            fix = GnssFix((self.t0_tod_s + te) % 86_400.0, float(lat), float(lon), float(h), FixQuality.RTK_FIXED,
                          speed, math.degrees(math.atan2(ve, vn)) % 360.0, None, self.epochs,
                          TimeBase.UTC_TIME_OF_DAY)
            self.epochs += 1
            self._queue.append((te + m.latency_s, fix))

    def due(self, t_s: float) -> list[GnssFix]:
        out = []
        while self._queue and self._queue[0][0] <= t_s + 1e-9:
            out.append(self._queue.popleft()[1])
        return out
