"""A recorded GNSS trace as a run replays it: times as UTC time of day, motion filled in, the segment.

Shared by the set-up (``rig.vve``, which picks the segment and the transform) and the GNSS
replayer process (which re-reads the trace the run's config names).
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from runtime.errors import VveError
from transport.gnss_fix import GPS_UTC_LEAP_S, SECONDS_PER_DAY, GnssFix, TimeBase
from transport.gnss_trace import ReadStats, read_trace
from virtual_env.frame_transform import geodetic_to_enu

MAX_VEHICLE_SPEED_MPS = 70.0   # 252 km/h: a faster jump between two fixes is a glitch
GLITCH_SLACK_M = 5.0           # position noise allowed on top of that speed
MAX_TRACE_SPREAD_M = 50_000.0  # a fix this far from the trace's median position is a glitch (0 N 0 E)


def utc_fixes(fixes: list[GnssFix]) -> list[GnssFix]:
    """Times as UTC time of day (GPST traces lose the leap seconds; week times become times of day)."""
    out = []
    for f in fixes:
        t = f.t_s
        if f.time_base in (TimeBase.GPST_TIME_OF_DAY, TimeBase.GPST_TIME_OF_WEEK):
            t -= GPS_UTC_LEAP_S
        out.append(replace(f, t_s=t % SECONDS_PER_DAY, time_base=TimeBase.UTC_TIME_OF_DAY))
    return out


def fill_motion(fixes: list[GnssFix]) -> list[GnssFix]:
    """Speed and course over ground from the neighbouring fixes where the trace has none (central
    differences on the tangent plane; one-sided at the ends)."""
    if len(fixes) < 2 or all(f.speed_mps is not None and f.course_deg is not None for f in fixes):
        return list(fixes)
    lat = np.array([f.lat_deg for f in fixes])
    lon = np.array([f.lon_deg for f in fixes])
    t = np.array([f.t_s for f in fixes])
    e, n, _ = geodetic_to_enu(lat, lon, np.zeros_like(lat), lat[0], lon[0], 0.0)
    out = []
    for i, f in enumerate(fixes):
        a, b = max(i - 1, 0), min(i + 1, len(fixes) - 1)
        dt = t[b] - t[a]
        de, dn = e[b] - e[a], n[b] - n[a]
        speed = math.hypot(de, dn) / dt if dt > 0 else 0.0
        course = math.degrees(math.atan2(de, dn)) % 360.0
        out.append(replace(f, speed_mps=f.speed_mps if f.speed_mps is not None else speed,
                           course_deg=f.course_deg if f.course_deg is not None else course))
    return out


def describe_read_stats(stats: ReadStats) -> str:
    """``ReadStats`` in words: "476 lines: 476 bad fields" (the counters that are not zero)."""
    counts = {k: v for k, v in vars(stats).items()
              if k not in ("lines", "fixes", "bad_columns", "glitches", "glitch_examples") and v}
    parts = [f"{v} {k.replace('_', ' ')}" for k, v in counts.items()]
    if stats.bad_columns:
        parts.append("bad fields by column: " + ", ".join(f"{c} {n}" for c, n in sorted(stats.bad_columns.items())))
    return f"{stats.lines} lines, {stats.fixes} fixes" + (": " + ", ".join(parts) if parts else "")


def load_trace(path: Path) -> tuple[list[GnssFix], ReadStats]:
    """The usable fixes of a trace: read, times made UTC, glitches dropped (counted in the stats'
    ``glitches``, the first few in ``glitch_examples``), then motion filled in (from good
    neighbours only); ``VveError`` when fewer than 2 are left."""
    path = Path(path)
    if not path.is_file():
        raise VveError(f"GNSS trace {path}: no such file")
    try:
        fixes, stats = read_trace(path)
    except OSError as exc:
        raise VveError(f"GNSS trace {path}: {exc}") from None
    if len(fixes) < 2:
        raise VveError(f"GNSS trace {path}: {len(fixes)} usable fixes (need 2 or more); "
                       f"the reader saw {describe_read_stats(stats)}")
    fixes, glitches = drop_glitches(utc_fixes(fixes))
    stats.glitches, stats.glitch_examples = len(glitches), glitches[:5]
    if len(fixes) < 2:
        raise VveError(f"GNSS trace {path}: fewer than 2 fixes are left after dropping {len(glitches)} glitches "
                       f"(the first: {glitches[0]['why']})")
    return fill_motion(fixes), stats


def segment_fixes(vve: dict) -> list[GnssFix]:
    """The fixes a run replays (re-read from the trace the config names)."""
    fixes, _ = load_trace(Path(vve["trace"]))
    t0 = fixes[0].t_s
    start = vve["segment_start_s"]
    first = next(i for i, f in enumerate(fixes) if f.t_s - t0 >= start - 1e-6)
    return fixes[first:]


def drop_glitches(fixes: list[GnssFix]) -> tuple[list[GnssFix], list[dict]]:
    """The fixes without glitches, and the glitches: a fix more than ``MAX_TRACE_SPREAD_M`` from
    the trace's median position, or one reached from the last good fix faster than
    ``MAX_VEHICLE_SPEED_MPS`` (plus ``GLITCH_SLACK_M``)."""
    lat = np.array([f.lat_deg for f in fixes])
    lon = np.array([f.lon_deg for f in fixes])
    e, n, _ = geodetic_to_enu(lat, lon, np.zeros_like(lat), float(np.median(lat)), float(np.median(lon)), 0.0)
    spread = np.hypot(e, n)
    kept: list[GnssFix] = []
    glitches: list[dict] = []
    last = None
    for i, f in enumerate(fixes):
        if spread[i] > MAX_TRACE_SPREAD_M:
            glitches.append({"t_s": f.t_s, "index": f.index, "why": f"{spread[i] / 1e3:.0f} km from the trace"})
            continue
        if last is not None:
            dt = max(f.t_s - fixes[last].t_s, 1e-3)
            jump = math.hypot(e[i] - e[last], n[i] - n[last])
            if jump > MAX_VEHICLE_SPEED_MPS * dt + GLITCH_SLACK_M:
                glitches.append({"t_s": f.t_s, "index": f.index,
                                 "why": f"a {jump:.0f} m jump in {dt:.2f} s ({jump / dt:.0f} m/s)"})
                continue
        kept.append(f)
        last = i
    return kept, glitches
