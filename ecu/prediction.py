"""Where a VRU will be: trajectory prediction baselines for the ECU's object handling (issue 17).

Both predict from what the object list says of an object (position, velocity), in the map frame:

* constant velocity (CV): ``p(t + h) = p + v h``. This is what the ECU's latency compensation
  (``TrackedObject.predicted``) does.
* constant turn rate and velocity (CTRV): the object keeps its speed ``v`` and the turn rate ``w``
  of its velocity's direction: ``p(t + h) = p + (v / w) [sin(psi + w h) - sin psi, cos psi -
  cos(psi + w h)]`` with ``psi`` the velocity's heading (CV when ``|w|`` is below 1e-6 rad/s).
  :class:`TurnRateEstimator` gives ``w`` per object from its successive reports: the change of the
  velocity's heading over the time between them, blended over reports (first-order filter,
  ``smoothing``), and 0 while the object moves slower than ``min_speed_mps`` (a standing or
  slow object's heading is noise). The estimate is limited to ``max_turn_rate_radps``.

``benchmarks/vru_prediction.py`` measures both against the world's ground truth over the
catalogue (ADE / FDE at 1, 2 and 3 s).

:class:`ObjectPredictor` is how the ECU uses them (``[ecu] prediction``): each frame it moves
every object of the latest list on to the frame's time (the list's age) and, with CTRV, hands the
controllers the velocity of the predicted arc's chord over ``horizon_s``,
``(p(t + horizon) - p(t)) / horizon``. The safety filter's barriers extrapolate an object at
constant velocity, so with that velocity they foresee a turning VRU where CTRV has it
``horizon_s`` on, not on its tangent. With CV both are what the ECU always did.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from runtime.angles import wrap_angle

if TYPE_CHECKING:
    from ecu.interfaces import TrackedObject

__all__ = ["predict_cv", "predict_ctrv", "TurnRateEstimator", "ObjectPredictor"]


def predict_cv(x_m: float, y_m: float, vx_mps: float, vy_mps: float, horizon_s: float) -> tuple[float, float]:
    """The position ``horizon_s`` on at constant velocity."""
    return x_m + vx_mps * horizon_s, y_m + vy_mps * horizon_s


def predict_ctrv(x_m: float, y_m: float, vx_mps: float, vy_mps: float, turn_rate_radps: float,
                 horizon_s: float) -> tuple[float, float]:
    """The position ``horizon_s`` on at constant speed and turn rate (module docstring)."""
    w = turn_rate_radps
    if abs(w) < 1e-6:
        return predict_cv(x_m, y_m, vx_mps, vy_mps, horizon_s)
    v, psi = math.hypot(vx_mps, vy_mps), math.atan2(vy_mps, vx_mps)
    return (x_m + v / w * (math.sin(psi + w * horizon_s) - math.sin(psi)),
            y_m + v / w * (math.cos(psi) - math.cos(psi + w * horizon_s)))


@dataclass
class TurnRateEstimator:
    """Per object id, the turn rate of its velocity's heading from its successive reports."""

    min_speed_mps: float = 0.5
    smoothing: float = 0.5            # weight of the newest heading change (1: no smoothing)
    max_turn_rate_radps: float = 2.0
    _last: dict[int, tuple[float, float, float]] = field(default_factory=dict)   # id -> (t_s, heading, rate)

    def __post_init__(self) -> None:
        if not (0.0 < self.smoothing <= 1.0):
            raise ValueError(f"smoothing must be in (0, 1], got {self.smoothing!r}")
        if not (self.min_speed_mps >= 0.0 and self.max_turn_rate_radps > 0.0):
            raise ValueError("min_speed_mps must be >= 0 and max_turn_rate_radps > 0")

    def update(self, object_id: int, t_s: float, vx_mps: float, vy_mps: float) -> float:
        """The object's turn rate after this report [rad/s]."""
        if math.hypot(vx_mps, vy_mps) < self.min_speed_mps:
            self._last.pop(object_id, None)   # its heading says nothing: start again once it moves
            return 0.0
        heading = math.atan2(vy_mps, vx_mps)
        prev = self._last.get(object_id)
        rate = 0.0
        if prev is not None and t_s > prev[0]:
            raw = float(wrap_angle(heading - prev[1])) / (t_s - prev[0])
            rate = prev[2] + self.smoothing * (raw - prev[2])
            rate = max(-self.max_turn_rate_radps, min(self.max_turn_rate_radps, rate))
        self._last[object_id] = (t_s, heading, rate)
        return rate

    def forget(self, keep_ids) -> None:
        """Drop the objects not in ``keep_ids`` (no longer in the object list)."""
        for k in [k for k in self._last if k not in keep_ids]:
            del self._last[k]


class ObjectPredictor:
    """The ECU's object handling (module docstring): ``model`` "cv" or "ctrv"."""

    def __init__(self, model: str = "cv", horizon_s: float = 1.0) -> None:
        if model not in ("cv", "ctrv"):
            raise ValueError(f"prediction model must be cv or ctrv, got {model!r}")
        if not (math.isfinite(horizon_s) and horizon_s > 0.0):
            raise ValueError(f"prediction horizon must be finite and > 0, got {horizon_s!r}")
        self.model, self.horizon_s = model, float(horizon_s)
        self.turn_rates = TurnRateEstimator()
        self._rate: dict[int, float] = {}

    def new_list(self, objects: "list[TrackedObject]") -> None:
        """A new object list arrived: with CTRV, update each object's turn rate from it."""
        if self.model != "ctrv":
            return
        self._rate = {o.object_id: self.turn_rates.update(o.object_id, o.t_s, o.vx_mps, o.vy_mps) for o in objects}
        self.turn_rates.forget(self._rate)

    def at(self, objects: "list[TrackedObject]", t_s: float) -> "list[TrackedObject]":
        """The objects as the controllers get them at ``t_s``."""
        if self.model == "cv":
            return [o.predicted(t_s) for o in objects]
        out = []
        for o in objects:
            w = self._rate.get(o.object_id, 0.0)
            x, y = predict_ctrv(o.x_m, o.y_m, o.vx_mps, o.vy_mps, w, t_s - o.t_s)
            # the velocity now (the arc's tangent turned on by w (t - t_obj)), then its chord over the horizon
            turn = w * (t_s - o.t_s)
            c, s = math.cos(turn), math.sin(turn)
            vx, vy = c * o.vx_mps - s * o.vy_mps, s * o.vx_mps + c * o.vy_mps
            hx, hy = predict_ctrv(x, y, vx, vy, w, self.horizon_s)
            out.append(dataclasses.replace(o, t_s=t_s, x_m=x, y_m=y, vx_mps=(hx - x) / self.horizon_s,
                                           vy_mps=(hy - y) / self.horizon_s))
        return out
