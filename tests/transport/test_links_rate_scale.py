"""--rate-scale N: each periodic message goes on the wire N times per cycle, each a new frame."""
from __future__ import annotations

import can
import pytest

from transport.can_codec import VehicleCanCodec
from transport.links import CanLinkEnd
from transport.can_bus_timing import can_frame_bit_bounds, can_frame_bit_count


def test_a_repeated_can_send_puts_n_frames_with_successive_counters_on_the_bus():
    codec = VehicleCanCodec()
    with can.Bus(interface="virtual", channel="rs") as tx_bus, can.Bus(interface="virtual", channel="rs") as rx_bus:
        sent: dict = {}
        records = []
        tx = CanLinkEnd(tx_bus, codec, "ECU", sent, lambda *r: records.append(r), repeat=4)
        rx = CanLinkEnd(rx_bus, VehicleCanCodec(), "PLANT", {}, lambda *r: None)
        for k in range(3):
            tx.send("SteeringCommand", {"SteerAngleCmd": 0.1, "CmdValid": 1, "SafetyFilterActive": 0}, k * 10_000_000)
        while rx.poll(0.0):
            pass
        rx.end_of_frame(0)
    assert sent["SteeringCommand"] == 12 and len(records) == 12
    assert rx.valid["SteeringCommand"] == 12
    assert rx.e2e["SteeringCommand"].summary()["counts"] == {"OK": 12}


@pytest.mark.parametrize("repeat", [0, -1, 1.5, True])
def test_rate_scale_must_be_a_whole_number_from_one(repeat):
    with can.Bus(interface="virtual", channel="rs2") as bus, pytest.raises(ValueError, match="rate scale"):
        CanLinkEnd(bus, VehicleCanCodec(), "ECU", {}, lambda *r: None, repeat=repeat)


@pytest.mark.parametrize("dlc", range(9))
def test_bit_bounds_bracket_the_exact_count(dlc):
    lo, hi = can_frame_bit_bounds(dlc)
    for data in (bytes(dlc), bytes([0xFF] * dlc), bytes([0x0F, 0x87, 0x3C, 0xE1, 0x78, 0x1E, 0xC3, 0xF0][:dlc])):
        for can_id in (0x000, 0x101, 0x7FF):
            assert lo <= can_frame_bit_count(can_id, data) <= hi
    assert can_frame_bit_bounds(8) == (111, 135)
