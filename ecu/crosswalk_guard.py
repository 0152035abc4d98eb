"""Occupied crosswalks as obstacles for the safety filter: the CBF layer's crosswalk rule.

The HOCBF filter keeps the ego away from objects; it knows nothing of a crosswalk, so on its own
it lets the ego drive onto a crosswalk while the pedestrians on it are still a few metres to the
side (their barrier holds), and a decision layer that says "go" at the wrong moment is not
caught. The guard closes that gap the filter's own way: while a pedestrian (an object of kind
"pedestrian" in the object list) has its centre on a crosswalk strip of the map that lies wholly
ahead of the ego's front, the strip itself is handed to the filter as one more, standing object
(kind "crosswalk", id -1 - index, the strip's rectangle). Its barrier then brings the ego to a
stop short of the strip (the filter's distance and margin before its circle cover) and holds it
there until the strip is clear. A strip the ego's front has already reached is left out (braking
on it would keep the ego there).

The guard is part of the safety layer: the ECU applies it whenever the safety slot is a filter
(not with ``--no-safety``), and the training tasks' low level does the same with ``safety=True``.
"""
from __future__ import annotations

import math
from typing import Sequence

from ecu.interfaces import EgoState, TrackedObject
from virtual_env.geometry import Footprint

GUARD_KIND = "crosswalk"


class CrosswalkGuard:
    """The map's crosswalk strips, and the standing objects they become while occupied."""

    def __init__(self, strips: Sequence[Footprint], ego_length_m: float = 4.8) -> None:
        self.strips = tuple(strips)
        # each strip's corners as float pairs, once (the strips are the map's): ahead() runs each
        # frame an occupied strip is checked, and numpy's corner array cost more than the test
        self._corners_m = tuple(tuple((x, y) for x, y in f.corners().tolist()) for f in self.strips)
        self.ego_half_length_m = 0.5 * ego_length_m
        self.active_frames = 0  # frames with at least one guard object (for the ECU's report)

    @classmethod
    def from_map(cls, crosswalks, ego_length_m: float = 4.8) -> "CrosswalkGuard":
        """From the scenario map's crosswalks (start_m, end_m, width_m each)."""
        return cls([Footprint.strip(c.start_m, c.end_m, c.width_m) for c in crosswalks], ego_length_m)

    def occupied(self, index: int, peds_xy: Sequence[tuple[float, float]]) -> bool:
        contains = self.strips[index].contains
        for x, y in peds_xy:
            if contains(x, y):
                return True
        return False

    def ahead(self, index: int, ego: EgoState) -> bool:
        """Whether the whole strip lies beyond the ego's front (along its heading)."""
        c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
        ex, ey = ego.x_m, ego.y_m
        near = min([c * (x - ex) + s * (y - ey) for x, y in self._corners_m[index]])
        return near > self.ego_half_length_m

    def objects(self, ego: EgoState, peds_xy: Sequence[tuple[float, float]]) -> list[TrackedObject]:
        """The standing objects for the occupied strips ahead (pedestrian centres ``peds_xy``)."""
        out = []
        for i, f in enumerate(self.strips):
            if self.occupied(i, peds_xy) and self.ahead(i, ego):
                out.append(TrackedObject(-1 - i, GUARD_KIND, ego.t_s, f.x_m, f.y_m, f.yaw_rad, 0.0, 0.0,
                                         f.length_m, f.width_m))
        self.active_frames += bool(out)
        return out

    def augment(self, ego: EgoState, objects: Sequence[TrackedObject]) -> list[TrackedObject]:
        """``objects`` plus the guard's objects (the pedestrians are taken from ``objects``)."""
        extra = self.objects(ego, [(o.x_m, o.y_m) for o in objects if o.kind == "pedestrian"])
        return [*objects, *extra] if extra else list(objects)


__all__ = ["CrosswalkGuard", "GUARD_KIND"]
