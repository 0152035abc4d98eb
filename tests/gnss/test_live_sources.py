"""The live GNSS sources (issue 12): their URLs, the epoch assembler, gpsd's JSON, and each source
on a real socket or a real pseudo-terminal, fed the rig's own NMEA of a recorded drive."""
from __future__ import annotations

import os
import socket
import time
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from transport import gpsd_json, nmea
from transport.gnss_epochs import EpochAssembler, EpochPart
from transport.gnss_fix import FixQuality
from transport.gnss_sources import SourceError, open_source, parse_source
from virtual_env.trace_segment import load_trace

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def drive():
    fixes, _ = load_trace(DATA / "rtklib-py_demo5_b34f_f.pos")
    return [replace(f, heading_deg=90.0) for f in fixes[2571:2591]]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- URLs ------------------------------------------------------------------------------------

def test_source_urls():
    assert parse_source("udp://127.0.0.1:10110").sender is None
    assert parse_source("udp://127.0.0.1:10110?from=127.0.0.2:4000").sender == ("127.0.0.2", 4000)
    spec = parse_source("udp://0.0.0.0:10110?from=192.168.1.50", allow_network=True)
    assert (spec.host, spec.port, spec.sender) == ("0.0.0.0", 10110, ("192.168.1.50", None))
    assert parse_source("gpsd://127.0.0.1:2947").kind == "gpsd"
    spec = parse_source("serial:///dev/ttyUSB0?baud=38400")
    assert (spec.kind, spec.path, spec.baud) == ("serial", "/dev/ttyUSB0", 38400)
    assert parse_source("serial:///dev/ttyACM0").baud == 115_200


@pytest.mark.parametrize("url, allow, message", [
    ("udp://0.0.0.0:10110?from=192.168.1.50", False, "--gnss-allow-network"),
    ("udp://0.0.0.0:10110", True, "?from=ADDR"),
    ("udp://127.0.0.1:99999", False, "port must be a number from 1 to 65535"),
    ("udp://127.0.0.1:10110?from=receiver.local", False, "from= takes the sender's IP address"),
    ("udp://127.0.0.1:10110?rate=10", False, "unknown option(s) ['rate']"),
    ("gpsd://10.0.0.5:2947", False, "--gnss-allow-network"),
    ("tcp://127.0.0.1:2947", False, "udp://ADDR:PORT, gpsd://HOST:PORT or serial://"),
    ("serial://dev/ttyUSB0", False, "absolute path"),
    ("serial:///dev/ttyUSB0?baud=fast", False, "baud must be a positive whole number"),
])
def test_bad_source_urls_say_what_is_wrong(url, allow, message):
    with pytest.raises(SourceError, match=None) as err:
        parse_source(url, allow_network=allow)
    assert message in str(err.value), str(err.value)


# --- the epoch assembler -----------------------------------------------------------------------

def _parts(fix, arrival_ns=0):
    out = []
    for line in nmea.epoch_sentences(fix, date=(2020, 12, 24)):
        s = nmea.parse_sentence(line)
        out.append(EpochPart(type(s).__name__, s.time_s if isinstance(s, (nmea.GGA, nmea.RMC)) else None,
                             s, arrival_ns))
    return out


def test_after_one_epoch_each_epoch_goes_out_with_its_last_part(drive):
    asm = EpochAssembler()
    handed = []
    for i, fix in enumerate(drive[:5]):
        for j, part in enumerate(_parts(fix)):
            for epoch in asm.add(part):
                handed.append((i, j, epoch))
    # the first epoch went out when the second began (its shape was not known yet); from then
    # on each goes out with its own last part (HDT, the fourth), not a period later
    assert [(i, j) for i, j, _ in handed] == [(1, 0), (1, 3), (2, 3), (3, 3), (4, 3)]
    assert asm.shape == {"RMC", "GGA", "VTG", "HDT"}
    assert all(len(e) == 4 for _, _, e in handed)


def test_a_repeated_datagram_is_late_and_a_new_kind_joins_the_shape(drive):
    asm = EpochAssembler()
    no_hdt = [replace(f, heading_deg=None) for f in drive[:4]]
    out = [e for part in _parts(no_hdt[0]) + _parts(no_hdt[1]) for e in asm.add(part)]
    assert asm.shape == {"RMC", "GGA", "VTG"} and len(out) == 2
    assert [e for part in _parts(no_hdt[1]) for e in asm.add(part)] == []   # the same epoch again
    assert asm.late_parts == 3
    # a receiver that starts sending HDT: the first HDT is late, then the epochs wait for it
    out = [e for part in _parts(drive[2]) for e in asm.add(part)]
    assert asm.shape == {"RMC", "GGA", "VTG", "HDT"}
    out = [e for part in _parts(drive[3]) for e in asm.add(part)]
    assert len(out) == 1 and out[0][-1].kind == "HDT"


# --- gpsd's JSON ----------------------------------------------------------------------------------

TPV = {"class": "TPV", "device": "udp://127.0.0.1:1", "status": 3, "mode": 3, "time": "2020-12-24T22:18:24.000Z",
       "lat": 40.092634023, "lon": -105.156837075, "altHAE": 1579.536, "track": 267.47, "speed": 9.875,
       "geoidSep": 0.0}   # as gpsd 3.22 reported it for the rig's NMEA (RTK fixed)


def test_a_gpsd_cycle_is_one_fix_with_nothing_invented():
    fix = gpsd_json.fix_from_reports(TPV, {"class": "ATT", "heading": 45.0}, {"class": "SKY", "uSat": 17, "hdop": 0.7})
    assert fix.t_s == 22 * 3600 + 18 * 60 + 24 and fix.utc_date == (2020, 12, 24)
    assert (fix.quality, fix.speed_mps, fix.course_deg, fix.heading_deg) == (FixQuality.RTK_FIXED, 9.875, 267.47, 45.0)
    assert (fix.num_sats, fix.hdop, fix.height_m) == (17, 0.7, 1579.536)
    bare = gpsd_json.fix_from_reports({k: v for k, v in TPV.items() if k not in ("status", "altHAE", "geoidSep")})
    assert (bare.quality, bare.height_m, bare.num_sats, bare.hdop, bare.heading_deg) == (FixQuality.SINGLE, None, None, None, None)
    assert gpsd_json.fix_from_reports({**TPV, "status": 4}).quality is FixQuality.RTK_FLOAT
    assert gpsd_json.fix_from_reports({**TPV, "status": 2}).quality is FixQuality.DGPS
    assert gpsd_json.fix_from_reports({**TPV, "status": 6}) is None    # GNSS + dead reckoning: not a fix to drive on
    assert gpsd_json.fix_from_reports({**TPV, "mode": 1}) is None


@pytest.mark.parametrize("report, message", [
    ({**TPV, "lat": 91.0}, "TPV lat=91.0"),
    ({**TPV, "speed": "fast"}, "TPV speed='fast'"),
    ({**TPV, "time": "yesterday"}, "not ISO 8601"),
    ({**TPV, "time": "2020-13-24T22:18:24.000Z"}, "out of range"),
])
def test_a_bad_gpsd_field_is_named(report, message):
    with pytest.raises(gpsd_json.GpsdError) as err:
        gpsd_json.fix_from_reports(report)
    assert message in str(err.value)


@settings(max_examples=2000, deadline=None)
@given(st.one_of(st.binary(max_size=300), st.text(max_size=300).map(str.encode),
                 st.dictionaries(st.sampled_from(list(TPV)), st.one_of(st.none(), st.floats(), st.integers(),
                                                                       st.text(max_size=30), st.booleans()))
                 .map(lambda d: __import__("json").dumps({"class": "TPV", **d}).encode())))
def test_gpsd_reports_never_crash_the_decoder(data):
    try:
        r = gpsd_json.parse_report(data)
        if r["class"] == "TPV":
            gpsd_json.fix_from_reports(r)
    except gpsd_json.GpsdError:
        pass


# --- the sources, on real sockets and a real pty ---------------------------------------------------

def test_udp_source_takes_sentences_from_the_named_sender_only(drive):
    port = _free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as good, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        good.bind(("127.0.0.1", 0))
        src = open_source(parse_source(f"udp://127.0.0.1:{port}?from=127.0.0.1:{good.getsockname()[1]}"))
        src.start()
        try:
            for fix in drive[:6]:
                for line in nmea.epoch_sentences(fix):   # one sentence per datagram, as many receivers send
                    good.sendto(line.encode() + b"\r\n", ("127.0.0.1", port))
                stranger.sendto(nmea.epoch_datagram(replace(fix, lat_deg=0.0)), ("127.0.0.1", port))
                good.sendto(b"$GNGGA,garbage*00\r\n", ("127.0.0.1", port))
                time.sleep(0.02)
            got = [src.get(1.0) for _ in range(5)]
        finally:
            src.close()
    assert [g.fix.t_s for g in got] == [f.t_s for f in drive[:5]]
    assert all(abs(g.fix.lat_deg - f.lat_deg) < 1e-8 for g, f in zip(got, drive))
    st_ = src.stats()
    assert st_["foreign"] == 6 and st_["first_foreign_sender"].startswith("127.0.0.1:")
    assert st_["nmea_checksum"] == 6


def test_serial_source_over_a_pseudo_terminal_and_its_end(drive):
    master, slave = os.openpty()
    path = os.ttyname(slave)
    src = open_source(parse_source(f"serial://{path}?baud=115200"))
    src.start()
    try:
        for fix in drive[:8]:
            os.write(master, nmea.epoch_datagram(fix))
            time.sleep(0.02)
        got = [src.get(1.0) for _ in range(7)]
        assert [g.fix.t_s for g in got] == [f.t_s for f in drive[:7]]
        assert got[0].fix.heading_deg == 90.0 and got[0].fix.quality is drive[0].quality
        os.close(master)                  # the receiver is unplugged
        os.close(slave)
        deadline = time.monotonic() + 5
        while src.ended is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert src.ended is not None and path in src.ended
    finally:
        src.close()


def test_a_source_that_cannot_be_opened_says_so():
    with pytest.raises(SourceError, match="cannot open the serial port"):
        open_source(parse_source("serial:///dev/no-such-receiver"))
    with pytest.raises(SourceError, match="cannot read gpsd at 127.0.0.1"):
        open_source(parse_source(f"gpsd://127.0.0.1:{_free_udp_port()}"))
    port = _free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", port))
        with pytest.raises(SourceError, match=f"cannot listen on UDP 127.0.0.1:{port}"):
            open_source(parse_source(f"udp://127.0.0.1:{port}"))
