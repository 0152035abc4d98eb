"""Port numbers for a run's sockets, chosen before the processes that bind them exist.

A port the kernel hands out for ``bind(0)`` lies in the ephemeral range
(``/proc/sys/net/ipv4/ip_local_port_range``), the same range every outgoing connection on the
machine draws its source port from. Between ``free_port()`` returning and the rig's process binding
the number, any connect() may take it, and on a busy machine one did ("Address already in use").
So the numbers here come from just below that range, where the kernel never puts a socket on its
own, each checked with a bind, and never handed out twice by one process.
"""
from __future__ import annotations

import collections
import random
import socket
import threading

_SPAN = 16384                 # how many numbers below the ephemeral range to draw from
_TRIES = 64
_handed_out: collections.deque[int] = collections.deque(maxlen=4096)
_lock = threading.Lock()      # sweeps start runs from threads


def ephemeral_range() -> tuple[int, int]:
    """The kernel's range for automatically chosen ports (Linux's default where unreadable)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            low, high = (int(x) for x in f.read().split())
        return low, high
    except (OSError, ValueError):
        return 32768, 60999


def chosen_range() -> tuple[int, int]:
    """The numbers ``free_port`` draws from: [low, high)."""
    eph_low = ephemeral_range()[0]
    return max(1024, eph_low - _SPAN), eph_low


def _socket(kind: int, host: str) -> socket.socket:
    return socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, kind)


def _bindable(port: int, kind: int, host: str) -> bool:
    with _socket(kind, host) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(kind: int = socket.SOCK_STREAM, host: str = "127.0.0.1") -> int:
    """A port free on ``host`` now, outside the ephemeral range, that this process has not handed
    out before (``host`` an address of this machine; for another host's, a number that is free
    here, which a bind there confirms or refuses with a clear message)."""
    low, high = chosen_range()
    with _lock:
        if high - low >= _TRIES:
            for _ in range(_TRIES):
                port = random.randrange(low, high)
                if port not in _handed_out and _bindable(port, kind, host):
                    _handed_out.append(port)
                    return port
        # a machine whose ephemeral range leaves no room below it: the kernel's choice
        with _socket(kind, host) as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
        _handed_out.append(port)
        return port
