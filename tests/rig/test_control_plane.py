"""Zenoh control plane: two real sessions on loopback with scouting off; record batch framing."""
import contextlib
import queue
import time

import pytest

from runtime.control_plane import ControlPlane, decode_records, encode_records, open_session, zenoh_config
from runtime.free_ports import free_port


def test_record_batches_round_trip_and_truncation_is_detected():
    recs = [("/can/VehicleDynamics", 10, b'{"a":1}'), ("/udp/EgoState", -5, b"{}"), ("/x", 0, b"")]
    batch = encode_records(recs)
    assert list(decode_records(batch)) == recs
    with pytest.raises(ValueError, match="truncated"):
        list(decode_records(batch[:-3]))


def test_endpoints_off_loopback_are_refused():
    with pytest.raises(ValueError, match="not on loopback"):
        zenoh_config("client", connect=["tcp/10.0.0.1:7447"])


PROBE = "probe"


def _wait_for_sample(q: "queue.SimpleQueue", send, timeout_s: float = 10.0) -> tuple[str, bytes]:
    """Send probes until the subscriber behind ``q`` gets one (its subscription has reached the
    sender), for up to ``timeout_s``; the first sample it gets."""
    deadline = time.monotonic() + timeout_s
    while True:
        send()
        try:
            return q.get(timeout=0.05)
        except queue.Empty:
            assert time.monotonic() < deadline, f"no sample within {timeout_s} s: the subscription did not spread"


def _get_skipping_probes(q: "queue.SimpleQueue", n: int, timeout_s: float = 10.0) -> list[tuple[str, bytes]]:
    got = []
    while len(got) < n:
        key, payload = q.get(timeout=timeout_s)
        if not key.endswith("/" + PROBE):
            got.append((key, payload))
    return got


@contextlib.contextmanager
def _planes(*client_runs: str):
    """A router's control plane for run A and one client's per run named, on a free loopback port;
    all closed afterwards."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = ControlPlane(open_session("router", ep), "runA")
    clients = [ControlPlane(open_session("client", ep), run) for run in client_runs]
    try:
        yield router, *clients
    finally:
        for cp in (*clients, router):
            cp.close()


def test_router_and_client_exchange_json_and_runs_do_not_cross_talk():
    with _planes("runA", "runB") as (router, client, other):
        q = router.subscribe_queue("ack", "*")
        q_b = ControlPlane(router.session, "runB").subscribe_queue("ack", "*")  # the router's view of run B
        # until each client's puts reach the router (no fixed sleep: the subscriptions spread when they do)
        _wait_for_sample(q, lambda: client.put_json({}, "ack", PROBE))
        _wait_for_sample(q_b, lambda: other.put_json({}, "ack", PROBE))
        other.put_json({"k": 99}, "ack", "ecu")
        for k in range(50):
            client.put_json({"k": k}, "ack", "plant")
        got = _get_skipping_probes(q, 50)
        assert [key for key, _ in got] == ["rig/runA/ack/plant"] * 50
        assert got[-1][1] == b'{"k":49}'
        # run B's message reached the router (its own subscriber has it) and not run A's subscriber
        assert _get_skipping_probes(q_b, 1) == [("rig/runB/ack/ecu", b'{"k":99}')]
        late = []
        while not q.empty():
            late.append(q.get_nowait()[0])
        assert set(late) <= {f"rig/runA/ack/{PROBE}"}, late


def _shared_memory_maps() -> list[str]:
    with open("/proc/self/maps") as maps:
        return [line.split()[-1] for line in maps if "/dev/shm/" in line]


def test_record_batches_go_over_tcp_not_zenohs_shared_memory():
    """Zenoh's shared-memory transport, on by default, mapped a 16 MB pool (``/dev/shm/*.zenoh``)
    the first time a process put more than 3 KB: 8-9 ms of CPU in that put, a missed real-time
    deadline in every process 0.2 s into a run, and a segment left in /dev/shm by any process
    killed with SIGKILL. The rig's sessions keep it off (runtime.control_plane.zenoh_config)."""
    before = set(_shared_memory_maps())
    with _planes("runA", "runA") as (_router, client, recorder):
        q = recorder.subscribe_queue("rec", "*")
        _wait_for_sample(q, lambda: client.put_bytes(b"", "rec", PROBE))
        batches = [bytes([i]) * 8000 for i in range(3)]   # past Zenoh's 3 KB shared-memory threshold
        for batch in batches:
            client.put_bytes(batch, "rec", "plant")
        assert [p for _k, p in _get_skipping_probes(q, 3)] == batches
        assert set(_shared_memory_maps()) == before, "a Zenoh session mapped shared memory"
