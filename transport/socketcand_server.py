"""The rig's loopback virtual CAN bus: a socketcand-protocol server (raw mode).

Where the kernel has no SocketCAN (no ``vcan``), the rig's processes still exchange real CAN frames
through a standard python-can interface: each process opens python-can's ``socketcand`` interface,
which connects over TCP to this server; the server plays the CAN bus and forwards every frame a client
sends to every *other* client that opened the same channel (a CAN controller does not receive its own
frames, and neither does a socketcand client).

Protocol subset spoken: see :mod:`transport.socketcand_protocol` (framing and parsing) and
docs/can_wire.md. Bit timing: :mod:`transport.can_bus_timing`; the clients, frames and channels
(arbitration, bus load): :mod:`transport.can_bus_channel`.

python-can's client reads each handshake answer with a single ``recv(256)`` and compares it exactly,
so every answer is sent alone, and a client that just switched to raw mode gets no frames for
``rawmode_holdoff_s`` (frames are held, not dropped) lest a frame share the TCP read with the ``< ok >``.

A malformed line is counted and skipped. A client that does not read never blocks the others: each
client has its own output buffer, and frames that would grow it past ``client_buffer_limit`` bytes are
dropped for that client and counted (the kernel send buffer of each connection is fixed at
``client_socket_sndbuf`` bytes so that it cannot silently absorb megabytes first).

Bus load is computed from the exact number of bits each frame takes on the wire at ``bitrate_bps``
(bit stuffing included). With ``model_timing`` the server also
delays each frame by its transmission time and arbitrates by identifier when frames contend for the
bus, like a real CAN bus; without it the bus is as fast as the sockets (like ``vcan``).

Run as its own process: ``python -m transport.socketcand_server --port P --ready-file F``.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import os
import selectors
import signal
import socket
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from transport.can_bus_channel import BusChannel, BusClient, BusFrame
from transport.can_bus_timing import DEFAULT_BITRATE_BPS, arbitration_key, can_frame_bit_count
from transport.socketcand_protocol import ProtocolError, format_frame, parse_send, take_command

__all__ = ["VirtualCanServer", "main"]

log = logging.getLogger(__name__)

DEFAULT_CLIENT_BUFFER_LIMIT = 256 * 1024
DEFAULT_CLIENT_SOCKET_SNDBUF = 64 * 1024
DEFAULT_RAWMODE_HOLDOFF_S = 0.02
MAX_PENDING_FRAMES = 4096  # per channel, timing model only
_RECV_SIZE = 65536


def _check_loopback(host: str) -> None:
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ValueError(f"cannot resolve host {host!r}: {exc}") from exc
    for info in infos:
        address = info[4][0]
        if not ipaddress.ip_address(address.split("%")[0]).is_loopback:
            raise ValueError(
                f"host {host!r} resolves to {address}, which is not a loopback address; the rig's "
                "virtual CAN bus serves loopback only unless allow_non_loopback=True")


class VirtualCanServer:
    """socketcand-protocol server that acts as a virtual CAN bus on loopback.

    ``start()`` binds and serves in a background thread; ``stop()`` (safe to call twice) closes every
    connection. Also a context manager. ``port`` is the bound port (useful with ``port=0``).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0,
                 bitrate_bps: int = DEFAULT_BITRATE_BPS, *, allow_non_loopback: bool = False,
                 model_timing: bool = False, client_buffer_limit: int = DEFAULT_CLIENT_BUFFER_LIMIT,
                 client_socket_sndbuf: int | None = DEFAULT_CLIENT_SOCKET_SNDBUF,
                 rawmode_holdoff_s: float = DEFAULT_RAWMODE_HOLDOFF_S,
                 busload_window_s: float = 1.0) -> None:
        if not allow_non_loopback:
            _check_loopback(host)
        if not 0 <= port <= 65535:
            raise ValueError(f"port {port} out of range 0..65535")
        if bitrate_bps <= 0:
            raise ValueError(f"bitrate_bps must be positive, got {bitrate_bps}")
        if client_buffer_limit < 1024:
            raise ValueError(f"client_buffer_limit must be at least 1024 bytes, got {client_buffer_limit}")
        if client_socket_sndbuf is not None and client_socket_sndbuf < 1024:
            raise ValueError(f"client_socket_sndbuf must be None or >= 1024, got {client_socket_sndbuf}")
        if rawmode_holdoff_s < 0 or busload_window_s <= 0:
            raise ValueError("rawmode_holdoff_s must be >= 0 and busload_window_s > 0")
        self._host = host
        self._requested_port = port
        self.bitrate_bps = int(bitrate_bps)
        self.model_timing = bool(model_timing)
        self.client_buffer_limit = int(client_buffer_limit)
        self.client_socket_sndbuf = client_socket_sndbuf
        self.rawmode_holdoff_s = float(rawmode_holdoff_s)
        self.busload_window_s = float(busload_window_s)
        self._bit_time_s = 1.0 / self.bitrate_bps
        self._lock = threading.Lock()
        self._listener: socket.socket | None = None
        self._selector: selectors.BaseSelector | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._address: tuple[str, int] | None = None
        self._clients: dict[int, BusClient] = {}
        self._channels: dict[str, BusChannel] = {}
        self._client_numbers = 0
        self._clients_total = 0
        self._disconnects = 0
        self._parse_errors = 0
        self._internal_errors = 0
        self._started_mono = 0.0
        self._held: set[BusClient] = set()
        self._error: BaseException | None = None
        self._wall_offset_value = 0.0
        self._wall_offset_at = -1e9

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> VirtualCanServer:
        """Bind, listen and serve in a background thread. Returns self."""
        if self._thread is not None:
            raise RuntimeError("a VirtualCanServer can be started once; make a new one")
        infos = socket.getaddrinfo(self._host, self._requested_port, type=socket.SOCK_STREAM)
        family, _, _, _, sockaddr = infos[0]
        listener = socket.socket(family, socket.SOCK_STREAM)
        try:
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind(sockaddr)
            listener.listen(64)
            listener.setblocking(False)
        except OSError:
            listener.close()
            raise
        self._listener = listener
        bound = listener.getsockname()
        self._address = (bound[0], bound[1])
        # select() has microsecond timeouts; epoll/poll round up to milliseconds, which would add up
        # to 1 ms to every modelled transmission.
        self._selector = selectors.SelectSelector() if self.model_timing else selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector.register(listener, selectors.EVENT_READ, "listener")
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._started_mono = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="virtual-can-server", daemon=True)
        self._thread.start()
        log.info("virtual CAN bus (socketcand protocol) listening on %s:%d, %d bit/s%s",
                 self._address[0], self._address[1], self.bitrate_bps,
                 ", bus timing modelled" if self.model_timing else "")
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop serving and close every connection. Safe to call more than once (and before start,
        where it does nothing)."""
        thread = self._thread
        if thread is None:
            return
        self._stopping.set()
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"x")
            except OSError:
                pass
        thread.join(timeout_s)
        if thread.is_alive():
            raise RuntimeError(f"virtual CAN server thread did not stop within {timeout_s} s")

    def __enter__(self) -> VirtualCanServer:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the server is bound to."""
        if self._address is None:
            raise RuntimeError("server not started")
        return self._address

    @property
    def port(self) -> int:
        """Bound TCP port."""
        return self.address[1]

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def stats(self) -> dict[str, Any]:
        """Snapshot of the counters: totals, per channel (frames in/out/dropped, bus load) and per
        connected client."""
        now = time.monotonic()
        with self._lock:
            channels = {}
            for ch in self._channels.values():
                entry = ch.stats(now, self.busload_window_s, self._bit_time_s, self.model_timing)
                channels[ch.name] = entry
            clients = [{"peer": c.peer, "channel": c.channel, "raw": c.raw,
                        "frames_in": c.frames_in, "frames_out": c.frames_out,
                        "frames_dropped": c.frames_dropped, "parse_errors": c.parse_errors,
                        "out_buffer_bytes": len(c.outbuf)}
                       for c in self._clients.values()]
            return {
                "address": list(self._address) if self._address else None,
                "bitrate_bps": self.bitrate_bps,
                "model_timing": self.model_timing,
                "uptime_s": now - self._started_mono if self._started_mono else 0.0,
                "clients": len(self._clients),
                "clients_total": self._clients_total,
                "disconnects": self._disconnects,
                "parse_errors": self._parse_errors,
                "internal_errors": self._internal_errors,
                "frames_in": sum(c["frames_in"] for c in channels.values()),
                "frames_out": sum(c["frames_out"] for c in channels.values()),
                "frames_dropped": sum(c["frames_dropped"] for c in channels.values()),
                "channels": channels,
                "connected": clients,
            }

    # ------------------------------------------------------------------ loop

    def _run(self) -> None:
        assert self._selector is not None
        try:
            while not self._stopping.is_set():
                events = self._selector.select(self._next_timeout())
                now = time.monotonic()
                self._run_timers(now)
                for key, mask in events:
                    if key.data == "listener":
                        self._accept()
                    elif key.data == "wake":
                        try:
                            self._wake_r.recv(4096)  # type: ignore[union-attr]
                        except BlockingIOError:
                            pass
                    else:
                        client: BusClient = key.data
                        if client.closed:
                            continue
                        try:
                            if mask & selectors.EVENT_READ:
                                self._read(client)
                            if mask & selectors.EVENT_WRITE and not client.closed:
                                self._flush(client)
                        except Exception:  # noqa: BLE001 - one client must not take the bus down
                            log.exception("client %d (%s): internal error, disconnecting it",
                                          client.number, client.peer)
                            self._internal_errors += 1
                            self._disconnect(client, "internal error")
                self._run_timers(time.monotonic())
        except BaseException as exc:  # noqa: BLE001 - recorded, logged and re-raised on the thread
            self._error = exc
            log.exception("virtual CAN server loop failed")
            raise
        finally:
            self._close_all()

    def _close_all(self) -> None:
        with self._lock:
            clients = list(self._clients.values())
        for client in clients:
            self._disconnect(client, "server stopping")
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                try:
                    if self._selector is not None and sock is not self._wake_w:
                        self._selector.unregister(sock)
                except (KeyError, ValueError):
                    pass
                sock.close()
        if self._selector is not None:
            self._selector.close()

    def _next_timeout(self) -> float | None:
        deadline = None
        for client in self._held:
            if deadline is None or client.hold_until < deadline:
                deadline = client.hold_until
        if self.model_timing:
            for ch in self._channels.values():
                if ch.in_flight is not None and (deadline is None or ch.in_flight_end < deadline):
                    deadline = ch.in_flight_end
        if deadline is None:
            return None
        return max(0.0, deadline - time.monotonic())

    def _run_timers(self, now: float) -> None:
        if self._held:
            for client in [c for c in self._held if c.hold_until <= now]:
                self._held.discard(client)
                if not client.closed:
                    self._flush(client)
        if self.model_timing:
            for ch in list(self._channels.values()):
                self._advance_bus(ch, now)

    # ------------------------------------------------------------------ connections

    def _accept(self) -> None:
        assert self._listener is not None and self._selector is not None
        while True:
            try:
                sock, peer = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.warning("accept failed: %s", exc)
                return
            sock.setblocking(False)
            if sock.family in (socket.AF_INET, socket.AF_INET6):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self.client_socket_sndbuf is not None:
                # a fixed kernel send buffer (no autotuning up to megabytes) keeps what a stalled
                # client can hold bounded, so the per-client limit below actually applies
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.client_socket_sndbuf)
            self._client_numbers += 1
            client = BusClient(sock=sock, peer=f"{peer[0]}:{peer[1]}", number=self._client_numbers)
            with self._lock:
                self._clients[sock.fileno()] = client
                self._clients_total += 1
            self._selector.register(sock, selectors.EVENT_READ, client)
            log.debug("client %d connected from %s", client.number, client.peer)
            self._send_reply(client, b"< hi >")

    def _disconnect(self, client: BusClient, reason: str) -> None:
        if client.closed:
            return
        client.closed = True
        self._held.discard(client)
        try:
            if self._selector is not None:
                self._selector.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        with self._lock:
            for number, known in list(self._clients.items()):
                if known is client:
                    del self._clients[number]
            if client.channel is not None and client.channel in self._channels:
                members = self._channels[client.channel].members
                if client in members:
                    members.remove(client)
            self._disconnects += 1
        try:
            client.sock.close()
        except OSError:
            pass
        log.debug("client %d (%s) disconnected: %s", client.number, client.peer, reason)

    def _read(self, client: BusClient) -> None:
        try:
            chunk = client.sock.recv(_RECV_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._disconnect(client, f"recv failed: {exc}")
            return
        if not chunk:
            self._disconnect(client, "closed by peer")
            return
        buf = client.inbuf
        buf += chunk
        while buf and not client.closed:
            errors, token, more = take_command(buf)
            for why in errors:
                self._parse_error(client, why)
            if token is not None:
                self._handle(client, token)
            if not more:
                break

    def _parse_error(self, client: BusClient, why: str) -> None:
        client.parse_errors += 1
        with self._lock:
            self._parse_errors += 1
        if client.parse_errors <= 10:
            log.warning("client %d (%s): skipped malformed input: %s", client.number, client.peer, why)

    def _handle(self, client: BusClient, token: bytes) -> None:
        try:
            words = token.decode("ascii").split()
        except UnicodeDecodeError:
            self._parse_error(client, f"non-ASCII command {token[:60]!r}")
            return
        if not words:
            self._parse_error(client, "empty command")
            return
        command = words[0]
        if command == "send":
            if client.channel is None:
                self._parse_error(client, "send before open")
                return
            frame = self._parse_send(client, words)
            if frame is not None:
                self._on_frame(client, frame)
        elif command == "echo" and len(words) == 1:
            self._send_reply(client, b"< echo >")
        elif command == "open" and len(words) == 2 and client.channel is None:
            self._open(client, words[1])
        elif command == "rawmode" and len(words) == 1 and client.channel is not None and not client.raw:
            client.raw = True
            client.hold_until = time.monotonic() + self.rawmode_holdoff_s
            self._send_reply(client, b"< ok >")
            if self.rawmode_holdoff_s > 0:
                self._held.add(client)
            with self._lock:
                self._channels[client.channel].members.append(client)
        else:
            self._parse_error(client, f"unsupported or out-of-place command {token[:60]!r}")
            if not client.raw:
                # Only answered before raw mode: python-can's client would take an error line in raw
                # mode for an error frame and fail parsing it.
                self._send_reply(client, b"< error unsupported command >")

    def _open(self, client: BusClient, name: str) -> None:
        if not name.isprintable() or len(name) > 64:
            self._parse_error(client, f"bad channel name {name[:64]!r}")
            self._send_reply(client, b"< error bad channel name >")
            return
        with self._lock:
            if name not in self._channels:
                self._channels[name] = BusChannel(name=name, created=time.monotonic())
        client.channel = name
        self._send_reply(client, b"< ok >")

    def _parse_send(self, client: BusClient, words: list[str]) -> BusFrame | None:
        try:
            can_id, extended, data = parse_send(words)
        except ProtocolError as exc:
            self._parse_error(client, str(exc))
            return None
        bits = can_frame_bit_count(can_id, data, extended)
        return BusFrame(can_id=can_id, is_extended_id=extended, data=data, sender=client,
                        arrival=time.monotonic(), bits=bits, key=arbitration_key(can_id, extended))

    # ------------------------------------------------------------------ the bus

    def _on_frame(self, client: BusClient, frame: BusFrame) -> None:
        ch = self._channels[client.channel]  # type: ignore[index]
        client.frames_in += 1
        ch.frames_in += 1
        if not self.model_timing:
            self._account_bits(ch, frame.arrival, frame.bits)
            self._deliver(ch, frame, time.time())
            return
        if ch.enqueue(frame, MAX_PENDING_FRAMES):
            self._advance_bus(ch, time.monotonic())

    def _advance_bus(self, ch: BusChannel, now: float) -> None:
        """Complete transmissions that ended by ``now`` and start the next winner of arbitration."""
        for frame, end in ch.transmissions(now, self._bit_time_s):
            self._account_bits(ch, end, frame.bits)
            self._deliver(ch, frame, end + self._wall_offset(now))

    def _wall_offset(self, now: float) -> float:
        """time.time() - time.monotonic(), refreshed once a second, so that modelled transmission end
        times keep their exact spacing when turned into wall-clock stamps."""
        if now - self._wall_offset_at > 1.0:
            self._wall_offset_value = time.time() - time.monotonic()
            self._wall_offset_at = now
        return self._wall_offset_value

    def _account_bits(self, ch: BusChannel, t: float, bits: int) -> None:
        with self._lock:
            ch.account_bits(t, bits, self.busload_window_s, self._bit_time_s)

    def _deliver(self, ch: BusChannel, frame: BusFrame, wall_time: float) -> None:
        line = format_frame(frame.can_id, frame.is_extended_id, frame.data, wall_time)
        for member in list(ch.members):
            if member is frame.sender or member.closed:
                continue
            if len(member.outbuf) + len(line) > self.client_buffer_limit:
                member.frames_dropped += 1
                ch.frames_dropped += 1
                continue
            member.outbuf += line
            member.frames_out += 1
            ch.frames_out += 1
            self._flush(member)

    # ------------------------------------------------------------------ output

    def _send_reply(self, client: BusClient, reply: bytes) -> None:
        client.outbuf += reply
        self._flush(client)

    def _flush(self, client: BusClient) -> None:
        if client.closed or not client.outbuf:
            self._set_want_write(client, False)
            return
        if client in self._held and client.hold_until > time.monotonic():
            return
        try:
            sent = client.sock.send(client.outbuf)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError as exc:
            self._disconnect(client, f"send failed: {exc}")
            return
        del client.outbuf[:sent]
        self._set_want_write(client, bool(client.outbuf))

    def _set_want_write(self, client: BusClient, want: bool) -> None:
        if client.want_write == want or client.closed or self._selector is None:
            return
        client.want_write = want
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want else 0)
        self._selector.modify(client.sock, events, client)


# ---------------------------------------------------------------------------- process entry point

def _write_ready_file(path: str, port: int) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="ascii") as handle:
        handle.write(f"{port}\n")
    os.replace(tmp, path)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the virtual CAN bus as its own process until SIGINT or SIGTERM; print stats on exit."""
    parser = argparse.ArgumentParser(
        prog="python -m transport.socketcand_server",
        description="The rig's loopback virtual CAN bus (socketcand protocol, raw mode) for "
                    "python-can's socketcand interface.")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=0, help="TCP port (default 0: any free port)")
    parser.add_argument("--bitrate", type=int, default=DEFAULT_BITRATE_BPS,
                        help="bus bit rate in bit/s for bus load and timing (default 500000)")
    parser.add_argument("--ready-file", help="write the bound port into this file once listening")
    parser.add_argument("--model-timing", action="store_true",
                        help="delay frames by their transmission time and arbitrate by id")
    parser.add_argument("--client-buffer-limit", type=int, default=DEFAULT_CLIENT_BUFFER_LIMIT,
                        help="bytes queued per client before its frames are dropped")
    parser.add_argument("--allow-non-loopback", action="store_true",
                        help="allow binding an address that is not loopback")
    parser.add_argument("--stats-interval", type=float, default=0.0,
                        help="also log stats every this many seconds (default: only on exit)")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        server = VirtualCanServer(args.host, args.port, args.bitrate,
                                  allow_non_loopback=args.allow_non_loopback,
                                  model_timing=args.model_timing,
                                  client_buffer_limit=args.client_buffer_limit)
    except ValueError as exc:
        parser.error(str(exc))
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            server.start()
        except OSError as exc:
            print(f"cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
            return 2
        if args.ready_file:
            _write_ready_file(args.ready_file, server.port)
        next_stats = time.monotonic() + args.stats_interval
        while not stop.wait(0.2):
            if not server.running:
                print("virtual CAN server loop died", file=sys.stderr)
                return 1
            if args.stats_interval > 0 and time.monotonic() >= next_stats:
                next_stats += args.stats_interval
                log.info("stats %s", json.dumps(server.stats))
    finally:
        server.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(json.dumps({"virtual_can_server_stats": server.stats}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
