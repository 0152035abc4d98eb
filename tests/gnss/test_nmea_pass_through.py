"""What a recording says beside the solution reaches the rig's NMEA as it was, and a field the
recording lacks stays empty: the rig invented 12 satellites, HDOP 1.0 and altitude 0 before.
RTKLIB files with integer columns printed as floats (rtklib-py) are read, and a rejected line
names its column."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from transport import nmea
from transport.gnss_trace import parse_nmea_lines, read_rtklib_pos
from virtual_env.trace_segment import describe_read_stats

DATA = Path(__file__).parent / "data"


def _gga_of(fix) -> nmea.GGA:
    sentences = [nmea.parse_sentence(line.encode()) for line in nmea.epoch_sentences(fix)]
    return next(s for s in sentences if isinstance(s, nmea.GGA))


def test_satellites_hdop_altitude_and_date_pass_through_from_a_real_log():
    fixes, _ = parse_nmea_lines((DATA / "gpsd_nmea-rtk.log").read_bytes().splitlines())
    originals = [nmea.parse_sentence(line) for line in (DATA / "gpsd_nmea-rtk.log").read_bytes().splitlines()
                 if line.startswith(b"$") and line[3:6] == b"GGA"]
    checked = 0
    for fix in fixes:
        src = next((g for g in originals if g.time_s == fix.t_s and g.quality > 0), None)
        if src is None:
            continue
        out = _gga_of(fix)
        assert (out.num_sats, out.hdop) == (src.num_sats, src.hdop)
        assert abs(out.altitude_msl_m - src.altitude_msl_m) < 1e-3 and abs(out.geoid_sep_m - src.geoid_sep_m) < 1e-3
        checked += 1
    assert checked > 50
    dated = [f for f in fixes if f.utc_date is not None]
    assert dated and nmea.rmc(dated[0]).split(",")[9] == "%02d%02d%02d" % (
        dated[0].utc_date[2], dated[0].utc_date[1], dated[0].utc_date[0] % 100)


def test_a_field_the_recording_lacks_is_left_empty_not_invented():
    fixes, _ = parse_nmea_lines((DATA / "gpsd_nmea-rtk.log").read_bytes().splitlines())
    bare = replace(fixes[0], num_sats=None, hdop=None, height_m=None, geoid_sep_m=None, utc_date=None)
    fields = nmea.gga(bare).split("*")[0].split(",")
    assert fields[7] == "" and fields[8] == "" and fields[9] == "" and fields[11] == ""
    assert nmea.rmc(bare).split(",")[9] == ""


def test_rtklib_py_float_columns_are_read(tmp_path):
    lines = (DATA / "rtklib-py_demo5_b34f_f.pos").read_text().splitlines()
    out = []
    for line in lines:
        if line.startswith("%") or not line.strip():
            out.append(line)
            continue
        tok = line.split()
        tok[5], tok[6] = f"{float(tok[5]):.7f}", f"{float(tok[6]):.7f}"   # "2" -> "2.0000000"
        out.append("   ".join(tok))
    path = tmp_path / "rtklib_py.pos"
    path.write_text("\n".join(out) + "\n")
    fixes, stats = read_rtklib_pos(path)
    ref, _ = read_rtklib_pos(DATA / "rtklib-py_demo5_b34f_f.pos")
    assert len(fixes) == len(ref) == 4521 and stats.bad_fields == 0
    assert [(f.quality, f.num_sats) for f in fixes] == [(f.quality, f.num_sats) for f in ref]


def test_a_rejected_pos_line_names_its_column(tmp_path):
    lines = (DATA / "rtklib-py_demo5_b34f_f.pos").read_text().splitlines()
    data = [i for i, line in enumerate(lines) if line and not line.startswith("%")]
    for i in data[:5]:
        tok = lines[i].split()
        tok[5] = "1.5"   # Q is a whole number
        lines[i] = "   ".join(tok)
    tok = lines[data[5]].split()
    tok[6] = "eleven"
    lines[data[5]] = "   ".join(tok)
    path = tmp_path / "bad.pos"
    path.write_text("\n".join(lines) + "\n")
    _fixes, stats = read_rtklib_pos(path)
    assert stats.bad_fields == 6 and stats.bad_columns == {"Q": 5, "ns": 1}
    assert "bad fields by column: Q 5, ns 1" in describe_read_stats(stats)
