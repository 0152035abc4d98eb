"""Traffic from anyone but the configured peer is dropped and counted; the rig keeps to loopback."""
from __future__ import annotations

import json
import socket
import time

import pytest

from transport import udp_codec
from transport.udp_link import UdpEndpoint

pytestmark = pytest.mark.e2e


def test_datagrams_from_a_stranger_are_dropped_and_counted_mid_run(tmp_path, rig):
    out = tmp_path / "stranger"
    p = rig.start(out, "--scenario", "fars145", "--realtime")
    rig.wait_running(p, out)
    cfg = json.loads((out / "config.json").read_text())
    world, ecu = tuple(cfg["udp"]["world"]), tuple(cfg["udp"]["ecu"])
    fake_ego = udp_codec.encode(udp_codec.EgoState(1000.0, 1000.0, 0.0, 0.0), 0, 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(50):
            s.sendto(fake_ego, world)      # a well-formed ego state from the wrong sender
            s.sendto(b"\x00garbage", ecu)
            time.sleep(0.002)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 0, stderr
    summ = json.loads((out / "summary.json").read_text())
    assert summ["foreign"]["world/udp"] == 50 and summ["foreign"]["ecu/udp"] == 50
    assert summ["collision"] is False            # the fake ego 1 km away was never believed
    assert "not from the peer (dropped)" in stdout


def test_sockets_refuse_to_leave_loopback_unless_told():
    with pytest.raises(ValueError, match="not loopback"):
        UdpEndpoint(("0.0.0.0", 0), ("127.0.0.1", 9))
    with pytest.raises(ValueError, match="not loopback"):
        UdpEndpoint(("127.0.0.1", 0), ("192.0.2.1", 9))


def test_a_port_in_use_is_a_clear_error():
    from runtime.errors import RigInitializationError
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        with pytest.raises(RigInitializationError, match=f"UDP port {port} on 127.0.0.1 is already in use"):
            UdpEndpoint(("127.0.0.1", port), ("127.0.0.1", 9))


def test_two_rigs_on_one_machine_do_not_cross_talk(tmp_path, rig):
    """Two runs at the same time, one of them with the safety filter off: each gets its own
    ports and Zenoh key space, counts stay exact, nobody sees the other's traffic."""
    a = rig.start(tmp_path / "a", "--scenario", "fars145", "--realtime")
    b = rig.start(tmp_path / "b", "--scenario", "fars145", "--realtime", "--no-safety")
    out_a, out_b = a.communicate(timeout=180), b.communicate(timeout=180)
    assert a.returncode == 0, out_a[1][-2000:]
    assert b.returncode == 1, out_b[1][-2000:]  # the collision run fails, as it does alone
    sa, sb = (json.loads((tmp_path / n / "summary.json").read_text()) for n in ("a", "b"))
    cfg_a, cfg_b = (json.loads((tmp_path / n / "config.json").read_text()) for n in ("a", "b"))
    assert cfg_a["zenoh_endpoint"] != cfg_b["zenoh_endpoint"] and cfg_a["udp"] != cfg_b["udp"]
    assert cfg_a["run_id"] != cfg_b["run_id"]
    for s in (sa, sb):
        assert all(v == 0 for v in s["foreign"].values()), s["foreign"]
        for kind in ("can", "udp"):
            for name, c in s["links"][kind].items():
                assert c["received"] == c["sent"], (name, c)
    assert sa["collision"] is False and sb["collision"] is True
