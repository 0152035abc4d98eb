"""Scenario files: load, validate and resolve (``scenarios/*.toml``).

A scenario holds the map (lanes, intersections, stop signs, crosswalks), the ego's start, route
and speed, the actors with paths, speeds and triggers, the virtual sensor, the end conditions and
the pass criteria. Configuration comes in a fixed order (STYLE 9): code defaults, then the
scenario file, then the command line. Every error names the file, the key and what was expected.
"""
from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass, field, fields, asdict
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import ScenarioError

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
ACTOR_KINDS = ("pedestrian", "bicyclist", "vehicle")
TRIGGER_KINDS = ("time", "ego_distance_to_point", "ego_time_to_point")


@dataclass(frozen=True)
class Pose:
    x_m: float
    y_m: float
    yaw_rad: float


@dataclass(frozen=True)
class Lane:
    lane_id: str
    centerline_m: tuple[tuple[float, float], ...]
    width_m: float


@dataclass(frozen=True)
class StopSign:
    position_m: tuple[float, float]
    facing_yaw_rad: float
    lane_id: str


@dataclass(frozen=True)
class Intersection:
    center_m: tuple[float, float]
    size_m: tuple[float, float]


@dataclass(frozen=True)
class Crosswalk:
    """A marked pedestrian crossing: a strip from ``start`` to ``end`` (its centre line), ``width_m`` wide."""
    start_m: tuple[float, float]
    end_m: tuple[float, float]
    width_m: float = 3.0


DEFAULT_OCCLUDER_HEIGHT_M = 2.0
# an actor's height when the scenario does not give one (the LiDAR sees heights; typical adults,
# a rider on a bicycle, a passenger car)
DEFAULT_ACTOR_HEIGHT_M = {"pedestrian": 1.75, "bicyclist": 1.75, "vehicle": 1.5}


@dataclass(frozen=True)
class OccluderSpec:
    """Something the sensor cannot see through (a parked car, a building, a wall): a polygon in the
    map frame, drawn in ``[map] occluders`` as a ``box`` (centre, yaw, length, width) or a
    ``polygon`` (its corners in order)."""
    name: str
    polygon_m: tuple[tuple[float, float], ...]
    height_m: float = DEFAULT_OCCLUDER_HEIGHT_M   # what the LiDAR sees of it (the object sensor ignores heights)


@dataclass(frozen=True)
class MapSpec:
    lanes: tuple[Lane, ...]
    intersections: tuple[Intersection, ...] = ()
    stop_signs: tuple[StopSign, ...] = ()
    crosswalks: tuple[Crosswalk, ...] = ()
    occluders: tuple[OccluderSpec, ...] = ()


@dataclass(frozen=True)
class EgoSpec:
    start: Pose
    start_speed_mps: float
    route_m: tuple[tuple[float, float], ...]
    speed_mps: float
    length_m: float = 4.8
    width_m: float = 1.9


@dataclass(frozen=True)
class Trigger:
    kind: str                                   # one of TRIGGER_KINDS
    value: float                                # s for time triggers, m for distance triggers
    point_m: tuple[float, float] | None = None  # None with a point trigger: the actor's conflict point


@dataclass(frozen=True)
class ActorSpec:
    actor_id: int
    kind: str
    path_m: tuple[tuple[float, float], ...]
    speed_mps: float
    length_m: float
    width_m: float
    trigger: Trigger
    start_speed_mps: float = 0.0
    accel_mps2: float = 2.0
    conflict_radius_m: float = 2.5
    # A recorded actor (VVE --vru-trace): the time of each path point after the trigger [s]; the
    # actor is where its recording was at that time, not driven by a speed profile.
    path_times_s: tuple[float, ...] | None = None
    height_m: float = 1.75   # the loader fills in the kind's DEFAULT_ACTOR_HEIGHT_M when none is given


# SensorSpec's detection-model fields (the scenario loader's [sensor] keys, the summary's sensor_model)
DETECTION_MODEL_FIELDS = ("detection_probability", "position_noise_std_m", "velocity_noise_std_mps",
                          "misclassification_probability", "false_positives_per_s", "latency_s", "latency_jitter_s")


PREDICTION_MODELS = ("cv", "ctrv")   # ecu.prediction.ObjectPredictor's models
SENSOR_KINDS = ("ideal", "lidar")   # the object list from the world, or the ECU's LiDAR perception
_GRID_TOL = 1e-9           # in azimuth steps: a fov edge that is a multiple of the step is a ray


def _finite_field(name: str, value) -> float:
    if not _finite_number(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class LidarSpec:
    """The virtual LiDAR (``virtual_env.lidar``, where its rays are described): a rotating scanner
    of ``channels`` beams evenly spaced in elevation, one ray per ``horizontal_resolution_deg`` over
    ``horizontal_fov_deg`` centred on the boresight, mounted at ``mount_*`` in the ego frame (x
    forward, y left, origin at the ego footprint's centre; ``mount_z_m`` above the ground). The
    defaults are a VLP-16-like sensor on the roof at 10 Hz. A bad field: ``ValueError`` whose
    message begins with the field's name."""

    channels: int = 16
    lowest_elevation_deg: float = -15.0    # channel 0; channels evenly spaced up to highest
    highest_elevation_deg: float = 15.0
    horizontal_resolution_deg: float = 0.4
    horizontal_fov_deg: float = 360.0      # centred on the boresight (mount yaw); 360 = full turn
    range_m: float = 100.0                 # max slant range of a return
    min_range_m: float = 0.5               # returns closer than this are dropped (the car's own body etc.)
    rate_hz: float = 10.0                  # scans per second (used by callers; scan() is one instant)
    range_noise_std_m: float = 0.02        # Gaussian along the ray
    dropout_probability: float = 0.0       # each return lost with this probability
    mount_x_m: float = 1.5                 # in the ego frame (x forward, y left), origin at the ego footprint centre
    mount_y_m: float = 0.0
    mount_z_m: float = 1.9                 # height above the ground
    mount_yaw_rad: float = 0.0
    record_every_scans: int = 1            # the recorder keeps every n-th scan's point cloud (/foxglove/lidar)

    def __post_init__(self) -> None:
        c = self.channels
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or not 1 <= c <= 256:
            raise ValueError(f"channels must be an integer in [1, 256] (the ring is uint8), got {c!r}")
        object.__setattr__(self, "channels", int(c))
        for f in ("lowest_elevation_deg", "highest_elevation_deg", "horizontal_resolution_deg",
                  "horizontal_fov_deg", "range_m", "min_range_m", "rate_hz", "range_noise_std_m",
                  "dropout_probability", "mount_x_m", "mount_y_m", "mount_z_m", "mount_yaw_rad"):
            object.__setattr__(self, f, _finite_field(f, getattr(self, f)))
        for f in ("lowest_elevation_deg", "highest_elevation_deg"):
            if not -90.0 < getattr(self, f) < 90.0:
                raise ValueError(f"{f} must be in (-90, 90), got {getattr(self, f)!r}")
        if self.lowest_elevation_deg > self.highest_elevation_deg:
            raise ValueError(f"lowest_elevation_deg ({self.lowest_elevation_deg!r}) must be "
                             f"<= highest_elevation_deg ({self.highest_elevation_deg!r})")
        if not 0.0 < self.horizontal_resolution_deg <= 360.0:
            raise ValueError(f"horizontal_resolution_deg must be in (0, 360], "
                             f"got {self.horizontal_resolution_deg!r}")
        if not 0.0 < self.horizontal_fov_deg <= 360.0:
            raise ValueError(f"horizontal_fov_deg must be in (0, 360], got {self.horizontal_fov_deg!r}")
        if not self.range_m > 0.0:
            raise ValueError(f"range_m must be > 0, got {self.range_m!r}")
        if not 0.0 <= self.min_range_m < self.range_m:
            raise ValueError(f"min_range_m must be in [0, range_m = {self.range_m!r}), "
                             f"got {self.min_range_m!r}")
        if not self.rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")
        if not self.range_noise_std_m >= 0.0:
            raise ValueError(f"range_noise_std_m must be >= 0, got {self.range_noise_std_m!r}")
        if not 0.0 <= self.dropout_probability <= 1.0:
            raise ValueError(f"dropout_probability must be in [0, 1], got {self.dropout_probability!r}")
        if not self.mount_z_m > 0.0:
            raise ValueError(f"mount_z_m must be > 0 (above the ground), got {self.mount_z_m!r}")
        r = self.record_every_scans
        if isinstance(r, bool) or not isinstance(r, int) or r < 1:
            raise ValueError(f"record_every_scans must be a whole number >= 1, got {r!r}")
        if self.range_m > 300.0:   # the wire's points reach +-327 m
            raise ValueError(f"range_m must be <= 300 (the PointCloud datagram's reach), got {self.range_m!r}")
        if abs(100.0 / self.rate_hz - round(100.0 / self.rate_hz)) > 1e-9:
            raise ValueError(f"rate_hz must divide the 100 Hz world rate (50, 25, 20, 10, 5, ...), got {self.rate_hz!r}")
        if self.rays_per_scan > 500_000:
            raise ValueError(f"{self.rays_per_scan} rays per scan is more than the rig's 500,000")

    def _azimuth_steps(self) -> tuple[int, int]:
        """First multiple ``k0`` of the resolution and the number ``A`` of azimuths."""
        res = self.horizontal_resolution_deg
        if self.horizontal_fov_deg >= 360.0:
            k0 = math.ceil(-180.0 / res - _GRID_TOL)
            k1 = math.ceil(180.0 / res - _GRID_TOL) - 1            # +180 is -180: not twice
        else:
            k1 = math.floor(0.5 * self.horizontal_fov_deg / res + _GRID_TOL)
            k0 = -k1
        return k0, k1 - k0 + 1

    @property
    def elevations_rad(self) -> np.ndarray:
        """Elevation of each channel (channels,), rad, ascending from channel 0."""
        return np.radians(np.linspace(self.lowest_elevation_deg, self.highest_elevation_deg, self.channels))

    @property
    def azimuths_rad(self) -> np.ndarray:
        """Azimuths (A,) in rad relative to the boresight, ascending, counter-clockwise positive."""
        k0, n = self._azimuth_steps()
        return np.radians((k0 + np.arange(n)) * self.horizontal_resolution_deg)

    @property
    def rays_per_scan(self) -> int:
        """channels x A."""
        return self.channels * self._azimuth_steps()[1]

    @property
    def points_per_s_max(self) -> float:
        """Rays per second at ``rate_hz``: the most points the scanner can report."""
        return self.rays_per_scan * self.rate_hz


@dataclass(frozen=True)
class SensorSpec:
    range_m: float = 60.0
    fov_deg: float = 120.0
    rate_hz: float = 20.0
    mount_x_m: float = 2.4
    # occlusion (virtual_env.occlusion): the map's occluders and the other actors hide an actor
    # unless at least min_visible_fraction of its silhouette is in sight; off, every actor in
    # range and field of view is seen (the ideal object list of the rig's first scenarios)
    occlusion: bool = False
    min_visible_fraction: float = 0.25
    # the detection model (virtual_env.sensor): all off by default, the ideal object list
    detection_probability: float = 1.0     # a visible actor is reported with this probability, each frame
    position_noise_std_m: float = 0.0      # Gaussian on the reported x and y
    velocity_noise_std_mps: float = 0.0    # Gaussian on the reported vx and vy
    misclassification_probability: float = 0.0   # a report's kind is another kind
    false_positives_per_s: float = 0.0     # phantom objects in range and field of view (Poisson)
    latency_s: float = 0.0                 # a frame reaches the object list this much later ...
    latency_jitter_s: float = 0.0          # ... plus U(0, jitter), in order
    # "ideal": the world's object list above; "lidar": the world sends LiDAR point clouds and the
    # ECU's perception (ecu.perception) makes the object list (occlusion is then the scan's own)
    kind: str = "ideal"
    lidar: LidarSpec = field(default_factory=LidarSpec)


@dataclass(frozen=True)
class EndSpec:
    duration_s: float
    ego_route_progress_m: float | None = None
    stop_on_collision: bool = True
    diverged_lateral_error_m: float = 10.0  # the ego is this far off its route: the run ends, diverged


@dataclass(frozen=True)
class PassCriteria:
    min_distance_m: float = 2.0
    ego_must_finish: bool = True
    max_lateral_error_m: float | None = None  # e.g. stay within the lane
    # the ego must not be on a crosswalk (footprints overlap) while a pedestrian's centre is on it
    yield_at_crosswalks: bool = False


@dataclass(frozen=True)
class EcuSpec:
    decision: str = "none"
    lateral: str = "pure_pursuit"
    longitudinal: str = "speed_pi"
    safety: str = "hocbf_qp"
    params: dict = field(default_factory=dict)  # slot -> {param: value}
    # how the ECU moves each object on before its controllers see it (ecu.prediction.ObjectPredictor):
    # "cv" at constant velocity, "ctrv" at constant turn rate, the velocity then the chord's over
    # prediction_horizon_s (what the safety filter's barriers extrapolate)
    prediction: str = "cv"
    prediction_horizon_s: float = 1.0


# the plant's tyre and wheel models by name (plant.vehicle_params.TYRE_WHEEL_MODELS gives their
# parameter values; the plant is above this layer, so the names are listed here too)
TYRE_WHEEL_MODEL_NAMES: tuple[str, ...] = ("rig", "report")


@dataclass(frozen=True)
class PlantSpec:
    """``[plant]``: which vehicle model the plant's FMU runs."""
    # "rig" (default) or "report": the report's Modified Dugoff tyre and Delta-omega wheel model
    # (eqs. 5.4-5.6; plant.vehicle_params.TYRE_WHEEL_MODELS, docs/vehicle_model.md)
    tyre_wheel_model: str = "rig"


@dataclass(frozen=True)
class VveSpec:
    """``[vve]``: how a VVE run of this scenario places the real car (every key optional; the
    command line's ``--vve-datum``, ``--vve-rotation-deg``, ``--vve-offset``, ``--lever-arm``,
    ``--gnss-min-quality`` and ``--fix-lost-timeout`` override them)."""
    datum: tuple[float, float, float] | None = None     # lat [deg], lon [deg], ellipsoidal h [m]
    rotation_deg: float | None = None                  # with offset_m: an explicit map transform
    offset_m: tuple[float, float] | None = None
    lever_arm_m: tuple[float, float, float] | None = None
    min_quality: str | None = None                     # rtk_fixed, rtk_float, dgps, single
    fix_lost_timeout_s: float | None = None


@dataclass(frozen=True)
class Scenario:
    name: str
    title: str
    description: str
    path: str
    seed: int
    map: MapSpec
    ego: EgoSpec
    actors: tuple[ActorSpec, ...]
    sensor: SensorSpec
    end: EndSpec
    pass_criteria: PassCriteria
    ecu: EcuSpec
    vve: VveSpec = field(default_factory=VveSpec)
    plant: PlantSpec = field(default_factory=PlantSpec)
    catalogue: bool = False  # one of the scenarios `rig catalogue` runs with the safety layer off and on

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Scenario":
        """Inverse of :meth:`to_dict` (the supervisor hands the resolved scenario to each process)."""
        return _Loader(d.get("path", "<resolved scenario>")).from_resolved(d)


def _finite_number(value: Any) -> bool:
    """An int or float (not a bool) that is a finite float; TOML integers may be too large for a
    float (math.isfinite raises OverflowError on them; found by fuzzing/fuzz_decoders.py scenario)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


class _Loader:
    """Reads one file's tables with errors that name the file and the full key."""

    def __init__(self, path: str) -> None:
        self.path = path

    def fail(self, key: str, problem: str) -> None:
        raise ScenarioError(self.path, key, problem)

    def table(self, value: Any, where: str) -> dict:
        if not isinstance(value, dict):
            self.fail(where, f"expected a table, got {value!r}")
        return value

    def check_keys(self, table: dict, where: str, allowed: set[str]) -> None:
        for k in table:
            if k not in allowed:
                near = difflib.get_close_matches(k, sorted(allowed), n=1)
                hint = f"; did you mean {near[0]!r}?" if near else f"; allowed keys: {', '.join(sorted(allowed))}"
                self.fail(f"{where}.{k}" if where else k, f"unknown key{hint}")

    def get(self, table: dict, where: str, key: str, kind, default: Any = ...) -> Any:
        full = f"{where}.{key}" if where else key
        if key not in table:
            if default is ...:
                self.fail(full, f"missing; expected {self._kind_name(kind)}")
            return default
        value = table[key]
        if kind is float:
            if not _finite_number(value):
                self.fail(full, f"expected a finite number, got {value!r}")
            return float(value)
        if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
            self.fail(full, f"expected an integer, got {value!r}")
        if kind is bool and not isinstance(value, bool):
            self.fail(full, f"expected true or false, got {value!r}")
        if kind is str and not isinstance(value, str):
            self.fail(full, f"expected a string, got {value!r}")
        if kind is dict and not isinstance(value, dict):
            self.fail(full, f"expected a table, got {value!r}")
        if kind is list and not isinstance(value, list):
            self.fail(full, f"expected an array, got {value!r}")
        return value

    @staticmethod
    def _kind_name(kind) -> str:
        return {float: "a number", int: "an integer", bool: "true or false", str: "a string",
                dict: "a table", list: "an array"}.get(kind, str(kind))

    def positive(self, value: float, full: str) -> float:
        if value <= 0:
            self.fail(full, f"must be > 0, got {value}")
        return value

    def point(self, value: Any, full: str) -> tuple[float, float]:
        if (not isinstance(value, list) or len(value) != 2
                or not all(_finite_number(v) for v in value)):
            self.fail(full, f"expected a point [x_m, y_m], got {value!r}")
        return (float(value[0]), float(value[1]))

    def polyline(self, table: dict, where: str, key: str) -> tuple[tuple[float, float], ...]:
        value = self.get(table, where, key, list)
        full = f"{where}.{key}"
        if len(value) < 2:
            self.fail(full, f"expected at least 2 points [[x_m, y_m], ...], got {len(value)}")
        pts = tuple(self.point(p, f"{full}[{i}]") for i, p in enumerate(value))
        for i in range(1, len(pts)):
            if pts[i] == pts[i - 1]:
                self.fail(f"{full}[{i}]", "repeats the previous point")
        return pts

    # --- the file's tables -------------------------------------------------------------------
    def load(self, doc: dict) -> Scenario:
        self.check_keys(doc, "", {"scenario", "map", "ego", "actors", "sensor", "end", "pass", "ecu", "vve", "plant"})
        head = self.get(doc, "", "scenario", dict)
        self.check_keys(head, "scenario", {"name", "title", "description", "seed", "catalogue"})
        m = self.get(doc, "", "map", dict)
        self.check_keys(m, "map", {"lanes", "intersections", "stop_signs", "crosswalks", "occluders"})
        lanes = []
        for i, lane in enumerate(self.get(m, "map", "lanes", list)):
            w = f"map.lanes[{i}]"
            self.table(lane, w)
            self.check_keys(lane, w, {"id", "centerline", "width_m"})
            lanes.append(Lane(self.get(lane, w, "id", str), self.polyline(lane, w, "centerline"),
                              self.positive(self.get(lane, w, "width_m", float, 3.5), f"{w}.width_m")))
        lane_ids = {lane.lane_id for lane in lanes}
        inters = []
        for i, it in enumerate(self.get(m, "map", "intersections", list, [])):
            w = f"map.intersections[{i}]"
            self.table(it, w)
            self.check_keys(it, w, {"center", "size_m"})
            inters.append(Intersection(self.point(self.get(it, w, "center", list), f"{w}.center"),
                                       self.point(self.get(it, w, "size_m", list), f"{w}.size_m")))
        signs = []
        for i, s in enumerate(self.get(m, "map", "stop_signs", list, [])):
            w = f"map.stop_signs[{i}]"
            self.table(s, w)
            self.check_keys(s, w, {"position", "facing_yaw_rad", "lane"})
            lane_id = self.get(s, w, "lane", str)
            if lane_id not in lane_ids:
                self.fail(f"{w}.lane", f"no lane {lane_id!r}; lanes are {sorted(lane_ids)}")
            signs.append(StopSign(self.point(self.get(s, w, "position", list), f"{w}.position"),
                                  self.get(s, w, "facing_yaw_rad", float), lane_id))
        walks = []
        for i, c in enumerate(self.get(m, "map", "crosswalks", list, [])):
            w = f"map.crosswalks[{i}]"
            self.table(c, w)
            self.check_keys(c, w, {"start", "end", "width_m"})
            walks.append(Crosswalk(self.point(self.get(c, w, "start", list), f"{w}.start"),
                                   self.point(self.get(c, w, "end", list), f"{w}.end"),
                                   self.positive(self.get(c, w, "width_m", float, 3.0), f"{w}.width_m")))
        occluders = tuple(self.occluder(o, f"map.occluders[{i}]")
                          for i, o in enumerate(self.get(m, "map", "occluders", list, [])))
        return Scenario(
            name=self.get(head, "scenario", "name", str),
            title=self.get(head, "scenario", "title", str),
            description=self.get(head, "scenario", "description", str, ""),
            path=self.path,
            seed=self.get(head, "scenario", "seed", int, 1),
            map=MapSpec(tuple(lanes), tuple(inters), tuple(signs), tuple(walks), occluders),
            ego=self.ego(self.get(doc, "", "ego", dict)),
            actors=tuple(self.actor(a, f"actors[{i}]") for i, a in enumerate(self.get(doc, "", "actors", list, []))),
            sensor=self.sensor(self.get(doc, "", "sensor", dict, {})),
            end=self.end(self.get(doc, "", "end", dict)),
            pass_criteria=self.pass_criteria(self.get(doc, "", "pass", dict, {})),
            ecu=self.ecu(self.get(doc, "", "ecu", dict, {})),
            vve=self.vve(self.get(doc, "", "vve", dict, {})),
            plant=self.plant(self.get(doc, "", "plant", dict, {})),
            catalogue=self.get(head, "scenario", "catalogue", bool, False),
        )

    def plant(self, t: dict) -> PlantSpec:
        self.check_keys(t, "plant", {"tyre_wheel_model"})
        model = self.get(t, "plant", "tyre_wheel_model", str, PlantSpec.tyre_wheel_model)
        if model not in TYRE_WHEEL_MODEL_NAMES:
            self.fail("plant.tyre_wheel_model", f"expected one of {', '.join(TYRE_WHEEL_MODEL_NAMES)}, got {model!r}")
        return PlantSpec(model)

    def vve(self, v: dict) -> VveSpec:
        self.check_keys(v, "vve", {"datum", "rotation_deg", "offset_m", "lever_arm_m", "min_quality",
                                   "fix_lost_timeout_s"})

        def numbers(key: str, n: int):
            if key not in v:
                return None
            vals = v[key]
            if not isinstance(vals, list) or len(vals) != n or not all(_finite_number(x) for x in vals):
                self.fail(f"vve.{key}", f"expected a list of {n} finite numbers, got {vals!r}")
            return tuple(float(x) for x in vals)
        datum = numbers("datum", 3)
        if datum is not None and not (-90.0 <= datum[0] <= 90.0 and -180.0 <= datum[1] <= 180.0):
            self.fail("vve.datum", f"latitude must be in [-90, 90] and longitude in [-180, 180], got {list(datum)}")
        rotation = self.get(v, "vve", "rotation_deg", float, None)
        offset = numbers("offset_m", 2)
        if (rotation is None) != (offset is None):
            self.fail("vve.rotation_deg" if rotation is None else "vve.offset_m",
                      "an explicit transform needs both rotation_deg and offset_m")
        quality = self.get(v, "vve", "min_quality", str, None)
        if quality is not None and quality not in ("rtk_fixed", "rtk_float", "dgps", "single"):
            self.fail("vve.min_quality", f"expected one of rtk_fixed, rtk_float, dgps, single, got {quality!r}")
        timeout = self.get(v, "vve", "fix_lost_timeout_s", float, None)
        if timeout is not None:
            self.positive(timeout, "vve.fix_lost_timeout_s")
        return VveSpec(datum, rotation, offset, numbers("lever_arm_m", 3), quality, timeout)

    def ego(self, e: dict) -> EgoSpec:
        self.check_keys(e, "ego", {"start", "start_speed_mps", "route", "speed_mps", "length_m", "width_m"})
        s = self.get(e, "ego", "start", dict)
        self.check_keys(s, "ego.start", {"x_m", "y_m", "yaw_rad"})
        speed = self.get(e, "ego", "speed_mps", float)
        if speed < 0:
            self.fail("ego.speed_mps", f"must be >= 0, got {speed}")
        return EgoSpec(
            start=Pose(self.get(s, "ego.start", "x_m", float), self.get(s, "ego.start", "y_m", float),
                       self.get(s, "ego.start", "yaw_rad", float)),
            start_speed_mps=self.get(e, "ego", "start_speed_mps", float, speed),
            route_m=self.polyline(e, "ego", "route"),
            speed_mps=speed,
            length_m=self.positive(self.get(e, "ego", "length_m", float, 4.8), "ego.length_m"),
            width_m=self.positive(self.get(e, "ego", "width_m", float, 1.9), "ego.width_m"),
        )

    def actor(self, a: Any, w: str) -> ActorSpec:
        self.table(a, w)
        self.check_keys(a, w, {"id", "kind", "path", "speed_mps", "start_speed_mps", "accel_mps2",
                               "length_m", "width_m", "height_m", "trigger", "conflict_radius_m"})
        kind = self.get(a, w, "kind", str)
        if kind not in ACTOR_KINDS:
            self.fail(f"{w}.kind", f"expected one of {ACTOR_KINDS}, got {kind!r}")
        t = self.get(a, w, "trigger", dict, {"kind": "time", "value": 0.0})
        tw = f"{w}.trigger"
        self.check_keys(t, tw, {"kind", "value", "point"})
        tkind = self.get(t, tw, "kind", str)
        if tkind not in TRIGGER_KINDS:
            self.fail(f"{tw}.kind", f"expected one of {TRIGGER_KINDS}, got {tkind!r}")
        point = None
        if "point" in t:
            point = self.point(t["point"], f"{tw}.point")
        default_len = {"pedestrian": 0.5, "bicyclist": 1.8, "vehicle": 4.5}[kind]
        default_wid = {"pedestrian": 0.5, "bicyclist": 0.6, "vehicle": 1.8}[kind]
        return ActorSpec(
            actor_id=self.get(a, w, "id", int),
            kind=kind,
            path_m=self.polyline(a, w, "path"),
            speed_mps=self.positive(self.get(a, w, "speed_mps", float), f"{w}.speed_mps"),
            length_m=self.positive(self.get(a, w, "length_m", float, default_len), f"{w}.length_m"),
            width_m=self.positive(self.get(a, w, "width_m", float, default_wid), f"{w}.width_m"),
            trigger=Trigger(tkind, self.get(t, tw, "value", float), point),
            start_speed_mps=self.get(a, w, "start_speed_mps", float, 0.0),
            accel_mps2=self.positive(self.get(a, w, "accel_mps2", float, 2.0), f"{w}.accel_mps2"),
            conflict_radius_m=self.positive(self.get(a, w, "conflict_radius_m", float, 2.5),
                                            f"{w}.conflict_radius_m"),
            height_m=self.positive(self.get(a, w, "height_m", float, DEFAULT_ACTOR_HEIGHT_M[kind]), f"{w}.height_m"),
        )

    def occluder(self, o: Any, w: str) -> OccluderSpec:
        self.table(o, w)
        self.check_keys(o, w, {"name", "box", "polygon", "height_m"})
        name = self.get(o, w, "name", str)
        height = self.positive(self.get(o, w, "height_m", float, DEFAULT_OCCLUDER_HEIGHT_M), f"{w}.height_m")
        if ("box" in o) == ("polygon" in o):
            self.fail(w, "give either box = { x_m, y_m, yaw_rad, length_m, width_m } or polygon = [[x_m, y_m], ...]")
        if "box" in o:
            b, bw = self.get(o, w, "box", dict), f"{w}.box"
            self.check_keys(b, bw, {"x_m", "y_m", "yaw_rad", "length_m", "width_m"})
            x, y = self.get(b, bw, "x_m", float), self.get(b, bw, "y_m", float)
            yaw = self.get(b, bw, "yaw_rad", float, 0.0)
            hl = 0.5 * self.positive(self.get(b, bw, "length_m", float), f"{bw}.length_m")
            hw = 0.5 * self.positive(self.get(b, bw, "width_m", float), f"{bw}.width_m")
            c, s_ = math.cos(yaw), math.sin(yaw)
            pts = tuple((x + c * dl - s_ * dw, y + s_ * dl + c * dw)
                        for dl, dw in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)))
            return OccluderSpec(name, pts, height)
        pts = self.polyline(o, w, "polygon")
        if len(pts) < 3:
            self.fail(f"{w}.polygon", f"expected at least 3 corners, got {len(pts)}")
        if pts[0] == pts[-1]:
            pts = pts[:-1]   # a closed ring written out: the same polygon
        area2 = sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(pts, pts[1:] + pts[:1]))
        if abs(area2) < 1e-9:
            self.fail(f"{w}.polygon", "has no area (its corners lie on one line)")
        return OccluderSpec(name, pts, height)

    def sensor(self, s: dict) -> SensorSpec:
        model = DETECTION_MODEL_FIELDS
        self.check_keys(s, "sensor", {"range_m", "fov_deg", "rate_hz", "mount_x_m", "occlusion",
                                      "min_visible_fraction", "kind", "lidar", *model})
        d = SensorSpec()
        kind = self.get(s, "sensor", "kind", str, d.kind)
        if kind not in SENSOR_KINDS:
            self.fail("sensor.kind", f"expected one of {', '.join(SENSOR_KINDS)}, got {kind!r}")
        spec = SensorSpec(
            kind=kind, lidar=self.lidar(self.get(s, "sensor", "lidar", dict, {})),
            range_m=self.positive(self.get(s, "sensor", "range_m", float, d.range_m), "sensor.range_m"),
            fov_deg=self.positive(self.get(s, "sensor", "fov_deg", float, d.fov_deg), "sensor.fov_deg"),
            rate_hz=self.positive(self.get(s, "sensor", "rate_hz", float, d.rate_hz), "sensor.rate_hz"),
            mount_x_m=self.get(s, "sensor", "mount_x_m", float, d.mount_x_m),
            occlusion=self.get(s, "sensor", "occlusion", bool, d.occlusion),
            min_visible_fraction=self.get(s, "sensor", "min_visible_fraction", float, d.min_visible_fraction),
            **{k: self.get(s, "sensor", k, float, getattr(d, k)) for k in model})
        for k in model:
            if getattr(spec, k) < 0.0:
                self.fail(f"sensor.{k}", f"must be >= 0, got {getattr(spec, k)}")
        for k in ("detection_probability", "misclassification_probability"):
            if getattr(spec, k) > 1.0:
                self.fail(f"sensor.{k}", f"is a probability, must be in [0, 1], got {getattr(spec, k)}")
        if spec.latency_s + spec.latency_jitter_s > 10.0:
            self.fail("sensor.latency_s", f"latency plus jitter must be <= 10 s, got "
                                          f"{spec.latency_s + spec.latency_jitter_s}")
        if not 0.0 < spec.min_visible_fraction <= 1.0:
            self.fail("sensor.min_visible_fraction", f"must be in (0, 1], got {spec.min_visible_fraction}")
        if spec.fov_deg > 360:
            self.fail("sensor.fov_deg", f"must be <= 360, got {spec.fov_deg}")
        ratio = 100.0 / spec.rate_hz  # inf for a rate below 5.6e-307 (found by fuzzing/fuzz_decoders.py scenario)
        if not math.isfinite(ratio) or abs(ratio - round(ratio)) > 1e-9:
            self.fail("sensor.rate_hz", f"must divide the 100 Hz world rate (100, 50, 25, 20, 10, ...), got {spec.rate_hz}")
        return spec

    def lidar(self, t: dict) -> LidarSpec:
        names = {f.name: f for f in fields(LidarSpec)}
        self.check_keys(t, "sensor.lidar", set(names))
        values = {k: self.get(t, "sensor.lidar", k, int if k in ("channels", "record_every_scans") else float)
                  for k in t}
        try:
            return LidarSpec(**values)
        except ValueError as exc:
            key = next((k for k in names if str(exc).startswith(k)), "")
            self.fail(f"sensor.lidar.{key}" if key else "sensor.lidar", str(exc))

    def end(self, e: dict) -> EndSpec:
        self.check_keys(e, "end", {"duration_s", "ego_route_progress_m", "stop_on_collision",
                                   "diverged_lateral_error_m"})
        prog = self.get(e, "end", "ego_route_progress_m", float, None)
        return EndSpec(self.positive(self.get(e, "end", "duration_s", float), "end.duration_s"),
                       None if prog is None else self.positive(prog, "end.ego_route_progress_m"),
                       self.get(e, "end", "stop_on_collision", bool, True),
                       self.positive(self.get(e, "end", "diverged_lateral_error_m", float, 10.0),
                                     "end.diverged_lateral_error_m"))

    def pass_criteria(self, p: dict) -> PassCriteria:
        self.check_keys(p, "pass", {"min_distance_m", "ego_must_finish", "max_lateral_error_m", "yield_at_crosswalks"})
        lat = self.get(p, "pass", "max_lateral_error_m", float, None)
        return PassCriteria(self.get(p, "pass", "min_distance_m", float, 2.0),
                            self.get(p, "pass", "ego_must_finish", bool, True),
                            None if lat is None else self.positive(lat, "pass.max_lateral_error_m"),
                            self.get(p, "pass", "yield_at_crosswalks", bool, False))

    def ecu(self, e: dict) -> EcuSpec:
        self.check_keys(e, "ecu", {"decision", "lateral", "longitudinal", "safety", "params", "prediction",
                                   "prediction_horizon_s"})
        d = EcuSpec()
        params = self.get(e, "ecu", "params", dict, {})
        for slot, table in params.items():
            if slot not in ("decision", "lateral", "longitudinal", "safety"):
                self.fail(f"ecu.params.{slot}", "expected one of decision, lateral, longitudinal, safety")
            if not isinstance(table, dict):
                self.fail(f"ecu.params.{slot}", "expected a table of parameters")
        prediction = self.get(e, "ecu", "prediction", str, d.prediction)
        if prediction not in PREDICTION_MODELS:
            self.fail("ecu.prediction", f"expected one of {', '.join(PREDICTION_MODELS)}, got {prediction!r}")
        horizon = self.positive(self.get(e, "ecu", "prediction_horizon_s", float, d.prediction_horizon_s),
                                "ecu.prediction_horizon_s")
        if horizon > 10.0:
            self.fail("ecu.prediction_horizon_s", f"must be <= 10 s, got {horizon}")
        return EcuSpec(self.get(e, "ecu", "decision", str, d.decision),
                       self.get(e, "ecu", "lateral", str, d.lateral),
                       self.get(e, "ecu", "longitudinal", str, d.longitudinal),
                       self.get(e, "ecu", "safety", str, d.safety), params, prediction, horizon)

    # --- the supervisor's resolved form ---------------------------------------------------------
    def from_resolved(self, d: dict) -> Scenario:
        tup = lambda pts: tuple(tuple(float(v) for v in p) for p in pts)
        m = d["map"]
        return Scenario(
            name=d["name"], title=d["title"], description=d["description"], path=d["path"], seed=d["seed"],
            map=MapSpec(tuple(Lane(l["lane_id"], tup(l["centerline_m"]), l["width_m"]) for l in m["lanes"]),
                        tuple(Intersection(tuple(i["center_m"]), tuple(i["size_m"])) for i in m["intersections"]),
                        tuple(StopSign(tuple(s["position_m"]), s["facing_yaw_rad"], s["lane_id"]) for s in m["stop_signs"]),
                        tuple(Crosswalk(tuple(c["start_m"]), tuple(c["end_m"]), c["width_m"])
                              for c in m.get("crosswalks", [])),
                        tuple(OccluderSpec(o["name"], tup(o["polygon_m"]), o.get("height_m", DEFAULT_OCCLUDER_HEIGHT_M))
                              for o in m.get("occluders", []))),
            ego=EgoSpec(Pose(**d["ego"]["start"]), d["ego"]["start_speed_mps"], tup(d["ego"]["route_m"]),
                        d["ego"]["speed_mps"], d["ego"]["length_m"], d["ego"]["width_m"]),
            actors=tuple(ActorSpec(a["actor_id"], a["kind"], tup(a["path_m"]), a["speed_mps"], a["length_m"],
                                   a["width_m"], Trigger(a["trigger"]["kind"], a["trigger"]["value"],
                                                         None if a["trigger"]["point_m"] is None else tuple(a["trigger"]["point_m"])),
                                   a["start_speed_mps"], a["accel_mps2"], a["conflict_radius_m"],
                                   None if a.get("path_times_s") is None else tuple(a["path_times_s"]),
                                   a.get("height_m", DEFAULT_ACTOR_HEIGHT_M.get(a["kind"], 1.75)))
                         for a in d["actors"]),
            sensor=SensorSpec(**{**d["sensor"], "lidar": LidarSpec(**d["sensor"].get("lidar", {}))}), end=EndSpec(**d["end"]),
            pass_criteria=PassCriteria(**d["pass_criteria"]), ecu=EcuSpec(**d["ecu"]),
            vve=VveSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.get("vve", {}).items()}),
            plant=PlantSpec(**d.get("plant", {})),
            catalogue=d.get("catalogue", False))


def scenario_path(name_or_path: str) -> Path:
    """A scenario by name (``fars145`` -> scenarios/fars145.toml) or by file path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    candidate = SCENARIO_DIR / f"{name_or_path}.toml"
    if not candidate.exists():
        known = ", ".join(sorted(q.stem for q in SCENARIO_DIR.glob("*.toml")))
        raise ScenarioError(str(candidate), "scenario", f"no scenario named {name_or_path!r}; known: {known}")
    return candidate


def load_scenario(name_or_path: str) -> Scenario:
    path = scenario_path(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(str(path), "file", f"cannot be read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:  # TOML is UTF-8; found by fuzzing/fuzz_decoders.py scenario
        raise ScenarioError(str(path), "file", f"is not UTF-8 text (TOML must be): {exc}") from exc
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(path), "file", f"is not valid TOML: {exc}") from exc
    except RecursionError:  # tomllib recurses per nesting level; found by fuzzing/fuzz_decoders.py scenario
        raise ScenarioError(str(path), "file", "is not usable TOML: arrays or tables nested too deeply") from None
    return _Loader(str(path)).load(doc)


def list_scenarios() -> list[Scenario]:
    return [load_scenario(str(p)) for p in sorted(SCENARIO_DIR.glob("*.toml"))]


def route_polyline(s: Scenario) -> np.ndarray:
    return np.asarray(s.ego.route_m, dtype=float)
