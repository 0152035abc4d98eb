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

Who is on the bus: the server keeps a record of every connection (peer address, connect and
disconnect times, frames received from it per CAN id, frames delivered to it, bytes, malformed
input by kind) and, on Linux, finds the process at the other end (:func:`identify_peer`: the
client's socket in ``/proc/net/tcp`` and the process holding it in ``/proc/*/fd``; a background
thread does it, never the bus loop). Given the run folder (``run_dir``), a client whose command
line says ``--config <run_dir>/config.json`` and that descends from the process that started the
server (the supervisor) is one of the rig's own, named by its module ("plant", "ecu", ...), and so
is a process the supervisor forked and names in ``RUN/processes.json`` (``runtime.fork_start``); anyone
else is a stranger, named by PID and command line, or by address when no process can be found.
:meth:`VirtualCanServer.members_report` is that record; the process writes it to
``--report-file`` every second and on exit (docs/can_wire.md, "Who is on the bus").

Run as its own process: ``python -m transport.socketcand_server --port P --ready-file F``.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import os
import queue
import selectors
import signal
import socket
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from runtime.gc_pauses import freeze_long_lived
from runtime.profiling import profiled
from runtime.realtime_priority import install_demotion, raise_to_realtime, scheduling_report
from transport.can_bus_channel import BusChannel, BusClient, BusFrame, PeerIdentity
from transport.can_bus_peers import _id_text, _short, forked_processes, identify_peer, rig_starter_pid, write_report
from transport.can_bus_timing import DEFAULT_BITRATE_BPS, arbitration_key, can_frame_bit_count
from transport.socketcand_protocol import ProtocolError, format_frame, parse_send, take_command

__all__ = ["VirtualCanServer", "main"]

log = logging.getLogger(__name__)

DEFAULT_CLIENT_BUFFER_LIMIT = 256 * 1024
DEFAULT_CLIENT_SOCKET_SNDBUF = 64 * 1024
DEFAULT_RAWMODE_HOLDOFF_S = 0.02
MAX_PENDING_FRAMES = 4096  # per channel, timing model only
_RECV_SIZE = 65536
REPORT_SCHEMA = "vve-rig/canbus-members/1"
MAX_LISTED_CLOSED = 256      # closed connections kept in the report; older ones only in the totals
MAX_IDENTIFY_PENDING = 64    # connections waiting for their process to be looked up
MAX_LOGGED_STRANGERS = 20    # strangers named in the log; the report lists them all
MAX_LOGGED_PARSE_ERRORS = 200  # malformed inputs logged, over all clients (10 per client at most)
CMDLINE_REPORT_CHARS = 300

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
                 busload_window_s: float = 1.0, run_dir: str | os.PathLike[str] | None = None,
                 identify_peers: bool = True, rt_priority: int = 0) -> None:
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
        self.rt_priority = int(rt_priority)   # the bus thread's SCHED_FIFO priority; 0: normal
        self.scheduling = ""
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
        # members with frames delivered in this pass of the loop: written once at its end, so that
        # the frames of one read (a sender's whole cycle) go out in one write, not one per frame
        self._dirty: dict[BusClient, None] = {}
        self._error: BaseException | None = None
        self._wall_offset_value = 0.0
        self._wall_offset_at = -1e9
        # who is on the bus: every connection (closed ones too, up to MAX_LISTED_CLOSED) ...
        self.run_dir = os.path.realpath(run_dir) if run_dir is not None else None
        self._run_config = os.path.join(self.run_dir, "config.json") if self.run_dir else None
        self.identify_peers = bool(identify_peers)
        self._starter_pid = rig_starter_pid() if self.identify_peers else None
        self._members: list[BusClient] = []
        # ... and what the connections no longer listed added to the totals
        self._forgotten: dict[str, Any] = {"clients": 0, "own": 0, "strangers": 0, "frames_in": 0,
                                           "frames_out": 0, "frames_dropped": 0, "bytes_in": 0,
                                           "bytes_out": 0, "frames_from_strangers": 0,
                                           "frames_to_strangers": 0, "errors": {}}
        self._started_wall = 0.0
        self._identify_queue: queue.SimpleQueue[tuple[BusClient, tuple[str, int], tuple[str, int]] | None] \
            = queue.SimpleQueue()
        self._identify_pending = 0
        self._strangers_seen = 0
        self._identify_thread: threading.Thread | None = None
        self._thread_cpu_s = {"bus": 0.0, "identify": 0.0}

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
        self._started_wall = time.time()
        self._thread = threading.Thread(target=lambda: profiled("canbus", self._run),
                                        name="virtual-can-server", daemon=True)
        self._thread.start()
        if self.identify_peers:
            self._identify_thread = threading.Thread(target=self._identify_loop,
                                                     name="virtual-can-identify", daemon=True)
            self._identify_thread.start()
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
        identify = self._identify_thread
        if identify is not None and identify.is_alive():
            self._identify_queue.put(None)
            # the look-up in progress takes tens of ms (those still queued are skipped); the
            # supervisor allows 3 s for the whole stop, so never wait long (a daemon thread)
            identify.join(min(timeout_s, 1.0))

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

    def members_report(self, final: bool = False) -> dict[str, Any]:
        """Who is and was on the bus: every connection (``clients``: the rig's own named by module,
        the others strangers), the ``strangers`` among them, and ``totals``. The JSON the process
        writes to ``--report-file``; docs/can_wire.md lists the keys. Safe from any thread."""
        now, wall = time.monotonic(), time.time()
        with self._lock:
            members = list(self._members)
            forgotten = json.loads(json.dumps(self._forgotten))
            channels = {ch.name: (ch.frames_in, ch.frames_out, ch.frames_dropped)
                        for ch in self._channels.values()}
            pending = self._identify_pending
        entries = [self._member_entry(c, now) for c in members]
        strangers = [e for e in entries if not e["own"]]
        errors_by_kind: dict[str, int] = dict(forgotten["errors"])
        for e in entries:
            for kind, n in e["errors"].items():
                errors_by_kind[kind] = errors_by_kind.get(kind, 0) + n
        totals = {
            "clients": self._clients_total,
            "connected": sum(1 for e in entries if e["disconnected_at"] is None),
            "own": forgotten["own"] + len(entries) - len(strangers),
            "strangers": forgotten["strangers"] + len(strangers),
            "clients_listed": len(entries),
            "clients_not_listed": forgotten["clients"],
            "frames_in": sum(v[0] for v in channels.values()),
            "frames_out": sum(v[1] for v in channels.values()),
            "frames_dropped": sum(v[2] for v in channels.values()),
            "frames_from_strangers": forgotten["frames_from_strangers"]
                                     + sum(e["frames_from_total"] for e in strangers),
            "frames_to_strangers": forgotten["frames_to_strangers"] + sum(e["frames_to"] for e in strangers),
            "bytes_in": forgotten["bytes_in"] + sum(e["bytes_from"] for e in entries),
            "bytes_out": forgotten["bytes_out"] + sum(e["bytes_to"] for e in entries),
            "protocol_errors": sum(errors_by_kind.values()),
            "errors_by_kind": dict(sorted(errors_by_kind.items())),
            "internal_errors": self._internal_errors,
            "identify_pending": pending,
        }
        return {
            "schema": REPORT_SCHEMA,
            "final": bool(final),
            "written_at": wall,
            "server": {
                "pid": os.getpid(),
                "address": f"{self._address[0]}:{self._address[1]}" if self._address else None,
                "run_dir": self.run_dir,
                "started_by_pid": self._starter_pid,
                "bitrate_bps": self.bitrate_bps,
                "started_at": self._started_wall or None,
                "uptime_s": max(0.0, now - self._started_mono) if self._started_mono else 0.0,
                "cpu_s": {"process": time.process_time(), **self._thread_cpu_s},
                "identifies_peers": self.identify_peers and os.path.isdir("/proc/self/net"),
                "bus_thread_scheduling": scheduling_report(self.scheduling) if self.scheduling else None,
            },
            "clients": entries,
            "strangers": strangers,
            "totals": totals,
        }

    @staticmethod
    def _member_entry(c: BusClient, now: float) -> dict[str, Any]:
        ident = c.identity
        frames_from = {_id_text(key): n for key, n in sorted(dict(c.frames_from).items())}
        errors = dict(sorted(dict(c.errors).items()))
        end = c.disconnected_mono if c.disconnected_mono is not None else now
        return {
            "client": c.number,
            "name": ident.name or f"stranger at {c.peer}",
            "own": ident.own,
            "pid": ident.pid,
            "ppid": ident.ppid,
            "uid": ident.uid,
            "cmdline": None if ident.cmdline is None else _short(" ".join(ident.cmdline), CMDLINE_REPORT_CHARS),
            "module": ident.module,
            "config": ident.config,
            "identified_by": ident.how,
            "address": c.peer,
            "channel": c.channel,
            "rawmode": c.raw,
            "connected_at": c.connected_at,
            "disconnected_at": c.disconnected_at,
            "disconnect_reason": c.disconnect_reason,
            "connected_s": max(0.0, end - c.connected_mono),
            "frames_from": frames_from,
            "frames_from_total": sum(frames_from.values()),
            "frames_to": c.frames_out,
            "frames_dropped": c.frames_dropped,
            "replies_dropped": c.replies_dropped,
            "bytes_from": c.bytes_in,
            "bytes_to": c.bytes_out,
            "errors": errors,
            "errors_total": sum(errors.values()),
        }

    # ------------------------------------------------------------------ loop

    def _run(self) -> None:
        assert self._selector is not None
        # real time: the bus keeps the ECU's and plant's deadlines too (runtime.realtime_priority)
        self.scheduling = raise_to_realtime(self.rt_priority, "the CAN bus") if self.rt_priority else \
            "normal (SCHED_OTHER)"
        try:
            next_cpu_sample = 0.0
            while not self._stopping.is_set():
                events = self._selector.select(self._next_timeout())
                now = time.monotonic()
                if now >= next_cpu_sample:  # for the report, about once a second
                    self._thread_cpu_s["bus"] = time.thread_time()
                    next_cpu_sample = now + 1.0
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
                self._flush_dirty()
        except BaseException as exc:  # noqa: BLE001 - recorded, logged and re-raised on the thread
            self._error = exc
            log.exception("virtual CAN server loop failed")
            raise
        finally:
            self._close_all()
            self._thread_cpu_s["bus"] = time.thread_time()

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
            client = BusClient(sock=sock, peer=f"{peer[0]}:{peer[1]}", number=self._client_numbers,
                               connected_at=time.time(), connected_mono=time.monotonic())
            with self._lock:
                self._clients[sock.fileno()] = client
                self._clients_total += 1
                self._members.append(client)
            self._selector.register(sock, selectors.EVENT_READ, client)
            log.debug("client %d connected from %s", client.number, client.peer)
            self._queue_identify(client, (peer[0], peer[1]), sock)
            self._send_reply(client, b"< hi >")

    def _queue_identify(self, client: BusClient, peer: tuple[str, int], sock: socket.socket) -> None:
        if not self.identify_peers:
            client.identity = PeerIdentity(how="not looked up (identify_peers off)",
                                           name=f"stranger at {client.peer}")
            return
        if self._identify_pending >= MAX_IDENTIFY_PENDING:
            client.identity = PeerIdentity(how=f"not looked up: more than {MAX_IDENTIFY_PENDING} "
                                               "connections were waiting for it",
                                           name=f"stranger at {client.peer}")
            return
        try:
            local = sock.getsockname()
        except OSError as exc:
            client.identity = PeerIdentity(how=f"not looked up: {exc}", name=f"stranger at {client.peer}")
            return
        with self._lock:
            self._identify_pending += 1
        self._identify_queue.put((client, peer, (local[0], local[1])))

    def _identify_loop(self) -> None:
        """The identifying thread: looks up the process of each new connection (tens of ms of
        /proc reading each, which the bus loop must not wait for)."""
        try:
            while True:
                item = self._identify_queue.get()
                if item is None:
                    return
                client, peer, local = item
                try:
                    if self._stopping.is_set():
                        ident = PeerIdentity(how="not looked up: the server was stopping",
                                             name=f"stranger at {client.peer}")
                    else:
                        ident = identify_peer(peer, local, self._run_config, self._starter_pid,
                                              forked_processes(self.run_dir))
                except Exception as exc:  # noqa: BLE001 - a lookup must never take the bus down
                    log.exception("client %d (%s): looking up its process failed", client.number, peer)
                    ident = PeerIdentity(how=f"lookup failed: {exc!r}", name=f"stranger at {client.peer}")
                with self._lock:
                    client.identity = ident
                    self._identify_pending -= 1
                self._thread_cpu_s["identify"] = time.thread_time()
                if ident.own:
                    log.info("client %d (%s) is %s, pid %s", client.number, client.peer, ident.name, ident.pid)
                elif self._run_config is not None:
                    self._strangers_seen += 1
                    if self._strangers_seen <= MAX_LOGGED_STRANGERS:
                        log.warning("a stranger on the CAN bus: client %d from %s is %s; %s",
                                    client.number, client.peer, ident.name, ident.how)
                    if self._strangers_seen == MAX_LOGGED_STRANGERS:
                        log.warning("%d strangers on the CAN bus; more are only counted in the report",
                                    MAX_LOGGED_STRANGERS)
                else:
                    log.info("client %d (%s): pid %s, %s", client.number, client.peer, ident.pid,
                             " ".join(ident.cmdline or ["?"])[:200])
        finally:
            self._thread_cpu_s["identify"] = time.thread_time()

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
            client.disconnected_at = time.time()
            client.disconnected_mono = time.monotonic()
            client.disconnect_reason = reason
            self._forget_old_members()
        try:
            client.sock.close()
        except OSError:
            pass
        log.debug("client %d (%s) disconnected: %s", client.number, client.peer, reason)

    def _forget_old_members(self) -> None:
        """Keep at most MAX_LISTED_CLOSED closed connections listed (a stranger that connects in a
        loop must not grow the report without bound); the oldest go, into the totals. Lock held."""
        closed = [c for c in self._members if c.closed]
        if len(closed) <= MAX_LISTED_CLOSED:
            return
        for old in closed[:len(closed) - MAX_LISTED_CLOSED]:
            self._members.remove(old)
            f = self._forgotten
            own = old.identity.own
            f["clients"] += 1
            f["own" if own else "strangers"] += 1
            f["frames_in"] += old.frames_in
            f["frames_out"] += old.frames_out
            f["frames_dropped"] += old.frames_dropped
            f["bytes_in"] += old.bytes_in
            f["bytes_out"] += old.bytes_out
            if not own:
                f["frames_from_strangers"] += old.frames_in
                f["frames_to_strangers"] += old.frames_out
            for kind, n in old.errors.items():
                f["errors"][kind] = f["errors"].get(kind, 0) + n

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
        client.bytes_in += len(chunk)
        buf = client.inbuf
        buf += chunk
        while buf and not client.closed:
            errors, token, more = take_command(buf)
            for kind, why in errors:
                self._parse_error(client, kind, why)
            if token is not None:
                self._handle(client, token)
            if not more:
                break

    def _parse_error(self, client: BusClient, kind: str, why: str) -> None:
        client.parse_errors += 1
        client.errors[kind] = client.errors.get(kind, 0) + 1
        with self._lock:
            self._parse_errors += 1
        if client.parse_errors <= 10 and self._parse_errors <= MAX_LOGGED_PARSE_ERRORS:
            log.warning("client %d (%s): skipped malformed input (%s): %s", client.number, client.peer,
                        kind, why)
        if self._parse_errors == MAX_LOGGED_PARSE_ERRORS:
            log.warning("%d malformed inputs on the CAN bus; more are only counted (per client and kind, "
                        "in the report)", MAX_LOGGED_PARSE_ERRORS)

    def _handle(self, client: BusClient, token: bytes) -> None:
        try:
            words = token.decode("ascii").split()
        except UnicodeDecodeError:
            self._parse_error(client, "non_ascii", f"non-ASCII command {token[:60]!r}")
            return
        if not words:
            self._parse_error(client, "empty", "empty command")
            return
        command = words[0]
        if command == "send":
            if client.channel is None:
                self._parse_error(client, "unsupported", "send before open")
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
            self._parse_error(client, "unsupported", f"unsupported or out-of-place command {token[:60]!r}")
            if not client.raw:
                # Only answered before raw mode: python-can's client would take an error line in raw
                # mode for an error frame and fail parsing it.
                self._send_reply(client, b"< error unsupported command >")

    def _open(self, client: BusClient, name: str) -> None:
        if not name.isprintable() or len(name) > 64:
            self._parse_error(client, "bad_channel", f"bad channel name {name[:64]!r}")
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
            self._parse_error(client, exc.kind, str(exc))
            return None
        bits = can_frame_bit_count(can_id, data, extended)
        return BusFrame(can_id=can_id, is_extended_id=extended, data=data, sender=client,
                        arrival=time.monotonic(), bits=bits, key=arbitration_key(can_id, extended))

    # ------------------------------------------------------------------ the bus

    def _on_frame(self, client: BusClient, frame: BusFrame) -> None:
        ch = self._channels[client.channel]  # type: ignore[index]
        client.frames_in += 1
        by_id = client.frames_from
        by_id[frame.key] = by_id.get(frame.key, 0) + 1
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
            self._dirty[member] = None

    def _flush_dirty(self) -> None:
        dirty, self._dirty = self._dirty, {}
        for member in dirty:
            self._flush(member)

    # ------------------------------------------------------------------ output

    def _send_reply(self, client: BusClient, reply: bytes) -> None:
        if len(client.outbuf) + len(reply) > self.client_buffer_limit:
            # a client that sends bad commands and never reads its answers must not grow the buffer
            client.replies_dropped += 1
            return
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
        client.bytes_out += sent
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
    """Run the virtual CAN bus as its own process until SIGINT or SIGTERM; print stats on exit
    (and write ``--report-file`` every ``--report-interval`` seconds and on exit)."""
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
    parser.add_argument("--report-file",
                        help="write who is on the bus (JSON: clients, strangers, totals) to this file "
                             "every --report-interval seconds and on exit, atomically")
    parser.add_argument("--report-interval", type=float, default=1.0,
                        help="seconds between two writes of --report-file (default 1)")
    parser.add_argument("--run-dir",
                        help="the run folder: a client started with --config RUN_DIR/config.json is "
                             "one of the rig's own, any other a stranger")
    parser.add_argument("--rt-priority", type=int, default=0, metavar="P",
                        help="run the bus thread at SCHED_FIFO priority P where permitted (0: normal, the default)")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        server = VirtualCanServer(args.host, args.port, args.bitrate,
                                  allow_non_loopback=args.allow_non_loopback,
                                  model_timing=args.model_timing,
                                  client_buffer_limit=args.client_buffer_limit,
                                  run_dir=args.run_dir, rt_priority=args.rt_priority)
    except ValueError as exc:
        parser.error(str(exc))
    if args.report_interval <= 0:
        parser.error(f"--report-interval must be positive, got {args.report_interval}")
    report_failed = False

    def report(final: bool) -> None:
        nonlocal report_failed
        if not args.report_file:
            return
        try:
            write_report(args.report_file, server.members_report(final=final))
        except OSError as exc:
            if not report_failed or final:
                log.warning("cannot write the bus report %s: %s", args.report_file, exc)
            report_failed = True
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    if args.rt_priority:
        install_demotion()   # SIGXCPU comes to the main thread; the bus thread is the one at priority
    try:
        try:
            server.start()
        except OSError as exc:
            print(f"cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
            return 2
        freeze_long_lived()   # the server's tables live for the run (runtime.gc_pauses)
        report(final=False)
        if args.ready_file:
            _write_ready_file(args.ready_file, server.port)
        next_stats = time.monotonic() + args.stats_interval
        next_report = time.monotonic() + args.report_interval
        while not stop.wait(min(0.2, args.report_interval)):
            if not server.running:
                print("virtual CAN server loop died", file=sys.stderr)
                return 1
            now = time.monotonic()
            if args.stats_interval > 0 and now >= next_stats:
                next_stats += args.stats_interval
                log.info("stats %s", json.dumps(server.stats))
            if now >= next_report:
                next_report = max(next_report + args.report_interval, now)
                report(final=False)
    finally:
        server.stop()
        report(final=True)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(json.dumps({"virtual_can_server_stats": server.stats}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
