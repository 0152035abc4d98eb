"""gpsd's JSON reports (gpsd_json(5), protocol 3.x) as the rig's :class:`~transport.gnss_fix.GnssFix`.

A fix is a TPV report (time, position, velocity), with the true heading of the ATT report that
follows it in the same cycle (a dual-antenna receiver's HDT) and the satellites used and HDOP of
the latest SKY report. What gpsd does not report stays None, never invented.

Fix quality from TPV ``status`` (gpsd 3.22: 2 DGPS, 3 RTK fixed, 4 RTK float; 1 or absent a
plain GNSS fix; 5-8 dead reckoning, surveyed time or simulation, which are not GNSS fixes to
drive on) and ``mode`` (0-1 no fix). Heights: ``altHAE`` (ellipsoidal, what ``GnssFix`` holds),
``geoidSep``; the deprecated ``alt`` is not read.
"""
from __future__ import annotations

import json
import math
import re

from transport.gnss_fix import FixQuality, GnssFix, TimeBase

QUALITY_OF_STATUS = {1: FixQuality.SINGLE, 2: FixQuality.DGPS, 3: FixQuality.RTK_FIXED,
                     4: FixQuality.RTK_FLOAT, 9: FixQuality.SINGLE}  # 9: P(Y) code, a GNSS fix
NOT_A_GNSS_FIX = {5, 6, 7, 8}
MAX_REPORT_CHARS = 16_384   # gpsd's longest reports (SKY with every satellite) are a few kB
_TIME = re.compile(r"^(\d{4})-(\d{2})-(\d{2})T(\d{2}):(\d{2}):(\d{2}(?:\.\d+)?)Z$")


class GpsdError(ValueError):
    """A report that cannot be used. ``kind``: ``json`` (not a JSON object), ``fields`` (a field
    of the wrong type or out of range)."""

    def __init__(self, kind: str, message: str) -> None:
        self.kind = kind
        super().__init__(message)


def parse_report(line: str | bytes) -> dict:
    """One line of gpsd's output as a report: a JSON object with a string ``class``."""
    if len(line) > MAX_REPORT_CHARS:
        raise GpsdError("json", f"report of {len(line)} characters is too long")
    try:
        report = json.loads(line)
    except (ValueError, UnicodeDecodeError) as exc:
        raise GpsdError("json", f"not JSON: {exc}") from None
    except RecursionError:  # json.loads recurses per nesting level; found by fuzzing/fuzz_decoders.py gpsd
        raise GpsdError("json", "JSON nested too deeply for a gpsd report") from None
    if not isinstance(report, dict) or not isinstance(report.get("class"), str):
        raise GpsdError("json", "not a gpsd report (a JSON object with a 'class')")
    return report


def _finite(v: int | float) -> bool:
    try:
        return math.isfinite(v)
    except OverflowError:  # an integer past the float range: JSON numbers have no limit
        return False


def _number(report: dict, key: str, lo: float = -math.inf, hi: float = math.inf) -> float | None:
    v = report.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite(v) or not lo <= v <= hi:
        raise GpsdError("fields", f"{report.get('class')} {key}={v!r} is not a number in [{lo}, {hi}]")
    return float(v)


def tpv_time(tpv: dict) -> tuple[float, tuple[int, int, int]] | None:
    """(UTC seconds of the day, (year, month, day)) of a TPV, or None when it has no time."""
    text = tpv.get("time")
    if text is None:
        return None
    m = _TIME.match(text) if isinstance(text, str) else None
    if m is None:
        raise GpsdError("fields", f"TPV time {text!r} is not ISO 8601 UTC (YYYY-MM-DDThh:mm:ss.sssZ)")
    y, mo, d, h, mi = (int(g) for g in m.groups()[:5])
    s = float(m.group(6))
    if not (1 <= mo <= 12 and 1 <= d <= 31 and h < 24 and mi < 60 and s < 61):
        raise GpsdError("fields", f"TPV time {text!r} is out of range")
    return h * 3600.0 + mi * 60.0 + s, (y, mo, d)


def quality_of(tpv: dict) -> FixQuality:
    """The fix quality a TPV reports (see the module docstring)."""
    mode = _number(tpv, "mode", 0, 3)
    status = _number(tpv, "status", 0, 99)
    if mode is None or mode < 2 or (status is not None and int(status) in NOT_A_GNSS_FIX):
        return FixQuality.NONE
    return QUALITY_OF_STATUS.get(1 if status is None else int(status), FixQuality.SINGLE)


def fix_from_reports(tpv: dict, att: dict | None = None, sky: dict | None = None) -> GnssFix | None:
    """The fix of one gpsd cycle, or None when the TPV holds no usable fix (no time, no
    position, or a quality that is not a GNSS fix). Raises :class:`GpsdError` on a bad field."""
    quality = quality_of(tpv)
    when = tpv_time(tpv)
    lat, lon = _number(tpv, "lat", -90, 90), _number(tpv, "lon", -180, 180)
    if quality is FixQuality.NONE or when is None or lat is None or lon is None:
        return None
    heading = None if att is None else _number(att, "heading", 0, 360)
    sats = None if sky is None else _number(sky, "uSat", 0, 1000)
    return GnssFix(when[0], lat, lon, _number(tpv, "altHAE", -1e5, 1e6), quality,
                   speed_mps=_number(tpv, "speed", 0, 1e4), course_deg=_number(tpv, "track", 0, 360),
                   heading_deg=heading, time_base=TimeBase.UTC_TIME_OF_DAY, utc_date=when[1],
                   num_sats=None if sats is None else int(sats),
                   hdop=None if sky is None else _number(sky, "hdop", 0, 1e4),
                   geoid_sep_m=_number(tpv, "geoidSep", -1e3, 1e3))
