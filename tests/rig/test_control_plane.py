"""Zenoh control plane: two real sessions on loopback with scouting off; record batch framing."""
import time

import pytest

from runtime.control_plane import ControlPlane, decode_records, encode_records, open_session, zenoh_config
from rig.supervisor import free_port


def test_record_batches_round_trip_and_truncation_is_detected():
    recs = [("/can/VehicleDynamics", 10, b'{"a":1}'), ("/udp/EgoState", -5, b"{}"), ("/x", 0, b"")]
    batch = encode_records(recs)
    assert list(decode_records(batch)) == recs
    with pytest.raises(ValueError, match="truncated"):
        list(decode_records(batch[:-3]))


def test_endpoints_off_loopback_are_refused():
    with pytest.raises(ValueError, match="not on loopback"):
        zenoh_config("client", connect=["tcp/10.0.0.1:7447"])


def test_router_and_client_exchange_json_and_runs_do_not_cross_talk():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = ControlPlane(open_session("router", ep), "runA")
    client = ControlPlane(open_session("client", ep), "runA")
    other = ControlPlane(open_session("client", ep), "runB")
    try:
        q = router.subscribe_queue("ack", "*")
        time.sleep(0.3)  # let the subscription reach the clients
        other.put_json({"k": 99}, "ack", "ecu")
        for k in range(50):
            client.put_json({"k": k}, "ack", "plant")
        got = [q.get(timeout=5) for _ in range(50)]
        assert [key for key, _ in got] == ["rig/runA/ack/plant"] * 50
        assert got[-1][1] == b'{"k":49}'
        time.sleep(0.1)
        assert q.empty()
    finally:
        for cp in (client, other, router):
            cp.close()
