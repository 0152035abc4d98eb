"""NMEA 0183 sentences of the GNSS link: parse and generate GGA, RMC, VTG, HDT and THS (docs/gnss.md).

A sentence is ``$<talker><type>,<field>,...*<hh>`` where ``hh`` is the XOR of every byte between
``$`` and ``*`` as two hex digits. Any GNSS talker is accepted (``GP`` GPS, ``GL`` GLONASS, ``GA``
Galileo, ``GB``/``BD`` BeiDou, ``GQ``/``QZ`` QZSS, ``GI`` NavIC, ``GN`` multi-constellation); for
HDT and THS the heading-sensor talkers ``HE`` (gyro) and ``IN`` (integrated navigation) too.

Units on the Python side: degrees (latitude north positive, longitude east positive), metres,
metres per second, seconds of the UTC day. NMEA's own units (ddmm.mmmm, knots, km/h) stay inside
this module. Headings and courses are true, clockwise from north, in degrees, as NMEA sends them.

One GNSS epoch is one UDP datagram: the epoch's sentences, each terminated by ``\\r\\n``
(:func:`epoch_datagram`, :func:`parse_epoch_datagram`).

Precision written by the generators (the round trip through :func:`parse_sentence` is exact to
these): latitude/longitude 1e-7 arc-minutes (about 0.2 mm), height 1 mm, time 1 ms, speed 0.001 kn,
course and heading 0.01 deg.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence, Union

from transport.gnss_fix import QUALITY_OF_GGA, QUALITY_OF_RMC_MODE, FixQuality, GnssFix, TimeBase


GNSS_TALKERS = frozenset({"GP", "GL", "GA", "GB", "BD", "GQ", "QZ", "GI", "GN"})
HEADING_TALKERS = GNSS_TALKERS | {"HE", "IN"}
SENTENCE_TYPES = ("GGA", "RMC", "VTG", "HDT", "THS")

KNOT_MPS = 1852.0 / 3600.0
# Longest sentence NMEA 0183 allows is 82 characters; receivers exceed it (high-precision GGA),
# so the parser only refuses lines that cannot be a sentence at all.
MAX_SENTENCE_CHARS = 255


class NmeaError(ValueError):
    """A line that is not a usable sentence. ``kind`` says why, the message says where.

    kinds: ``no_start`` (no leading ``$``), ``truncated`` (no ``*hh`` checksum), ``checksum``
    (mismatch; the message gives expected and got), ``talker`` (unknown talker for the type),
    ``type`` (a well-formed sentence of a type this module does not read), ``fields`` (too few or
    malformed fields), ``number`` (a field that should be a number is not one).
    """

    def __init__(self, kind: str, message: str) -> None:
        self.kind = kind
        super().__init__(message)


@dataclass(frozen=True)
class GGA:
    """Fix data. ``quality`` is the raw GGA indicator: 0 none, 1 single, 2 DGPS, 3 PPS,
    4 RTK fixed, 5 RTK float, 6 estimated, 7 manual, 8 simulation."""

    talker: str
    time_s: float | None
    lat_deg: float | None
    lon_deg: float | None
    quality: int
    num_sats: int | None
    hdop: float | None
    altitude_msl_m: float | None
    geoid_sep_m: float | None
    age_s: float | None
    station_id: str


@dataclass(frozen=True)
class RMC:
    """Recommended minimum data. ``status`` is 'A' (valid) or 'V'; ``mode`` the NMEA 2.3 mode
    indicator (A autonomous, D differential, R RTK fixed, F RTK float, E estimated, N none, ...)
    or '' when the sender is older; ``date`` is (year, month, day) or None."""

    talker: str
    time_s: float | None
    status: str
    lat_deg: float | None
    lon_deg: float | None
    speed_mps: float | None
    course_deg: float | None
    date: tuple[int, int, int] | None
    mode: str


@dataclass(frozen=True)
class VTG:
    """Course and speed over ground (true course; speed from the km/h field, else the knots field)."""

    talker: str
    course_deg: float | None
    speed_mps: float | None
    mode: str


@dataclass(frozen=True)
class HDT:
    """True heading, clockwise from north."""

    talker: str
    heading_deg: float | None


@dataclass(frozen=True)
class THS:
    """True heading and status: A autonomous, E estimated, M manual, S simulator, V invalid."""

    talker: str
    heading_deg: float | None
    mode: str


Sentence = Union[GGA, RMC, VTG, HDT, THS]


def checksum(body: str | bytes) -> int:
    """XOR of every byte of ``body`` (the text between ``$`` and ``*``, both excluded)."""
    data = body.encode("ascii") if isinstance(body, str) else body
    value = 0
    for byte in data:
        value ^= byte
    return value


def make_sentence(body: str) -> str:
    """``$body*hh`` with its checksum, without line terminator."""
    return f"${body}*{checksum(body):02X}"


# --- parsing ---------------------------------------------------------------------------------

def _number(text: str, name: str, stype: str) -> float | None:
    if text == "":
        return None
    try:
        value = float(text)
    except ValueError:
        raise NmeaError("number", f"{stype}: field {name} is not a number: {text!r}") from None
    if not math.isfinite(value):
        raise NmeaError("number", f"{stype}: field {name} is not finite: {text!r}")
    return value


def _integer(text: str, name: str, stype: str) -> int | None:
    if text == "":
        return None
    if not text.isdigit():
        raise NmeaError("number", f"{stype}: field {name} is not an integer: {text!r}")
    return int(text)


def _time(text: str, stype: str) -> float | None:
    """hhmmss[.sss] -> seconds of the day."""
    if text == "":
        return None
    if len(text) < 6 or not text[:6].isdigit():
        raise NmeaError("number", f"{stype}: bad time {text!r}")
    hh, mm = int(text[0:2]), int(text[2:4])
    ss = _number(text[4:], "time", stype)
    if hh > 23 or mm > 59 or ss is None or not 0.0 <= ss < 61.0:  # 60.x is a leap second
        raise NmeaError("number", f"{stype}: time out of range {text!r}")
    return hh * 3600.0 + mm * 60.0 + ss


def _angle(value_text: str, hemi: str, degree_digits: int, name: str, stype: str) -> float | None:
    """(d)ddmm.mmmm + hemisphere -> signed degrees."""
    if value_text == "" and hemi == "":
        return None
    positive, negative = ("N", "S") if degree_digits == 2 else ("E", "W")
    if hemi not in (positive, negative):
        raise NmeaError("fields", f"{stype}: {name} hemisphere {hemi!r} is not {positive}/{negative}")
    if value_text == "":
        raise NmeaError("fields", f"{stype}: {name} missing")
    head = value_text.split(".")[0]
    if len(head) != degree_digits + 2 or not head.isdigit():
        raise NmeaError("number", f"{stype}: bad {name} {value_text!r}")
    degrees = int(value_text[:degree_digits])
    minutes = _number(value_text[degree_digits:], name, stype)
    assert minutes is not None
    if minutes >= 60.0:
        raise NmeaError("number", f"{stype}: {name} minutes >= 60 in {value_text!r}")
    value = degrees + minutes / 60.0
    if value > (90.0 if degree_digits == 2 else 180.0):
        raise NmeaError("number", f"{stype}: {name} out of range {value_text!r}")
    return -value if hemi == negative else value


def _need(fields: list[str], count: int, stype: str) -> None:
    if len(fields) < count:
        raise NmeaError("fields", f"{stype}: {len(fields)} fields, at least {count} expected")


def _parse_gga(talker: str, f: list[str]) -> GGA:
    _need(f, 14, "GGA")
    quality = _integer(f[5], "quality", "GGA")
    if quality is None or quality > 8:
        raise NmeaError("fields", f"GGA: quality {f[5]!r} is not 0..8")
    lat = _angle(f[1], f[2], 2, "latitude", "GGA")
    lon = _angle(f[3], f[4], 3, "longitude", "GGA")
    if quality > 0 and (lat is None or lon is None):
        raise NmeaError("fields", f"GGA: quality {quality} without a position")
    if f[9] not in ("M", "") or f[11] not in ("M", ""):
        raise NmeaError("fields", "GGA: altitude units are not M")
    return GGA(talker, _time(f[0], "GGA"), lat, lon, quality, _integer(f[6], "satellites", "GGA"),
               _number(f[7], "hdop", "GGA"), _number(f[8], "altitude", "GGA"),
               _number(f[10], "geoid separation", "GGA"), _number(f[12], "age", "GGA"),
               f[13])


def _parse_date(text: str) -> tuple[int, int, int] | None:
    if text == "":
        return None
    if len(text) != 6 or not text.isdigit():
        raise NmeaError("number", f"RMC: bad date {text!r}")
    day, month, yy = int(text[0:2]), int(text[2:4]), int(text[4:6])
    if not (1 <= day <= 31 and 1 <= month <= 12):
        raise NmeaError("number", f"RMC: date out of range {text!r}")
    # NMEA has two-digit years; GNSS receivers postdate 1980.
    return (2000 + yy if yy < 80 else 1900 + yy, month, day)


def _parse_rmc(talker: str, f: list[str]) -> RMC:
    _need(f, 11, "RMC")
    if f[1] not in ("A", "V"):
        raise NmeaError("fields", f"RMC: status {f[1]!r} is not A/V")
    knots = _number(f[6], "speed", "RMC")
    return RMC(talker, _time(f[0], "RMC"), f[1], _angle(f[2], f[3], 2, "latitude", "RMC"),
               _angle(f[4], f[5], 3, "longitude", "RMC"), None if knots is None else knots * KNOT_MPS,
               _number(f[7], "course", "RMC"), _parse_date(f[8]), f[11] if len(f) > 11 else "")


def _parse_vtg(talker: str, f: list[str]) -> VTG:
    _need(f, 8, "VTG")
    if f[1] not in ("T", "") or f[5] not in ("N", "") or f[7] not in ("K", ""):
        raise NmeaError("fields", "VTG: unit letters are not T, N, K")
    course = _number(f[0], "course", "VTG")
    knots = _number(f[4], "speed knots", "VTG")
    kmh = _number(f[6], "speed km/h", "VTG")
    speed = kmh / 3.6 if kmh is not None else (None if knots is None else knots * KNOT_MPS)
    return VTG(talker, course, speed, f[8] if len(f) > 8 else "")


def _heading(text: str, stype: str) -> float | None:
    value = _number(text, "heading", stype)
    if value is not None and not 0.0 <= value <= 360.0:
        raise NmeaError("number", f"{stype}: heading {text!r} outside 0..360")
    return value


def _parse_hdt(talker: str, f: list[str]) -> HDT:
    _need(f, 2, "HDT")
    if f[1] != "T":
        raise NmeaError("fields", f"HDT: reference {f[1]!r} is not T")
    return HDT(talker, _heading(f[0], "HDT"))


def _parse_ths(talker: str, f: list[str]) -> THS:
    _need(f, 2, "THS")
    if f[1] not in ("A", "E", "M", "S", "V"):
        raise NmeaError("fields", f"THS: mode {f[1]!r} is not one of A E M S V")
    return THS(talker, _heading(f[0], "THS"), f[1])


_PARSERS = {"GGA": _parse_gga, "RMC": _parse_rmc, "VTG": _parse_vtg, "HDT": _parse_hdt, "THS": _parse_ths}


def parse_sentence(line: str | bytes) -> Sentence:
    """Parse one sentence (a trailing ``\\r\\n`` is allowed). Raises :class:`NmeaError`."""
    data = line.encode("latin-1", "replace") if isinstance(line, str) else bytes(line)
    data = data.rstrip(b"\r\n")
    if not data.startswith(b"$"):
        raise NmeaError("no_start", "not an NMEA sentence: no leading '$'")
    if len(data) > MAX_SENTENCE_CHARS:
        raise NmeaError("fields", f"sentence of {len(data)} characters is too long")
    star = data.rfind(b"*")
    if star < 0 or len(data) - star < 3:
        raise NmeaError("truncated", "truncated sentence: no '*hh' checksum")
    body, tail = data[1:star], data[star + 1:]
    try:
        got = int(tail.decode("ascii"), 16) if len(tail) == 2 else -1
    except (UnicodeDecodeError, ValueError):
        got = -1
    if got < 0:
        raise NmeaError("truncated", f"malformed checksum field {tail!r}")
    expected = checksum(body)
    if got != expected:
        raise NmeaError("checksum", f"bad checksum: expected {expected:02X}, got {got:02X}")
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise NmeaError("fields", "non-ASCII bytes in the sentence") from None
    if not text.isprintable() or "$" in text or "*" in text:
        raise NmeaError("fields", "reserved or control characters in the sentence")
    address, _, rest = text.partition(",")
    if len(address) != 5 or not address.isalpha() or not address.isupper():
        raise NmeaError("type", f"unknown sentence address {address!r}")
    talker, stype = address[:2], address[2:]
    if stype not in _PARSERS:
        raise NmeaError("type", f"unsupported sentence type {address!r}")
    allowed = HEADING_TALKERS if stype in ("HDT", "THS") else GNSS_TALKERS
    if talker not in allowed:
        raise NmeaError("talker", f"unknown talker {talker!r} for {stype}")
    return _PARSERS[stype](talker, rest.split(","))


# --- generation ------------------------------------------------------------------------------

def _fmt_time(time_s: float) -> str:
    ms = int(round(time_s * 1000.0)) % 86_400_000
    hh, rem = divmod(ms, 3_600_000)
    mm, rem = divmod(rem, 60_000)
    return f"{hh:02d}{mm:02d}{rem // 1000:02d}.{rem % 1000:03d}"


def _fmt_angle(value: float, degree_digits: int) -> tuple[str, str]:
    hemi = ("N" if value >= 0 else "S") if degree_digits == 2 else ("E" if value >= 0 else "W")
    # Work in integer units of 1e-7 arc-minutes so that rounding never produces 60.0000000 minutes.
    units = int(round(abs(value) * 60.0 * 1e7))
    degrees, minute_units = divmod(units, 60 * 10**7)
    minutes, frac = divmod(minute_units, 10**7)
    return f"{degrees:0{degree_digits}d}{minutes:02d}.{frac:07d}", hemi


def _opt(value: float | None, fmt: str) -> str:
    return "" if value is None else format(value, fmt)


def _check_fix(fix: GnssFix) -> None:
    if not (-90.0 <= fix.lat_deg <= 90.0 and -180.0 <= fix.lon_deg <= 180.0):
        raise ValueError(f"position out of range: {fix.lat_deg}, {fix.lon_deg}")


def gga(fix: GnssFix, *, talker: str = "GN", num_sats: int | None = None, hdop: float | None = None,
        geoid_sep_m: float | None = None, age_s: float | None = None, station_id: str = "") -> str:
    """GGA from ``fix``: altitude = ``fix.height_m - geoid_sep_m`` (GGA splits the ellipsoidal
    height into MSL altitude and geoid separation). Satellites, HDOP and the geoid separation are
    the arguments, else the fix's own; a field that neither has is left empty, never invented (a
    fix without a geoid separation writes its ellipsoidal height as the altitude with separation
    0, as receivers without a geoid model do). ``fix.t_s`` is written as the UTC time of day."""
    _check_fix(fix)
    lat, ns = _fmt_angle(fix.lat_deg, 2)
    lon, ew = _fmt_angle(fix.lon_deg, 3)
    num_sats = fix.num_sats if num_sats is None else num_sats
    hdop = fix.hdop if hdop is None else hdop
    sep = (fix.geoid_sep_m if geoid_sep_m is None else geoid_sep_m) or 0.0
    if fix.height_m is None:
        altitude = sep_text = ""
    else:
        altitude, sep_text = f"{fix.height_m - sep:.3f}", f"{sep:.3f}"
    body = (f"{talker}GGA,{_fmt_time(fix.t_s)},{lat},{ns},{lon},{ew},{fix.quality.gga_indicator},"
            f"{_opt(num_sats, '02d')},{_opt(hdop, '.1f')},{altitude},M,{sep_text},M,"
            f"{_opt(age_s, '.1f')},{station_id}")
    return make_sentence(body)


def rmc(fix: GnssFix, *, talker: str = "GN", date: tuple[int, int, int] | None = None) -> str:
    """RMC (NMEA 4.1 layout with mode and navigational status) from ``fix``; the date is ``date``,
    else the fix's ``utc_date`` (gpsd takes no time from GGA until an RMC or ZDA gave a year)."""
    _check_fix(fix)
    date = fix.utc_date if date is None else date
    lat, ns = _fmt_angle(fix.lat_deg, 2)
    lon, ew = _fmt_angle(fix.lon_deg, 3)
    status = "A" if fix.quality.gga_indicator > 0 else "V"
    speed = None if fix.speed_mps is None else fix.speed_mps / KNOT_MPS
    date_text = "" if date is None else f"{date[2]:02d}{date[1]:02d}{date[0] % 100:02d}"
    body = (f"{talker}RMC,{_fmt_time(fix.t_s)},{status},{lat},{ns},{lon},{ew},{_opt(speed, '.3f')},"
            f"{_opt(fix.course_deg, '.2f')},{date_text},,,{fix.quality.rmc_mode},"
            f"{'V' if status == 'V' else 'S'}")
    return make_sentence(body)


def vtg(fix: GnssFix, *, talker: str = "GN") -> str:
    """VTG from ``fix`` (true course; speed in knots and km/h)."""
    knots = None if fix.speed_mps is None else fix.speed_mps / KNOT_MPS
    kmh = None if fix.speed_mps is None else fix.speed_mps * 3.6
    body = (f"{talker}VTG,{_opt(fix.course_deg, '.2f')},T,,M,{_opt(knots, '.3f')},N,"
            f"{_opt(kmh, '.3f')},K,{fix.quality.rmc_mode}")
    return make_sentence(body)


def hdt(fix: GnssFix, *, talker: str = "GN") -> str:
    """HDT from ``fix.heading_deg`` (true, clockwise from north). Raises ValueError without one."""
    if fix.heading_deg is None:
        raise ValueError("fix has no heading")
    return make_sentence(f"{talker}HDT,{fix.heading_deg % 360.0:.2f},T")


def epoch_sentences(fix: GnssFix, *, talker: str = "GN", date: tuple[int, int, int] | None = None,
                    geoid_sep_m: float | None = None) -> list[str]:
    """The epoch as sent on the link: RMC, GGA, then VTG when the fix has speed or course, HDT
    when it has a heading. RMC first, as u-blox receivers send it: its date lets gpsd time the
    epoch's first report too."""
    out = [rmc(fix, talker=talker, date=date), gga(fix, talker=talker, geoid_sep_m=geoid_sep_m)]
    if fix.speed_mps is not None or fix.course_deg is not None:
        out.append(vtg(fix, talker=talker))
    if fix.heading_deg is not None:
        out.append(hdt(fix, talker=talker))
    return out


def epoch_datagram(fix: GnssFix, **options) -> bytes:
    """One epoch, one datagram payload: the sentences of :func:`epoch_sentences`, each ending
    in ``\\r\\n``. ``options`` go to :func:`epoch_sentences`."""
    return "".join(s + "\r\n" for s in epoch_sentences(fix, **options)).encode("ascii")


def parse_epoch_datagram(payload: bytes) -> GnssFix:
    """Inverse of :func:`epoch_datagram`: the fix the datagram carries. Raises :class:`NmeaError`
    if any sentence is damaged or the datagram holds no position or more than one epoch."""

    lines = [line for line in payload.split(b"\n") if line.strip(b"\r")]
    if not lines:
        raise NmeaError("fields", "empty datagram")
    sentences = [parse_sentence(line) for line in lines]
    times = {s.time_s for s in sentences if isinstance(s, (GGA, RMC)) and s.time_s is not None}
    if len(times) > 1:
        raise NmeaError("fields", f"datagram holds {len(times)} epochs, one expected")
    fix = fix_from_sentences(sentences, index=0)
    if fix is None:
        raise NmeaError("fields", "datagram holds no position")
    return fix


def fix_from_sentences(sentences: Sequence[Sentence], index: int,
                       day_offset_s: float = 0.0) -> GnssFix | None:
    """Combine the sentences of one epoch. Position, height and quality from the first GGA
    with a position, else from the first valid RMC (no height); speed and course from RMC,
    else VTG; heading from HDT, else THS (unless its mode is V). None without a position or when
    the quality maps to NONE."""
    gga = next((s for s in sentences if isinstance(s, GGA) and s.lat_deg is not None
                and s.quality > 0), None)
    rmc = next((s for s in sentences if isinstance(s, RMC)), None)
    vtg = next((s for s in sentences if isinstance(s, VTG)), None)
    hdt = next((s for s in sentences if isinstance(s, HDT) and s.heading_deg is not None), None)
    ths = next((s for s in sentences if isinstance(s, THS) and s.heading_deg is not None
                and s.mode != "V"), None)
    if gga is not None:
        if gga.time_s is None:
            return None
        t, lat, lon = gga.time_s, gga.lat_deg, gga.lon_deg
        height = None if gga.altitude_msl_m is None else gga.altitude_msl_m + (gga.geoid_sep_m or 0.0)
        quality = QUALITY_OF_GGA[gga.quality]
    elif rmc is not None and rmc.status == "A" and rmc.lat_deg is not None and rmc.lon_deg is not None \
            and rmc.time_s is not None:
        t, lat, lon, height = rmc.time_s, rmc.lat_deg, rmc.lon_deg, None
        quality = QUALITY_OF_RMC_MODE.get(rmc.mode, FixQuality.NONE) if rmc.mode else FixQuality.SINGLE
    else:
        return None
    if quality is FixQuality.NONE:  # estimated, manual or simulated: not a GNSS fix to replay
        return None
    assert lat is not None and lon is not None
    speed = course = None
    if rmc is not None and rmc.status == "A":
        speed, course = rmc.speed_mps, rmc.course_deg
    if vtg is not None:
        speed = vtg.speed_mps if speed is None else speed
        course = vtg.course_deg if course is None else course
    heading = hdt.heading_deg if hdt is not None else (ths.heading_deg if ths is not None else None)
    return GnssFix(t + day_offset_s, lat, lon, height, quality, speed, course, heading, index,
                   TimeBase.UTC_TIME_OF_DAY, utc_date=rmc.date if rmc is not None else None,
                   num_sats=gga.num_sats if gga is not None else None,
                   hdop=gga.hdop if gga is not None else None,
                   geoid_sep_m=gga.geoid_sep_m if gga is not None and gga.altitude_msl_m is not None else None)
