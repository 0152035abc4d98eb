"""The lockstep barrier: the supervisor's ticks and the processes' acknowledgements.

Each lockstep tick is one message from the supervisor to every lockstep process (``k`` and, per
process, how many of each input its peers have sent) and one acknowledgement back from each (what
it has sent, its status). Two carriers, the same messages:

* ``udp`` (default when every lockstep process runs on this host): JSON datagrams on loopback
  between the supervisor's barrier socket and one socket per process. A round trip is about 20 us
  here against about 250 us through the Zenoh router, and a tick took 7 publishes and 12 TCP
  transfers through it. A process says hello from its socket once it has the start command; the
  supervisor ticks only the addresses that said hello and drops (and counts) datagrams from any
  other. Loopback UDP does not lose datagrams unless a socket buffer overflows; should one be
  lost all the same, the supervisor sends the tick again after :data:`RESEND_S`, and a process
  that has already stepped that tick answers with its acknowledgement again instead of stepping.
* ``zenoh``: ``tick`` and ``ack/NAME`` on the run's control plane, as before; used when processes
  run on other hosts (a deployment off loopback), where the control plane's authentication
  guards who may tick.

Zenoh stays the control plane for everything else (commands, health, records, reports).
"""
from __future__ import annotations

import json
import queue
import socket
import time

from runtime.control_plane import encode_json, key_source

BARRIERS = ("udp", "zenoh")
RESEND_S = 0.5          # a tick unanswered this long is sent again (a lost datagram; never on a quiet loopback)
HELLO_EVERY_S = 0.2     # a process says hello again this often until its first tick
MAX_DATAGRAM = 65507


class UdpBarrierServer:
    """The supervisor's end of the UDP barrier: one socket, the members' addresses from their hellos."""

    kind = "udp"

    def __init__(self, host: str = "127.0.0.1"):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((host, 0))
        self.address = f"{host}:{self.sock.getsockname()[1]}"
        self.members: dict[str, tuple[str, int]] = {}
        self._names: dict[tuple[str, int], str] = {}
        self._last_tick = b""
        self.foreign = 0      # datagrams from an address that is no member, or not JSON: dropped
        self.resent = 0       # ticks sent again after RESEND_S

    def start(self, names, timeout_s: float, on_wait) -> None:
        """Wait for a hello from each of ``names`` (``on_wait()`` between receives, which may raise);
        :class:`TimeoutError` names the ones that did not say hello within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        missing = set(names) - set(self.members)
        while missing:
            got = self._recv(0.05)
            if got is None:
                on_wait()
                if time.monotonic() > deadline:
                    raise TimeoutError(f"process {', '.join(sorted(missing))} did not join the lockstep barrier "
                                       f"(udp {self.address}) within {timeout_s:g} s")
                continue
            msg, addr = got
            name = msg.get("hello")
            if name in missing:
                self.members[name], self._names[addr] = addr, name
                missing.discard(name)

    def tick(self, tick: dict) -> None:
        self._last_tick = encode_json(tick)
        for addr in self.members.values():
            self.sock.sendto(self._last_tick, addr)

    def resend(self, names) -> None:
        for n in names:
            self.sock.sendto(self._last_tick, self.members[n])
            self.resent += 1

    def _recv(self, timeout_s: float) -> tuple[dict, tuple[str, int]] | None:
        deadline = time.monotonic() + timeout_s
        while True:
            self.sock.settimeout(max(0.0, deadline - time.monotonic()))
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (socket.timeout, BlockingIOError):
                return None
            try:
                msg = json.loads(data)
                if isinstance(msg, dict):
                    return msg, addr
            except ValueError:
                pass
            self.foreign += 1   # not a JSON object: whoever sent it, not ours

    def recv_ack(self, timeout_s: float) -> tuple[str, dict] | None:
        """The next acknowledgement (its sender's name and the message), or None after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            got = self._recv(max(0.0, deadline - time.monotonic()))
            if got is None:
                return None
            msg, addr = got
            name = self._names.get(addr)
            if name is not None and "hello" not in msg:
                return name, msg
            if name is None:
                self.foreign += 1   # a stranger's datagram; a member's late hello is simply not an ack

    def close(self) -> None:
        self.sock.close()


class ZenohBarrierServer:
    """The supervisor's end over the control plane: ``tick`` out, ``ack/NAME`` in."""

    kind = "zenoh"
    foreign = resent = 0

    def __init__(self, cp):
        self.cp = cp
        self._acks = cp.subscribe_queue("ack", "*")

    def start(self, names, timeout_s: float, on_wait) -> None:
        time.sleep(0.1)   # the processes' tick subscriptions reach the router

    def tick(self, tick: dict) -> None:
        self.cp.put_json(tick, "tick")

    def resend(self, names) -> None:
        pass   # Zenoh's reliable channel does not lose a tick

    def recv_ack(self, timeout_s: float) -> tuple[str, dict] | None:
        try:
            key, payload = self._acks.get(timeout=timeout_s)
        except queue.Empty:
            return None
        return key_source(key), json.loads(payload)

    def close(self) -> None:
        pass


class UdpBarrierMember:
    """A process's end of the UDP barrier."""

    def __init__(self, address: str, name: str):
        host, _, port = address.rpartition(":")
        self.server = (host, int(port))
        self.name = name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.connect(self.server)   # the kernel then drops datagrams from any other address
        self._hello_at = 0.0
        self._last_k: int | None = None   # the last tick acknowledged; None: says hello until the first
        self._last_ack = b""

    def next_tick(self, timeout_s: float) -> dict | None:
        """The next new tick, or None after ``timeout_s``; says hello until the first tick, and
        answers a tick it has already acknowledged (a resend) with the same acknowledgement."""
        deadline = time.monotonic() + timeout_s
        while True:
            now = time.monotonic()
            if self._last_k is None and now >= self._hello_at:
                self.sock.send(encode_json({"hello": self.name}))
                self._hello_at = now + HELLO_EVERY_S
            wait = deadline - now
            if self._last_k is None:
                wait = min(wait, max(0.0, self._hello_at - now))
            self.sock.settimeout(max(0.0, wait))
            try:
                data = self.sock.recv(MAX_DATAGRAM)
            except (socket.timeout, BlockingIOError, ConnectionRefusedError):
                if time.monotonic() >= deadline:
                    return None
                continue
            try:
                tick = json.loads(data)
                k = int(tick["k"])
            except (ValueError, KeyError, TypeError):
                continue
            if self._last_k is not None and k <= self._last_k:
                if k == self._last_k:
                    self.sock.send(self._last_ack)   # our acknowledgement was lost: again
                continue
            return tick

    def ack(self, ack: dict) -> None:
        self._last_k = int(ack["k"])
        self._last_ack = encode_json(ack)
        self.sock.send(self._last_ack)

    def close(self) -> None:
        self.sock.close()


class ZenohBarrierMember:
    def __init__(self, cp, name: str):
        self.cp = cp
        self.name = name
        self._ticks = cp.subscribe_queue("tick")

    def next_tick(self, timeout_s: float) -> dict | None:
        try:
            _key, payload = self._ticks.get(timeout=timeout_s)
        except queue.Empty:
            return None
        return json.loads(payload)

    def ack(self, ack: dict) -> None:
        self.cp.put_json(ack, "ack", self.name)

    def close(self) -> None:
        pass
