"""Recorded GNSS traces -> :class:`GnssFix` lists, for the gnss replay process (docs/gnss.md).

Readers (each returns ``(fixes, ReadStats)``; damaged lines or records are counted in the stats
and skipped, a damaged file never raises):

* :func:`read_nmea_log`: NMEA 0183 text (gpsd logs included: ``#`` headers, JSON lines). The
  sentences of one epoch (GGA, RMC, VTG, HDT/THS) are combined by their UTC time: GGA and RMC
  carry a time and open an epoch when it differs from the current one; VTG, HDT and THS carry
  none and join the current epoch.
* :func:`read_rtklib_pos`: RTKLIB solution files (``.pos``), lat/lon/height or ECEF, with
  date/time or GPS week/time-of-week columns.
* :func:`read_ubx`: u-blox binary, UBX-NAV-PVT only (other UBX messages and interleaved NMEA are
  skipped: NAV-PVT already carries the solution), decoded with pyubx2.
* :func:`read_trace`: picks one of the above by content (and suffix when the content is unclear).

Time (``GnssFix.t_s`` with ``GnssFix.time_base``):

* NMEA: UTC seconds of the day from the GGA/RMC time field, unwrapped across midnight (a step
  back of more than 12 h adds a day) so that it increases through the trace.
* RTKLIB: seconds since 00:00 of the first epoch's date in the file's time system (GPST unless
  the header says UTC); with week/TOW columns, GPST time of week plus 604800 s per week rollover.
* UBX: GPST time of week from ``iTOW``.

Quality (normalised :class:`FixQuality`): see the tables in docs/gnss.md.
"""
from __future__ import annotations

import datetime as _dt
import math
import re
import struct
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable

from transport import nmea
from transport.gnss_fix import GPS_UTC_LEAP_S, SECONDS_PER_DAY, FixQuality, GnssFix, TimeBase
from transport.nmea import fix_from_sentences

SECONDS_PER_WEEK = 604_800.0


# RTKLIB Q: 1 fix, 2 float, 3 SBAS, 4 DGPS, 5 single, 6 PPP (a corrected, non-RTK solution).
QUALITY_OF_RTKLIB_Q = {1: FixQuality.RTK_FIXED, 2: FixQuality.RTK_FLOAT, 3: FixQuality.DGPS,
                       4: FixQuality.DGPS, 5: FixQuality.SINGLE, 6: FixQuality.DGPS}


@dataclass
class ReadStats:
    """What a reader saw. ``lines``: text lines (NMEA, .pos) or UBX frames with a valid header
    (UBX). Every line or frame lands in exactly one of the other counters, or makes a fix."""

    lines: int = 0
    fixes: int = 0
    skipped_non_nmea: int = 0  # NMEA: lines without '$' (# headers, JSON); UBX: interleaved NMEA
    comments: int = 0          # .pos '%' header lines, blank lines
    bad_checksum: int = 0      # NMEA XOR or UBX Fletcher checksum mismatch
    truncated: int = 0         # NMEA without '*hh'; UBX frame cut off by the end of the file
    bad_fields: int = 0        # wrong talker, missing fields, bad numbers, wrong column count
    unsupported: int = 0       # well-formed, but a type not read (GSA, PSTI, UBX other than NAV-PVT)
    no_position: int = 0       # epochs/records without a usable position (quality none, invalid)
    skipped_bytes: int = 0     # UBX: bytes outside any frame or sentence
    # .pos: which column made a line a bad_fields line (column name -> lines), so that a
    # rejected file says what is wrong with it
    bad_columns: dict = field(default_factory=dict)
    # set by the VVE set-up after reading: fixes dropped as glitches (impossible jumps, far away)
    glitches: int = 0
    glitch_examples: list = field(default_factory=list)


# --- NMEA -------------------------------------------------------------------------------------

def _epoch_time(sentence: nmea.Sentence) -> float | None:
    return sentence.time_s if isinstance(sentence, (nmea.GGA, nmea.RMC)) else None


def parse_nmea_lines(lines: Iterable[bytes]) -> tuple[list[GnssFix], ReadStats]:
    """The body of :func:`read_nmea_log`, on lines already split (without terminators)."""
    stats = ReadStats()
    fixes: list[GnssFix] = []
    epoch: list[nmea.Sentence] = []
    epoch_time: float | None = None
    epoch_index = 0
    day_offset = 0.0
    last_t: float | None = None

    def flush() -> None:
        nonlocal last_t, day_offset
        if not epoch:
            return
        if epoch_time is None:  # only untimed sentences (VTG/HDT/THS) before any GGA/RMC
            stats.no_position += 1
            return
        if last_t is not None and epoch_time + day_offset < last_t - SECONDS_PER_DAY / 2:
            day_offset += SECONDS_PER_DAY
        fix = fix_from_sentences(epoch, epoch_index, day_offset)
        if fix is None:
            stats.no_position += 1
            return
        last_t = fix.t_s
        fixes.append(fix)

    kinds = {"no_start": "skipped_non_nmea", "truncated": "truncated", "checksum": "bad_checksum",
             "type": "unsupported", "talker": "bad_fields", "fields": "bad_fields",
             "number": "bad_fields"}
    for number, raw in enumerate(lines):
        stats.lines += 1
        line = raw.strip(b"\r\n\t ")
        if not line:
            stats.comments += 1
            continue
        try:
            sentence = nmea.parse_sentence(line)
        except nmea.NmeaError as exc:
            setattr(stats, kinds[exc.kind], getattr(stats, kinds[exc.kind]) + 1)
            continue
        t = _epoch_time(sentence)
        if t is not None and t != epoch_time:
            flush()
            epoch, epoch_time, epoch_index = [], t, number
        epoch.append(sentence)
    flush()
    stats.fixes = len(fixes)
    return fixes, stats


def read_nmea_log(path: str | Path) -> tuple[list[GnssFix], ReadStats]:
    """Fixes of an NMEA 0183 log; ``index`` is the 0-based line of each epoch's first sentence."""
    return parse_nmea_lines(_split_lines(Path(path).read_bytes()))


def _split_lines(data: bytes) -> list[bytes]:
    """Lines without their terminator; a final newline does not make an extra empty line."""
    lines = data.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    return lines


# --- RTKLIB .pos ------------------------------------------------------------------------------

_DATE_TIME = re.compile(r"^(\d{4})/(\d{1,2})/(\d{1,2})$")


@dataclass
class _PosState:
    """What the column header of a ``.pos`` file said, and the first epoch's date or GPS week."""

    names: list[str] | None = None
    time_base: TimeBase = TimeBase.GPST_TIME_OF_DAY
    ecef: bool = False
    day0: _dt.date | None = None
    week0: int | None = None


def _read_pos_header(line: str, state: _PosState) -> None:
    """Take the time system, position format and column names from a ``%`` column-header line."""
    tokens = line[1:].split()
    if tokens and tokens[0] in ("GPST", "UTC", "JST") and len(tokens) >= 5:
        state.names = tokens
        state.time_base = TimeBase.GPST_TIME_OF_DAY if tokens[0] == "GPST" else TimeBase.UTC_TIME_OF_DAY
        state.ecef = tokens[1].startswith("x-ecef")


def _pos_epoch_time(tokens: list[str], state: _PosState) -> tuple[float, TimeBase]:
    """The epoch's time and time base from its first two columns; ValueError if they are damaged."""
    date_match = _DATE_TIME.match(tokens[0])
    if date_match:
        date = _dt.date(*(int(g) for g in date_match.groups()))
        hh, mm, ss = tokens[1].split(":")
        tod = int(hh) * 3600.0 + int(mm) * 60.0 + float(ss)
        if not (0 <= int(hh) < 24 and 0 <= int(mm) < 60 and 0.0 <= float(ss) < 61.0):
            raise ValueError("time out of range")
        state.day0 = state.day0 or date
        t = (date - state.day0).days * SECONDS_PER_DAY + tod
        tb = state.time_base
    else:
        week, tow = int(tokens[0]), float(tokens[1])
        if not 0.0 <= tow < SECONDS_PER_WEEK:
            raise ValueError("time of week out of range")
        state.week0 = week if state.week0 is None else state.week0
        t = (week - state.week0) * SECONDS_PER_WEEK + tow
        tb = TimeBase.GPST_TIME_OF_WEEK
    return t, tb


def _pos_line_to_fix(line: str, number: int, state: _PosState, stats: ReadStats) -> GnssFix | None:
    """The fix of one ``.pos`` data line, or None (counted in ``stats``) if it has none."""
    names = state.names
    tokens = line.split()
    # The time label names two data columns (date and time, or week and time of week).
    if (names is not None and len(tokens) != len(names) + 1) or len(tokens) < 7:
        return _bad_pos_line(stats, f"number of columns ({len(tokens)})")
    column = "?"
    try:
        for i, tok in enumerate(tokens[2:], start=2):
            column = _pos_column_name(names, i)
            if not math.isfinite(float(tok)):
                raise ValueError("non-finite value")
        values = [float(tok) for tok in tokens[2:]]
        column = _pos_column_name(names, 5)
        q = _whole_number(tokens[5])      # "1" or, from rtklib-py style writers, "1.0000000"
        column = _pos_column_name(names, 6)
        num_sats = _whole_number(tokens[6])
        column = "time"
        t, tb = _pos_epoch_time(tokens, state)
    except ValueError:
        return _bad_pos_line(stats, column)
    quality = QUALITY_OF_RTKLIB_Q.get(q)
    if quality is None:
        if q == 0:  # RTKLIB writes Q=0 for epochs without a solution
            stats.no_position += 1
            return None
        return _bad_pos_line(stats, _pos_column_name(names, 5))
    if state.ecef:
        import pymap3d  # only ECEF solution files need it here

        lat, lon, height = pymap3d.ecef2geodetic(values[0], values[1], values[2])
        lat, lon, height = float(lat), float(lon), float(height)
    else:
        lat, lon, height = values[0], values[1], values[2]
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return _bad_pos_line(stats, "position out of range")
    speed = course = None
    if names is not None and "vn(m/s)" in names and "ve(m/s)" in names:
        vn = values[names.index("vn(m/s)") - 1]
        ve = values[names.index("ve(m/s)") - 1]
        speed = math.hypot(vn, ve)
        course = math.degrees(math.atan2(ve, vn)) % 360.0
    utc_date = _pos_utc_date(tokens, tb)
    return GnssFix(t, lat, lon, height, quality, speed, course, None, number, tb, utc_date=utc_date,
                   num_sats=num_sats)


def _bad_pos_line(stats: ReadStats, column: str) -> None:
    """Count a rejected ``.pos`` line under ``bad_fields`` and the column that failed."""
    stats.bad_fields += 1
    stats.bad_columns[column] = stats.bad_columns.get(column, 0) + 1
    return None


def _pos_column_name(names: list[str] | None, token_index: int) -> str:
    """The header's name of data token ``token_index`` (the time label covers tokens 0 and 1)."""
    if names is not None and 1 <= token_index - 1 < len(names):
        return names[token_index - 1]
    return f"column {token_index + 1}"


def _whole_number(token: str) -> int:
    """An integer column written as ``3`` or ``3.000``; ValueError for ``3.5`` or junk."""
    value = float(token)
    if not value.is_integer():
        raise ValueError(f"{token!r} is not a whole number")
    return int(value)


def _pos_utc_date(tokens: list[str], tb: TimeBase) -> tuple[int, int, int] | None:
    """The UTC date of a date/time line (GPST less the leap seconds); None for week/TOW lines."""
    m = _DATE_TIME.match(tokens[0])
    if not m:
        return None
    hh, mm, ss = tokens[1].split(":")
    stamp = _dt.datetime(*(int(g) for g in m.groups())) + _dt.timedelta(hours=int(hh), minutes=int(mm),
                                                                        seconds=float(ss))
    if tb is not TimeBase.UTC_TIME_OF_DAY:
        stamp -= _dt.timedelta(seconds=GPS_UTC_LEAP_S)
    return stamp.year, stamp.month, stamp.day


def read_rtklib_pos(path: str | Path) -> tuple[list[GnssFix], ReadStats]:
    """Fixes of an RTKLIB ``.pos`` solution; ``index`` is the 0-based line.

    The column header (the last ``%`` line naming the columns) decides the time system (GPST or
    UTC), the position format (lat/lon/height in degrees or x/y/z-ecef) and the column count; data
    lines with another column count or an unparsable value are counted as ``bad_fields``.
    Velocity columns ``vn(m/s)``/``ve(m/s)`` give speed and course when present.
    """
    stats = ReadStats()
    fixes: list[GnssFix] = []
    state = _PosState()
    for number, raw in enumerate(_split_lines(Path(path).read_bytes())):
        stats.lines += 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            _bad_pos_line(stats, "not text (non-ASCII bytes)")
            continue
        if not line:
            stats.comments += 1
            continue
        if line.startswith("%"):
            stats.comments += 1
            _read_pos_header(line, state)
            continue
        fix = _pos_line_to_fix(line, number, state, stats)
        if fix is not None:
            fixes.append(fix)
    stats.fixes = len(fixes)
    return fixes, stats


# --- u-blox UBX -------------------------------------------------------------------------------

UBX_SYNC = b"\xb5\x62"
NAV_PVT = (0x01, 0x07)
_UBX_HEADER = struct.Struct("<BBH")


def ubx_checksum(frame_body: bytes) -> bytes:
    """8-bit Fletcher checksum (CK_A, CK_B) over class, id, length and payload."""
    a = b = 0
    for byte in frame_body:
        a = (a + byte) & 0xFF
        b = (b + a) & 0xFF
    return bytes((a, b))


def _nav_pvt_fix(raw: bytes, index: int) -> GnssFix | None:
    from pyubx2 import UBXReader  # imported when used: only UBX traces need it

    msg = UBXReader.parse(raw)
    if not (msg.gnssFixOk and msg.fixType in (2, 3, 4)) or getattr(msg, "invalidLlh", 0):
        return None
    if msg.carrSoln == 2:
        quality = FixQuality.RTK_FIXED
    elif msg.carrSoln == 1:
        quality = FixQuality.RTK_FLOAT
    elif msg.diffSoln:
        quality = FixQuality.DGPS
    else:
        quality = FixQuality.SINGLE
    lat, lon = float(msg.lat), float(msg.lon)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):  # lat/lon are int32 * 1e-7 deg on the wire
        raise ValueError(f"NAV-PVT position out of range: {lat}, {lon}")  # -> bad_fields
    heading = float(msg.headVeh) % 360.0 if msg.headVehValid else None
    utc_date = (int(msg.year), int(msg.month), int(msg.day)) if getattr(msg, "validDate", 0) else None
    return GnssFix(msg.iTOW / 1000.0, lat, lon, msg.height / 1000.0, quality,
                   msg.gSpeed / 1000.0, float(msg.headMot) % 360.0, heading, index,
                   TimeBase.GPST_TIME_OF_WEEK, utc_date=utc_date, num_sats=int(msg.numSV))


def parse_ubx_bytes(data: bytes) -> tuple[list[GnssFix], ReadStats]:
    """The body of :func:`read_ubx` on bytes in memory."""
    stats = ReadStats()
    fixes: list[GnssFix] = []
    week_offset = 0.0
    last_tow: float | None = None
    pos, n = 0, len(data)
    while pos < n:
        sync = data.find(UBX_SYNC, pos)
        dollar = data.find(b"$", pos)
        nxt = min(i for i in (sync, dollar, n) if i >= 0)
        stats.skipped_bytes += nxt - pos
        pos = nxt
        if pos >= n:
            break
        if pos == dollar and (sync < 0 or dollar < sync):
            end = data.find(b"\n", pos)
            end = n if end < 0 else end + 1
            # A '$' inside binary garbage is not a sentence; only a printable line is.
            if all(32 <= c < 127 for c in data[pos:end].rstrip(b"\r\n")):
                stats.skipped_non_nmea += 1
                pos = end
            else:
                stats.skipped_bytes += 1
                pos += 1
            continue
        if pos + 6 > n:
            stats.lines += 1
            stats.truncated += 1
            break
        cls, mid, length = _UBX_HEADER.unpack_from(data, pos + 2)
        stats.lines += 1
        end = pos + 6 + length + 2
        if end > n:
            stats.truncated += 1
            stats.skipped_bytes += 1
            pos += 1
            continue
        if ubx_checksum(data[pos + 2:end - 2]) != data[end - 2:end]:
            stats.bad_checksum += 1
            stats.skipped_bytes += 1
            pos += 1  # resynchronise on the next sync pattern
            continue
        if (cls, mid) != NAV_PVT:
            stats.unsupported += 1
        elif length != 92:
            stats.bad_fields += 1
        else:
            try:
                fix = _nav_pvt_fix(data[pos:end], pos)
            except Exception:  # pyubx2 raises its own error types for values it cannot decode
                stats.bad_fields += 1
                fix = None
            else:
                if fix is None:
                    stats.no_position += 1
            if fix is not None:
                if last_tow is not None and fix.t_s + week_offset < last_tow - SECONDS_PER_WEEK / 2:
                    week_offset += SECONDS_PER_WEEK
                fix = replace(fix, t_s=fix.t_s + week_offset)
                last_tow = fix.t_s
                fixes.append(fix)
        pos = end
    stats.fixes = len(fixes)
    return fixes, stats


def read_ubx(path: str | Path) -> tuple[list[GnssFix], ReadStats]:
    """Fixes of the UBX-NAV-PVT messages of a u-blox binary log; ``index`` is the byte offset.

    Quality: ``gnssFixOk`` and fixType 2D/3D/GNSS+DR required, then carrSoln 2 -> RTK_FIXED,
    1 -> RTK_FLOAT, diffSoln -> DGPS, else SINGLE. Speed from ``gSpeed``, course from ``headMot``,
    heading from ``headVeh`` only when ``headVehValid`` is set. Time: GPST time of week (iTOW),
    unwrapped across week rollovers.
    """
    return parse_ubx_bytes(Path(path).read_bytes())


# --- dispatch ---------------------------------------------------------------------------------

def trace_format(path: str | Path) -> str:
    """"ubx" if the file holds a valid UBX frame near its start (or ends in .ubx), "pos" (RTKLIB)
    if it has '%' headers or ends in .pos, "nmea" otherwise."""
    p = Path(path)
    head = p.read_bytes()[:65536]
    suffix = p.suffix.lower()
    if suffix == ".ubx" or _has_ubx_frame(head):
        return "ubx"
    if suffix == ".pos" or any(line.startswith(b"%") for line in head.split(b"\n")[:50]):
        return "pos"
    return "nmea"


def read_trace(path: str | Path) -> tuple[list[GnssFix], ReadStats]:
    """Read any supported trace, in the format :func:`trace_format` finds."""
    return {"ubx": read_ubx, "pos": read_rtklib_pos, "nmea": read_nmea_log}[trace_format(path)](Path(path))


def _has_ubx_frame(data: bytes) -> bool:
    pos = data.find(UBX_SYNC)
    while 0 <= pos and pos + 8 <= len(data):
        length = _UBX_HEADER.unpack_from(data, pos + 2)[2]
        end = pos + 8 + length
        if end <= len(data) and ubx_checksum(data[pos + 2:end - 2]) == data[end - 2:end]:
            return True
        pos = data.find(UBX_SYNC, pos + 1)
    return False
