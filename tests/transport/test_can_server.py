"""The rig's loopback virtual CAN bus (socketcand protocol server): protocol, robustness, bus model.

Every test talks to a real server over real TCP sockets on 127.0.0.1, with python-can's own
socketcand client or with a raw socket where the test needs to misbehave on purpose.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from transport.can_bus_timing import can_frame_bit_count, crc15_can
from transport.socketcand_server import VirtualCanServer

REPO = Path(__file__).resolve().parents[2]
LOOPBACK = "127.0.0.1"

# python-can's socketcand client logs a warning for every TCP read that ends inside a command
logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)


def wait_until(predicate, timeout_s: float = 15.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


class RawClient:
    """A socketcand client on a plain socket, for tests that need exact bytes or misbehaviour."""

    def __init__(self, port: int, channel: str | None = "vcan0", raw: bool = True,
                 rcvbuf: int | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(10)
        self.sock.connect((LOOPBACK, port))
        self.buffer = b""
        assert self.sock.recv(256) == b"< hi >"
        if channel is not None:
            self.sock.sendall(f"< open {channel} >".encode())
            assert self.sock.recv(256) == b"< ok >"
            if raw:
                self.sock.sendall(b"< rawmode >")
                assert self.sock.recv(256) == b"< ok >"

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def tokens(self, n: int, timeout_s: float = 10.0) -> list[str]:
        out: list[str] = []
        deadline = time.monotonic() + timeout_s
        while len(out) < n:
            while b">" in self.buffer and len(out) < n:
                token, self.buffer = self.buffer.split(b">", 1)
                out.append(token.decode().strip() + " >")
            if len(out) >= n:
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"got {len(out)} of {n} tokens: {out[-3:]}")
            self.sock.settimeout(remaining)
            chunk = self.sock.recv(65536)
            if not chunk:
                raise AssertionError(f"server closed the connection after {len(out)} tokens")
            self.buffer += chunk
        return out

    def close(self) -> None:
        self.sock.close()


def pc_client(port: int, channel: str = "vcan0") -> can.BusABC:
    return can.Bus(interface="socketcand", channel=channel, host=LOOPBACK, port=port, tcp_tune=True)


@pytest.fixture()
def server():
    srv = VirtualCanServer().start()
    yield srv
    srv.stop()


def frame(can_id: int, data: bytes, extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=extended)


# ---------------------------------------------------------------------------- protocol

def test_handshake_answers_come_alone_and_frames_reach_the_other_clients_only(server):
    a = RawClient(server.port)  # asserts "< hi >", "< ok >", "< ok >" each in its own read
    b = RawClient(server.port)
    other_channel = RawClient(server.port, channel="can1")
    a.send(b"< send 101 8 1 22 33 44 55 66 77 FF >")
    (token,) = b.tokens(1)
    words = token.split()
    assert words[:3] == ["<", "frame", "101"] and words[-1] == ">"
    seconds, usec = words[3].split(".")
    assert len(usec) == 6 and abs(int(seconds) + int(usec) / 1e6 - time.time()) < 60
    assert words[4] == "01223344556677FF"
    a.sock.settimeout(0.3)
    with pytest.raises(TimeoutError):
        a.sock.recv(256)  # no echo to the sender
    other_channel.sock.settimeout(0.3)
    with pytest.raises(TimeoutError):
        other_channel.sock.recv(256)  # channels are separate buses
    stats = server.stats
    assert stats["channels"]["vcan0"]["frames_in"] == 1
    assert stats["channels"]["vcan0"]["frames_out"] == 1
    assert stats["channels"]["can1"]["frames_in"] == 0
    assert stats["clients"] == 3
    for c in (a, b, other_channel):
        c.close()


def test_python_can_clients_exchange_standard_extended_and_empty_frames(server):
    a, b = pc_client(server.port), pc_client(server.port)
    try:
        sent = [frame(0x101, bytes(range(8))), frame(0x7FF, b"\x00"), frame(0x000, b""),
                frame(0x1ABCDEF0, b"\xde\xad\xbe\xef", extended=True), frame(0x123, b"\xff" * 8)]
        for msg in sent:
            a.send(msg)
        for msg in sent:
            got = b.recv(10)
            assert got is not None
            assert (got.arbitration_id, got.is_extended_id, bytes(got.data), got.dlc) == \
                (msg.arbitration_id, msg.is_extended_id, bytes(msg.data), len(msg.data))
            assert abs(got.timestamp - time.time()) < 60
        b.send(frame(0x202, b"\x01\x02"))
        back = a.recv(10)
        assert back is not None and back.arbitration_id == 0x202
        assert a.recv(0.2) is None and b.recv(0.2) is None  # nothing echoed
    finally:
        a.shutdown()
        b.shutdown()


def test_echo_and_errors_before_raw_mode(server):
    c = RawClient(server.port, channel=None)
    c.send(b"< echo >")
    assert c.sock.recv(256) == b"< echo >"
    c.send(b"< rawmode >")  # raw mode needs an open channel first
    assert c.sock.recv(256).startswith(b"< error ")
    c.send(b"< open vcan0 >")
    assert c.sock.recv(256) == b"< ok >"
    c.send(b"< open vcan1 >")  # already open
    assert c.sock.recv(256).startswith(b"< error ")
    c.send(b"< rawmode >")
    assert c.sock.recv(256) == b"< ok >"
    c.send(b"< echo >")
    assert c.tokens(1) == ["< echo >"]
    assert server.stats["parse_errors"] == 2
    c.close()


# ---------------------------------------------------------------------------- robustness

def test_malformed_lines_are_counted_and_skipped(server):
    bad = RawClient(server.port)
    listener = pc_client(server.port)
    try:
        bad.send(b"hello world\n"               # text outside < >
                 b"< send 1Z3 8 >"               # bad hex
                 b"< send 101 9 1 2 3 4 5 6 7 8 9 >"  # DLC 9 on classic CAN
                 b"< send 101 3 1 2 >"           # DLC does not match the bytes
                 b"< send 800 1 1 >"             # standard id out of range
                 b"< send 101 1 100 >"           # byte out of range
                 b"< bogus >"                    # unknown command
                 b"< >"                          # empty
                 b"< send 101 8 1 2 3 "          # unterminated, then a good one
                 b"< send 101 2 11 22 >")
        got = listener.recv(10)
        assert got is not None and got.arbitration_id == 0x101 and bytes(got.data) == b"\x11\x22"
        wait_until(lambda: server.stats["parse_errors"] == 9, what="9 parse errors")
        bad.send(b"\xff\xfe< \x80\x81 >" + b"< send " + b"1" * 600)  # non-ASCII, then overlong
        wait_until(lambda: server.stats["parse_errors"] == 12, what="12 parse errors")
        bad.send(b"> < send 7FF 1 AA >")
        got = listener.recv(10)
        assert got is not None and got.arbitration_id == 0x7FF and bytes(got.data) == b"\xaa"
        assert listener.recv(0.2) is None
        assert server.running
        assert server.stats["connected"][0]["parse_errors"] >= 12
    finally:
        bad.close()
        listener.shutdown()


def test_client_disconnect_mid_stream(server):
    sender = pc_client(server.port)
    receiver = pc_client(server.port)
    try:
        quitter = RawClient(server.port)
        quitter.send(b"< send 101 8 01 02 03")  # half a command, then gone
        quitter.close()
        aborter = RawClient(server.port)
        aborter.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        for i in range(200):
            sender.send(frame(0x100 + (i % 16), i.to_bytes(2, "little")))
        aborter.close()  # reset with frames queued for it
        for i in range(200, 400):
            sender.send(frame(0x100 + (i % 16), i.to_bytes(2, "little")))
        for i in range(400):
            got = receiver.recv(10)
            assert got is not None and int.from_bytes(got.data, "little") == i
        wait_until(lambda: server.stats["clients"] == 2, what="dead clients removed")
        stats = server.stats
        assert stats["disconnects"] == 2 and stats["clients_total"] == 4
        assert stats["channels"]["vcan0"]["frames_in"] == 400
        assert server.running
    finally:
        sender.shutdown()
        receiver.shutdown()


def test_a_client_that_does_not_read_does_not_block_the_others():
    with VirtualCanServer(client_buffer_limit=4096, client_socket_sndbuf=4096) as srv:
        stalled = RawClient(srv.port, rcvbuf=4096)  # never reads
        tx, rx = pc_client(srv.port), pc_client(srv.port)
        try:
            n = 0
            # the fast client reads every 20 frames (1 kB), well inside its 4 kB buffer
            for _ in range(150):
                for _ in range(20):
                    tx.send(frame(0x201, n.to_bytes(4, "little") + bytes(4)))
                    n += 1
                for expected in range(n - 20, n):
                    got = rx.recv(10)
                    assert got is not None, f"fast client starved at frame {expected}"
                    assert int.from_bytes(got.data[:4], "little") == expected
            stats = srv.stats
            by_peer = {c["peer"]: c for c in stats["connected"]}
            host, port = stalled.sock.getsockname()
            slow = by_peer[f"{host}:{port}"]
            assert slow["frames_dropped"] > 0
            assert slow["frames_dropped"] + slow["frames_out"] == n
            assert stats["channels"]["vcan0"]["frames_dropped"] == slow["frames_dropped"]
            assert sum(c["frames_dropped"] for c in stats["connected"]) == slow["frames_dropped"]
            # what the stalled client does get is in order
            stalled.sock.setblocking(True)
            tokens = stalled.tokens(slow["frames_out"], timeout_s=20)
            seq = [int.from_bytes(bytes.fromhex(t.split()[4])[:4], "little") for t in tokens]
            assert seq == sorted(seq) and len(set(seq)) == len(seq)
        finally:
            stalled.close()
            tx.shutdown()
            rx.shutdown()


def test_handshake_succeeds_while_the_bus_is_busy(server):
    """Frames must not share a TCP read with the '< ok >' that python-can's client expects alone."""
    sender = pc_client(server.port)
    stop = threading.Event()

    def flood():
        i = 0
        while not stop.is_set():
            sender.send(frame(0x201, (i & 0xFFFFFFFF).to_bytes(4, "little")))
            i += 1
            if i % 20 == 0:
                time.sleep(0.0005)

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    try:
        for _ in range(15):
            bus = pc_client(server.port)  # raises CanError if the handshake reply is not alone
            try:
                assert bus.recv(10) is not None
            finally:
                bus.shutdown()
    finally:
        stop.set()
        thread.join(10)
        sender.shutdown()


def test_refuses_non_loopback_hosts():
    with pytest.raises(ValueError, match="not a loopback address"):
        VirtualCanServer(host="0.0.0.0")
    VirtualCanServer(host="0.0.0.0", allow_non_loopback=True)  # allowed on request (not started)
    VirtualCanServer(host="localhost")
    with pytest.raises(ValueError):
        VirtualCanServer(port=70000)


def test_stop_is_idempotent_and_frees_the_port():
    srv = VirtualCanServer()
    srv.stop()  # before start: nothing to do
    srv.start()
    port = srv.port
    client = pc_client(port)
    srv.stop()
    srv.stop()
    assert not srv.running
    client.shutdown()
    with VirtualCanServer(port=port) as again:  # SO_REUSEADDR: the port can be bound again at once
        assert again.port == port


# ---------------------------------------------------------------------------- bus model

def test_crc15_check_value():
    bits = [(byte >> (7 - i)) & 1 for byte in b"123456789" for i in range(8)]
    assert crc15_can(bits) == 0x059E  # CRC-15/CAN check value


def test_frame_bit_count_known_values():
    # id 0, DLC 0: 34 zero bits (CRC of zeros is 0) -> 6 stuff bits; + 10 tail + 3 IFS
    assert can_frame_bit_count(0, b"") == 53
    assert can_frame_bit_count(0, b"", include_interframe_space=False) == 50
    with pytest.raises(ValueError):
        can_frame_bit_count(0x800, b"")
    with pytest.raises(ValueError):
        can_frame_bit_count(0x1, bytes(9))


def stuffed_length(bits: list[int]) -> int:
    out: list[int] = []
    for bit in bits:
        out.append(bit)
        if len(out) >= 5 and len(set(out[-5:])) == 1:
            out.append(1 - bit)
    return len(out)


def reference_bits(can_id: int, data: bytes, extended: bool) -> list[int]:
    def field_bits(value, width):
        return [int(c) for c in format(value, f"0{width}b")]
    if extended:
        head = [0] + field_bits(can_id >> 18, 11) + [1, 1] + field_bits(can_id & 0x3FFFF, 18) + [0, 0, 0]
    else:
        head = [0] + field_bits(can_id, 11) + [0, 0, 0]
    body = head + field_bits(len(data), 4) + [b for byte in data for b in field_bits(byte, 8)]
    return body + field_bits(crc15_can(body), 15)


@settings(max_examples=300, deadline=None)
@given(st.booleans(), st.integers(0, 0x1FFFFFFF), st.binary(max_size=8))
def test_frame_bit_count_matches_reference_stuffing(extended, raw_id, data):
    can_id = raw_id if extended else raw_id & 0x7FF
    bits = reference_bits(can_id, data, extended)
    expected = stuffed_length(bits) + 10 + 3
    assert can_frame_bit_count(can_id, data, extended) == expected
    fixed = (67 if extended else 47) + 8 * len(data)
    worst = fixed + (len(bits) - 1) // 4
    assert fixed <= expected <= worst


def test_bus_load_statistics(server):
    a, b = pc_client(server.port), pc_client(server.port)
    try:
        frames = [frame(0x201 + (i % 5), bytes([i % 256] * 8)) for i in range(50)]
        for msg in frames:
            a.send(msg)
        for _ in frames:
            assert b.recv(10) is not None
        stats = server.stats["channels"]["vcan0"]
        bits = sum(can_frame_bit_count(m.arbitration_id, bytes(m.data)) for m in frames)
        assert stats["bits"] == bits
        assert stats["busload_mean"] > 0
        assert stats["busload_recent"] > 0
        assert stats["busload_recent"] <= bits / 500_000 / 1e-3  # bounded by a 1 ms minimum window
    finally:
        a.shutdown()
        b.shutdown()


def test_timing_model_arbitrates_by_identifier():
    bitrate = 125_000
    with VirtualCanServer(bitrate_bps=bitrate, model_timing=True) as srv:
        a, b = RawClient(srv.port), RawClient(srv.port)
        # one write: 7FF takes the idle bus at once, the rest contend when it is free again
        a.send(b"< send 7FF 1 1 >< send 500 1 2 >< send 00040000 1 3 >"
               b"< send 100 1 4 >< send 001 1 5 >< send 300 1 6 >")
        tokens = b.tokens(6)
        ids = [t.split()[2] for t in tokens]
        assert ids == ["7FF", "001", "00040000", "100", "300", "500"]
        stamps = [float(t.split()[3]) for t in tokens]
        durations = [can_frame_bit_count(int(i, 16), b"\x00", len(i) == 8) / bitrate for i in ids]
        for k in range(1, 6):
            # back to back on the modelled bus: the stamps are transmission end times
            assert stamps[k] - stamps[k - 1] >= 0.9 * durations[k]
        stats = srv.stats["channels"]["vcan0"]
        assert stats["max_pending"] >= 5 and stats["bus_overruns"] == 0
        assert stats["max_queue_delay_s"] >= sum(durations[:5]) * 0.9
        a.close()
        b.close()


# ---------------------------------------------------------------------------- as a process

def server_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT])
def test_runs_as_its_own_process(tmp_path, stop_signal):
    ready = tmp_path / "port"
    proc = subprocess.Popen([sys.executable, "-m", "transport.socketcand_server", "--port", "0",
                             "--ready-file", str(ready)], cwd=REPO, env=server_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(ready.exists, timeout_s=30, what="ready file")
        port = int(ready.read_text())
        a, b = pc_client(port), pc_client(port)
        a.send(frame(0x205, b"\x01\x02\x03\x04\x05\x06\x07\x08"))
        got = b.recv(10)
        assert got is not None and bytes(got.data) == bytes(range(1, 9))
        a.shutdown()
        b.shutdown()
        proc.send_signal(stop_signal)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1])["virtual_can_server_stats"]
    assert stats["frames_in"] == 1 and stats["frames_out"] == 1 and stats["clients"] == 0
    assert stats["clients_total"] == 2


def test_process_refuses_a_non_loopback_host(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "transport.socketcand_server", "--host", "0.0.0.0",
                           "--ready-file", str(tmp_path / "port")], cwd=REPO, env=server_env(),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "not a loopback address" in proc.stderr
    assert not (tmp_path / "port").exists()


def test_frame_bit_count_keeps_a_bounded_header_cache_and_the_reference_count():
    """The per-id header state is cached; a client sending ever new ids neither grows it without
    bound nor gets other counts than the bit-by-bit reference."""
    import random
    from transport import can_bus_timing
    rnd = random.Random(11)
    for i in range(can_bus_timing._HEADER_CACHE_MAX + 500):
        can_id = rnd.randrange(1 << 29)
        data = bytes(rnd.randrange(256) for _ in range(rnd.randrange(9)))
        if i % 97 == 0:
            assert can_frame_bit_count(can_id, data, True) == stuffed_length(reference_bits(can_id, data, True)) + 13
        else:
            can_frame_bit_count(can_id, data, True)
        assert len(can_bus_timing._headers) <= can_bus_timing._HEADER_CACHE_MAX
    for can_id, data in ((0x201, bytes(8)), (0x201, b"\xff" * 8), (0x7FF, b"\x00\xff" * 4)):
        assert can_frame_bit_count(can_id, data) == stuffed_length(reference_bits(can_id, data, False)) + 13
