"""The run's port numbers: free, outside the kernel's ephemeral range, never handed out twice.

Found on a loaded machine: two tests failed with "Address already in use" because the number
``bind(0)`` returned lay in the ephemeral range and an outgoing connection took it before the
rig's process bound it.
"""
from __future__ import annotations

import socket

from runtime.free_ports import chosen_range, ephemeral_range, free_port


def test_ports_are_below_the_ephemeral_range_bindable_and_unique_within_a_process():
    eph_low = ephemeral_range()[0]
    low, high = chosen_range()
    assert high == eph_low and low < high
    ports = [free_port(kind) for _ in range(200) for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM)]
    assert len(set(ports)) == len(ports)
    assert all(low <= p < high for p in ports), "a port from the range connect() draws from"
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):   # free means a bind succeeds
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", free_port(kind)))


def test_a_port_in_use_is_not_handed_out():
    low, high = chosen_range()
    held = []
    try:   # hold a slice of the range; none of those numbers may come back
        for port in range(low, low + 2000):
            s = socket.socket()
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                s.close()
                continue
            held.append(s)
        taken = {s.getsockname()[1] for s in held}
        assert not taken & {free_port() for _ in range(300)}
    finally:
        for s in held:
            s.close()
