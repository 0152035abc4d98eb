"""Bad input never crashes a GNSS reader: random, bit-flipped and resealed NMEA, RTKLIB and UBX.

Each reader either returns fixes with every input line (or UBX frame) accounted for in exactly
one of its counters, or (one sentence / one datagram) raises ``NmeaError``; nothing else.
Resealed inputs get a fresh, correct checksum after the mutation, so the parsers' field checks
are fuzzed, not only their checksum checks.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from hypothesis import HealthCheck, given, settings, strategies as st

from transport import nmea
from transport.gnss_fix import FixQuality, GnssFix
from transport.gnss_trace import ReadStats, parse_nmea_lines, parse_ubx_bytes, read_rtklib_pos, ubx_checksum

EXAMPLES = int(os.environ.get("RIG_FUZZ_EXAMPLES", "400"))
DATA = Path(__file__).resolve().parents[1] / "gnss" / "data"
NMEA_LINES = [line for line in (DATA / "gpsd_nmea-rtk.log").read_bytes().split(b"\n")
              if line.startswith(b"$")][:400]
POS_LINES = (DATA / "rtklib-py_demo5_b34f_f.pos").read_bytes().split(b"\n")[:200]
UBX = (DATA / "gnss_imu_walk_0827_gnss_1730.ubx").read_bytes()[:20000]
COUNTERS = ("skipped_non_nmea", "comments", "bad_checksum", "truncated", "bad_fields", "unsupported")


def _check_fixes(fixes: list[GnssFix]) -> None:
    for f in fixes:
        assert math.isfinite(f.t_s) and -90.0 <= f.lat_deg <= 90.0 and -180.0 <= f.lon_deg <= 180.0
        assert isinstance(f.quality, FixQuality) and f.quality != FixQuality.NONE
        for v in (f.height_m, f.speed_mps, f.course_deg, f.heading_deg):
            assert v is None or math.isfinite(v)


def _check_line_accounting(stats: ReadStats) -> None:
    """Lines that made no fix are each counted once (epochs group several NMEA lines)."""
    assert all(getattr(stats, c) >= 0 for c in COUNTERS)
    assert sum(getattr(stats, c) for c in COUNTERS) <= stats.lines


def _reseal(line: bytes) -> bytes:
    """``line`` with the checksum recomputed over whatever its body now is."""
    body = line[1:line.rfind(b"*")] if b"*" in line else line[1:]
    return b"$" + body + b"*%02X" % nmea.checksum(body)


flip = st.tuples(st.integers(0, 10**6), st.integers(0, 7))


def _flip(data: bytes, flips) -> bytes:
    b = bytearray(data)
    for pos, bit in flips:
        if b:
            b[pos % len(b)] ^= 1 << bit
    return bytes(b)


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.binary(max_size=120))
def test_nmea_sentence_parser_on_random_bytes(data):
    for line in (data, b"$" + data, _reseal(b"$" + data)):
        try:
            nmea.parse_sentence(line)
        except nmea.NmeaError:
            pass


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.sampled_from(NMEA_LINES), st.lists(flip, min_size=1, max_size=3), st.booleans())
def test_nmea_sentence_parser_on_bit_flipped_real_sentences(line, flips, reseal):
    bad = _flip(line, flips)
    if reseal and bad.startswith(b"$"):
        bad = _reseal(bad)
    try:
        s = nmea.parse_sentence(bad)
    except nmea.NmeaError as exc:
        assert exc.kind in ("no_start", "truncated", "checksum", "type", "talker", "fields", "number")
    else:
        for v in vars(s).values():
            assert not isinstance(v, float) or math.isfinite(v)


field_edit = st.one_of(st.just(""), st.text("0123456789.-+NSEWAVM", max_size=12),
                       st.text(max_size=6), st.sampled_from(["nan", "inf", "-0", "1e999", "99999999"]))


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.sampled_from(NMEA_LINES), st.lists(st.tuples(st.integers(0, 20), field_edit), min_size=1, max_size=4),
       st.integers(-3, 3))
def test_nmea_field_mutations_resealed(line, edits, drop_or_add):
    """Fields replaced by junk, dropped or appended, with a valid checksum: only NmeaError."""
    body = line[1:line.rfind(b"*")].decode("ascii")
    fields = body.split(",")
    for i, value in edits:
        fields[i % len(fields)] = value
    if drop_or_add < 0:
        fields = fields[:max(1, len(fields) + drop_or_add)]
    else:
        fields += [""] * drop_or_add
    text = ",".join(fields).encode("ascii", "replace")
    try:
        nmea.parse_sentence(_reseal(b"$" + text))
    except nmea.NmeaError:
        pass


@settings(max_examples=EXAMPLES // 2, deadline=None)
@given(st.lists(st.one_of(st.sampled_from(NMEA_LINES), st.binary(max_size=80)), max_size=60),
       st.lists(flip, max_size=20))
def test_nmea_log_reader_on_mixed_garbage(lines, flips):
    joined = _flip(b"\n".join(lines), flips)
    fixes, stats = parse_nmea_lines(joined.split(b"\n"))
    assert stats.lines == len(joined.split(b"\n"))
    assert stats.fixes == len(fixes)
    _check_line_accounting(stats)
    _check_fixes(fixes)


@settings(max_examples=EXAMPLES // 2, deadline=None)
@given(st.lists(st.sampled_from(NMEA_LINES[:40]), min_size=1, max_size=6), st.lists(flip, max_size=4),
       st.booleans())
def test_nmea_epoch_datagram_on_damaged_payloads(lines, flips, reseal):
    payload = _flip(b"\r\n".join(lines) + b"\r\n", flips)
    if reseal:
        payload = b"\r\n".join(_reseal(x) if x.startswith(b"$") else x for x in payload.split(b"\r\n"))
    try:
        fix = nmea.parse_epoch_datagram(payload)
    except nmea.NmeaError:
        pass
    else:
        _check_fixes([fix])


@settings(max_examples=EXAMPLES // 2, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(flip, min_size=1, max_size=30), st.integers(0, 200), st.lists(st.binary(max_size=60), max_size=5))
def test_rtklib_reader_on_corrupted_copies(tmp_path, flips, cut_line, junk_lines):
    lines = list(POS_LINES)
    lines = lines[:len(lines) - cut_line % 20] + junk_lines
    data = _flip(b"\n".join(lines), flips)
    path = tmp_path / "fuzz.pos"
    path.write_bytes(data)
    fixes, stats = read_rtklib_pos(path)
    assert stats.fixes == len(fixes)
    assert sum(getattr(stats, c) for c in COUNTERS) + stats.no_position + stats.fixes == stats.lines
    _check_fixes(fixes)


@settings(max_examples=EXAMPLES // 2, deadline=None)
@given(st.binary(max_size=400))
def test_ubx_reader_on_random_bytes(data):
    fixes, stats = parse_ubx_bytes(b"\xb5\x62" + data)
    assert stats.fixes == len(fixes)
    _check_fixes(fixes)


def _ubx_frames(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of the valid frames in ``data``."""
    frames, pos = [], data.find(b"\xb5\x62")
    while 0 <= pos and pos + 8 <= len(data):
        length = int.from_bytes(data[pos + 4:pos + 6], "little")
        end = pos + 8 + length
        if end <= len(data) and ubx_checksum(data[pos + 2:end - 2]) == data[end - 2:end]:
            frames.append((pos, end))
            pos = data.find(b"\xb5\x62", end)
        else:
            pos = data.find(b"\xb5\x62", pos + 1)
    return frames


UBX_FRAMES = _ubx_frames(UBX)


@settings(max_examples=EXAMPLES // 2, deadline=None)
@given(st.lists(flip, min_size=1, max_size=10), st.integers(0, 20000), st.booleans())
def test_ubx_reader_on_bit_flipped_and_truncated_logs(flips, cut, reseal):
    data = bytearray(_flip(UBX, flips)[:len(UBX) - cut])
    if reseal:  # recompute every frame's checksum so the payload decoder sees the flipped values
        for start, end in UBX_FRAMES:
            if end <= len(data):
                data[end - 2:end] = ubx_checksum(bytes(data[start + 2:end - 2]))
    fixes, stats = parse_ubx_bytes(bytes(data))
    assert stats.fixes == len(fixes)
    assert stats.fixes <= len(UBX_FRAMES)
    _check_fixes(fixes)


def test_the_fuzzed_ubx_log_has_frames_and_fixes():
    """The fuzz inputs are real: the undamaged slice decodes to fixes."""
    fixes, _ = parse_ubx_bytes(UBX)
    assert len(UBX_FRAMES) > 10 and len(fixes) > 5
