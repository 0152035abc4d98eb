"""Safety metrics of the ego against each vulnerable road user (VRU) over a run (pure code).

The world process calls :meth:`VruMetrics.update` once per tick per VRU with the ego and VRU
footprints and velocities (map frame, ENU, SI units) and, optionally, the conflict zone where the
VRU's path crosses the ego's route. Definitions (docs/world_metrics.md gives them in full):

* distance ``d(t)``: :func:`~virtual_env.geometry.footprint_distance_m` of the two footprints at
  the tick; ``min_distance_m`` is its minimum over ticks (0 at a swept contact, below).
* collision: the footprints touch at a tick, or -- with ``swept_collision`` -- they touch while both
  translate in a straight line from their previous-tick to their current-tick positions (previous
  yaw kept), which catches contacts shorter than a tick. ``collision_t_s`` is the first contact time
  (interpolated between ticks when the swept test finds it).
* time to collision ``TTC(t)``: :func:`~virtual_env.geometry.time_to_collision_s` with both
  velocities held constant, horizon ``ttc_horizon_s``; 0 while in contact. ``min_ttc_s`` is the
  minimum over ticks of the finite values.
* time to zone ``TTZ``: 0 while the road user's footprint touches the zone; otherwise the time until
  the footprint, translating at the current velocity, first touches the zone; inf if the speed is at
  most ``stopped_speed_mps`` or the straight path misses the zone. A road user is *approaching* when
  its TTZ is finite and > 0.
* zone gap ``|TTZ_ego - TTZ_vru|`` on ticks where both are approaching; ``min_ttz_gap_s`` is its
  minimum (a predicted post-encroachment-style gap: how far apart in time the two would arrive).
* VRU zone entry: a tick whose VRU TTZ is 0 after a tick whose VRU TTZ was not 0 (a VRU that starts
  inside the zone has not entered it). ``ego_ttz_at_vru_entry_s`` is the ego's TTZ at the first
  entry tick (None if the ego was not approaching then).
* TTZ class of a tick (:func:`ttz_class`), the urgency classes of the seed report's TTZ plots
  (sec. 5.3.1-5.3.2, figs. 5.13 and 5.15: "red circles indicate both pedestrian and vehicle's TTZ
  times less than 2 seconds (very urgent), orange ... less than 4 seconds, blue ... less than 6
  seconds"): ``"red"`` when both TTZ_ego and TTZ_vru are < TTZ_RED_S (2 s), else ``"orange"`` when
  both are < TTZ_ORANGE_S (4 s), else ``"blue"`` when both are < TTZ_BLUE_S (6 s), else ``"none"``.
  The bounds are strict ("less than"): exactly 2 s is orange, exactly 6 s is none. A TTZ of 0 (in
  the zone) is below every bound; inf (stopped, heading past the zone, or no zone) is above them, so
  a tick with either road user stopped is ``"none"``. The classes are on the two TTZ values, not on
  their gap: both can be 1 s (red) with a gap of 0 or both 5 s (blue) with a gap of 0.
  ``ttz_class_ticks`` in the summary counts the ticks of each class ({"red": n, "orange": n,
  "blue": n, "none": n}, summing to ``ticks``).

:meth:`VruMetrics.summary` and :meth:`VruMetrics.tick_record` return JSON-safe dicts: inf and NaN
become None. :class:`RunMetrics` keeps one :class:`VruMetrics` per VRU and applies the pass rule of
the design (no collision and a minimum distance of at least ``pass_min_distance_m`` to every VRU).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Union

from virtual_env.geometry import (
    Footprint,
    _check_velocity,
    _collision_sweep_s,
    _convex_ccw,
    _disc_sweep_s,
    _distance_m,
    _polygon_normals,
    _polygon_sweep,
    _sat_terms,
)

__all__ = ["DiscZone", "PolygonZone", "ConflictZone", "time_to_zone_s", "TTZ_RED_S", "TTZ_ORANGE_S", "TTZ_BLUE_S",
           "TTZ_CLASSES", "ttz_class", "VruMetrics", "RunMetrics"]

# The seed report's TTZ classes (sec. 5.3.1, fig. 5.13): both TTZ below the bound, strictly.
TTZ_RED_S = 2.0     # "very urgent"
TTZ_ORANGE_S = 4.0
TTZ_BLUE_S = 6.0
TTZ_CLASSES = ("red", "orange", "blue", "none")  # most urgent first; "none": not both below TTZ_BLUE_S


@dataclass(frozen=True, slots=True)
class DiscZone:
    """Closed disc conflict zone: centre ``(x_m, y_m)`` and ``radius_m`` > 0."""

    x_m: float
    y_m: float
    radius_m: float

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "radius_m"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"DiscZone.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        if self.radius_m <= 0.0:
            raise ValueError(f"DiscZone.radius_m must be > 0, got {self.radius_m!r}")

    def _first_contact_s(self, f: Footprint, vx: float, vy: float, horizon_s: float) -> float:
        # the radius was checked when the zone was made; vx, vy and horizon_s by the callers
        return _disc_sweep_s(f, vx, vy, self.x_m, self.y_m, self.radius_m, horizon_s)


@dataclass(frozen=True)
class PolygonZone:
    """Closed, strictly convex polygon conflict zone; ``vertices`` in either winding order."""

    vertices: tuple[tuple[float, float], ...]
    _normals: tuple[tuple[float, float], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        poly = _convex_ccw(self.vertices)
        object.__setattr__(self, "vertices", tuple((float(x), float(y)) for x, y in poly.tolist()))
        object.__setattr__(self, "_normals", _polygon_normals(poly))

    def _first_contact_s(self, f: Footprint, vx: float, vy: float, horizon_s: float) -> float:
        return _polygon_sweep(f, vx, vy, self.vertices, self._normals, horizon_s)


ConflictZone = Union[DiscZone, PolygonZone]


def time_to_zone_s(zone: ConflictZone, f: Footprint, v_xy, stopped_speed_mps: float = 0.05) -> float:
    """TTZ of a road user: 0 touching the zone, inf if stopped or not heading into it, else the time
    until its footprint, translating at ``v_xy``, first touches the zone."""
    vx, vy = _check_velocity(v_xy, "v_xy")
    return _ttz_s(zone, f, vx, vy, stopped_speed_mps)


def _ttz_s(zone: ConflictZone, f: Footprint, vx: float, vy: float, stopped_speed_mps: float) -> float:
    """:func:`time_to_zone_s` with a checked velocity."""
    if zone._first_contact_s(f, 0.0, 0.0, 0.0) == 0.0:
        return 0.0
    if math.hypot(vx, vy) <= stopped_speed_mps:
        return math.inf
    return zone._first_contact_s(f, vx, vy, math.inf)


def ttz_class(ttz_ego_s: float | None, ttz_vru_s: float | None) -> str:
    """The report's urgency class of a tick (module docstring): "red" if both TTZ are < TTZ_RED_S,
    else "orange" if both are < TTZ_ORANGE_S, else "blue" if both are < TTZ_BLUE_S, else "none".
    None or NaN (an undefined TTZ, as JSON records carry inf) counts as inf."""
    worst = -math.inf
    for ttz in (ttz_ego_s, ttz_vru_s):
        if ttz is None or ttz != ttz:
            return "none"
        worst = max(worst, float(ttz))
    if worst < TTZ_RED_S:
        return "red"
    if worst < TTZ_ORANGE_S:
        return "orange"
    if worst < TTZ_BLUE_S:
        return "blue"
    return "none"


def _json(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


class VruMetrics:
    """Accumulates the metrics of one VRU against the ego over a run (see the module docstring)."""

    def __init__(self, actor_id: int, kind: str = "pedestrian", ttc_horizon_s: float = 10.0,
                 stopped_speed_mps: float = 0.05, swept_collision: bool = True,
                 pass_min_distance_m: float = 2.0) -> None:
        if not ttc_horizon_s > 0.0:
            raise ValueError(f"ttc_horizon_s must be > 0, got {ttc_horizon_s!r}")
        if not (stopped_speed_mps >= 0.0 and math.isfinite(stopped_speed_mps)):
            raise ValueError(f"stopped_speed_mps must be finite and >= 0, got {stopped_speed_mps!r}")
        if not (pass_min_distance_m >= 0.0 and math.isfinite(pass_min_distance_m)):
            raise ValueError(f"pass_min_distance_m must be finite and >= 0, got {pass_min_distance_m!r}")
        self.actor_id = int(actor_id)
        self.kind = str(kind)
        self.ttc_horizon_s = float(ttc_horizon_s)
        self.stopped_speed_mps = float(stopped_speed_mps)
        self.swept_collision = bool(swept_collision)
        self.pass_min_distance_m = float(pass_min_distance_m)
        self.reset()

    def reset(self) -> None:
        """Forget the run so far."""
        self.ticks = 0
        self.t_first_s: float | None = None
        self._prev: tuple[float, Footprint, Footprint] | None = None
        self._prev_terms: list | None = None   # _sat_terms of the previous tick's two footprints
        self._prev_vru_in_zone: bool | None = None
        self.min_distance_m = math.inf
        self.min_distance_t_s: float | None = None
        self.collision = False
        self.collision_t_s: float | None = None
        self.min_ttc_s = math.inf
        self.min_ttc_t_s: float | None = None
        self.min_ttz_gap_s = math.inf
        self.min_ttz_gap_t_s: float | None = None
        self.zone_entries: list[tuple[float, float]] = []   # (t_s, ego TTZ at that tick)
        self.ttz_class_ticks = dict.fromkeys(TTZ_CLASSES, 0)
        self._last: dict = self._record(None, math.nan, None, math.inf, math.inf, math.inf, math.inf, None)

    def _record(self, t_s, distance_m, contact, ttc_s, ttz_ego_s, ttz_vru_s, gap_s, vru_in_zone) -> dict:
        return {"t_s": _json(t_s), "actor_id": self.actor_id, "kind": self.kind,
                "distance_m": _json(distance_m), "contact": contact, "ttc_s": _json(ttc_s),
                "ttz_ego_s": _json(ttz_ego_s), "ttz_vru_s": _json(ttz_vru_s),
                "ttz_gap_s": _json(gap_s), "vru_in_zone": vru_in_zone}

    def update(self, t_s: float, ego: Footprint, ego_v_xy, vru: Footprint, vru_v_xy,
               zone: ConflictZone | None = None) -> dict:
        """Add one tick; returns :meth:`tick_record`. ``t_s`` must increase strictly."""
        t_s = float(t_s)
        if not math.isfinite(t_s):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        if self._prev is not None and t_s <= self._prev[0]:
            raise ValueError(f"t_s must increase: {t_s!r} after {self._prev[0]!r}")
        evx, evy = _check_velocity(ego_v_xy, "ego_v_xy")
        vvx, vvy = _check_velocity(vru_v_xy, "vru_v_xy")
        if self.t_first_s is None:
            self.t_first_s = t_s

        # the SAT terms of the pair, once: the distance and the TTC use them, and the next tick's
        # swept test (which is on this tick's footprints)
        terms = _sat_terms(ego, vru)
        distance = _distance_m(ego, vru, terms)   # footprint_distance_m(ego, vru)
        contact = distance == 0.0
        contact_t = t_s if contact else None
        if self.swept_collision and self._prev is not None and not self.collision:
            t0, ego0, vru0 = self._prev
            dt = t_s - t0   # > 0 and not NaN (checked above): a valid horizon
            vex, vey = (ego.x_m - ego0.x_m) / dt, (ego.y_m - ego0.y_m) / dt
            vrx, vry = (vru.x_m - vru0.x_m) / dt, (vru.y_m - vru0.y_m) / dt
            # as time_to_collision_s checks them (a huge jump over a tiny dt can overflow)
            _check_velocity((vex, vey), "va_xy")
            _check_velocity((vrx, vry), "vb_xy")
            tc = _collision_sweep_s(self._prev_terms, vex - vrx, vey - vry, dt)   # of ego0, vru0
            if math.isfinite(tc):
                contact_t = min(t0 + tc, t_s)
        if distance < self.min_distance_m:
            self.min_distance_m, self.min_distance_t_s = distance, t_s
        if contact_t is not None and not self.collision:
            self.collision, self.collision_t_s = True, contact_t
            if self.min_distance_m > 0.0:   # contact between ticks
                self.min_distance_m, self.min_distance_t_s = 0.0, contact_t

        # ttc_horizon_s was checked (> 0) in __init__
        ttc = _collision_sweep_s(terms, evx - vvx, evy - vvy, self.ttc_horizon_s)
        if ttc < self.min_ttc_s:
            self.min_ttc_s, self.min_ttc_t_s = ttc, t_s

        ttz_ego = ttz_vru = gap = math.inf
        vru_in_zone = None
        if zone is not None:
            ttz_ego = _ttz_s(zone, ego, evx, evy, self.stopped_speed_mps)
            ttz_vru = _ttz_s(zone, vru, vvx, vvy, self.stopped_speed_mps)
            vru_in_zone = ttz_vru == 0.0
            if 0.0 < ttz_ego < math.inf and 0.0 < ttz_vru < math.inf:
                gap = abs(ttz_ego - ttz_vru)
                if gap < self.min_ttz_gap_s:
                    self.min_ttz_gap_s, self.min_ttz_gap_t_s = gap, t_s
            if vru_in_zone and self._prev_vru_in_zone is False:
                self.zone_entries.append((t_s, ttz_ego))
            self._prev_vru_in_zone = vru_in_zone
        self.ttz_class_ticks[ttz_class(ttz_ego, ttz_vru)] += 1

        self.ticks += 1
        self._prev = (t_s, ego, vru)
        self._prev_terms = terms
        self._last = self._record(t_s, distance, contact, ttc, ttz_ego, ttz_vru, gap, vru_in_zone)
        return self._last

    def tick_record(self) -> dict:
        """Latest tick's values (all None before the first update), JSON-safe, for telemetry."""
        return dict(self._last)

    @property
    def passed(self) -> bool | None:
        """No collision and minimum distance >= ``pass_min_distance_m``; None before any tick."""
        if self.ticks == 0:
            return None
        return not self.collision and self.min_distance_m >= self.pass_min_distance_m

    def summary(self) -> dict:
        """Run summary, JSON-safe (inf/NaN -> None)."""
        first = self.zone_entries[0] if self.zone_entries else (None, None)
        return {
            "actor_id": self.actor_id, "kind": self.kind, "ticks": self.ticks,
            "t_first_s": _json(self.t_first_s),
            "t_last_s": _json(self._prev[0]) if self._prev else None,
            "min_distance_m": _json(self.min_distance_m), "min_distance_t_s": self.min_distance_t_s,
            "collision": self.collision, "collision_t_s": self.collision_t_s,
            "min_ttc_s": _json(self.min_ttc_s), "min_ttc_t_s": self.min_ttc_t_s,
            "min_ttz_gap_s": _json(self.min_ttz_gap_s), "min_ttz_gap_t_s": self.min_ttz_gap_t_s,
            "vru_zone_entry_t_s": first[0], "ego_ttz_at_vru_entry_s": _json(first[1]),
            "vru_zone_entries": [{"t_s": t, "ego_ttz_s": _json(e)} for t, e in self.zone_entries],
            "pass_min_distance_m": self.pass_min_distance_m, "passed": self.passed,
            "ttz_class_ticks": dict(self.ttz_class_ticks),
        }


class RunMetrics:
    """One :class:`VruMetrics` per VRU id, created on first sight with the keyword arguments given."""

    def __init__(self, **vru_kwargs) -> None:
        self._kwargs = vru_kwargs
        self.vrus: dict[int, VruMetrics] = {}

    def update(self, t_s: float, ego: Footprint, ego_v_xy,
               vrus: Iterable[tuple[int, str, Footprint, float, float, ConflictZone | None]]) -> list[dict]:
        """Add one tick for each ``(actor_id, kind, footprint, vx_mps, vy_mps, zone)``; returns the
        tick records in the given order."""
        out = []
        for actor_id, kind, f, vx, vy, zone in vrus:
            m = self.vrus.get(actor_id)
            if m is None:
                m = self.vrus[actor_id] = VruMetrics(actor_id, kind, **self._kwargs)
            out.append(m.update(t_s, ego, (ego_v_xy[0], ego_v_xy[1]), f, (vx, vy), zone))
        return out

    def summary(self) -> dict:
        """Per-VRU summaries (by id) and the run verdict; ``passed`` is None with no VRU seen."""
        per = [self.vrus[k].summary() for k in sorted(self.vrus)]
        dists = [s["min_distance_m"] for s in per if s["min_distance_m"] is not None]
        return {"vrus": per,
                "collision": any(s["collision"] for s in per),
                "min_distance_m": min(dists) if dists else None,
                "passed": all(s["passed"] for s in per) if per else None}
