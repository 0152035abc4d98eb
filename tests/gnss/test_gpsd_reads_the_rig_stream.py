"""gpsd, the field's GNSS daemon, fed the rig's own GNSS stream: the sender the replayer and the
closed-loop plant use (``transport.gnss_link.GnssSender``), replaying real recordings. gpsd 3.22
took no time from the rig's NMEA and gave speed and track only on its first report, because every
RMC had an empty date ("can't use GGA time until after ZDA or RMC has supplied a year")."""
from __future__ import annotations

import contextlib
import json
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

from runtime.free_ports import free_port
from transport.gnss_link import GnssSender
from transport.udp_link import UdpEndpoint
from virtual_env.trace_segment import load_trace

DATA = Path(__file__).parent / "data"
GPSD = shutil.which("gpsd") or next((p for p in ("/usr/sbin/gpsd", "/sbin/gpsd") if Path(p).exists()), None)
pytestmark = pytest.mark.skipif(GPSD is None, reason="gpsd is not installed (./install.sh installs Debian's gpsd)")


def _read_json(conn: socket.socket, buf: bytearray, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data = conn.recv(65536)
        except socket.timeout:
            continue
        if not data:
            return
        buf += data


@contextlib.contextmanager
def _watched_gpsd():
    """A real gpsd listening for NMEA on a UDP port: yields (udp_port, connection watching it)."""
    udp_port, tcp_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    gpsd = subprocess.Popen([GPSD, "-N", "-n", "-b", "-S", str(tcp_port), f"udp://127.0.0.1:{udp_port}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30.0
        while True:   # gpsd is listening once it takes a connection
            try:
                conn = socket.create_connection(("127.0.0.1", tcp_port), timeout=1.0)
                break
            except OSError:
                assert gpsd.poll() is None and time.monotonic() < deadline, gpsd.stderr.read()
                time.sleep(0.05)
        conn.settimeout(0.05)
        conn.sendall(b'?WATCH={"enable":true,"json":true}\n')
        try:
            yield udp_port, conn
        finally:
            conn.close()
    finally:
        gpsd.terminate()
        gpsd.wait(timeout=10)


def _fix_reports(buf: bytearray) -> list[dict]:
    reports = [json.loads(line) for line in buf.decode().splitlines() if line.strip()]
    return [r for r in reports if r.get("class") == "TPV" and r.get("mode", 0) >= 2]


def _gpsd_reports(fixes, start_date=None) -> list[dict]:
    """Send ``fixes`` through the rig's GNSS sender to a real gpsd listening on UDP; its TPVs."""
    buf = bytearray()
    with _watched_gpsd() as (udp_port, conn):
        _read_json(conn, buf, 0.3)
        sender = GnssSender({"gpsd": UdpEndpoint(("127.0.0.1", 0), ("127.0.0.1", udp_port))}, {},
                            lambda *_: None, start_date=start_date)
        for i, fix in enumerate(fixes):
            sender.send(fix, i * 100_000_000)
            _read_json(conn, buf, 0.03)   # gpsd reads one datagram at a time; pace like a receiver
        _read_json(conn, buf, 1.0)
        sender.shutdown()
    return _fix_reports(buf)


@pytest.mark.parametrize("trace, first, n", [
    ("gnss_imu_walk_0827_gnss_1730.ubx", 200, 40),     # u-blox NAV-PVT, a walk: its own UTC date
    ("rtklib-py_demo5_b34f_f.pos", 3000, 40),           # RTKLIB solution, GPST dates
])
def test_gpsd_reports_time_speed_and_track_in_every_tpv(trace, first, n):
    fixes, _ = load_trace(DATA / trace)
    seg = fixes[first:first + n]
    tpvs = _gpsd_reports(seg)
    assert len(tpvs) >= n - 2, f"gpsd reported {len(tpvs)} fixes of {n}"
    for tpv in tpvs:
        assert "time" in tpv and "speed" in tpv and "track" in tpv, tpv
    # each report matched to the fix it came from by its time; speed within 0.01 m/s
    by_time = {round(f.t_s, 3): f for f in seg}
    matched = 0
    for tpv in tpvs:
        hms = tpv["time"][11:-1]
        h, m, s = hms.split(":")
        fix = by_time.get(round(int(h) * 3600 + int(m) * 60 + float(s), 3))
        if fix is not None:
            matched += 1
            assert abs(tpv["speed"] - fix.speed_mps) <= 0.01, (tpv, fix)
            assert tpv["time"][:10] == "%04d-%02d-%02d" % fix.utc_date
    assert matched >= n - 2
    moving = [t["speed"] for t in tpvs]
    print(f"\n[gpsd] {trace}: {len(tpvs)} TPVs, all with time, speed and track; "
          f"speed {min(moving):.3f}-{max(moving):.3f} m/s")


def test_a_trace_without_dates_gets_the_run_start_date():
    fixes, _ = load_trace(DATA / "rtklib-py_demo5_b34f_f.pos")
    undated = [f.__class__(**{**f.__dict__, "utc_date": None}) for f in fixes[500:520]]
    tpvs = _gpsd_reports(undated, start_date=(2026, 12, 17))
    assert len(tpvs) >= 18 and all(t["time"].startswith("2026-12-17T") for t in tpvs)


@pytest.mark.e2e
def test_gpsd_listens_to_a_replay_through_the_gnss_mirror(tmp_path, rig):
    """`rig up --vve --trace ... --gnss-mirror 127.0.0.1:PORT`: gpsd reads the run's own stream."""
    trace = DATA / "rtklib-py_demo5_b34f_f.pos"
    buf = bytearray()
    with _watched_gpsd() as (udp_port, conn):
        p = subprocess.Popen([*rig.command(), "up", "--scenario", "fars145", "--vve", "--trace", str(trace),
                              "--trace-start", "2571", "--gnss-mirror", f"127.0.0.1:{udp_port}",
                              "--out", str(tmp_path / "run"), "--quiet"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
        while p.poll() is None:
            _read_json(conn, buf, 0.2)
        _read_json(conn, buf, 1.0)
        _out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err[-2000:]
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    mirrored = s["links"]["gnss"]["GnssToMirror"]["sent"]
    tpvs = _fix_reports(buf)
    print(f"\n[gpsd] mirror of a fars145 replay: {mirrored} epochs sent, {len(tpvs)} TPVs")
    assert mirrored >= 5 and len(tpvs) >= mirrored - 1
    assert all("time" in t and "speed" in t and "track" in t for t in tpvs)
    fixes, _ = load_trace(trace)
    speed_at = {round(f.t_s, 3): f.speed_mps for f in fixes}
    for t in tpvs:
        h, m, sec = t["time"][11:-1].split(":")
        want = speed_at.get(round(int(h) * 3600 + int(m) * 60 + float(sec), 3))
        assert want is not None and abs(t["speed"] - want) <= 0.01, (t, want)
