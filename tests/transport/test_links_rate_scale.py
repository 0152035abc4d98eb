"""--rate-scale N: each periodic message goes on the wire N times per cycle, each a new frame."""
from __future__ import annotations

import json

import can
import pytest

from runtime.control_plane import encode_json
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


def test_the_records_of_copies_are_what_decoding_each_frame_gives():
    """The codec decodes a copy (the payload of the last frame of its id but the counter) from that
    frame's signals: each record must be what a fresh codec decoding the copy itself gives."""
    codec = VehicleCanCodec()
    with can.Bus(interface="virtual", channel="rec_copies") as tx_bus:
        records = []
        tx = CanLinkEnd(tx_bus, VehicleCanCodec(), "PLANT", {}, lambda *r: records.append(r), repeat=5)
        for k in range(3):
            tx.send("VehiclePosition", {"PosX": 1.5 * k, "PosY": -2.0}, k * 10_000_000)
            tx.send("WheelSpeeds", {"WheelSpeedFront": 3.0, "WheelSpeedRear": 3.0 + k}, k * 10_000_000)
        assert len(records) == 30
        # the sender writes each record's JSON straight (VehicleCanCodec.recorded_json): byte for
        # byte what encoding the receiver's decoded form gives
        assert all(type(encoded) is bytes for _t, _k, encoded in records)
        records = [(topic, t, json.loads(encoded), encoded) for topic, t, encoded in records]
        for topic, _t, form, encoded in records:
            msg = can.Message(arbitration_id=form["frame_id"], data=bytes.fromhex(form["data_hex"]),
                              is_extended_id=False)
            assert encoded == encode_json(codec.recorded_form(codec.decode(msg))), topic
        assert [f["alive_counter"] for t, _, f, _e in records if t == "/can/WheelSpeeds"] == list(range(15))
