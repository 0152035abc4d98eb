"""Opening the vehicle CAN bus, and back-to-back transport tests run on every available backend.

The back-to-back tests are written once (like python-can's ``test/back2back_test.py``) and run on
each backend that this machine has: the rig's loopback virtual CAN bus (socketcand protocol server
in its own process) always, SocketCAN ``vcan0`` only where the kernel has it. The ECU and plant
sides are separate OS processes (this file run as a script), a third process listens like the
recorder, and every frame is a real DBC frame with counter and CRC.

Run as a peer: ``python test_can_bus.py --peer ROLE --interface ... --channel ... [--port P]``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
if __name__ == "__main__" and str(REPO) not in sys.path:  # run as a peer process
    sys.path.insert(0, str(REPO))

import can  # noqa: E402
import pytest  # noqa: E402

from transport.can_bus import open_can_bus, vcan_available  # noqa: E402
from transport.can_codec import FrameError, VehicleCanCodec  # noqa: E402
from transport.socketcand_server import VirtualCanServer  # noqa: E402

logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)

FRAMES_PER_SIDE = 1000
PEER_TIMEOUT_S = 45.0
SEND_PERIOD_S = 0.0005  # each side offers 2000 frames/s: 1000 frames in about half a second


# ---------------------------------------------------------------------------- the traffic

def frame_values(codec: VehicleCanCodec, name: str, i: int) -> dict[str, float | int]:
    """Deterministic signal values for frame i of a message, spread over each signal's whole range
    (both ends included every few frames)."""
    values: dict[str, float | int] = {}
    message = codec.database.get_message_by_name(name)
    for k, signal_name in enumerate(codec.signal_names(name)):
        sig = message.get_signal_by_name(signal_name)
        low = round(sig.minimum / sig.scale)
        high = round(sig.maximum / sig.scale)
        span = high - low + 1
        pick = (i + k) % 7
        raw = low if pick == 0 else high if pick == 1 else low + (i * 2654435761 + k * 40503) % span
        value = raw * sig.scale
        values[signal_name] = int(round(value)) if float(sig.scale).is_integer() else value
    return values


def planned_frames(node: str, count: int) -> list[tuple[int, str]]:
    """(frame id, data hex) of the frames a node sends, in order, from a fresh codec."""
    codec = VehicleCanCodec()
    names = codec.messages_sent_by(node)
    out = []
    for i in range(count):
        name = names[i % len(names)]
        msg = codec.encode(name, frame_values(codec, name, i))
        out.append((msg.arbitration_id, bytes(msg.data).hex()))
    return out


# ---------------------------------------------------------------------------- the peer process

SOCKETCAN_RCVBUF_BYTES = 8 << 20  # the kernel books twice that: some 20000 frames, 5 s of this test's traffic
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux asm-generic/socket.h; Python lacks it


def hold_a_burst(bus: can.BusABC) -> None:
    """Give a SocketCAN peer's socket room for seconds of traffic. The kernel drops a CAN frame that
    arrives while the socket's receive queue is full (212992 bytes by default: about 250 frames,
    60 ms of this test's 4000 frames/s), and a peer that waits that long for the CPU (in the one-CPU
    UML guest of `rig vcan-run` on a busy host it does) would lose frames the bus delivered.
    As root SO_RCVBUFFORCE passes net.core.rmem_max; otherwise SO_RCVBUF gets what that allows."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return
    for option in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, SOCKETCAN_RCVBUF_BYTES)
            return
        except OSError:
            continue


def run_peer(args: argparse.Namespace) -> int:
    bus, description = open_can_bus(args.interface, channel=args.channel, port=args.port)
    if args.interface == "socketcan":
        hold_a_burst(bus)
    codec = VehicleCanCodec()
    received: list[tuple[int, str]] = []
    bad: list[str] = []
    sends = 0

    def take(msg: can.Message | None) -> None:
        if msg is None:
            return
        try:
            decoded = codec.decode(msg)
            for name, value in decoded.signals.items():
                if value != value:  # NaN can never come out of an integer raw value
                    bad.append(f"{decoded.name}.{name} is NaN")
        except FrameError as exc:
            bad.append(str(exc))
        received.append((msg.arbitration_id, bytes(msg.data).hex()))

    try:
        print(f"READY {description}", flush=True)
        if sys.stdin.readline().strip() != "GO":
            return 3
        names = codec.messages_sent_by(args.peer.upper()) if args.peer != "listener" else []
        start = time.monotonic()
        for i in range(args.count if names else 0):
            name = names[i % len(names)]
            bus.send(codec.encode(name, frame_values(codec, name, i)))
            sends += 1
            deadline = start + (i + 1) * SEND_PERIOD_S
            # keep reading while pacing, so neither side's receive queue grows
            while True:
                take(bus.recv(0))
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                take(bus.recv(remaining))
        end = time.monotonic() + PEER_TIMEOUT_S
        while len(received) < args.expect and time.monotonic() < end:
            take(bus.recv(0.5))
        take(bus.recv(0.3))  # anything extra (an echo, a duplicate) would show up here
    finally:
        bus.shutdown()
    print(json.dumps({"description": description, "sent": sends, "received": received,
                      "bad": bad}), flush=True)
    return 0


# ---------------------------------------------------------------------------- the test harness

def peer_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


class Peer:
    def __init__(self, role: str, interface: str, channel: str, port: int | None, count: int,
                 expect: int) -> None:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--peer", role, "--interface",
               interface, "--channel", channel, "--count", str(count), "--expect", str(expect)]
        if port is not None:
            cmd += ["--port", str(port)]
        self.role = role
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=peer_env(), stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def line(self, timeout_s: float) -> str:
        try:
            line = self.lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"{self.role} peer said nothing for {timeout_s} s") from None
        if line is None:
            self.proc.wait(10)
            raise AssertionError(f"{self.role} peer exited {self.proc.returncode}: "
                                 f"{self.proc.stderr.read() if self.proc.stderr else ''}")
        return line

    def go(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write("GO\n")
        self.proc.stdin.flush()

    def result(self) -> dict:
        result = json.loads(self.line(PEER_TIMEOUT_S + 30))
        self.proc.wait(30)
        assert self.proc.returncode == 0, self.proc.stderr.read() if self.proc.stderr else ""
        return result

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def start_server_process(tmp_path: Path) -> tuple[subprocess.Popen, int]:
    ready = tmp_path / "can_server.port"
    proc = subprocess.Popen([sys.executable, "-m", "transport.socketcand_server", "--port", "0",
                             "--ready-file", str(ready)], cwd=REPO, env=peer_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"virtual CAN server did not start: {proc.communicate()[1]}")
        time.sleep(0.02)
    return proc, int(ready.read_text())


# the SocketCAN cases carry the ``vcan`` marker, so ``pytest -m vcan`` selects them (and `rig vcan-run`
# runs them inside a UML kernel that has vcan0: tests/transport/test_socketcan_in_uml.py)
BACKENDS = ["virtual_can_server", pytest.param("socketcan_vcan0", marks=pytest.mark.vcan)]


@pytest.fixture(params=BACKENDS)
def backend(request, tmp_path):
    """(interface, channel, port) for a backend, with its server process when it needs one."""
    if request.param == "socketcan_vcan0":
        if not vcan_available("vcan0"):
            pytest.skip("SocketCAN vcan0 is not present in this kernel (no vcan module); the same "
                        "back-to-back tests run on the rig's loopback virtual CAN bus instead")
        yield "socketcan", "vcan0", None
        return
    proc, port = start_server_process(tmp_path)
    try:
        yield "socketcand", "vcan0", port
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        stats = json.loads(out.strip().splitlines()[-1])["virtual_can_server_stats"]
        assert stats["frames_dropped"] == 0 and stats["parse_errors"] == 0, stats


def test_back_to_back_ecu_and_plant_processes(backend, request):
    interface, channel, port = backend
    n = FRAMES_PER_SIDE
    peers = [Peer("ecu", interface, channel, port, n, expect=n),
             Peer("plant", interface, channel, port, n, expect=n),
             Peer("listener", interface, channel, port, 0, expect=2 * n)]
    try:
        for peer in peers:
            ready = peer.line(60)
            assert ready.startswith("READY "), ready
        for peer in peers:
            peer.go()
        ecu, plant, listener = (peer.result() for peer in peers)
    finally:
        for peer in peers:
            peer.kill()
    ecu_frames, plant_frames = planned_frames("ECU", n), planned_frames("PLANT", n)
    assert ecu["sent"] == plant["sent"] == n
    for side in (ecu, plant, listener):
        assert side["bad"] == []
    # each side gets exactly the other side's frames, in order, byte for byte, and never its own
    assert [tuple(f) for f in plant["received"]] == ecu_frames
    assert [tuple(f) for f in ecu["received"]] == plant_frames
    # the listener sees both directions; each sender's order is kept
    seen = [tuple(f) for f in listener["received"]]
    assert len(seen) == 2 * n
    ecu_ids = {0x101, 0x102}
    assert [f for f in seen if f[0] in ecu_ids] == ecu_frames
    assert [f for f in seen if f[0] not in ecu_ids] == plant_frames
    if interface == "socketcand":
        assert "socketcand protocol on 127.0.0.1" in ecu["description"]


def test_back_to_back_all_messages_reach_another_process(backend):
    """Every DBC message (both directions' ids) sent from this process arrives intact in another."""
    interface, channel, port = backend
    codec = VehicleCanCodec()
    a_bus, _ = open_can_bus(interface, channel=channel, port=port)
    peer = Peer("listener", interface, channel, port, 0, expect=len(codec.message_names()) * 16)
    try:
        assert peer.line(60).startswith("READY ")
        peer.go()
        sent = []
        for i in range(16):
            for name in codec.message_names():
                msg = codec.encode(name, frame_values(codec, name, i))
                a_bus.send(msg)
                sent.append((msg.arbitration_id, bytes(msg.data).hex()))
        result = peer.result()
    finally:
        a_bus.shutdown()
        peer.kill()
    assert result["bad"] == []
    assert [tuple(f) for f in result["received"]] == sent
    for frame_id, data_hex in result["received"]:
        decoded = codec.decode(can.Message(arbitration_id=frame_id, is_extended_id=False,
                                           data=bytes.fromhex(data_hex)))
        assert 0 <= decoded.alive_counter < 16


# ---------------------------------------------------------------------------- open_can_bus

def test_auto_falls_back_to_the_virtual_can_server_and_says_so():
    if vcan_available("vcan0"):
        pytest.skip("this kernel has vcan0, so 'auto' picks SocketCAN")
    with VirtualCanServer() as server:
        bus, description = open_can_bus("auto", port=server.port)
        try:
            assert description == (
                "SocketCAN vcan0 not found in this kernel; using the rig's loopback virtual CAN bus "
                f"(socketcand protocol on 127.0.0.1:{server.port}, channel vcan0)")
            assert isinstance(bus, can.BusABC)
            assert bus.channel_info == f"socketcand on vcan0@127.0.0.1:{server.port}"
        finally:
            bus.shutdown()
            bus.shutdown()  # safe twice, as for any python-can bus


def test_auto_without_vcan_needs_a_port():
    if vcan_available("vcan0"):
        pytest.skip("this kernel has vcan0, so 'auto' needs no port")
    with pytest.raises(ValueError, match=r"SocketCAN vcan0 not found.*needs its TCP port"):
        open_can_bus("auto")
    with pytest.raises(ValueError, match="needs its TCP port"):
        open_can_bus("socketcand")


@pytest.mark.vcan
def test_auto_uses_socketcan_when_present():
    if not vcan_available("vcan0"):
        pytest.skip("SocketCAN vcan0 is not present in this kernel")
    bus, description = open_can_bus("auto", port=None)
    try:
        assert description == "SocketCAN vcan0"
    finally:
        bus.shutdown()


def test_udp_multicast_is_refused_with_the_reason():
    with pytest.raises(ValueError, match="leave through the machine's real network"):
        open_can_bus("udp_multicast")
    with pytest.raises(ValueError, match="loopback"):
        open_can_bus("UDP_MULTICAST", channel="239.74.163.2")


def test_other_interfaces_pass_through_to_python_can():
    bus, description = open_can_bus("virtual", channel="rig-test", receive_own_messages=True)
    try:
        assert "in-process only" in description
        bus.send(can.Message(arbitration_id=0x101, data=b"\x01", is_extended_id=False))
        got = bus.recv(1)
        assert got is not None and got.arbitration_id == 0x101
    finally:
        bus.shutdown()
    with pytest.raises(can.CanInterfaceNotImplementedError):
        open_can_bus("no_such_interface")
    with pytest.raises(ValueError):
        open_can_bus("")


def test_vcan_available_checks_the_device_type():
    assert vcan_available("no_such_can_device") is False
    assert vcan_available("lo") is False  # exists, but is not a CAN device
    assert vcan_available("../lo") is False
    assert vcan_available("") is False


# ---------------------------------------------------------------------------- entry point

def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--peer", required=True, choices=["ecu", "plant", "listener"])
    parser.add_argument("--interface", required=True)
    parser.add_argument("--channel", default="vcan0")
    parser.add_argument("--port", type=int)
    parser.add_argument("--count", type=int, default=FRAMES_PER_SIDE)
    parser.add_argument("--expect", type=int, default=FRAMES_PER_SIDE)
    return parser.parse_args(argv)


if __name__ == "__main__":
    sys.exit(run_peer(_parse(sys.argv[1:])))
