"""The real vehicle's pose in the virtual world from its GNSS fixes (VVE mode; pure code, no I/O).

Both the world (to place the ego among the virtual VRUs) and the ECU (to control the car in the
frame of its route and of the object lists) turn each NMEA epoch into a virtual-world pose with the
same :class:`~virtual_env.frame_transform.FrameTransform` (the run's, written into the config by the
supervisor), so that they agree exactly.

Per fix: heading by :func:`~virtual_env.frame_transform.select_heading` (true heading, else course
over ground above 1 m/s, else the bearing from the previous fix; else the last heading, at first the
run's start heading), then ``FrameTransform.to_virtual`` (lever arm included). Yaw rate and
acceleration are differences between successive fixes. Between fixes the pose is extrapolated by
the fix's age to the current time along the yaw at the fix's speed and yaw rate (a constant-turn
arc); the age is the current UTC time of day (the run's start time of day plus the run time) minus
the fix's UTC time, so a late datagram is carried forward by exactly its lateness.

A live receiver's clock is not the rig's (``utc_tod_at_start_s`` None in the config): the run's
start time of day is then learnt from the arrivals, as the receiver time minus the run time of
arrival of the least-delayed fix so far, so that a fix is carried forward by how much later than
that one it arrived.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from transport.gnss_fix import SECONDS_PER_DAY, FixQuality, GnssFix
from runtime.angles import wrap_angle
from virtual_env.frame_transform import FrameTransform, select_heading, transform_from_options

MAX_EXTRAPOLATION_S = 2.0  # beyond this a fix is too old to carry forward: the pose is held


@dataclass(frozen=True)
class VirtualPose:
    """A reference-point pose in the virtual map frame. ``t_fix_s`` UTC time of day of the fix it
    comes from, ``age_s`` how far it was carried forward from that fix."""

    t_fix_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    yaw_rate_radps: float
    accel_mps2: float
    quality: FixQuality
    heading_source: str
    age_s: float = 0.0


def tod_difference_s(later_s: float, earlier_s: float) -> float:
    """``later - earlier`` for times of day, in [-12 h, 12 h) (across midnight)."""
    return (later_s - earlier_s + SECONDS_PER_DAY / 2) % SECONDS_PER_DAY - SECONDS_PER_DAY / 2


class GnssPoseTracker:
    """Fixes in, virtual poses out (see the module docstring)."""

    def __init__(self, transform: FrameTransform, utc_tod_at_start_s: float | None, start_heading_rad: float,
                 min_course_speed_mps: float = 1.0) -> None:
        self.transform = transform
        self.learn_clock = utc_tod_at_start_s is None   # a live receiver: learnt from the arrivals
        self.utc_tod_at_start_s = 0.0 if utc_tod_at_start_s is None else utc_tod_at_start_s
        self.min_course_speed_mps = min_course_speed_mps
        self._heading = start_heading_rad
        self._prev_fix: GnssFix | None = None
        self.fix_pose: VirtualPose | None = None  # the pose at the latest fix, not carried forward
        self.heading_sources: dict[str, int] = {}

    @classmethod
    def from_options(cls, vve: dict) -> "GnssPoseTracker":
        """The tracker of a run, from its config's ``options["vve"]`` (the one transform every
        process uses, the run's UTC start and start heading)."""
        return cls(transform_from_options(vve), vve["utc_tod_at_start_s"], vve["start_heading_rad"])

    def now_tod_s(self, t_run_s: float) -> float:
        return (self.utc_tod_at_start_s + t_run_s) % SECONDS_PER_DAY

    def add_fix(self, fix: GnssFix, arrival_run_s: float | None = None) -> VirtualPose | None:
        """Take a new fix; returns its pose (at the fix time), or None for a repeated or older
        epoch. ``arrival_run_s``: the run time it arrived at (used when the clock is learnt)."""
        prev, prev_pose = self._prev_fix, self.fix_pose
        if prev is not None and tod_difference_s(fix.t_s, prev.t_s) <= 0.0:
            return None
        if self.learn_clock and arrival_run_s is not None:
            start = (fix.t_s - arrival_run_s) % SECONDS_PER_DAY
            if prev is None or tod_difference_s(start, self.utc_tod_at_start_s) > 0.0:
                self.utc_tod_at_start_s = start
        est = select_heading(fix, prev, min_speed_mps=self.min_course_speed_mps)
        if est.heading_rad is not None:
            self._heading = est.heading_rad
        self.heading_sources[est.source] = self.heading_sources.get(est.source, 0) + 1
        h = 0.0 if fix.height_m is None else fix.height_m
        x, y, yaw = self.transform.to_virtual(fix.lat_deg, fix.lon_deg, h, self._heading)
        speed = fix.speed_mps
        yaw_rate = accel = 0.0
        if prev_pose is not None:
            dt = tod_difference_s(fix.t_s, prev_pose.t_fix_s)
            if speed is None:
                speed = math.hypot(x - prev_pose.x_m, y - prev_pose.y_m) / dt
            yaw_rate = wrap_angle(yaw - prev_pose.yaw_rad) / dt
            accel = (speed - prev_pose.speed_mps) / dt
        self._prev_fix = fix
        self.fix_pose = VirtualPose(fix.t_s, x, y, yaw, speed or 0.0, yaw_rate, accel, fix.quality, est.source)
        return self.fix_pose

    def pose_at(self, t_run_s: float) -> VirtualPose | None:
        """The latest fix's pose carried forward to run time ``t_run_s`` (None before any fix)."""
        p = self.fix_pose
        if p is None:
            return None
        age = tod_difference_s(self.now_tod_s(t_run_s), p.t_fix_s)
        age = min(max(age, 0.0), MAX_EXTRAPOLATION_S)
        if age == 0.0:
            return p
        d = p.speed_mps * age
        dyaw = p.yaw_rate_radps * age
        if abs(dyaw) < 1e-9:
            dx, dy = d * math.cos(p.yaw_rad), d * math.sin(p.yaw_rad)
        else:  # constant-turn arc
            r = p.speed_mps / p.yaw_rate_radps
            dx = r * (math.sin(p.yaw_rad + dyaw) - math.sin(p.yaw_rad))
            dy = -r * (math.cos(p.yaw_rad + dyaw) - math.cos(p.yaw_rad))
        return VirtualPose(p.t_fix_s, p.x_m + dx, p.y_m + dy, wrap_angle(p.yaw_rad + dyaw), p.speed_mps,
                           p.yaw_rate_radps, p.accel_mps2, p.quality, p.heading_source, age)
