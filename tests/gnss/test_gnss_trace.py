"""Trace readers on the real recordings (counts checked against counting done here, independently of
the readers) and on damaged copies made here: damage is counted and skipped, never raised."""
import random
import re
import struct
from pathlib import Path

import pytest

from transport import gnss_trace as gt
from transport import nmea
from transport.gnss_fix import FixQuality, TimeBase

DATA = Path(__file__).parent / "data"
POS = DATA / "rtklib-py_demo5_b34f_f.pos"
NAVSAT = DATA / "nmea_navsat_driver_test_nmea.log"
GPSD_RTK = DATA / "gpsd_nmea-rtk.log"
SKYTRAQ = DATA / "gpsd_skytraq-PX1172RH_DS.log"
M8P = DATA / "gpsd_ublox-neo-m8p.log"
WALK = DATA / "gnss_imu_walk_0827_gnss_1730.ubx"
GGA_DIGIT = {1: FixQuality.SINGLE, 2: FixQuality.DGPS, 4: FixQuality.RTK_FIXED, 5: FixQuality.RTK_FLOAT}
GGA_RE = re.compile(r"^\$G[A-Z]GGA,(\d{6}\.\d+),[^,]*,[NS],[^,]*,[EW],(\d),")


# --- independent reference counting ------------------------------------------------------------

def _text_lines(path):
    return path.read_bytes().decode("latin-1").split("\n")[:-1]


def _gga_epochs(lines):
    """{time text: quality digit} of the first GGA of each time, by regular expression."""
    out = {}
    for line in lines:
        m = GGA_RE.match(line)
        if m and m.group(2) != "0":
            out.setdefault(m.group(1), int(m.group(2)))
    return out


def _hms(text):
    return int(text[:2]) * 3600 + int(text[2:4]) * 60 + float(text[4:])


def _fletcher(body):
    a = b = 0
    for x in body:
        a = (a + x) % 256
        b = (b + a) % 256
    return bytes([a, b])


def _nav_pvt_frames(data):
    """(offset, iTOW ms, lat, lon, height mm, flags, gSpeed, headMot) of every NAV-PVT frame with a
    valid checksum, found by scanning for its 6-byte header and decoded with struct here."""
    out, pos = [], data.find(b"\xb5\x62\x01\x07\x5c\x00")
    while pos >= 0:
        end = pos + 6 + 92 + 2
        if end <= len(data) and _fletcher(data[pos + 2:end - 2]) == data[end - 2:end]:
            p = data[pos + 6:pos + 6 + 92]
            itow, = struct.unpack_from("<I", p, 0)
            flags = p[21]
            lon, lat, height = struct.unpack_from("<iii", p, 24)
            gspeed, headmot = struct.unpack_from("<ii", p, 60)
            out.append((pos, itow, lat * 1e-7, lon * 1e-7, height, flags, gspeed, headmot * 1e-5))
        pos = data.find(b"\xb5\x62\x01\x07\x5c\x00", pos + 1)
    return out


# --- NMEA logs ---------------------------------------------------------------------------------

@pytest.mark.parametrize("path", [NAVSAT, GPSD_RTK, SKYTRAQ])
def test_nmea_logs_counted_independently(path):
    lines = _text_lines(path)
    fixes, stats = gt.read_nmea_log(path)
    epochs = _gga_epochs(lines)
    assert stats.lines == len(lines)
    assert stats.skipped_non_nmea == sum(1 for ln in lines if ln.strip() and not ln.startswith("$"))
    assert stats.comments == sum(1 for ln in lines if not ln.strip())
    supported = sum(1 for ln in lines if re.match(r"^\$[A-Z]{2}(GGA|RMC|VTG|HDT|THS),", ln))
    assert stats.unsupported == sum(1 for ln in lines if ln.startswith("$")) - supported
    assert stats.bad_checksum == stats.truncated == stats.bad_fields == stats.no_position == 0
    assert stats.fixes == len(fixes) == len(epochs)
    assert [f.t_s for f in fixes] == [_hms(t) for t in epochs]
    assert [f.quality for f in fixes] == [GGA_DIGIT[q] for q in epochs.values()]
    assert all(f.time_base is TimeBase.UTC_TIME_OF_DAY and f.height_m is not None for f in fixes)
    assert all(b.t_s > a.t_s for a, b in zip(fixes, fixes[1:]))
    for f in fixes:  # index points at the epoch's first sentence
        assert _hms(lines[f.index].split(",")[1]) == f.t_s


def test_navsat_log_is_rtk_fixed_with_ellipsoidal_height():
    fixes, _ = gt.read_nmea_log(NAVSAT)
    assert len(fixes) == 120 and {f.quality for f in fixes} == {FixQuality.RTK_FIXED}
    first = fixes[0]  # GGA 419.166 m MSL + 47.535 m geoid separation
    assert first.height_m == pytest.approx(419.166 + 47.535, abs=1e-9)
    assert first.speed_mps == pytest.approx(0.011 * 1852 / 3600, rel=1e-12) and first.course_deg is None


def test_gpsd_rtk_log_goes_from_dgps_to_rtk_fixed():
    fixes, _ = gt.read_nmea_log(GPSD_RTK)
    q = [f.quality for f in fixes]
    assert q[0] is FixQuality.DGPS and q[-1] is FixQuality.RTK_FIXED
    first_fixed = q.index(FixQuality.RTK_FIXED)
    assert set(q[:first_fixed]) == {FixQuality.DGPS}
    assert fixes[0].course_deg == 124.888


def test_skytraq_heading_from_hdt_and_ths():
    lines = _text_lines(SKYTRAQ)
    hdt = [float(ln.split(",")[1].split("*")[0]) for ln in lines if ln.startswith("$GNHDT")]
    fixes, stats = gt.read_nmea_log(SKYTRAQ)
    assert [f.heading_deg for f in fixes] == hdt and len(hdt) == 9
    assert {f.quality for f in fixes} == {FixQuality.RTK_FLOAT}
    assert all(f.course_deg == 171.0 and f.speed_mps == 0.0 for f in fixes)  # from RMC
    # Without the HDT lines the THS heading is used.
    no_hdt = [ln.encode() for ln in lines if not ln.startswith("$GNHDT")]
    fixes2, _ = gt.parse_nmea_lines(no_hdt)
    ths = [float(ln.split(",")[1]) for ln in lines if ln.startswith("$GNTHS")]
    assert [f.heading_deg for f in fixes2] == ths


def _recheck(body):
    return f"${body}*{nmea.checksum(body):02X}"


def _corrupt(line, how, rng):
    body = line[1:line.rindex("*")]
    if how == "checksum":
        i = rng.randrange(7, len(body))
        repl = "7" if body[i] != "7" else "8"
        return "$" + body[:i] + repl + body[i + 1:] + line[line.rindex("*"):]
    if how == "truncated":
        return line[:rng.randrange(8, line.rindex("*"))]
    if how == "talker":
        return _recheck("XX" + body[2:])
    if how == "fields":
        return _recheck(",".join(body.split(",")[:6]))
    if how == "number":
        f = body.split(",")
        f[2] = f[2][:3] + "#" + f[2][4:]
        return _recheck(",".join(f))
    if how == "inserted":
        junk = bytes(rng.choice([b for b in range(256) if b not in (10, 13, 42)]) for _ in range(5))
        i = rng.randrange(7, len(line) - 3)
        return line[:i] + junk.decode("latin-1") + line[i:]
    if how == "appended":
        return line + "".join(chr(rng.choice([b for b in range(128, 256)])) for _ in range(4))
    raise AssertionError(how)


KIND_FIELD = {"checksum": "bad_checksum", "truncated": "truncated", "talker": "bad_fields",
              "fields": "bad_fields", "number": "bad_fields"}


@pytest.mark.parametrize("path", [NAVSAT, GPSD_RTK])
def test_corrupted_gga_lines_are_counted_and_the_epoch_falls_back_to_rmc(path, tmp_path):
    rng = random.Random(7)
    lines = _text_lines(path)
    gga_rows = [i for i, ln in enumerate(lines) if GGA_RE.match(ln)]
    hows = ["checksum", "truncated", "talker", "fields", "number", "inserted", "appended"] * 3
    chosen = rng.sample(gga_rows, len(hows))
    damaged = list(lines)
    for i, how in zip(chosen, hows):
        damaged[i] = _corrupt(lines[i], how, rng)
    out = tmp_path / "damaged.log"
    out.write_bytes("\n".join(damaged).encode("latin-1") + b"\n")

    fixes, stats = gt.read_nmea_log(out)
    clean, clean_stats = gt.read_nmea_log(path)
    for field in set(KIND_FIELD.values()):
        expected = sum(3 for how, f in KIND_FIELD.items() if f == field)
        got = getattr(stats, field)
        assert expected <= got <= expected + 6, field  # + the 6 randomly damaged ones, wherever they land
    rejected = stats.bad_checksum + stats.truncated + stats.bad_fields
    assert rejected == len(hows)
    # Every epoch still has its RMC, so none is lost; the damaged ones have no height.
    assert [f.t_s for f in fixes] == [f.t_s for f in clean]
    no_height = [f for f in fixes if f.height_m is None]
    assert len(no_height) == len(hows)
    # ... and start at their RMC, the epoch's first surviving sentence.
    damaged_times = sorted(_hms(lines[i].split(",")[1]) for i in chosen)
    assert sorted(f.t_s for f in no_height) == damaged_times
    for f in no_height:
        assert re.match(r"^\$G[A-Z]RMC,", lines[f.index]) and _hms(lines[f.index].split(",")[1]) == f.t_s


def test_random_garbage_between_lines_never_raises_and_loses_nothing(tmp_path):
    rng = random.Random(11)
    lines = _text_lines(SKYTRAQ)
    noisy = []
    for ln in lines:
        noisy.append(ln.encode("latin-1"))
        if rng.random() < 0.3:
            noisy.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60))))
    path = tmp_path / "noisy.log"
    path.write_bytes(b"\n".join(noisy) + b"\n")
    fixes, stats = gt.read_nmea_log(path)
    clean, _ = gt.read_nmea_log(SKYTRAQ)
    assert [(f.t_s, f.lat_deg, f.heading_deg) for f in fixes] == [(f.t_s, f.lat_deg, f.heading_deg) for f in clean]
    assert stats.lines > len(lines)


def test_nmea_time_unwraps_across_midnight():
    def line(t):
        return nmea.gga(gt.GnssFix(t, 10.0, 20.0, 5.0, FixQuality.SINGLE)).encode()
    fixes, stats = gt.parse_nmea_lines([line(86399.0), line(86399.5), line(0.0), line(0.5)])
    assert [f.t_s for f in fixes] == [86399.0, 86399.5, 86400.0, 86400.5]


# --- RTKLIB .pos -------------------------------------------------------------------------------

def test_pos_car_drive_counted_independently():
    lines = _text_lines(POS)
    data = [ln.split() for ln in lines if ln and not ln.startswith("%")]
    fixes, stats = gt.read_rtklib_pos(POS)
    assert stats.lines == len(lines) and stats.comments == sum(1 for ln in lines if ln.startswith("%"))
    assert stats.fixes == len(fixes) == len(data) == 4521
    assert stats.bad_fields == stats.no_position == 0
    q = [int(d[5]) for d in data]
    assert sum(f.quality is FixQuality.RTK_FIXED for f in fixes) == q.count(1)
    assert sum(f.quality is FixQuality.RTK_FLOAT for f in fixes) == q.count(2)
    assert 0.98 < q.count(1) / len(q) < 0.99
    assert [f.lat_deg for f in fixes] == [float(d[2]) for d in data]
    assert [f.height_m for f in fixes] == [float(d[4]) for d in data]
    assert fixes[0].t_s == 21 * 3600 + 28 * 60 + 42.0 and fixes[0].time_base is TimeBase.GPST_TIME_OF_DAY
    assert fixes[-1].t_s - fixes[0].t_s == 4520.0  # 21:28:42 .. 22:44:02 at 1 Hz


def test_pos_damaged_lines_are_counted(tmp_path):
    rng = random.Random(3)
    lines = _text_lines(POS)
    rows = [i for i, ln in enumerate(lines) if ln and not ln.startswith("%")]
    chosen = rng.sample(rows, 40)
    damaged = [ln.encode() for ln in lines]
    for k, i in enumerate(chosen):
        ln = lines[i]
        match k % 5:
            case 0: damaged[i] = ln[: len(ln) // 2].encode()                      # truncated
            case 1: damaged[i] = ln.replace(ln.split()[2], "4O.O97", 1).encode()  # bad number
            case 2: damaged[i] = ln.encode() + bytes([0x8F, 0x00, 0xFF])          # bytes appended
            case 3: damaged[i] = ln.encode()[:30] + b"\xde\xad" + ln.encode()[30:]  # bytes inserted
            case 4: damaged[i] = " ".join(ln.split()[:5] + ["7"] + ln.split()[6:]).encode()  # unknown Q
    path = tmp_path / "damaged.pos"
    path.write_bytes(b"\n".join(damaged) + b"\n")
    fixes, stats = gt.read_rtklib_pos(path)
    assert stats.bad_fields == 40 and stats.fixes == 4521 - 40
    bad_idx = set(chosen)
    clean, _ = gt.read_rtklib_pos(POS)
    assert [(f.index, f.lat_deg) for f in fixes] == [(f.index, f.lat_deg) for f in clean if f.index not in bad_idx]


def test_pos_week_tow_and_velocity_columns(tmp_path):
    text = ("%  GPST          latitude(deg) longitude(deg)  height(m)   Q  ns   sdn(m)   sde(m)   sdu(m)  "
            "sdne(m)  sdeu(m)  sdun(m) age(s)  ratio  vn(m/s)  ve(m/s)  vu(m/s)\n"
            "2137 604799.000   40.0 -105.0  1500.0   5  11   1 1 1 0 0 0 0.0 0.0  3.0  4.0  0.0\n"
            "2138      0.000   40.0 -105.0  1500.0   4  11   1 1 1 0 0 0 0.0 0.0  0.0 -2.0  0.0\n")
    path = tmp_path / "w.pos"
    path.write_text(text)
    fixes, stats = gt.read_trace(path)
    assert [f.t_s for f in fixes] == [604799.0, 604800.0]
    assert [f.quality for f in fixes] == [FixQuality.SINGLE, FixQuality.DGPS]
    assert fixes[0].speed_mps == pytest.approx(5.0) and fixes[0].course_deg == pytest.approx(53.130102354)
    assert fixes[1].course_deg == pytest.approx(270.0)
    assert fixes[0].time_base is TimeBase.GPST_TIME_OF_WEEK


# --- UBX ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("path", [M8P, WALK])
def test_ubx_nav_pvt_counted_and_decoded_independently(path):
    data = path.read_bytes()
    ref = _nav_pvt_frames(data)
    fixes, stats = gt.read_ubx(path)
    assert stats.fixes == len(fixes) == len(ref) and len(ref) > 50
    assert stats.bad_checksum == stats.bad_fields == 0
    for f, (off, itow, lat, lon, height, flags, gspeed, headmot) in zip(fixes, ref):
        assert f.index == off and f.t_s == itow / 1000.0 and f.time_base is TimeBase.GPST_TIME_OF_WEEK
        assert f.lat_deg == pytest.approx(lat, abs=1e-12) and f.lon_deg == pytest.approx(lon, abs=1e-12)
        assert f.height_m == pytest.approx(height / 1000.0, abs=1e-9)
        assert f.speed_mps == pytest.approx(gspeed / 1000.0) and f.course_deg == pytest.approx(headmot % 360)
        carr = flags >> 6
        expected = {2: FixQuality.RTK_FIXED, 1: FixQuality.RTK_FLOAT}.get(
            carr, FixQuality.DGPS if flags & 2 else FixQuality.SINGLE)
        assert f.quality is expected
        assert f.heading_deg is None  # neither receiver sets headVehValid


def test_m8p_counts_and_its_cut_off_last_frame():
    data = M8P.read_bytes()
    fixes, stats = gt.read_ubx(M8P)
    assert stats.truncated == 1 and data.rfind(b"\xb5\x62\x01\x07") + 100 > len(data)
    frames = 0
    pos = data.find(b"\xb5\x62")
    while pos >= 0 and pos + 8 <= len(data):
        length, = struct.unpack_from("<H", data, pos + 4)
        end = pos + 8 + length
        if end <= len(data) and _fletcher(data[pos + 2:end - 2]) == data[end - 2:end]:
            frames += 1
            pos = data.find(b"\xb5\x62", end)
        else:
            pos = data.find(b"\xb5\x62", pos + 1)
    assert frames == 484  # 59 epochs x 8 messages + 12 RXM-RTCM; the 60th NAV-PVT is cut off
    assert stats.fixes + stats.unsupported == frames and stats.lines == frames + 1
    assert {f.quality for f in fixes} == {FixQuality.SINGLE}


def test_walk_interleaved_nmea_is_skipped_and_agrees_with_nav_pvt():
    data = WALK.read_bytes()
    sentences = re.findall(rb"\$[A-Z]{5},[ -~]*\*[0-9A-F]{2}\r?\n", data)
    fixes, stats = gt.read_ubx(WALK)
    assert stats.skipped_non_nmea == len(sentences) == 2010
    gga = [s.decode() for s in sentences if s.startswith(b"$GNGGA")]
    digits = [int(s.split(",")[6]) for s in gga]
    assert len(gga) == len(fixes) == 536
    # The receiver's own GGA quality (4 fixed, 5 float) per epoch equals the NAV-PVT carrier solution.
    assert [GGA_DIGIT[d] for d in digits] == [f.quality for f in fixes]
    assert {FixQuality.RTK_FIXED, FixQuality.RTK_FLOAT} == set(f.quality for f in fixes)


def test_ubx_damage_is_counted_and_skipped(tmp_path):
    data = bytearray(WALK.read_bytes())
    ref = _nav_pvt_frames(bytes(data))
    clean, clean_stats = gt.read_ubx(WALK)
    rng = random.Random(5)
    flipped = rng.sample(range(len(ref)), 5)
    for k in flipped:  # one payload byte flipped in five NAV-PVT frames
        data[ref[k][0] + 6 + rng.randrange(92)] ^= 0x5A
    cut = ref[-1][0] + 50  # the last NAV-PVT cut in half, then random bytes follow
    tail = bytes(rng.randrange(256) for _ in range(300))
    junk = bytes(rng.randrange(256) for _ in range(1000))
    mid = ref[len(ref) // 2][0]
    damaged = bytes(data[:mid]) + junk + bytes(data[mid:cut]) + tail
    path = tmp_path / "damaged.ubx"
    path.write_bytes(damaged)
    fixes, stats = gt.read_ubx(path)
    assert stats.bad_checksum >= 6  # five flipped frames and the cut one (or it runs past the end)
    lost = {ref[k][1] for k in flipped} | {ref[-1][1]}
    assert [f.t_s for f in fixes] == [f.t_s for f in clean if f.t_s * 1000 not in lost]
    assert stats.skipped_bytes >= len(junk) // 2


def test_read_trace_picks_the_reader_by_content(tmp_path):
    for path, reader in [(POS, gt.read_rtklib_pos), (NAVSAT, gt.read_nmea_log), (SKYTRAQ, gt.read_nmea_log),
                         (M8P, gt.read_ubx), (WALK, gt.read_ubx)]:
        renamed = tmp_path / ("trace" + path.suffix.replace(".ubx", ".bin").replace(".pos", ".txt"))
        renamed.write_bytes(path.read_bytes())
        assert gt.read_trace(renamed) == reader(path), path.name


def test_empty_and_binary_garbage_files_give_no_fixes(tmp_path):
    empty = tmp_path / "empty.log"
    empty.write_bytes(b"")
    assert gt.read_trace(empty)[0] == []
    rng = random.Random(1)
    junk = tmp_path / "junk.bin"
    junk.write_bytes(bytes(rng.randrange(256) for _ in range(20000)))
    fixes, stats = gt.read_trace(junk)
    assert fixes == [] and stats.fixes == 0


def test_epochs_without_a_gnss_fix_are_counted_not_returned():
    def gga(q, t):
        return f"$GNGGA,{t},4846.4008666,N,00854.7249096,E,{q},12,0.47,419.166,M,47.535,M,,"
    bodies = [gga(6, "000001.00"), gga(0, "000002.00"), gga(4, "000003.00"),
              "GNRMC,000004.00,A,4846.4008666,N,00854.7249096,E,0.0,,010120,,,E", gga(5, "000005.00")]
    lines = [_recheck(b[1:] if b.startswith("$") else b).encode() for b in bodies]
    fixes, stats = gt.parse_nmea_lines(lines)
    assert [(f.t_s, f.quality) for f in fixes] == [(3.0, FixQuality.RTK_FIXED), (5.0, FixQuality.RTK_FLOAT)]
    assert stats.no_position == 3 and stats.fixes == 2
