"""Real GNSS pose -> virtual world map pose, for VVE mode (pure code, no I/O; docs/gnss.md).

Frames and conventions
----------------------
* Geodetic: WGS84 latitude, longitude (degrees), ellipsoidal height (m).
* Local ENU about a datum (lat0, lon0, h0): east e, north n, up u (m), the tangent plane at the
  datum (pymap3d ``geodetic2enu``/``enu2geodetic``, exact and invertible, no map projection).
* Heading (NMEA HDT/THS, RMC/VTG course): true, clockwise from north. Here in radians as
  ``heading_rad``; NMEA sends degrees.
* ENU yaw and map yaw: counter-clockwise from +x (east in ENU), as in virtual_env/geometry.py.
  ``psi = pi/2 - heading`` (:func:`heading_to_yaw`), so heading 0 (north) is yaw +pi/2 and
  heading pi/2 (east) is yaw 0.
* Vehicle frame: x forward, y left, z up, origin at the vehicle's reference point. The antenna
  lever arm ``l = (lx, ly, lz)`` is the antenna's position in that frame.

Equations (``R(a)`` the planar rotation by ``a``, counter-clockwise)
--------------------------------------------------------------------
    (e_a, n_a, u_a) = geodetic2enu(lat, lon, h; lat0, lon0, h0)        antenna in ENU
    psi             = pi/2 - heading
    (e_r, n_r)      = (e_a, n_a) - R(psi) (lx, ly),   u_r = u_a - lz      reference point (flat car:
                                                                          roll and pitch ignored)
    (x, y)          = R(theta) (e_r, n_r) + (tx, ty)                      map frame
    yaw             = wrap(psi + theta)

The map transform is rigid (rotation ``theta``, offset ``(tx, ty)``), so distances and angles in
the ENU plane are preserved exactly. :meth:`FrameTransform.from_start_pose` solves for ``theta``
and ``(tx, ty)`` so that the real start pose maps onto the virtual spawn pose:

    theta    = wrap(yaw_spawn - psi_0)
    (tx, ty) = (x_spawn, y_spawn) - R(theta) (e_r0, n_r0)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import pymap3d

from runtime.angles import wrap_angle

if TYPE_CHECKING:
    from transport.gnss_fix import GnssFix

_ELLIPSOID = pymap3d.Ellipsoid.from_name("wgs84")


def heading_to_yaw(heading_rad):
    """True heading (clockwise from north) -> ENU yaw (counter-clockwise from east), wrapped."""
    return wrap_angle(math.pi / 2.0 - heading_rad)


def yaw_to_heading(yaw_rad):
    """ENU yaw (counter-clockwise from east) -> true heading (clockwise from north) in [0, 2 pi)."""
    return (math.pi / 2.0 - yaw_rad) % (2.0 * math.pi)


def geodetic_to_enu(lat_deg, lon_deg, h_m, lat0_deg, lon0_deg, h0_m):
    """WGS84 geodetic -> (e, n, u) in m about the datum. Scalars or numpy arrays."""
    return pymap3d.geodetic2enu(lat_deg, lon_deg, h_m, lat0_deg, lon0_deg, h0_m, ell=_ELLIPSOID)


def enu_to_geodetic(e_m, n_m, u_m, lat0_deg, lon0_deg, h0_m):
    """(e, n, u) about the datum -> WGS84 (lat, lon, h). Scalars or numpy arrays."""
    return pymap3d.enu2geodetic(e_m, n_m, u_m, lat0_deg, lon0_deg, h0_m, ell=_ELLIPSOID)


def _scalar(value):
    return float(value) if np.ndim(value) == 0 else value


@dataclass(frozen=True)
class FrameTransform:
    """Geodetic -> ENU about the datum -> rigid planar map transform (see the module docstring).

    ``rotation_rad`` is ``theta``, ``offset_x_m``/``offset_y_m`` are ``(tx, ty)``,
    ``lever_arm_m`` the antenna's position in the vehicle frame (x forward, y left, z up).
    """

    datum_lat_deg: float
    datum_lon_deg: float
    datum_h_m: float
    rotation_rad: float
    offset_x_m: float
    offset_y_m: float
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        values = (self.datum_lat_deg, self.datum_lon_deg, self.datum_h_m, self.rotation_rad,
                  self.offset_x_m, self.offset_y_m, *self.lever_arm_m)
        if len(self.lever_arm_m) != 3 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"FrameTransform needs finite values and a 3-axis lever arm: {values}")
        if not (-90.0 <= self.datum_lat_deg <= 90.0 and -180.0 <= self.datum_lon_deg <= 180.0):
            raise ValueError(f"datum out of range: {self.datum_lat_deg}, {self.datum_lon_deg}")

    @classmethod
    def from_start_pose(cls, datum_lat: float, datum_lon: float, datum_h: float,
                        real_start_enu_xy: tuple[float, float], real_start_heading_rad: float,
                        virtual_spawn_x: float, virtual_spawn_y: float, virtual_spawn_yaw: float,
                        lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> FrameTransform:
        """The transform that maps the real start (antenna ENU position about the datum and true
        heading, clockwise from north) onto the spawn pose (map x, y, yaw counter-clockwise)."""
        psi0 = heading_to_yaw(real_start_heading_rad)
        e_r, n_r = _antenna_to_reference(real_start_enu_xy[0], real_start_enu_xy[1], psi0, lever_arm_m)
        theta = wrap_angle(virtual_spawn_yaw - psi0)
        c, s = math.cos(theta), math.sin(theta)
        tx = virtual_spawn_x - (c * e_r - s * n_r)
        ty = virtual_spawn_y - (s * e_r + c * n_r)
        return cls(float(datum_lat), float(datum_lon), float(datum_h), float(theta), float(tx),
                   float(ty), tuple(float(v) for v in lever_arm_m))

    @classmethod
    def from_start_fix(cls, fix: GnssFix, heading_rad: float, virtual_spawn_x: float,
                       virtual_spawn_y: float, virtual_spawn_yaw: float,
                       lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> FrameTransform:
        """:meth:`from_start_pose` with the datum at the start fix itself (start ENU = (0, 0))."""
        h = 0.0 if fix.height_m is None else fix.height_m
        return cls.from_start_pose(fix.lat_deg, fix.lon_deg, h, (0.0, 0.0), heading_rad,
                                   virtual_spawn_x, virtual_spawn_y, virtual_spawn_yaw, lever_arm_m)

    # ENU plane <-> map plane -------------------------------------------------------------
    def enu_to_map(self, e_m, n_m, yaw_enu_rad):
        """Rigid planar transform of a reference-point pose: ENU (e, n, psi) -> map (x, y, yaw)."""
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        x = c * np.asarray(e_m) - s * np.asarray(n_m) + self.offset_x_m
        y = s * np.asarray(e_m) + c * np.asarray(n_m) + self.offset_y_m
        return _scalar(x), _scalar(y), _scalar(wrap_angle(np.asarray(yaw_enu_rad) + self.rotation_rad))

    def map_to_enu(self, x_m, y_m, yaw_rad):
        """Inverse of :meth:`enu_to_map`."""
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        dx, dy = np.asarray(x_m) - self.offset_x_m, np.asarray(y_m) - self.offset_y_m
        return (_scalar(c * dx + s * dy), _scalar(-s * dx + c * dy),
                _scalar(wrap_angle(np.asarray(yaw_rad) - self.rotation_rad)))

    # geodetic <-> map ----------------------------------------------------------------------
    def to_virtual_3d(self, lat_deg, lon_deg, h_m, heading_rad):
        """Antenna fix and true heading -> reference point (x, y, z, yaw) in the map frame;
        ``z`` is the reference point's ENU up about the datum. Scalars or numpy arrays."""
        e, n, u = geodetic_to_enu(lat_deg, lon_deg, h_m, self.datum_lat_deg, self.datum_lon_deg,
                                  self.datum_h_m)
        psi = heading_to_yaw(heading_rad)
        e_r, n_r = _antenna_to_reference(e, n, psi, self.lever_arm_m)
        x, y, yaw = self.enu_to_map(e_r, n_r, psi)
        return x, y, _scalar(np.asarray(u) - self.lever_arm_m[2]), yaw

    def to_virtual(self, lat_deg, lon_deg, h_m, heading_rad):
        """Antenna fix and true heading (clockwise from north) -> map (x, y, yaw)."""
        x, y, _, yaw = self.to_virtual_3d(lat_deg, lon_deg, h_m, heading_rad)
        return x, y, yaw

    def to_geodetic(self, x_m, y_m, yaw_rad, z_m=0.0):
        """Inverse of :meth:`to_virtual_3d`: map pose (and reference ENU up ``z_m``) -> antenna
        (lat, lon, h) and true heading in [0, 2 pi)."""
        e_r, n_r, psi = self.map_to_enu(x_m, y_m, yaw_rad)
        lx, ly, lz = self.lever_arm_m
        c, s = np.cos(psi), np.sin(psi)
        e_a, n_a = e_r + c * lx - s * ly, n_r + s * lx + c * ly
        lat, lon, h = enu_to_geodetic(e_a, n_a, np.asarray(z_m) + lz, self.datum_lat_deg,
                                      self.datum_lon_deg, self.datum_h_m)
        return _scalar(lat), _scalar(lon), _scalar(h), _scalar(yaw_to_heading(psi))


def _antenna_to_reference(e_a, n_a, psi, lever_arm_m):
    lx, ly = lever_arm_m[0], lever_arm_m[1]
    c, s = np.cos(psi), np.sin(psi)
    return _scalar(np.asarray(e_a) - (c * lx - s * ly)), _scalar(np.asarray(n_a) - (s * lx + c * ly))


# --- heading and extrapolation ------------------------------------------------------------------

@dataclass(frozen=True)
class HeadingEstimate:
    """``heading_rad`` true, clockwise from north, in [0, 2 pi); None when nothing gives one.
    ``source``: 'true_heading' (HDT/THS/headVeh), 'course' (course over ground), 'track'
    (bearing between successive fixes) or 'none'."""

    heading_rad: float | None
    source: str


def bearing_rad(from_fix: GnssFix, to_fix: GnssFix) -> tuple[float, float]:
    """(true bearing in [0, 2 pi), horizontal distance in m) from one fix to another, on the
    tangent plane at ``from_fix``."""
    e, n, _ = geodetic_to_enu(to_fix.lat_deg, to_fix.lon_deg, from_fix.height_m or 0.0,
                              from_fix.lat_deg, from_fix.lon_deg, from_fix.height_m or 0.0)
    return math.atan2(e, n) % (2.0 * math.pi), math.hypot(e, n)


def select_heading(fix: GnssFix, previous: GnssFix | None = None, *, min_speed_mps: float = 1.0,
                   min_track_m: float = 0.5) -> HeadingEstimate:
    """The fix's true heading when the receiver gives one; else its course over ground when the
    speed is at least ``min_speed_mps`` (below it the course is noise); else the bearing from
    ``previous`` when the two are at least ``min_track_m`` apart; else none."""
    if fix.heading_deg is not None:
        return HeadingEstimate(math.radians(fix.heading_deg) % (2.0 * math.pi), "true_heading")
    if fix.course_deg is not None and fix.speed_mps is not None and fix.speed_mps >= min_speed_mps:
        return HeadingEstimate(math.radians(fix.course_deg) % (2.0 * math.pi), "course")
    if previous is not None:
        bearing, distance = bearing_rad(previous, fix)
        if distance >= min_track_m:
            return HeadingEstimate(bearing, "track")
    return HeadingEstimate(None, "none")


def extrapolate(fix: GnssFix, speed_mps: float, heading_rad: float, age_s: float) -> GnssFix:
    """Dead-reckon ``fix`` by ``age_s`` at constant ``speed_mps`` along ``heading_rad`` (true,
    clockwise from north) on the tangent plane at the fix; height kept, ``t_s`` advanced."""
    if not all(math.isfinite(v) for v in (speed_mps, heading_rad, age_s)):
        raise ValueError(f"extrapolate needs finite values: {speed_mps}, {heading_rad}, {age_s}")
    d = speed_mps * age_s
    h = 0.0 if fix.height_m is None else fix.height_m
    lat, lon, _ = enu_to_geodetic(d * math.sin(heading_rad), d * math.cos(heading_rad), 0.0,
                                  fix.lat_deg, fix.lon_deg, h)
    return replace(fix, t_s=fix.t_s + age_s, lat_deg=float(lat), lon_deg=float(lon))


def transform_from_options(vve: dict) -> FrameTransform:
    t = vve["transform"]
    return FrameTransform(t["datum_lat_deg"], t["datum_lon_deg"], t["datum_h_m"], t["rotation_rad"],
                          t["offset_x_m"], t["offset_y_m"], tuple(t["lever_arm_m"]))
