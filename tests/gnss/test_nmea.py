"""NMEA 0183 sentences: checksums and fields of real sentences, every kind of damage rejected with a
reason, generated sentences and epoch datagrams round-trip to the stated precision."""
import math
import re
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from transport import nmea
from transport.gnss_fix import FixQuality, GnssFix

DATA = Path(__file__).parent / "data"
NMEA_FILES = ["nmea_navsat_driver_test_nmea.log", "gpsd_nmea-rtk.log", "gpsd_skytraq-PX1172RH_DS.log"]

NAVSAT_GGA = "$GNGGA,092542.00,4846.4008666,N,00854.7249096,E,4,12,0.47,419.166,M,47.535,M,0.0,0000*66"
SKYTRAQ_GGA = "$GPGGA,003832.000,4404.1271062,N,12118.8438377,W,5,14,0.8,1127.630,M,-20.300,M,1.000,0000*74"


def _with_checksum(body: str) -> str:
    return f"${body}*{nmea.checksum(body):02X}"


@pytest.mark.parametrize("name", NMEA_FILES)
def test_checksum_matches_every_sentence_of_the_real_logs(name):
    lines = [ln for ln in (DATA / name).read_text().splitlines() if ln.startswith("$")]
    assert len(lines) > 50
    for line in lines:
        body, hexsum = line[1:].rsplit("*", 1)
        assert nmea.checksum(body) == int(hexsum, 16), line


def test_real_gga_fields():
    s = nmea.parse_sentence(NAVSAT_GGA + "\r\n")
    assert isinstance(s, nmea.GGA) and s.talker == "GN"
    assert s.time_s == 9 * 3600 + 25 * 60 + 42.0
    assert s.lat_deg == pytest.approx(48 + 46.4008666 / 60, abs=1e-12)
    assert s.lon_deg == pytest.approx(8 + 54.7249096 / 60, abs=1e-12)
    assert (s.quality, s.num_sats, s.hdop) == (4, 12, 0.47)
    assert (s.altitude_msl_m, s.geoid_sep_m, s.age_s, s.station_id) == (419.166, 47.535, 0.0, "0000")
    w = nmea.parse_sentence(SKYTRAQ_GGA)
    assert w.talker == "GP" and w.quality == 5
    assert w.lat_deg == pytest.approx(44 + 4.1271062 / 60, abs=1e-12)
    assert w.lon_deg == pytest.approx(-(121 + 18.8438377 / 60), abs=1e-12)


def test_real_rmc_vtg_hdt_ths_fields():
    rmc = nmea.parse_sentence("$GNRMC,132819.60,A,4134.49795459,N,09345.03431408,W,0.148,124.888,180320,"
                              "11.5985,E,D*3F")
    assert isinstance(rmc, nmea.RMC) and rmc.status == "A" and rmc.mode == "D"
    assert rmc.speed_mps == pytest.approx(0.148 * 1852 / 3600, rel=1e-12)
    assert rmc.course_deg == 124.888 and rmc.date == (2020, 3, 18)
    assert rmc.lon_deg == pytest.approx(-(93 + 45.03431408 / 60), abs=1e-12)
    vtg = nmea.parse_sentence("$GNVTG,171.0,T,,M,000.0,N,000.0,K,D*11")
    assert isinstance(vtg, nmea.VTG) and (vtg.course_deg, vtg.speed_mps, vtg.mode) == (171.0, 0.0, "D")
    hdt = nmea.parse_sentence("$GNHDT,244.28,T*13")
    assert isinstance(hdt, nmea.HDT) and hdt.heading_deg == 244.28
    ths = nmea.parse_sentence("$GNTHS,244.28,A*11")
    assert isinstance(ths, nmea.THS) and (ths.heading_deg, ths.mode) == (244.28, "A")


@pytest.mark.parametrize("line, kind, words", [
    ("GNGGA,092542.00,4846.4008666,N*00", "no_start", "'$'"),
    (NAVSAT_GGA[:-1] + "7", "checksum", "expected 66, got 67"),
    (NAVSAT_GGA[:40], "truncated", "checksum"),
    (NAVSAT_GGA[:-1], "truncated", "checksum"),
    (_with_checksum("XXGGA" + NAVSAT_GGA[6:-3]), "talker", "'XX'"),
    (_with_checksum("HEGGA" + NAVSAT_GGA[6:-3]), "talker", "'HE'"),
    ("$GNGSA,A,3,74,,,,,,,,,,,,1.7,0.8,1.6,2*38", "type", "GNGSA"),
    ("$PSTI,036,003832.000,290322,244.28,2.77,0.00,R*5D", "type", "PSTI"),
    (_with_checksum("GNGGA,092542.00,4846.4008666,N,00854.7249096,E,4,12"), "fields", "at least 14"),
    (_with_checksum("GNRMC,092542.00,A,4846.4008666,N"), "fields", "at least 11"),
    (_with_checksum("GNHDT,244.28"), "fields", "at least 2"),
    (_with_checksum("GNGGA,092542.00,4846.40x8666,N,00854.7249096,E,4,12,0.47,419.166,M,47.535,M,0.0,0000"),
     "number", "latitude"),
    (_with_checksum("GNGGA,092542.00,4846.4008666,N,00854.7249096,E,4,12,0.47,41x.166,M,47.535,M,0.0,0000"),
     "number", "altitude"),
    (_with_checksum("GNGGA,096542.00,4846.4008666,N,00854.7249096,E,4,12,0.47,419.166,M,47.535,M,0.0,0000"),
     "number", "time"),
    (_with_checksum("GNGGA,092542.00,4866.4008666,N,00854.7249096,E,4,12,0.47,419.166,M,47.535,M,0.0,0000"),
     "number", "minutes"),
    (_with_checksum("GNGGA,092542.00,4846.4008666,Q,00854.7249096,E,4,12,0.47,419.166,M,47.535,M,0.0,0000"),
     "fields", "hemisphere"),
    (_with_checksum("GNGGA,092542.00,,,,,4,12,0.47,419.166,M,47.535,M,0.0,0000"), "fields", "without a position"),
    (_with_checksum("GNHDT,nan,T"), "number", "not finite"),
    (_with_checksum("GNHDT,361.0,T"), "number", "0..360"),
    (_with_checksum("GNTHS,12.0,Q"), "fields", "mode"),
])
def test_damage_is_rejected_with_its_reason(line, kind, words):
    with pytest.raises(nmea.NmeaError) as err:
        nmea.parse_sentence(line)
    assert err.value.kind == kind
    assert words in str(err.value)
    assert isinstance(err.value, ValueError)


def test_gga_without_fix_parses_with_no_position():
    s = nmea.parse_sentence(_with_checksum("GPGGA,000001.00,,,,,0,00,99.99,,,,,,"))
    assert s.quality == 0 and s.lat_deg is None and s.altitude_msl_m is None


def test_any_gnss_talker_is_accepted():
    for talker in ("GP", "GN", "GL", "GA", "GB", "BD", "GQ", "QZ", "GI"):
        s = nmea.parse_sentence(_with_checksum(talker + NAVSAT_GGA[3:-3]))
        assert s.talker == talker


def _fix(**kw):
    base = dict(t_s=12 * 3600 + 34 * 60 + 56.789, lat_deg=40.097025378, lon_deg=-105.147247371,
                height_m=1578.8456, quality=FixQuality.RTK_FIXED, speed_mps=12.34, course_deg=271.5,
                heading_deg=270.25)
    base.update(kw)
    return GnssFix(**base)


def _assert_round_trip(fix, back):
    assert back.t_s == pytest.approx(fix.t_s, abs=0.0005 + 1e-9)
    assert back.lat_deg == pytest.approx(fix.lat_deg, abs=1e-9)
    assert back.lon_deg == pytest.approx(fix.lon_deg, abs=1e-9)
    assert back.height_m == pytest.approx(fix.height_m, abs=0.0005 + 1e-9)
    assert back.quality == fix.quality
    if fix.quality is not FixQuality.NONE and fix.speed_mps is not None:
        assert back.speed_mps == pytest.approx(fix.speed_mps, abs=0.0005 * 1852 / 3600 + 1e-12)
    if fix.quality is not FixQuality.NONE and fix.course_deg is not None:
        assert back.course_deg == pytest.approx(fix.course_deg, abs=0.005 + 1e-9)
    if fix.heading_deg is not None:
        assert back.heading_deg == pytest.approx(fix.heading_deg % 360.0, abs=0.005 + 1e-9)


def test_generated_sentences_are_valid_and_round_trip():
    fix = _fix()
    g, r, v, h = (nmea.parse_sentence(f(fix)) for f in (nmea.gga, nmea.rmc, nmea.vtg, nmea.hdt))
    assert g.quality == 4 and r.mode == "R" and r.status == "A" and v.mode == "R"
    assert g.altitude_msl_m == 1578.846 and g.lat_deg == pytest.approx(fix.lat_deg, abs=1e-9)
    assert r.speed_mps == pytest.approx(12.34, abs=3e-4) and v.speed_mps == pytest.approx(12.34, abs=2e-4)
    assert h.heading_deg == 270.25
    sep = nmea.parse_sentence(nmea.gga(fix, geoid_sep_m=-20.3))
    assert sep.altitude_msl_m + sep.geoid_sep_m == pytest.approx(fix.height_m, abs=5e-4)


def test_generated_sentence_text_is_exact():
    fix = GnssFix(9 * 3600 + 25 * 60 + 42.0, 48 + 46.4008666 / 60, 8 + 54.7249096 / 60, 466.701,
                  FixQuality.RTK_FIXED)
    line = nmea.gga(fix, num_sats=12, hdop=0.5, geoid_sep_m=47.535, station_id="0000")
    assert line.startswith("$GNGGA,092542.000,4846.4008666,N,00854.7249096,E,4,12,0.5,419.166,M,47.535,M,,0000*")
    assert re.fullmatch(r"\$[^*]+\*[0-9A-F]{2}", line)


@pytest.mark.parametrize("quality, digit, mode", [(FixQuality.NONE, 0, "N"), (FixQuality.SINGLE, 1, "A"),
                                                  (FixQuality.DGPS, 2, "D"), (FixQuality.RTK_FIXED, 4, "R"),
                                                  (FixQuality.RTK_FLOAT, 5, "F")])
def test_quality_is_written_as_the_gga_digit_and_rmc_mode(quality, digit, mode):
    fix = _fix(quality=quality)
    assert nmea.parse_sentence(nmea.gga(fix)).quality == digit
    rmc = nmea.parse_sentence(nmea.rmc(fix))
    assert rmc.mode == mode and rmc.status == ("V" if digit == 0 else "A")


def test_minutes_never_round_up_to_sixty():
    fix = _fix(lat_deg=10.999999999999, lon_deg=-0.9999999999999)
    g = nmea.parse_sentence(nmea.gga(fix))
    assert "1100.0000000,N" in nmea.gga(fix) and "00100.0000000,W" in nmea.gga(fix)
    assert g.lat_deg == pytest.approx(11.0, abs=1e-9) and g.lon_deg == pytest.approx(-1.0, abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(t=st.floats(0.0, 86399.999), lat=st.floats(-90.0, 90.0), lon=st.floats(-180.0, 180.0),
       h=st.floats(-500.0, 9000.0), q=st.sampled_from(list(FixQuality)),
       speed=st.none() | st.floats(0.0, 100.0), course=st.none() | st.floats(0.0, 359.99),
       heading=st.none() | st.floats(0.0, 359.99))
def test_epoch_datagram_round_trips(t, lat, lon, h, q, speed, course, heading):
    fix = GnssFix(t, lat, lon, h, q, speed, course, heading)
    payload = nmea.epoch_datagram(fix)
    assert payload.endswith(b"\r\n") and payload.count(b"\r\n") == 2 + (speed is not None or course is not None) \
        + (heading is not None)
    for line in payload.split(b"\r\n")[:-1]:
        nmea.parse_sentence(line)
    if q is FixQuality.NONE:
        with pytest.raises(nmea.NmeaError, match="no position"):
            nmea.parse_epoch_datagram(payload)
        return
    _assert_round_trip(fix, nmea.parse_epoch_datagram(payload))


def test_datagram_with_two_epochs_or_damage_is_rejected():
    a, b = _fix(), _fix(t_s=_fix().t_s + 0.1)
    with pytest.raises(nmea.NmeaError, match="2 epochs"):
        nmea.parse_epoch_datagram(nmea.epoch_datagram(a) + nmea.epoch_datagram(b))
    damaged = bytearray(nmea.epoch_datagram(a))
    damaged[10] ^= 0x01
    with pytest.raises(nmea.NmeaError) as err:
        nmea.parse_epoch_datagram(bytes(damaged))
    assert err.value.kind == "checksum"
    with pytest.raises(nmea.NmeaError):
        nmea.parse_epoch_datagram(b"")


def test_hdt_needs_a_heading_and_positions_are_checked():
    with pytest.raises(ValueError):
        nmea.hdt(_fix(heading_deg=None))
    with pytest.raises(ValueError):
        nmea.gga(_fix(lat_deg=91.0))
    assert math.isclose(nmea.KNOT_MPS, 0.514444, rel_tol=1e-6)
