r"""The unicycle of the CLF-CBF-QP path follower (``ecu.controllers.clf_cbf_unicycle``; the
report's eqs. 4.1-4.3, with the path parameter of eq. 4.20).

State (x, y, theta) [m, m, rad], command :class:`UnicycleCommand` (forward speed v, yaw rate w):

    p_x' = v cos(theta),   p_y' = v sin(theta),   theta' = w

``unicycle_step`` is the exact flow over one step for a constant command. The paths are
parametrised by arc length s [m] (:class:`UnicyclePath`): ``StraightPath``, ``CircularPath``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class UnicycleCommand:
    """Command of the unicycle: forward speed and yaw rate."""

    speed_mps: float
    yaw_rate_radps: float


# --------------------------------------------------------------------------------- paths

class UnicyclePath(Protocol):
    """A path parametrised by arc length s [m]."""

    def point(self, s: float) -> np.ndarray: ...          # r(s) (2,)
    def tangent(self, s: float) -> np.ndarray: ...        # unit t(s) (2,)
    def curvature(self, s: float) -> float: ...           # kappa(s) [1/m], left turn positive
    def project(self, p: np.ndarray) -> float: ...        # s of the point nearest to p


@dataclass(frozen=True)
class StraightPath:
    """r(s) = origin + s [cos heading, sin heading], s unbounded."""

    origin_m: tuple[float, float] = (0.0, 0.0)
    heading_rad: float = 0.0

    def point(self, s: float) -> np.ndarray:
        return np.asarray(self.origin_m, dtype=float) + s * self.tangent(s)

    def tangent(self, s: float) -> np.ndarray:
        return np.array([math.cos(self.heading_rad), math.sin(self.heading_rad)])

    def curvature(self, s: float) -> float:
        return 0.0

    def project(self, p: np.ndarray) -> float:
        return float((np.asarray(p, dtype=float) - np.asarray(self.origin_m, dtype=float)) @ self.tangent(0.0))


@dataclass(frozen=True)
class CircularPath:
    """Circle of ``radius_m`` about ``center_m``, starting at polar angle ``start_angle_rad``,
    counter-clockwise if ``ccw`` (curvature +1/R) else clockwise (-1/R)."""

    center_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 20.0
    start_angle_rad: float = -0.5 * math.pi
    ccw: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.radius_m) and self.radius_m > 0.0):
            raise ValueError(f"CircularPath.radius_m must be > 0, got {self.radius_m}")

    def _angle(self, s: float) -> float:
        return self.start_angle_rad + (1.0 if self.ccw else -1.0) * s / self.radius_m

    def point(self, s: float) -> np.ndarray:
        a = self._angle(s)
        return np.asarray(self.center_m, dtype=float) + self.radius_m * np.array([math.cos(a), math.sin(a)])

    def tangent(self, s: float) -> np.ndarray:
        a = self._angle(s)
        sign = 1.0 if self.ccw else -1.0
        return sign * np.array([-math.sin(a), math.cos(a)])

    def curvature(self, s: float) -> float:
        return (1.0 if self.ccw else -1.0) / self.radius_m

    def project(self, p: np.ndarray) -> float:
        d = np.asarray(p, dtype=float) - np.asarray(self.center_m, dtype=float)
        a = math.atan2(d[1], d[0]) - self.start_angle_rad
        a = a if self.ccw else -a
        return self.radius_m * (a % (2.0 * math.pi))


# --------------------------------------------------------------------------------- flow

def unicycle_step(state: np.ndarray, cmd: UnicycleCommand, dt_s: float) -> np.ndarray:
    """Exact unicycle flow (x, y, theta) over ``dt_s`` for constant speed and yaw rate."""
    x, y, th = state
    v, w = cmd.speed_mps, cmd.yaw_rate_radps
    if abs(w * dt_s) < 1e-9:
        return np.array([x + v * dt_s * math.cos(th), y + v * dt_s * math.sin(th), th])
    th1 = th + w * dt_s
    return np.array([x + v / w * (math.sin(th1) - math.sin(th)), y - v / w * (math.cos(th1) - math.cos(th)), th1])


__all__ = ["UnicycleCommand", "UnicyclePath", "StraightPath", "CircularPath", "unicycle_step"]
