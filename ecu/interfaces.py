"""Data the ECU's controllers exchange with its loop.

Controllers do no I/O (STYLE 6): each has ``__init__(params)``, ``reset()`` and
``update(...) -> (output, debug)`` where ``debug`` is a flat dict of floats that the
loop records as telemetry. Units are SI and are in every field name; angles are in
radians, yaw is measured counter-clockwise from the map's +x axis (ENU: x east, y north).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, Sequence

import numpy as np

from transport.udp_codec import ObjectRecord

if TYPE_CHECKING:
    from ecu.braking_profile import StopProfile


@dataclass(frozen=True)
class EgoState:
    """What the ECU knows of its own vehicle at time ``t_s`` (from CAN, or GNSS in VVE)."""

    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    yaw_rate_radps: float = 0.0
    ax_mps2: float = 0.0
    steer_angle_rad: float = 0.0


@dataclass(frozen=True)
class TrackedObject:
    """One object of the world's object list, in the map frame, valid at ``t_s``.

    The wire's :class:`transport.udp_codec.ObjectRecord` (the same nine fields, names, units and
    frame) plus ``t_s``, its time of validity. It is a type of its own for that one difference: the
    ECU moves every object on to its own time (:meth:`predicted`), so each object carries the time
    it was valid at, while on the wire that time is the ObjectList datagram's sender time, once per
    list. :meth:`from_record` is the one conversion (tests/ecu/test_object_record.py keeps the
    fields of the two in step).
    """

    object_id: int
    kind: str  # "pedestrian", "bicyclist", "vehicle" or "unknown"
    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    length_m: float
    width_m: float

    @classmethod
    def from_record(cls, record: ObjectRecord, t_s: float) -> "TrackedObject":
        """The object list's ``record`` as a tracked object valid at ``t_s`` (the list's sender time)."""
        return cls(record.object_id, record.kind, t_s, record.x_m, record.y_m, record.yaw_rad,
                   record.vx_mps, record.vy_mps, record.length_m, record.width_m)

    def predicted(self, t_s: float) -> "TrackedObject":
        """The object moved on at constant velocity to time ``t_s`` (compensates the list's age)."""
        dt = t_s - self.t_s
        return TrackedObject(self.object_id, self.kind, t_s, self.x_m + self.vx_mps * dt,
                             self.y_m + self.vy_mps * dt, self.yaw_rad, self.vx_mps, self.vy_mps,
                             self.length_m, self.width_m)


@dataclass(frozen=True)
class MotionCommand:
    """The ECU's command before it is mapped onto actuator torques."""

    accel_mps2: float
    steer_rad: float


@dataclass(frozen=True)
class Route:
    """The scenario's route as a polyline of waypoints (map frame) and a target speed."""

    waypoints_m: np.ndarray  # shape (N, 2), N >= 2
    speed_mps: float

    def __post_init__(self) -> None:
        wp = np.asarray(self.waypoints_m, dtype=float)
        if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 2:
            raise ValueError(f"route waypoints must have shape (N>=2, 2), got {wp.shape}")
        object.__setattr__(self, "waypoints_m", wp)


@dataclass(frozen=True)
class Decision:
    """The high level's choice (5 Hz): which lateral offset of the route to follow, how fast, and
    whether to brake to a stop. The low level (lateral, longitudinal, safety) carries it out.

    A stop is a target speed of 0 for the longitudinal slot, unless the decision gives a
    ``stop_profile`` (``ecu.braking_profile.StopProfile``, a desired braking profile to a stop
    point): then the target follows that profile, frame by frame (:meth:`speed_reference`)."""

    target_speed_mps: float
    lane_offset_m: float = 0.0   # left of the route positive (one lane = the lane width)
    stop: bool = False
    stop_profile: "StopProfile | None" = None   # only with stop

    def speed_reference(self, ego: EgoState) -> tuple[float, float | None]:
        """What the longitudinal slot tracks this frame: ``(target_speed_mps, target_accel_mps2)``.
        Go: the target speed, no reference acceleration; stop: 0, none; stop with a profile: the
        profile's speed and deceleration at the ego's position."""
        if not self.stop:
            return self.target_speed_mps, None
        if self.stop_profile is None:
            return 0.0, None
        return self.stop_profile.reference(ego.x_m, ego.y_m)


def offset_route(route: Route, offset_m: float) -> Route:
    """``route`` moved ``offset_m`` to its left (right for negative), vertex normals averaged."""
    if offset_m == 0.0:
        return route
    wp = route.waypoints_m
    seg = np.diff(wp, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    normals = np.stack([-seg[:, 1], seg[:, 0]], axis=1)
    vert = np.vstack([normals[:1], normals[:-1] + normals[1:], normals[-1:]])
    vert /= np.linalg.norm(vert, axis=1, keepdims=True)
    return Route(wp + offset_m * vert, route.speed_mps)


class DecisionMaker(Protocol):
    def reset(self) -> None: ...
    def update(self, ego: EgoState, objects: Sequence[TrackedObject], route: Route) -> tuple[Decision, dict]: ...


class LateralController(Protocol):
    def reset(self) -> None: ...
    def update(self, ego: EgoState, route: Route) -> tuple[float, dict]: ...  # steer_rad


class LongitudinalController(Protocol):
    """``target_accel_mps2``: the reference's acceleration when the target follows a profile
    (``Decision.speed_reference``), None for a set speed."""

    def reset(self) -> None: ...
    def update(self, ego: EgoState, target_speed_mps: float, dt_s: float,
               target_accel_mps2: float | None = None) -> tuple[float, dict]: ...  # accel_mps2


class SafetyFilter(Protocol):
    """``route`` is the route the lateral slot followed this tick (after the decision's lane
    offset), for a safety controller that tracks it itself; filters that do not need it ignore it."""

    def reset(self) -> None: ...
    def update(self, ego: EgoState, nominal: MotionCommand, objects: Sequence[TrackedObject],
               route: Route | None = None) -> tuple[MotionCommand, dict]: ...
