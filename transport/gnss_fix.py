"""One GNSS fix: the record every GNSS reader, codec, link and pose tracker speaks.

``FixQuality`` is the solution quality normalised across NMEA GGA/RMC, RTKLIB and UBX; its
mapping to and from the NMEA fields is here, next to it.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

SECONDS_PER_DAY = 86_400.0
GPS_UTC_LEAP_S = 18.0          # GPST - UTC since 2017-01-01


class FixQuality(enum.IntEnum):
    """Solution quality, ordered from worst to best."""

    NONE = 0
    SINGLE = 1
    DGPS = 2
    RTK_FLOAT = 3
    RTK_FIXED = 4

    @property
    def gga_indicator(self) -> int:
        """The GGA fix-quality digit that represents this quality."""
        return _GGA_OF_QUALITY[self]

    @property
    def rmc_mode(self) -> str:
        """The RMC/VTG mode indicator (NMEA 2.3+) that represents this quality."""
        return _RMC_MODE_OF_QUALITY[self]


_GGA_OF_QUALITY = {FixQuality.NONE: 0, FixQuality.SINGLE: 1, FixQuality.DGPS: 2,
                   FixQuality.RTK_FIXED: 4, FixQuality.RTK_FLOAT: 5}
_RMC_MODE_OF_QUALITY = {FixQuality.NONE: "N", FixQuality.SINGLE: "A", FixQuality.DGPS: "D",
                        FixQuality.RTK_FIXED: "R", FixQuality.RTK_FLOAT: "F"}
# GGA 3 (PPS) is a plain GNSS fix; 6 (estimated/dead reckoning), 7 (manual) and 8 (simulation)
# are not GNSS fixes and must not be replayed as if they were.
QUALITY_OF_GGA = {0: FixQuality.NONE, 1: FixQuality.SINGLE, 2: FixQuality.DGPS, 3: FixQuality.SINGLE,
                  4: FixQuality.RTK_FIXED, 5: FixQuality.RTK_FLOAT, 6: FixQuality.NONE,
                  7: FixQuality.NONE, 8: FixQuality.NONE}
QUALITY_OF_RMC_MODE = {"A": FixQuality.SINGLE, "D": FixQuality.DGPS, "P": FixQuality.SINGLE,
                       "R": FixQuality.RTK_FIXED, "F": FixQuality.RTK_FLOAT}


class TimeBase(enum.Enum):
    UTC_TIME_OF_DAY = "utc_tod"
    GPST_TIME_OF_DAY = "gpst_tod"
    GPST_TIME_OF_WEEK = "gpst_tow"


@dataclass(frozen=True)
class GnssFix:
    """One epoch of a GNSS solution.

    ``t_s`` in the time base ``time_base`` (see the module docstring); ``lat_deg``/``lon_deg``
    WGS84, ``height_m`` ellipsoidal (WGS84) height, or None when the source has none (an
    RMC-only epoch); ``speed_mps`` and ``course_deg`` over ground; ``heading_deg`` the true
    heading of a dual-antenna receiver or heading sensor (course and heading clockwise from
    north, degrees); ``index`` the 0-based line (text) or byte offset (UBX) it came from.
    ``utc_date``, ``num_sats``, ``hdop`` and ``geoid_sep_m`` are what the source said beside
    the solution, or None where it said nothing.
    """

    t_s: float
    lat_deg: float
    lon_deg: float
    height_m: float | None
    quality: FixQuality
    speed_mps: float | None = None
    course_deg: float | None = None
    heading_deg: float | None = None
    index: int = 0
    time_base: TimeBase = TimeBase.UTC_TIME_OF_DAY
    # What the receiver reported beside the solution, None where the source has no such field
    # (passed through to the NMEA the rig sends, never invented):
    utc_date: tuple[int, int, int] | None = None   # (year, month, day) of the epoch, UTC
    num_sats: int | None = None                    # satellites used
    hdop: float | None = None                      # horizontal dilution of precision
    geoid_sep_m: float | None = None               # geoid separation (height = MSL altitude + this)
