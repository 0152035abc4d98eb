"""Foxglove's own schemas beside the rig's: the scene, the frames and the GNSS fixes of a run.

The recorder builds these from the records it receives (nothing in the world or the ECU changes):

| topic | schema | when | what |
|---|---|---|---|
| ``/foxglove/map`` | ``foxglove.SceneUpdate`` | once, t = 0 | lanes, intersections, crosswalks, stop signs, the ego's route, each VRU's conflict zone (``config.json``'s scenario), and the ego's body (frame ``ego``, frame-locked) |
| ``/foxglove/scene`` | ``foxglove.SceneUpdate`` | every world tick | every actor's footprint (a box of its length and width, ``actor/<id>``, its kind in the metadata), the line to the nearest VRU now, and the minimum-distance line so far (``/world/actors``, ``/telemetry/world``, the ego pose) |
| ``/foxglove/tf`` | ``foxglove.FrameTransform`` | every ego pose | ``map`` -> ``ego`` from ``/udp/EgoState`` (the pose the world receives) |
| ``/foxglove/tf_static`` | ``foxglove.FrameTransform`` | once, t = 0, VVE | ``map`` -> ``enu``: the run's frame transformation (ENU about the datum into the map) |
| ``/foxglove/gnss_fix`` | ``foxglove.LocationFix`` | every placed fix, VVE | ``/world/gnss_fix``: latitude, longitude, height, heading and ENU velocity, coloured by fix quality |
| ``/foxglove/lidar`` | ``foxglove.PointCloud`` | every recorded scan, sensor kind lidar | ``/world/lidar``: the scan's returns (float32 x, y, z in the sensor frame and the u8 channel ``ring``), the cloud's pose the sensor's in ``map`` |
| ``/foxglove/perception`` | ``foxglove.SceneUpdate`` | every scan the ECU processed, sensor kind lidar | ``/ecu/perception``: the ECU's tracked objects as boxes (``track/<id>``, kind in the metadata), replacing the last |

Every ``/foxglove/scene`` message holds the whole dynamic scene (after a seek Foxglove shows the
last message of each topic, so nothing may depend on earlier messages); the map is one message.
The schemas are those of the ``foxglove-schemas-protobuf`` package (Foxglove's published .proto
files, compiled): each is registered as its ``FileDescriptorSet``, the messages are protobuf.

Timestamps inside the messages are the record's ``log_time`` (the run's wall-clock start plus the
simulated time). A record that cannot be converted raises; the recorder counts it and goes on.
"""
from __future__ import annotations

import base64
import json
import math
import re
from collections import deque

import numpy as np

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.descriptor_pb2 import FileDescriptorSet

MAP = "/foxglove/map"
SCENE = "/foxglove/scene"
TF = "/foxglove/tf"
TF_STATIC = "/foxglove/tf_static"
GNSS_FIX = "/foxglove/gnss_fix"
LIDAR = "/foxglove/lidar"
PERCEPTION = "/foxglove/perception"
TOPICS = (MAP, SCENE, TF, TF_STATIC, GNSS_FIX, LIDAR, PERCEPTION)
SCHEMA_OF_TOPIC = {MAP: SceneUpdate, SCENE: SceneUpdate, TF: FrameTransform, TF_STATIC: FrameTransform,
                   GNSS_FIX: LocationFix, LIDAR: PointCloud, PERCEPTION: SceneUpdate}
# /world/lidar's points as the wire carries them (i16 cm, u8 ring) and as Foxglove draws them
WIRE_POINT = np.dtype([("x", "<i2"), ("y", "<i2"), ("z", "<i2"), ("ring", "u1")])
CLOUD_POINT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "u1")])

MAP_FRAME, EGO_FRAME, ENU_FRAME = "map", "ego", "enu"
VRU_KINDS = ("pedestrian", "bicyclist")
HEIGHT_M = {"pedestrian": 1.8, "bicyclist": 1.7, "vehicle": 1.5}
EGO_HEIGHT_M = 1.5
COLOUR = {"ego": (0.15, 0.45, 0.95, 0.85), "pedestrian": (0.95, 0.2, 0.75, 0.9),
          "bicyclist": (1.0, 0.55, 0.0, 0.9), "vehicle": (0.6, 0.6, 0.65, 0.9), "other": (0.8, 0.8, 0.8, 0.9),
          "asphalt": (0.22, 0.22, 0.25, 1.0), "junction": (0.3, 0.3, 0.33, 1.0), "marking": (0.95, 0.95, 0.95, 1.0),
          "route": (0.2, 0.85, 0.3, 0.9), "zone": (1.0, 0.85, 0.1, 0.25), "stop": (0.85, 0.05, 0.05, 1.0),
          "pole": (0.5, 0.5, 0.5, 1.0), "closest": (0.9, 0.9, 0.9, 0.9), "min": (1.0, 0.1, 0.1, 1.0)}
QUALITY_COLOUR = {"RTK_FIXED": (0.1, 0.8, 0.2, 1.0), "RTK_FLOAT": (1.0, 0.8, 0.0, 1.0),
                  "DGPS": (1.0, 0.5, 0.0, 1.0), "SINGLE": (0.9, 0.2, 0.1, 1.0)}
INACTIVE_ALPHA = 0.3      # an actor that has not started (or has finished) its path
LINE_LIST, LINE_STRIP = LinePrimitive.Type.LINE_LIST, LinePrimitive.Type.LINE_STRIP
_VRU_DISTANCE_JSON = re.compile(rb'"vru(\d+)_distance_m":\s*([^,}\s]+)')


def file_descriptor_set(message_class) -> bytes:
    """The serialized ``FileDescriptorSet`` of a protobuf message class: its file and every file it
    imports, dependencies first (what MCAP's ``protobuf`` schema encoding and Foxglove expect)."""
    fds, seen = FileDescriptorSet(), set()

    def add(fd) -> None:
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()


def schema_of(topic: str) -> tuple[str, bytes]:
    """(schema name, FileDescriptorSet) of a Foxglove topic."""
    cls = SCHEMA_OF_TOPIC[topic]
    return cls.DESCRIPTOR.full_name, file_descriptor_set(cls)


# --- small geometry helpers -------------------------------------------------------------------------

def _finite(*values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"not a finite number: {v!r}")


def _set_stamp(msg, log_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(log_ns, 1_000_000_000)


def _set_yaw(q, yaw: float) -> None:
    q.x, q.y, q.z, q.w = 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


def _set_colour(c, rgba) -> None:
    c.r, c.g, c.b, c.a = rgba


def _box_frame(box) -> tuple[float, float, float, float, float, float]:
    """(x, y, cos yaw, sin yaw, half length, half width) of a box ``(x, y, yaw, length, width)``."""
    x, y, yaw, length, width = box
    return x, y, math.cos(yaw), math.sin(yaw), 0.5 * length, 0.5 * width


def closest_points(a, b):
    """((xa, ya), (xb, yb), distance) of the closest pair of points of two disjoint boxes
    ``(x, y, yaw, length, width)``: the pair of two disjoint convex polygons has a vertex of one of
    them, so every corner of each is clamped to the other: the corner taken into the other box's
    own frame, clamped to its half sizes, and back. (Each box's cos and sin are taken once, and the
    clamp is written out in the loop: this runs every world tick.)"""
    fa, fb = _box_frame(a), _box_frame(b)
    best_d2, best = math.inf, None
    for (x, y, c, s, hl, hw), (ox, oy, oc, os_, ohl, ohw), swap in ((fa, fb, False), (fb, fa, True)):
        for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)):
            px, py = x + c * dx - s * dy, y + s * dx + c * dy
            ex, ey = px - ox, py - oy
            lx, ly = oc * ex + os_ * ey, oc * ey - os_ * ex
            lx = -ohl if lx < -ohl else (ohl if lx > ohl else lx)
            ly = -ohw if ly < -ohw else (ohw if ly > ohw else ly)
            qx, qy = ox + oc * lx - os_ * ly, oy + os_ * lx + oc * ly
            d2 = (px - qx) ** 2 + (py - qy) ** 2
            if d2 < best_d2:
                best_d2, best = d2, (((qx, qy), (px, py)) if swap else ((px, py), (qx, qy)))
    return best[0], best[1], math.sqrt(best_d2)


def _cube(entity: SceneEntity, x: float, y: float, z: float, yaw: float, size, rgba) -> None:
    c = entity.cubes.add()
    c.pose.position.x, c.pose.position.y, c.pose.position.z = x, y, z
    _set_yaw(c.pose.orientation, yaw)
    c.size.x, c.size.y, c.size.z = size
    _set_colour(c.color, rgba)


def _text(entity: SceneEntity, x: float, y: float, z: float, text: str, rgba=(1.0, 1.0, 1.0, 1.0),
          font_px: float = 14.0):
    t = entity.texts.add()
    t.pose.position.x, t.pose.position.y, t.pose.position.z = x, y, z
    t.pose.orientation.w = 1.0
    t.billboard, t.scale_invariant, t.font_size, t.text = True, True, font_px, text
    _set_colour(t.color, rgba)
    return t


def _line(entity: SceneEntity, kind, points, rgba, thickness_m: float, z: float = 0.0):
    ln = entity.lines.add()
    ln.type = kind
    ln.pose.orientation.w = 1.0
    ln.thickness, ln.scale_invariant = thickness_m, False
    for x, y in points:
        p = ln.points.add()
        p.x, p.y, p.z = x, y, z
    _set_colour(ln.color, rgba)
    return ln


def _offset(p0, p1, d: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """The segment p0-p1 moved sideways by ``d`` (to its left)."""
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    n = math.hypot(dx, dy)
    if n == 0.0:
        return p0, p1
    nx, ny = -dy / n * d, dx / n * d
    return (p0[0] + nx, p0[1] + ny), (p1[0] + nx, p1[1] + ny)


# --- the converter ------------------------------------------------------------------------------------

class FoxgloveScene:
    """Turns the rig's records into Foxglove messages: ``start()`` for the static ones at t = 0,
    ``convert(topic, t_ns, data)`` for each record, ``flush()`` after each batch. Each returns
    ``[(topic, t_ns, protobuf bytes)]`` with ``t_ns`` the simulated time of the source record.

    ``CARRIED_IN_FULL``: records whose Foxglove message holds all they say (a LiDAR scan: its
    points, pose and time), which the recorder writes only as that message (a scan is some 60 KB
    of JSON; twice per scan would double the recording)."""

    CARRIED_IN_FULL = frozenset({"/world/lidar"})
    # the topics ``convert`` reads; for any other it returns [] (the recorder does not call it)
    CONVERTED = frozenset({"/udp/EgoState", "/world/actors", "/telemetry/world", "/world/gnss_fix",
                           "/world/lidar", "/ecu/perception"})

    def __init__(self, scenario: dict | None, vve: dict | None = None, wall_t0_ns: int = 0) -> None:
        self.scenario = scenario or {}
        self.vve = vve or {}
        self.wall_t0_ns = int(wall_t0_ns)
        ego = self.scenario.get("ego") or {}
        self.ego_size = (float(ego.get("length_m") or 4.8), float(ego.get("width_m") or 1.9))
        self._handlers = {"/udp/EgoState": self._ego_state, "/world/actors": self._actors,
                          "/telemetry/world": self._world, "/world/gnss_fix": self._gnss_fix,
                          "/world/lidar": self._lidar, "/ecu/perception": self._perception}
        assert self._handlers.keys() == self.CONVERTED
        self._ego = deque(maxlen=64)        # (t_ns, x, y, yaw) of the latest ego poses
        self._ego_in_order = True           # every pose so far came at or after the one before
        self._tf = FrameTransform(parent_frame_id=MAP_FRAME, child_frame_id=EGO_FRAME)
        self._tf.rotation.w = 1.0
        self._tf_parts = (self._tf.timestamp, self._tf.translation, self._tf.rotation)   # set every ego pose
        self._actor_ids: tuple[int, ...] = ()
        self._actor_parts: list[list] = []
        self._actor_index: dict[int, int] = {}
        self._actor_scene = SceneUpdate()
        self._pending: tuple[int, list[dict]] | None = None   # (t_ns, actors) waiting for /telemetry/world
        self._min: tuple[float, int, float, tuple, tuple] | None = None  # (d, vru, t_s, p_ego, p_vru)
        self._min_bytes: bytes | None = None
        self._near_line: tuple | None = None   # _line_entity's (SceneUpdate, parts)
        self._fix = LocationFix(frame_id=EGO_FRAME)
        self._fix.position_covariance.extend([0.0] * 9)
        self._fix.position_covariance_type = LocationFix.PositionCovarianceType.UNKNOWN
        tf = self.vve.get("transform") or {}
        self._rotation_rad = float(tf["rotation_rad"]) if "rotation_rad" in tf else None

    def convert(self, topic: str, t_ns: int, data: bytes) -> list[tuple[str, int, bytes]]:
        handler = self._handlers.get(topic)
        return [] if handler is None else handler(t_ns, data)

    # --- static: the map, the ego's body, the VVE frame ---------------------------------------------
    def start(self) -> list[tuple[str, int, bytes]]:
        out = [(MAP, 0, self._map().SerializeToString())]
        tf = self.vve.get("transform")
        if tf:
            m = FrameTransform(parent_frame_id=MAP_FRAME, child_frame_id=ENU_FRAME)
            _set_stamp(m, self.wall_t0_ns)
            m.translation.x, m.translation.y = float(tf["offset_x_m"]), float(tf["offset_y_m"])
            _set_yaw(m.rotation, float(tf["rotation_rad"]))
            out.append((TF_STATIC, 0, m.SerializeToString()))
        return out

    def _map_entity(self, u: SceneUpdate, eid: str, frame: str = MAP_FRAME, locked: bool = True) -> SceneEntity:
        e = u.entities.add()
        _set_stamp(e, self.wall_t0_ns)
        e.frame_id, e.id, e.frame_locked = frame, eid, locked
        return e

    def _map(self) -> SceneUpdate:
        u = SceneUpdate()
        m = self.scenario.get("map") or {}
        for lane in m.get("lanes") or ():
            pts = [(float(x), float(y)) for x, y in lane["centerline_m"]]
            hw = 0.5 * float(lane["width_m"])
            e = self._map_entity(u, f"lane/{lane['lane_id']}")
            tri = e.triangles.add()
            tri.pose.orientation.w = 1.0
            _set_colour(tri.color, COLOUR["asphalt"])
            edges = []
            for p0, p1 in zip(pts, pts[1:]):
                (l0, l1), (r0, r1) = _offset(p0, p1, hw), _offset(p0, p1, -hw)
                for x, y in (l0, r0, r1, l0, r1, l1):
                    q = tri.points.add()
                    q.x, q.y, q.z = x, y, 0.0
                edges += [l0, l1, r0, r1]
            _line(e, LINE_LIST, edges, COLOUR["marking"], 0.12, z=0.01)
        for i, it in enumerate(m.get("intersections") or ()):
            e = self._map_entity(u, f"intersection/{i}")
            (cx, cy), (sx, sy) = it["center_m"], it["size_m"]
            _cube(e, float(cx), float(cy), 0.005, 0.0, (float(sx), float(sy), 0.01), COLOUR["junction"])
        for i, cw in enumerate(m.get("crosswalks") or ()):
            e = self._map_entity(u, f"crosswalk/{i}")
            (x0, y0), (x1, y1) = cw["start_m"], cw["end_m"]
            length, width = math.hypot(x1 - x0, y1 - y0), float(cw.get("width_m", 3.0))
            yaw = math.atan2(y1 - y0, x1 - x0)
            bars = max(int(length // 1.0), 1)
            for k in range(bars):   # zebra bars 0.5 m wide every metre, across the walking direction
                s = (k + 0.5) * length / bars
                _cube(e, x0 + s * math.cos(yaw), y0 + s * math.sin(yaw), 0.02, yaw, (0.5, width, 0.01),
                      COLOUR["marking"])
            _text(e, 0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.3, f"crosswalk {i}", font_px=12.0)
        for i, sign in enumerate(m.get("stop_signs") or ()):
            e = self._map_entity(u, f"stop_sign/{i}")
            x, y = (float(v) for v in sign["position_m"])
            _cube(e, x, y, 1.0, 0.0, (0.08, 0.08, 2.0), COLOUR["pole"])
            _cube(e, x, y, 2.2, float(sign.get("facing_yaw_rad", 0.0)), (0.05, 0.75, 0.75), COLOUR["stop"])
            _text(e, x, y, 2.9, "STOP", COLOUR["stop"], font_px=12.0)
        route = (self.scenario.get("ego") or {}).get("route_m")
        if route:
            e = self._map_entity(u, "ego/route")
            _line(e, LINE_STRIP, [(float(x), float(y)) for x, y in route], COLOUR["route"], 0.15, z=0.03)
        for aid, (x, y, r) in self._conflict_zones().items():
            e = self._map_entity(u, f"conflict_zone/{aid}")
            c = e.cylinders.add()
            c.pose.position.x, c.pose.position.y, c.pose.position.z = x, y, 0.02
            c.pose.orientation.w = 1.0
            c.size.x = c.size.y = 2.0 * r
            c.size.z, c.bottom_scale, c.top_scale = 0.02, 1.0, 1.0
            _set_colour(c.color, COLOUR["zone"])
            _text(e, x, y, 0.3, f"conflict zone, VRU {aid}", COLOUR["zone"][:3] + (1.0,), font_px=11.0)
        # the ego's body: a box in the ego frame, so it follows /foxglove/tf at the TF's own rate
        e = self._map_entity(u, "ego", frame=EGO_FRAME)
        length, width = self.ego_size
        _cube(e, 0.0, 0.0, 0.5 * EGO_HEIGHT_M, 0.0, (length, width, EGO_HEIGHT_M), COLOUR["ego"])
        _cube(e, 0.5 * length - 0.15, 0.0, EGO_HEIGHT_M + 0.01, 0.0, (0.3, width, 0.02), COLOUR["marking"])  # its front
        _text(e, 0.0, 0.0, EGO_HEIGHT_M + 0.8, "ego")
        return u

    def _conflict_zones(self) -> dict[int, tuple[float, float, float]]:
        from virtual_env.actors import Polyline, crossing_point
        route = (self.scenario.get("ego") or {}).get("route_m")
        out = {}
        if not route:
            return out
        for a in self.scenario.get("actors") or ():
            if a.get("kind") in VRU_KINDS and a.get("path_m"):
                x, y = crossing_point(Polyline(a["path_m"]), Polyline(route))
                out[int(a["actor_id"])] = (float(x), float(y), float(a.get("conflict_radius_m", 2.5)))
        return out

    # --- the ego frame --------------------------------------------------------------------------------
    def _ego_pose(self, t_ns: int, x: float, y: float, yaw: float) -> list[tuple[str, int, bytes]]:
        _finite(x, y, yaw)
        if self._ego and t_ns < self._ego[-1][0]:
            self._ego_in_order = False   # for good: _ego_before then scans every pose
        self._ego.append((t_ns, x, y, yaw))
        stamp, translation, rotation = self._tf_parts
        stamp.seconds, stamp.nanos = divmod(self.wall_t0_ns + t_ns, 1_000_000_000)
        translation.x, translation.y = x, y
        rotation.z, rotation.w = math.sin(0.5 * yaw), math.cos(0.5 * yaw)   # x and y stay 0 (_set_yaw)
        return [(TF, t_ns, self._tf.SerializeToString())]

    def _ego_state(self, t_ns: int, data: bytes) -> list[tuple[str, int, bytes]]:
        """The ego pose the world receives (the ECU's EgoState; every mode has one, also VVE): one
        source, so two lockstep runs give the same frames whatever order the batches come in."""
        if self._ego and self._ego[-1][0] == t_ns:
            return []   # one pose per tick (--rate-scale sends the same state N times a tick)
        d = json.loads(data)
        return self._ego_pose(t_ns, float(d["x_m"]), float(d["y_m"]), float(d["yaw_rad"]))

    def _ego_before(self, t_ns: int):
        """The ego pose the world used at tick ``t_ns``: the latest one sent before it (else the first)."""
        ego = self._ego
        if self._ego_in_order:
            # poses in time order (the ECU sends them so): the last one before t_ns, from the end
            for pose in reversed(ego):
                if pose[0] < t_ns:
                    return pose
            return ego[0] if ego else None
        best = None
        for pose in ego:
            if pose[0] < t_ns:
                best = pose
        return best if best is not None else (ego[0] if ego else None)

    # --- the dynamic scene ------------------------------------------------------------------------------
    def _actors(self, t_ns: int, data: bytes) -> list[tuple[str, int, bytes]]:
        actors = json.loads(data)["actors"]
        out = self.flush()   # a tick whose /telemetry/world never came
        self._pending = (t_ns, actors)
        return out

    def _world(self, t_ns: int, data: bytes) -> list[tuple[str, int, bytes]]:
        if self._pending is None or self._pending[0] != t_ns:
            return self.flush()
        # only the world's distance to each VRU is needed: read those keys, not the whole record
        # (400 keys with 100 VRUs); "null", "NaN" and the like are skipped
        dist = {}
        for vid, value in _VRU_DISTANCE_JSON.findall(data):
            try:
                d = float(value)
            except ValueError:
                continue
            if math.isfinite(d):
                dist[int(vid)] = d
        return self._emit_scene(dist)

    def flush(self) -> list[tuple[str, int, bytes]]:
        """The pending tick's scene, without new distance figures (called after every batch)."""
        return [] if self._pending is None else self._emit_scene(None)

    def _rebuild(self, actors: list[dict]) -> None:
        u = SceneUpdate()
        parts = []
        for a in actors:
            kind = str(a.get("kind", "other"))
            e = u.entities.add()
            e.frame_id, e.id = MAP_FRAME, f"actor/{int(a['actor_id'])}"
            kv = e.metadata.add()   # shown when the box is picked; no text label: 100 of them clutter
            kv.key, kv.value = "kind", kind
            _cube(e, 0.0, 0.0, 0.0, 0.0, (1.0, 1.0, 1.0), COLOUR.get(kind, COLOUR["other"]))
            c = e.cubes[0]
            # the parts written every tick, held once (upb sub-message views stay valid in their parent)
            parts.append([e.timestamp, c.pose.position, c.pose.orientation, c.size, c.color, None])
        self._actor_scene = u
        self._actor_parts = parts
        self._actor_ids = tuple(int(a["actor_id"]) for a in actors)
        self._actor_index = {aid: i for i, aid in enumerate(self._actor_ids)}

    def _emit_scene(self, dist: dict[int, float] | None) -> list[tuple[str, int, bytes]]:
        t_ns, actors = self._pending
        self._pending = None
        ids = tuple(a["actor_id"] for a in actors)
        if ids != self._actor_ids:
            self._rebuild(actors)
        log_ns = self.wall_t0_ns + t_ns
        sec, nsec = divmod(log_ns, 1_000_000_000)
        isfinite, sin, cos = math.isfinite, math.sin, math.cos
        for a, part in zip(actors, self._actor_parts):
            stamp, pos, rot, size, colour, shape = part
            x, y, yaw = float(a["x_m"]), float(a["y_m"]), float(a["yaw_rad"])
            if not (isfinite(x) and isfinite(y) and isfinite(yaw)):
                raise ValueError(f"actor {a['actor_id']}: pose ({x}, {y}, {yaw}) is not finite")
            stamp.seconds, stamp.nanos = sec, nsec
            pos.x, pos.y = x, y
            rot.z, rot.w = sin(0.5 * yaw), cos(0.5 * yaw)
            now = (a.get("length_m"), a.get("width_m"), a.get("kind", "other"), a.get("active", True))
            if now != shape:   # size, height and faintness only when they change
                length, width = float(now[0] or 0.5), float(now[1] or 0.5)
                if not (isfinite(length) and isfinite(width)):
                    raise ValueError(f"actor {a['actor_id']}: size {length} x {width} is not finite")
                h = HEIGHT_M.get(str(now[2]), 1.5)
                pos.z = 0.5 * h
                size.x, size.y, size.z = length, width, h
                colour.a = COLOUR.get(str(now[2]), COLOUR["other"])[3] if now[3] else INACTIVE_ALPHA
                part[5] = now
        # serialized SceneUpdates concatenated are one whose entities are all their lists (protobuf
        # merges repeated fields): the actors' message and the lines' are each reused tick after tick
        data = self._actor_scene.SerializeToString() + self._distance_lines(t_ns, log_ns, actors, dist)
        return [(SCENE, t_ns, data)]

    def _line_entity(self, eid: str, rgba, thickness_m: float, z: float, font_px: float) -> tuple:
        """A SceneUpdate of one line and its label, with the parts ``_place_line`` sets each time
        (held once, as the actors' are: upb sub-message views stay valid in their parent)."""
        u = SceneUpdate()
        e = u.entities.add()
        e.frame_id, e.id = MAP_FRAME, eid
        ln = _line(e, LINE_STRIP, ((0.0, 0.0), (0.0, 0.0)), rgba, thickness_m, z=z)
        t = _text(e, 0.0, 0.0, z + 0.4, "", rgba, font_px)
        a, b = ln.points
        return u, e.timestamp, a, b, t.pose.position, t

    @staticmethod
    def _place_line(line: tuple, log_ns: int, p, q, text: str) -> bytes:
        u, stamp, a, b, text_pos, t = line
        stamp.seconds, stamp.nanos = divmod(log_ns, 1_000_000_000)
        a.x, a.y, b.x, b.y = p[0], p[1], q[0], q[1]
        text_pos.x, text_pos.y = 0.5 * (p[0] + q[0]), 0.5 * (p[1] + q[1])
        t.text = text
        return u.SerializeToString()

    def _distance_lines(self, t_ns: int, log_ns: int, actors: list[dict], dist: dict[int, float] | None) -> bytes:
        """The line to the nearest VRU at this tick and the minimum-distance line so far, from the
        world's own distances (``/telemetry/world``) between the footprints it used."""
        ego = self._ego_before(t_ns)
        if ego is None:
            return b""
        out = b""
        near = None
        index = self._actor_index
        if dist:   # the first VRU at the least distance, as min() would give it
            for v, d in dist.items():
                if v in index and (near is None or d < near[1]):
                    near = (v, d)
        if near is not None:
            vid, d = near
            _t, ex, ey, eyaw = ego
            a = actors[index[vid]]
            pose = (float(a["x_m"]), float(a["y_m"]), float(a["yaw_rad"]), float(a.get("length_m") or 0.5),
                    float(a.get("width_m") or 0.5))
            p, q = self._segment((ex, ey, eyaw, *self.ego_size), pose, d)
            if self._near_line is None:
                self._near_line = self._line_entity("distance/nearest_vru", COLOUR["closest"], 0.05, 0.6, 12.0)
            out += self._place_line(self._near_line, log_ns, p, q, f"VRU {vid}: {d:.2f} m")
            if self._min is None or d < self._min[0]:
                self._min = (d, vid, t_ns / 1e9, p, q)
                self._min_bytes = None
        if self._min is not None:
            if self._min_bytes is None:   # the minimum so far: rebuilt when it changes, else the same bytes
                d, vid, t_s, p, q = self._min
                u = self._line_entity("distance/minimum", COLOUR["min"], 0.08, 0.62, 13.0)
                self._min_bytes = self._place_line(u, log_ns, p, q,
                                                   f"minimum distance {d:.2f} m (VRU {vid}), t = {t_s:.2f} s")
            out += self._min_bytes
        return out

    @staticmethod
    def _segment(ego_box, box, d: float):
        """The segment that shows distance ``d`` between the ego's box and an actor's."""
        if d <= 0.0:   # touching: centre to centre
            return (ego_box[0], ego_box[1]), (box[0], box[1])
        p, q, _ = closest_points(ego_box, box)
        return p, q

    # --- VVE: the car's fixes on the map ---------------------------------------------------------------
    # --- the LiDAR: its scans and what the ECU's perception made of them ----------------------------
    def _lidar(self, t_ns: int, data: bytes) -> list[tuple[str, int, bytes]]:
        d = json.loads(data)
        raw = np.frombuffer(base64.b64decode(d["points_b64"], validate=True), dtype=WIRE_POINT)
        if len(raw) != int(d["count"]):
            raise ValueError(f"/world/lidar scan {d.get('scan_id')}: {len(raw)} points, the record says {d['count']}")
        x, y, z, yaw = (float(v) for v in d["sensor_pose"])
        _finite(x, y, z, yaw)
        pts = np.empty(len(raw), dtype=CLOUD_POINT)
        for k in ("x", "y", "z"):
            pts[k] = raw[k].astype(np.float32) * np.float32(0.01)
        pts["ring"] = raw["ring"]
        m = PointCloud(frame_id=MAP_FRAME, point_stride=CLOUD_POINT.itemsize, data=pts.tobytes())
        _set_stamp(m, self.wall_t0_ns + t_ns)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = x, y, z
        _set_yaw(m.pose.orientation, yaw)
        for name in ("x", "y", "z", "ring"):
            m.fields.add(name=name, offset=CLOUD_POINT.fields[name][1],
                         type=PackedElementField.NumericType.FLOAT32 if name != "ring"
                         else PackedElementField.NumericType.UINT8)
        return [(LIDAR, t_ns, m.SerializeToString())]

    def _perception(self, t_ns: int, data: bytes) -> list[tuple[str, int, bytes]]:
        u = SceneUpdate()
        u.deletions.add(type=SceneEntityDeletion.Type.ALL)
        _set_stamp(u.deletions[0], self.wall_t0_ns + t_ns)
        for o in json.loads(data)["objects"]:
            x, y, yaw = float(o["x_m"]), float(o["y_m"]), float(o["yaw_rad"])
            length, width = float(o["length_m"]), float(o["width_m"])
            _finite(x, y, yaw, length, width)
            e = u.entities.add(id=f"track/{int(o['object_id'])}", frame_id=MAP_FRAME)
            _set_stamp(e, self.wall_t0_ns + t_ns)
            e.metadata.add(key="kind", value=str(o["kind"]))
            h = HEIGHT_M.get(o["kind"], 1.5)
            rgba = COLOUR.get(o["kind"], COLOUR["other"])
            _cube(e, x, y, 0.5 * h, yaw, (max(length, 0.05), max(width, 0.05), h), (*rgba[:3], 0.35))
            _text(e, x, y, h + 0.4, f"{o['kind']} {int(o['object_id'])}", rgba)
        return [(PERCEPTION, t_ns, u.SerializeToString())]

    def _gnss_fix(self, t_ns: int, data: bytes) -> list[tuple[str, int, bytes]]:
        d = json.loads(data)
        lat, lon, h = float(d["lat_deg"]), float(d["lon_deg"]), float(d.get("height_m") or 0.0)
        _finite(lat, lon, h)
        m = self._fix
        _set_stamp(m, self.wall_t0_ns + t_ns)
        m.latitude, m.longitude, m.altitude = lat, lon, h
        _set_colour(m.color, QUALITY_COLOUR.get(str(d.get("quality")), (0.6, 0.6, 0.6, 1.0)))
        yaw, speed = d.get("yaw_rad"), d.get("speed_mps")
        m.ClearField("heading")
        m.ClearField("velocity")
        if self._rotation_rad is not None and isinstance(yaw, (int, float)) and math.isfinite(yaw):
            yaw_enu = float(yaw) - self._rotation_rad           # map yaw -> ENU yaw (from east, CCW)
            m.heading = (math.pi / 2 - yaw_enu) % (2 * math.pi)  # clockwise from north
            if isinstance(speed, (int, float)) and math.isfinite(speed):
                m.velocity.x, m.velocity.y = speed * math.cos(yaw_enu), speed * math.sin(yaw_enu)
        return [(GNSS_FIX, t_ns, m.SerializeToString())]
