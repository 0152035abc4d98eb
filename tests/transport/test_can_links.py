"""The CAN link end: out-of-range signals are sent saturated and counted, never a crash."""
import time

import can

from transport.can_codec import VehicleCanCodec
from transport.links import CanLinkEnd


def test_out_of_range_signal_is_saturated_and_counted():
    codec = VehicleCanCodec()
    with can.Bus(interface="virtual", channel="sat") as tx_bus, can.Bus(interface="virtual", channel="sat") as rx_bus:
        recorded = []
        tx = CanLinkEnd(tx_bus, codec, "PLANT", {}, lambda *a: recorded.append(a))
        rx = CanLinkEnd(rx_bus, codec, "ECU", {}, lambda *a: None)
        tx.send("WheelSpeeds", {"WheelSpeedFront": 400.0, "WheelSpeedRear": -400.0}, 0)
        tx.send("WheelSpeeds", {"WheelSpeedFront": 10.0, "WheelSpeedRear": 10.0}, 10_000_000)
        assert tx.saturated["WheelSpeeds"] == 1 and tx.stats()["saturated"] == {"WheelSpeeds": 1}
        assert rx.poll(1.0)
        assert rx.latest["WheelSpeeds"]["WheelSpeedFront"] == 327.67
        assert rx.latest["WheelSpeeds"]["WheelSpeedRear"] == -327.68
        assert rx.poll(1.0) and rx.latest["WheelSpeeds"]["WheelSpeedFront"] == 10.0
        assert [r[0] for r in recorded] == ["/can/WheelSpeeds"] * 2


def test_non_finite_signal_is_not_sent_and_counted():
    codec = VehicleCanCodec()
    with can.Bus(interface="virtual", channel="nan") as tx_bus, can.Bus(interface="virtual", channel="nan") as rx_bus:
        sent = {}
        tx = CanLinkEnd(tx_bus, codec, "PLANT", sent, lambda *a: None)
        tx.send("WheelSpeeds", {"WheelSpeedFront": float("nan"), "WheelSpeedRear": 1.0}, 0)
        assert tx.unsendable["WheelSpeeds"] == 1 and sent == {}
        assert rx_bus.recv(0.05) is None


def test_a_cycles_frames_go_to_the_socketcand_server_in_one_write_and_arrive_in_order():
    """CanLinkEnd.open's link ends hold a cycle's frames until pump(): through the rig's socketcand
    server and python-can's own client they arrive all, in the order sent, after the pump and not
    before, and the server read the cycle as one TCP write (its bytes in one recv)."""
    from transport.can_bus import frame_batch_sender, open_can_bus
    from transport.socketcand_server import VirtualCanServer
    codec = VehicleCanCodec()
    with VirtualCanServer(identify_peers=False) as server:
        tx_bus, _ = open_can_bus("socketcand", port=server.port)
        rx_bus, _ = open_can_bus("socketcand", port=server.port)
        try:
            assert frame_batch_sender(tx_bus).__name__ == "send_together"
            tx = CanLinkEnd(tx_bus, codec, "PLANT", {}, lambda *a: None, hold_until_pump=True)
            time.sleep(0.3)   # both in raw mode on the server (its hold-off for a new member)
            reads = []
            orig_read = server._read
            server._read = lambda client: (reads.append(client.bytes_in), orig_read(client))
            names = ["VehicleMotion", "VehiclePosition", "VehicleHeading", "VehicleDynamics", "WheelSpeeds"]
            for n in names:
                tx.send(n, {s: 0.0 for s in codec.signal_names(n)}, 0)
            assert rx_bus.recv(0.2) is None            # held until the cycle ends
            tx.pump(0)
            got = []
            deadline = time.monotonic() + 5
            while len(got) < len(names) and time.monotonic() < deadline:
                msg = rx_bus.recv(0.5)
                if msg is not None:
                    got.append(msg.arbitration_id)
            assert got == [codec.frame_id(n) for n in names]
            assert len(reads) == 1, f"the server read the cycle in {len(reads)} pieces"
        finally:
            tx_bus.shutdown()
            rx_bus.shutdown()


def test_a_batch_longer_than_the_clients_read_arrives_whole_and_quietly(caplog):
    """python-can's client reads 1024 bytes at a time: a 50-frame cycle (--rate-scale 10) ends reads
    inside frames, which it completes from the next read. Every frame arrives, and the client's
    warning about each such read (thousands a run) is filtered out."""
    import logging
    from transport.can_bus import open_can_bus
    from transport.socketcand_server import VirtualCanServer
    codec = VehicleCanCodec()
    with VirtualCanServer(identify_peers=False) as server:
        tx_bus, _ = open_can_bus("socketcand", port=server.port)
        rx_bus, _ = open_can_bus("socketcand", port=server.port)
        try:
            tx = CanLinkEnd(tx_bus, codec, "PLANT", {}, lambda *a: None, repeat=10, hold_until_pump=True)
            time.sleep(0.3)
            with caplog.at_level(logging.DEBUG, logger="can.interfaces.socketcand.socketcand"):
                for n in ["VehicleMotion", "VehiclePosition", "VehicleHeading", "VehicleDynamics", "WheelSpeeds"]:
                    tx.send(n, {s: 0.5 for s in codec.signal_names(n)}, 0)
                tx.pump(0)
                got = 0
                deadline = time.monotonic() + 5
                while got < 50 and time.monotonic() < deadline:
                    got += rx_bus.recv(0.5) is not None
            assert got == 50
            assert not [r for r in caplog.records if "incomplete" in r.getMessage()]
        finally:
            tx_bus.shutdown()
            rx_bus.shutdown()


def test_the_batched_send_command_is_python_cans_own_for_every_frame_shape():
    """What the rig writes for a node's frames in one go is, frame by frame, the command python-can's
    socketcand client writes (so a real socketcand reads it the same)."""
    import random
    from can.interfaces.socketcand.socketcand import convert_can_message_to_ascii_message
    from transport.can_bus import socketcand_send_command
    rnd = random.Random(7)
    for _ in range(3000):
        extended = rnd.random() < 0.3
        can_id = rnd.randrange(1 << 29) if extended else rnd.randrange(1 << 11)
        data = bytes(rnd.randrange(256) for _ in range(rnd.randrange(9)))
        msg = can.Message(arbitration_id=can_id, is_extended_id=extended, data=data)
        assert socketcand_send_command(msg) == convert_can_message_to_ascii_message(msg), msg
