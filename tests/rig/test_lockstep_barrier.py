"""The lockstep barrier's UDP carrier (runtime.lockstep_barrier) on real loopback sockets: members
join by hello, ticks go to each, a stranger's datagram is counted and dropped, a tick sent again is
answered with the same acknowledgement and is not stepped twice; and a whole run recorded with the
UDP barrier equals one recorded with the ticks on Zenoh."""
from __future__ import annotations

import json
import socket
import sys
import threading
from pathlib import Path

import pytest

from rig.runner import run_up
from runtime.lockstep_barrier import UdpBarrierMember, UdpBarrierServer

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from repeat_catalogue import recording_digest  # noqa: E402  (the repeat check's comparison)


def _member_loop(member: UdpBarrierMember, steps: list[int], until_k: int) -> None:
    """A process's lockstep loop: step each new tick once, acknowledge it."""
    while True:
        tick = member.next_tick(5.0)
        assert tick is not None, "no tick within 5 s"
        steps.append(tick["k"])
        member.ack({"k": tick["k"], "sent": {"m": tick["k"] + 1}, "status": {}})
        if tick["k"] >= until_k:
            return


def test_members_join_ticks_reach_each_and_acks_come_back():
    server = UdpBarrierServer()
    members = {n: UdpBarrierMember(server.address, n) for n in ("world", "ecu", "plant")}
    steps = {n: [] for n in members}
    threads = [threading.Thread(target=_member_loop, args=(m, steps[n], 9), daemon=True) for n, m in members.items()]
    for t in threads:
        t.start()
    server.start(list(members), timeout_s=5.0, on_wait=lambda: None)
    for k in range(10):
        server.tick({"k": k, "expect": {}})
        got = {}
        while len(got) < 3:
            ack = server.recv_ack(5.0)
            assert ack is not None
            got[ack[0]] = ack[1]
        assert {n: a["k"] for n, a in got.items()} == {n: k for n in members}
        assert all(a["sent"] == {"m": k + 1} for a in got.values())
    for t in threads:
        t.join(5.0)
    assert steps == {n: list(range(10)) for n in members}
    assert server.foreign == 0
    server.close()
    for m in members.values():
        m.close()


def test_a_strangers_datagram_is_counted_and_dropped_and_a_resent_tick_is_not_stepped_twice():
    server = UdpBarrierServer()
    member = UdpBarrierMember(server.address, "plant")
    steps: list[int] = []
    thread = threading.Thread(target=_member_loop, args=(member, steps, 1), daemon=True)
    thread.start()
    server.start(["plant"], timeout_s=5.0, on_wait=lambda: None)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        host, port = server.address.rsplit(":", 1)
        stranger.sendto(json.dumps({"k": 0, "sent": {"m": 999}}).encode(), (host, int(port)))
        stranger.sendto(b"\xff not json", (host, int(port)))
        server.tick({"k": 0, "expect": {}})
        name, ack = server.recv_ack(5.0)
    assert (name, ack["k"], ack["sent"]) == ("plant", 0, {"m": 1})
    assert server.foreign == 2
    server.resend(["plant"])             # as if the acknowledgement had been lost
    name, again = server.recv_ack(5.0)
    assert (name, again) == ("plant", ack), "the same acknowledgement, not a second step"
    assert server.resent == 1
    server.tick({"k": 1, "expect": {}})
    assert server.recv_ack(5.0)[1]["k"] == 1
    thread.join(5.0)
    assert steps == [0, 1]
    server.close()
    member.close()


def test_a_member_that_never_says_hello_is_named():
    server = UdpBarrierServer()
    with pytest.raises(TimeoutError, match=r"process ecu did not join the lockstep barrier"):
        server.start(["ecu"], timeout_s=0.3, on_wait=lambda: None)
    server.close()


def test_a_run_on_the_udp_barrier_records_what_a_run_on_zenoh_ticks_records(tmp_path):
    runs = {}
    for barrier in ("udp", "zenoh"):
        run = run_up(tmp_path / barrier, "--scenario", "fars145", "--quiet", "--lockstep-barrier", barrier)
        assert run.returncode == 0, run.stderr
        runs[barrier] = run.summary
        assert runs[barrier]["lockstep_barrier"] == {"carrier": barrier, "foreign_datagrams": 0, "ticks_resent": 0}
    assert runs["udp"]["min_distance_m"] == runs["zenoh"]["min_distance_m"]
    a, b = (recording_digest(tmp_path / d / "run.mcap") for d in ("udp", "zenoh"))
    assert a == b, [t for t in a.keys() | b.keys() if a.get(t) != b.get(t)]
    print(f"real-time factor: udp barrier {runs['udp']['realtime_factor']:.2f}, "
          f"zenoh ticks {runs['zenoh']['realtime_factor']:.2f}")
