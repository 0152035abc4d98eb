"""A UDP endpoint of the Ethernet link, bound to loopback unless configured otherwise.

Shaped like python-can's ``BusABC`` (STYLE 7): ``send``, ``recv(timeout)``, ``shutdown()`` that is
safe to call twice, and context-manager support. Datagrams from any source but the configured peer
are dropped and counted, so two rigs on one machine cannot feed each other.
"""
from __future__ import annotations

import errno
import ipaddress
import socket
from dataclasses import dataclass

from runtime.errors import RigInitializationError


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


@dataclass
class UdpStats:
    sent: int = 0
    received: int = 0
    foreign_dropped: int = 0  # from an address that is not the peer


class UdpEndpoint:
    """One socket: ``bind`` is where we listen, ``peer`` where we send and whom we accept."""

    def __init__(self, bind: tuple[str, int], peer: tuple[str, int], *,
                 allow_non_loopback: bool = False, recv_buffer_bytes: int = 4 * 1024 * 1024) -> None:
        for role, (host, _port) in (("bind", bind), ("peer", peer)):
            if not allow_non_loopback and not is_loopback(host):
                raise ValueError(f"UDP {role} address {host} is not loopback; set allow_non_loopback "
                                 "to let rig traffic leave this machine")
        self.peer = (socket.gethostbyname(peer[0]), peer[1])
        self.stats = UdpStats()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, recv_buffer_bytes)
        try:
            self._sock.bind(bind)
        except OSError as exc:
            self._sock.close()
            if exc.errno == errno.EADDRINUSE:
                raise RigInitializationError(f"UDP port {bind[1]} on {bind[0]} is already in use; "
                                             "pick another port or stop the program using it") from exc
            raise RigInitializationError(f"cannot bind UDP {bind[0]}:{bind[1]}: {exc}") from exc
        self.address = self._sock.getsockname()
        self._closed = False

    def send(self, datagram: bytes) -> None:
        self._sock.sendto(datagram, self.peer)
        self.stats.sent += 1

    def recv(self, timeout: float | None = 0.0) -> bytes | None:
        """The next datagram from the peer, or None when none arrives within ``timeout`` seconds."""
        self._sock.settimeout(timeout)
        while True:
            try:
                data, src = self._sock.recvfrom(65535)
            except (socket.timeout, BlockingIOError):
                return None
            if src[0] != self.peer[0] or src[1] != self.peer[1]:
                self.stats.foreign_dropped += 1
                continue
            self.stats.received += 1
            return data

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        if not self._closed:
            self._closed = True
            self._sock.close()

    def __enter__(self) -> "UdpEndpoint":
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()
