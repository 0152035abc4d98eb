"""The Ethernet link's UDP datagrams: one definition of every format (docs/udp_wire.md).

Every datagram is ``header | payload | crc32``, little endian:

====== ==== ================ ===========================================================
offset size field            meaning
====== ==== ================ ===========================================================
0      4    magic            b"VVER"
4      1    version          1
5      1    msg_type         1 = EgoState, 2 = ObjectList, 3 = PointCloud
6      2    flags            bit 0: valid (the sender's data is trustworthy)
8      4    sequence         per sender and type, +1 per datagram, wraps at 2**32
12     8    sender_time_ns   simulated time in lockstep, CLOCK_MONOTONIC in real time
20     2    payload_length   bytes of payload that follow the header
22     2    reserved         0
24     n    payload          see the type's table
24+n   4    crc32            CRC-32 (IEEE, zlib) of bytes 0 .. 24+n-1
====== ==== ================ ===========================================================
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

MAGIC = b"VVER"
VERSION = 1
HEADER = struct.Struct("<4sBBHIqHH")
CRC = struct.Struct("<I")
FLAG_VALID = 0x0001
# Largest datagram that crosses a 1500-byte Ethernet MTU unfragmented (1500 - IP 20 - UDP 8).
MAX_DATAGRAM_BYTES = 1472

OBJECT_CLASSES = ("unknown", "pedestrian", "bicyclist", "vehicle")


class DatagramError(ValueError):
    """A datagram that is not one of ours or is damaged; the message says why."""


@dataclass(frozen=True)
class Header:
    msg_type: int
    sequence: int
    sender_time_ns: int
    flags: int = FLAG_VALID
    version: int = VERSION

    @property
    def valid(self) -> bool:
        return bool(self.flags & FLAG_VALID)


@dataclass(frozen=True)
class EgoState:
    """ECU -> world at 100 Hz: the ego's pose and motion in the map frame."""

    MSG_TYPE: ClassVar[int] = 1
    NAME: ClassVar[str] = "EgoState"
    SENDER: ClassVar[str] = "ecu"
    RECEIVER: ClassVar[str] = "world"
    RATE_HZ: ClassVar[float] = 100.0
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<dddfffffBBH")
    UNITS: ClassVar[dict] = {"x_m": "m", "y_m": "m", "yaw_rad": "rad", "speed_mps": "m/s",
                             "yaw_rate_radps": "rad/s", "ax_mps2": "m/s^2", "ay_mps2": "m/s^2",
                             "steer_angle_rad": "rad", "source": "0 plant, 1 GNSS",
                             "fix_quality": "NMEA GGA quality, 0 when the source is the plant"}

    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    yaw_rate_radps: float = 0.0
    ax_mps2: float = 0.0
    ay_mps2: float = 0.0
    steer_angle_rad: float = 0.0
    source: int = 0
    fix_quality: int = 0

    def pack(self) -> bytes:
        return self.PAYLOAD.pack(self.x_m, self.y_m, self.yaw_rad, self.speed_mps,
                                 self.yaw_rate_radps, self.ax_mps2, self.ay_mps2,
                                 self.steer_angle_rad, self.source, self.fix_quality, 0)

    @classmethod
    def unpack(cls, payload: bytes) -> "EgoState":
        if len(payload) != cls.PAYLOAD.size:
            raise DatagramError(f"EgoState payload is {len(payload)} bytes, expected {cls.PAYLOAD.size}")
        v = cls.PAYLOAD.unpack(payload)
        return cls(*v[:10])

    def recorded_form(self) -> dict:
        return {k: getattr(self, k) for k in self.UNITS}


@dataclass(frozen=True, slots=True)
class ObjectRecord:
    """One object of the world's object list, in the map frame: the one definition of the object
    record. The world's virtual sensor reports it (``virtual_env.sensor``), the ObjectList datagram
    carries it (:meth:`pack` / :meth:`unpack_from` are the conversion at the wire: ``kind`` as its
    class code, the floats after the two positions as f32), and the ECU takes it into its
    ``ecu.interfaces.TrackedObject`` (``TrackedObject.from_record``), which adds the time of
    validity (on the wire the datagram's sender time, not a field of each object)."""

    ENTRY: ClassVar[struct.Struct] = struct.Struct("<IBBHddfffff")
    UNITS: ClassVar[dict] = {"object_id": "", "kind": "unknown/pedestrian/bicyclist/vehicle",
                             "x_m": "m", "y_m": "m", "yaw_rad": "rad", "vx_mps": "m/s",
                             "vy_mps": "m/s", "length_m": "m", "width_m": "m"}

    object_id: int
    kind: str
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    length_m: float
    width_m: float

    def pack(self) -> bytes:
        try:
            cls_code = OBJECT_CLASSES.index(self.kind)
        except ValueError:
            raise ValueError(f"unknown object kind {self.kind!r}; known: {OBJECT_CLASSES}") from None
        return self.ENTRY.pack(self.object_id, cls_code, 0, 0, self.x_m, self.y_m, self.yaw_rad,
                               self.vx_mps, self.vy_mps, self.length_m, self.width_m)

    @classmethod
    def unpack_from(cls, buf: bytes, offset: int) -> "ObjectRecord":
        oid, code, _, _, x, y, yaw, vx, vy, length, width = cls.ENTRY.unpack_from(buf, offset)
        if code >= len(OBJECT_CLASSES):
            raise DatagramError(f"object {oid}: class code {code} is not one of 0..{len(OBJECT_CLASSES) - 1}")
        return cls(oid, OBJECT_CLASSES[code], x, y, yaw, vx, vy, length, width)


@dataclass(frozen=True)
class ObjectList:
    """World -> ECU: the virtual sensor's detections in the map frame, valid at the sender time.

    A list longer than :attr:`MAX_PER_DATAGRAM` objects is split into ``parts`` datagrams that
    share ``list_id``; a receiver uses the list once it holds every part.
    """

    MSG_TYPE: ClassVar[int] = 2
    NAME: ClassVar[str] = "ObjectList"
    SENDER: ClassVar[str] = "world"
    RECEIVER: ClassVar[str] = "ecu"
    RATE_HZ: ClassVar[float] = 20.0
    PREFIX: ClassVar[struct.Struct] = struct.Struct("<IHBB")  # list_id, count, part, parts
    MAX_PER_DATAGRAM: ClassVar[int] = (MAX_DATAGRAM_BYTES - HEADER.size - CRC.size - 8) // ObjectRecord.ENTRY.size

    list_id: int
    objects: tuple[ObjectRecord, ...] = field(default_factory=tuple)
    part: int = 0
    parts: int = 1

    def pack(self) -> bytes:
        if len(self.objects) > self.MAX_PER_DATAGRAM:
            raise ValueError(f"{len(self.objects)} objects do not fit one datagram; use split()")
        return self.PREFIX.pack(self.list_id, len(self.objects), self.part, self.parts) + b"".join(
            o.pack() for o in self.objects)

    @classmethod
    def unpack(cls, payload: bytes) -> "ObjectList":
        if len(payload) < cls.PREFIX.size:
            raise DatagramError(f"ObjectList payload is {len(payload)} bytes, shorter than its prefix")
        list_id, count, part, parts = cls.PREFIX.unpack_from(payload, 0)
        expected = cls.PREFIX.size + count * ObjectRecord.ENTRY.size
        if len(payload) != expected:
            raise DatagramError(f"ObjectList says {count} objects ({expected} bytes), payload has {len(payload)}")
        if parts == 0 or part >= parts:
            raise DatagramError(f"ObjectList part {part} of {parts} is impossible")
        objs = tuple(ObjectRecord.unpack_from(payload, cls.PREFIX.size + i * ObjectRecord.ENTRY.size)
                     for i in range(count))
        return cls(list_id, objs, part, parts)

    @classmethod
    def split(cls, list_id: int, objects: list[ObjectRecord]) -> list["ObjectList"]:
        n = cls.MAX_PER_DATAGRAM
        chunks = [tuple(objects[i:i + n]) for i in range(0, len(objects), n)] or [()]
        return [cls(list_id, c, i, len(chunks)) for i, c in enumerate(chunks)]

    def recorded_form(self) -> dict:
        return {"list_id": self.list_id, "part": self.part, "parts": self.parts,
                "objects": [{k: getattr(o, k) for k in ObjectRecord.UNITS} for o in self.objects]}


@dataclass(frozen=True)
class PointCloud:
    """World -> ECU: one part of a LiDAR scan, the returns in the SENSOR frame (x along the
    boresight, y left, z up, origin at the sensor), the way a real LiDAR sends its packets.

    A scan is split into ``parts`` datagrams sharing ``scan_id``; a receiver uses it once it holds
    every part. ``pose_time_ns`` is the time of the ego pose the scan was taken from (the
    EgoState's sender time the world had): the receiver places the points in the map with its own
    ego pose of that time. Each point is x, y, z as i16 in centimetres (+-327 m, 1 cm steps) and
    its channel (ring) as u8: 7 bytes.
    """

    MSG_TYPE: ClassVar[int] = 3
    NAME: ClassVar[str] = "PointCloud"
    SENDER: ClassVar[str] = "world"
    RECEIVER: ClassVar[str] = "ecu"
    RATE_HZ: ClassVar[float] = 10.0
    PREFIX: ClassVar[struct.Struct] = struct.Struct("<IHHHq")  # scan_id, part, parts, count, pose_time_ns
    POINT: ClassVar[np.dtype] = np.dtype([("x", "<i2"), ("y", "<i2"), ("z", "<i2"), ("ring", "u1")])
    SCALE_M: ClassVar[float] = 0.01
    MAX_ABS_M: ClassVar[float] = 32767 * 0.01
    MAX_PER_DATAGRAM: ClassVar[int] = (MAX_DATAGRAM_BYTES - HEADER.size - CRC.size - 18) // 7

    scan_id: int
    pose_time_ns: int
    points: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=PointCloud.POINT))  # POINT records
    part: int = 0
    parts: int = 1

    def pack(self) -> bytes:
        if len(self.points) > self.MAX_PER_DATAGRAM:
            raise ValueError(f"{len(self.points)} points do not fit one datagram; use split()")
        return self.PREFIX.pack(self.scan_id, self.part, self.parts, len(self.points),
                                self.pose_time_ns) + np.ascontiguousarray(self.points, self.POINT).tobytes()

    @classmethod
    def unpack(cls, payload: bytes) -> "PointCloud":
        if len(payload) < cls.PREFIX.size:
            raise DatagramError(f"PointCloud payload is {len(payload)} bytes, shorter than its prefix")
        scan_id, part, parts, count, pose_ns = cls.PREFIX.unpack_from(payload, 0)
        expected = cls.PREFIX.size + count * cls.POINT.itemsize
        if len(payload) != expected:
            raise DatagramError(f"PointCloud says {count} points ({expected} bytes), payload has {len(payload)}")
        if parts == 0 or part >= parts:
            raise DatagramError(f"PointCloud part {part} of {parts} is impossible")
        points = np.frombuffer(payload, dtype=cls.POINT, count=count, offset=cls.PREFIX.size)
        return cls(scan_id, pose_ns, points, part, parts)

    @classmethod
    def points_of(cls, xyz_m: np.ndarray, ring: np.ndarray) -> np.ndarray:
        """``xyz_m`` (N, 3) in m and ``ring`` (N,) as the wire's point records (rounded to 1 cm).
        A coordinate beyond +-327 m does not fit: ValueError."""
        xyz_m = np.asarray(xyz_m, dtype=np.float64).reshape(-1, 3)
        if xyz_m.size and not (np.isfinite(xyz_m).all() and np.abs(xyz_m).max() <= cls.MAX_ABS_M):
            raise ValueError(f"PointCloud coordinates must be finite and within +-{cls.MAX_ABS_M} m")
        out = np.empty(len(xyz_m), dtype=cls.POINT)
        q = np.rint(xyz_m / cls.SCALE_M).astype(np.int16)
        out["x"], out["y"], out["z"] = q[:, 0], q[:, 1], q[:, 2]
        out["ring"] = np.asarray(ring, dtype=np.uint8)
        return out

    @classmethod
    def xyz_m(cls, points: np.ndarray) -> np.ndarray:
        """The point records' coordinates as float32 (N, 3) in m."""
        return np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float32) * np.float32(cls.SCALE_M)

    @classmethod
    def split(cls, scan_id: int, pose_time_ns: int, points: np.ndarray) -> list["PointCloud"]:
        n = cls.MAX_PER_DATAGRAM
        chunks = [points[i:i + n] for i in range(0, len(points), n)] or [points[:0]]
        if len(chunks) > 0xFFFF:
            raise ValueError(f"a scan of {len(points)} points needs {len(chunks)} datagrams, more than 65535")
        return [cls(scan_id, pose_time_ns, c, i, len(chunks)) for i, c in enumerate(chunks)]

    def recorded_form(self) -> dict:
        # the points themselves are recorded once per scan by the world (/world/lidar), not per datagram
        return {"scan_id": self.scan_id, "part": self.part, "parts": self.parts, "count": len(self.points),
                "pose_time_ns": self.pose_time_ns}


DATAGRAM_TYPES: dict[int, type] = {EgoState.MSG_TYPE: EgoState, ObjectList.MSG_TYPE: ObjectList,
                                   PointCloud.MSG_TYPE: PointCloud}
DATAGRAMS_BY_NAME: dict[str, type] = {t.NAME: t for t in DATAGRAM_TYPES.values()}


def gather_part(pending: dict[int, dict[int, object]], whole_id: int, part: int, parts: int,
                msg) -> tuple[list | None, int]:
    """A multi-part datagram (an ObjectList's ``list_id``, a PointCloud's ``scan_id``) into its
    whole: ``pending`` holds the parts so far by id. Returns the whole's parts in part order once
    it holds ``parts`` of them (else None), and how many older, still incomplete wholes it gave up."""
    got = pending.setdefault(whole_id, {})
    got[part] = msg
    if len(got) < parts:
        return None, 0
    del pending[whole_id]
    stale = [k for k in pending if k < whole_id]
    for k in stale:
        del pending[k]
    return [got[k] for k in sorted(got)], len(stale)


def encode(msg, sequence: int, sender_time_ns: int, valid: bool = True) -> bytes:
    """One datagram carrying ``msg`` (an :class:`EgoState`, :class:`ObjectList` or :class:`PointCloud`)."""
    payload = msg.pack()
    head = HEADER.pack(MAGIC, VERSION, msg.MSG_TYPE, FLAG_VALID if valid else 0,
                       sequence & 0xFFFFFFFF, int(sender_time_ns), len(payload), 0)
    body = head + payload
    return body + CRC.pack(zlib.crc32(body))


def decode(datagram: bytes) -> tuple[Header, object]:
    """Header and message of ``datagram``; :class:`DatagramError` says what is wrong with a bad one."""
    n = len(datagram)
    if n < HEADER.size + CRC.size:
        raise DatagramError(f"datagram of {n} bytes is shorter than header and CRC ({HEADER.size + CRC.size})")
    magic, version, msg_type, flags, seq, t_ns, plen, _ = HEADER.unpack_from(datagram, 0)
    if magic != MAGIC:
        raise DatagramError(f"bad magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise DatagramError(f"unsupported version {version}, this rig speaks {VERSION}")
    if HEADER.size + plen + CRC.size != n:
        raise DatagramError(f"payload_length {plen} does not match the datagram's {n} bytes")
    (crc,) = CRC.unpack_from(datagram, n - CRC.size)
    actual = zlib.crc32(datagram[:n - CRC.size])
    if crc != actual:
        raise DatagramError(f"CRC mismatch: datagram says {crc:#010x}, contents give {actual:#010x}")
    kind = DATAGRAM_TYPES.get(msg_type)
    if kind is None:
        raise DatagramError(f"unknown msg_type {msg_type}; known: {sorted(DATAGRAM_TYPES)}")
    try:
        msg = kind.unpack(datagram[HEADER.size:HEADER.size + plen])
    except struct.error as exc:
        raise DatagramError(f"{kind.NAME} payload does not unpack: {exc}") from exc
    return Header(msg_type, seq, t_ns, flags, version), msg


def _number(desc: str) -> dict:
    return {"type": "number", "description": desc}


def json_schema(name: str) -> dict:
    """JSON Schema of a datagram's recorded form (MCAP channel schema), derived from the tables above."""
    head = {"sequence": {"type": "integer"}, "sender_time_ns": {"type": "integer"},
            "valid": {"type": "boolean"}}
    if name == EgoState.NAME:
        props = {k: _number(u) for k, u in EgoState.UNITS.items()}
    elif name == ObjectList.NAME:
        obj = {"type": "object", "properties": {
            k: ({"type": "string"} if k == "kind" else _number(u)) for k, u in ObjectRecord.UNITS.items()}}
        props = {"list_id": {"type": "integer"}, "part": {"type": "integer"},
                 "parts": {"type": "integer"}, "objects": {"type": "array", "items": obj}}
    elif name == PointCloud.NAME:
        props = {k: {"type": "integer"} for k in ("scan_id", "part", "parts", "count", "pose_time_ns")}
    else:
        raise ValueError(f"unknown datagram {name!r}; known: {sorted(DATAGRAMS_BY_NAME)}")
    return {"type": "object", "title": name, "properties": {**head, **props}}
