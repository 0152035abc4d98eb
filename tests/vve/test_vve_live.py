"""VVE with a live receiver (issue 12): `rig up --vve --gnss SOURCE` through the real gpsd, over UDP
from a sender process (`rig gnss-play`), and from a serial port (a pseudo-terminal pair), each fed
real recordings: the run places the car by the alignment it records, and produces a verdict."""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import socket
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from recorder.recovery import recover_messages
from runtime.free_ports import free_port
from virtual_env.frame_transform import transform_from_options

pytestmark = pytest.mark.e2e

DATA = Path(__file__).resolve().parents[1] / "gnss" / "data"
SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
CAR_DRIVE = DATA / "rtklib-py_demo5_b34f_f.pos"
WALK_UBX = DATA / "gnss_imu_walk_0827_gnss_1730.ubx"
STATIC_NMEA = DATA / "nmea_navsat_driver_test_nmea.log"
GPSD = shutil.which("gpsd") or next((p for p in ("/usr/sbin/gpsd", "/sbin/gpsd") if Path(p).exists()), None)


def _short_fars145(tmp_path: Path, duration_s: float) -> Path:
    text = (SCENARIOS / "fars145.toml").read_text()
    path = tmp_path / "fars145_short.toml"
    path.write_text(re.sub(r"(?m)^duration_s = .*$", f"duration_s = {duration_s}", text, count=1))
    return path


@contextmanager
def _gnss_play(rig, trace: Path, port: int, *args: str):
    """`rig gnss-play TRACE --to 127.0.0.1:PORT ...`: the sender process, stopped at the end."""
    p = subprocess.Popen([*rig.command(), "gnss-play", str(trace), "--to", f"127.0.0.1:{port}", *args],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    try:
        yield p
    finally:
        p.terminate()
        p.wait(timeout=10)


def _check_placed(run, min_fixes: int) -> dict:
    """The run aligned, forwarded fixes, and the world placed every fix by the recorded transform."""
    assert run.returncode in (0, 1), run.stderr[-3000:]
    s = run.summary
    assert s["verdict"] in ("pass", "fail"), s["reason"]
    live = s["vve"]["live"]
    assert s["vve"]["fixes_sent"] >= min_fixes, live
    cfg = json.loads((run.out / "config.json").read_text())["options"]["vve"]
    transform = transform_from_options(cfg)
    messages, complete = recover_messages(run.out / "run.mcap")
    assert complete
    poses = [json.loads(data) for topic, _t, data in messages if topic == "/world/gnss_fix"]
    assert len(poses) >= min_fixes - 2
    for data in poses:   # the same transform in every process
        x, y, _ = transform.to_virtual(data["lat_deg"], data["lon_deg"], data["height_m"] or 0.0, data["yaw_rad"])
        assert math.hypot(x - data["x_m"], y - data["y_m"]) < 1e-6
    lat = live["arrival_to_ecu_use_ms"]
    assert lat["fixes"] >= min_fixes - 2 and 0.0 <= lat["median"] <= lat["p99"]
    return s


def _walk_nmea(tmp_path: Path) -> Path:
    """The NMEA a u-blox receiver interleaved with its UBX on a walk, byte for byte (GNRMC, GNGGA,
    GNGLL at 4 Hz, RTK fixed and float): a recorded NMEA log of a receiver that moves."""
    lines = re.findall(rb"\$G[A-Z]{4},[^\r\n$]*\*[0-9A-F]{2}", WALK_UBX.read_bytes())
    path = tmp_path / "walk.nmea"
    path.write_bytes(b"".join(line + b"\r\n" for line in lines))
    return path


@pytest.mark.skipif(GPSD is None, reason="gpsd is not installed (./install.sh installs Debian's gpsd)")
def test_rig_up_through_the_real_gpsd_fed_a_recorded_nmea_log(tmp_path, rig):
    udp_port, tcp_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    gpsd = subprocess.Popen([GPSD, "-N", "-n", "-b", "-S", str(tcp_port), f"udp://127.0.0.1:{udp_port}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", tcp_port), timeout=1).close()
                break
            except OSError:
                assert gpsd.poll() is None and time.monotonic() < deadline, "gpsd did not start"
                time.sleep(0.05)
        # 10 s into the walk: standing, then walking off (heading from its course after ~6 s);
        # 1.13x, so that the receiver's epochs do not keep one phase against the ECU's frames
        with _gnss_play(rig, _walk_nmea(tmp_path), udp_port, "--start", "10", "--speed", "1.13"):
            run = rig.up(tmp_path / "run", "--scenario", "fars145", "--vve", "--gnss", f"gpsd://127.0.0.1:{tcp_port}",
                         "--gnss-min-quality", "rtk_float", "--quiet", timeout_s=180)
    finally:
        gpsd.terminate()
        gpsd.wait(timeout=10)
    assert "VVE live: running in real time (lockstep cannot pace a live receiver)" in run.stderr
    s = _check_placed(run, min_fixes=30)
    al = s["vve"]["live"]["alignment"]
    assert al["residual_m"] < 1e-6 and al["residual_heading_deg"] < 1e-6
    assert al["heading_source"] == "course over ground" and al["fix"]["utc_date"] == [2025, 8, 28]
    assert s["time_mode"] == "realtime"
    lat = s["vve"]["live"]["arrival_to_ecu_use_ms"]
    print(f"\n[vve live gpsd] {s['vve']['fixes_sent']} fixes, aligned after {al['waited_s']:.1f} s; "
          f"arrival to ECU use {lat['median']:.2f} ms median, {lat['p99']:.2f} ms p99; verdict {s['verdict']}")


def test_rig_up_from_udp_fed_by_a_sender_process(tmp_path, rig):
    port = free_port(socket.SOCK_DGRAM)
    with _gnss_play(rig, CAR_DRIVE, port, "--start", "2565", "--speed", "1.07"):
        run = rig.up(tmp_path / "run", "--scenario", str(_short_fars145(tmp_path, 8.0)), "--vve",
                     "--gnss", f"udp://127.0.0.1:{port}?from=127.0.0.1", "--gnss-mirror", "127.0.0.1:9",
                     "--quiet", timeout_s=120)
    s = _check_placed(run, min_fixes=4)   # 1 Hz, until the recorded car leaves the route
    al = s["vve"]["live"]["alignment"]
    assert al["residual_m"] < 1e-6 and al["heading_source"] == "course over ground"
    assert s["vve"]["live"]["source_stats"]["foreign"] == 0
    assert s["links"]["gnss"]["GnssToMirror"]["sent"] == s["vve"]["fixes_sent"]


def _write_static_log(fd: int, stop: threading.Event, stop_after_s: float) -> None:
    """A static RTK receiver's recorded NMEA (GNGGA + GNRMC at 2 Hz), line by line at its pace, as
    a serial receiver sends it; then the receiver is unplugged (the pty's master end closes)."""
    lines = [l for l in STATIC_NMEA.read_bytes().splitlines() if l.startswith(b"$")]
    t_end = time.monotonic() + stop_after_s
    try:
        for i in range(0, len(lines), 2):
            if stop.is_set() or time.monotonic() > t_end:
                return
            os.write(fd, lines[i] + b"\r\n" + lines[i + 1] + b"\r\n")
            time.sleep(0.5)
    finally:
        os.close(fd)


def test_rig_up_from_a_serial_receiver_with_a_given_transform_and_its_unplugging(tmp_path, rig):
    master, slave = os.openpty()
    path = os.ttyname(slave)
    stop = threading.Event()
    writer = threading.Thread(target=_write_static_log, args=(master, stop, 14.0), daemon=True)
    writer.start()
    try:
        # the receiver stands still: no heading to align on, so the transform is given
        run = rig.up(tmp_path / "run", "--scenario", str(_short_fars145(tmp_path, 30.0)), "--vve",
                     "--gnss", f"serial://{path}?baud=115200", "--vve-rotation-deg", "0", "--vve-offset", "1.75,-70",
                     "--quiet", timeout_s=120)
    finally:
        stop.set()
        writer.join(timeout=5)
        os.close(slave)
    s = _check_placed(run, min_fixes=8)
    live = s["vve"]["live"]
    assert live["alignment"]["heading_source"] == "explicit transform"
    # unplugged after 14 s: the run ended there, and says so
    assert live["source_ended_t_s"] is not None and live["source_ended_t_s"] < 25.0
    assert "the live GNSS source ended at t=" in s["reason"], s["reason"]
    assert s["vve"]["quality_sent"] == {"RTK_FIXED": s["vve"]["fixes_sent"]}


def test_a_live_source_that_sends_nothing_fails_at_set_up(tmp_path, rig):
    port = free_port(socket.SOCK_DGRAM)
    run = rig.up(tmp_path / "run", "--scenario", "fars145", "--vve", "--gnss", f"udp://127.0.0.1:{port}",
                 "--gnss-wait", "1.5", "--quiet", timeout_s=60)
    assert run.returncode == 2
    assert f"no GNSS fix from udp://127.0.0.1:{port} within 1.5 s (nothing arrived)" in run.stderr, run.stderr
    assert not (tmp_path / "run").exists()


def test_a_live_source_below_the_minimum_quality_fails_at_set_up_naming_the_option(tmp_path, rig):
    """The walk's GGA as a receiver without corrections sends it: every fix quality 1 (single)."""
    from transport.nmea import checksum

    def single(m: re.Match) -> bytes:
        fields = m.group(1).split(b",")
        fields[6] = b"1"
        body = b",".join(fields)
        return b"$%s*%02X" % (body, checksum(body))
    gga = [l for l in _walk_nmea(tmp_path).read_bytes().splitlines() if l.startswith(b"$GNGGA")]
    plain = tmp_path / "walk_single.nmea"
    plain.write_bytes(b"".join(re.sub(rb"^\$([^*]*)\*[0-9A-F]{2}$", single, l) + b"\r\n" for l in gga))
    port = free_port(socket.SOCK_DGRAM)
    with _gnss_play(rig, plain, port, "--start", "20", "--speed", "4"):
        run = rig.up(tmp_path / "run", "--scenario", "fars145", "--vve", "--gnss", f"udp://127.0.0.1:{port}",
                     "--gnss-wait", "3", "--quiet", timeout_s=60)
    assert run.returncode == 2
    assert "none at or above --gnss-min-quality rtk_fixed (the best: single)" in run.stderr, run.stderr
    assert "give --gnss-min-quality single" in run.stderr
