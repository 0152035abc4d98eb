"""The state of the rig's virtual CAN bus: its clients, its frames, and per channel arbitration and bus load.

A :class:`BusClient` is one TCP connection of :mod:`transport.socketcand_server` (its buffers,
handshake state, counters, and who is at the other end: :class:`PeerIdentity`). A
:class:`BusChannel` is the state of one bus (one socketcand channel name): its raw-mode members,
its counters, the sliding window of bits for the bus load and, with the timing model, the frames
waiting for the bus and the one being transmitted. No I/O
and no clock of their own: the server passes the times in and holds the lock.
"""

from __future__ import annotations

import socket
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Iterator

__all__ = ["BusChannel", "BusClient", "BusFrame", "PeerIdentity"]


@dataclass(slots=True)
class PeerIdentity:
    """Who is at the other end of a connection, as far as the server could tell (see
    ``socketcand_server.identify_peer``). ``how`` says how it was found, or why not."""
    how: str = "pending"
    pid: int | None = None
    ppid: int | None = None
    uid: int | None = None
    cmdline: list[str] | None = None
    module: str | None = None     # the ``-m`` module (or a rig module named in the command line)
    config: str | None = None     # the ``--config`` path, resolved against the process's cwd
    own: bool = False             # a process of this run (its --config is the run's config.json)
    name: str | None = None       # the rig's name for it ("plant", "ecu", ...) or the stranger's


@dataclass(eq=False, slots=True)
class BusClient:
    sock: socket.socket
    peer: str
    number: int
    connected_at: float = 0.0      # time.time()
    connected_mono: float = 0.0    # time.monotonic()
    disconnected_at: float | None = None
    disconnected_mono: float | None = None
    disconnect_reason: str | None = None
    identity: PeerIdentity = field(default_factory=PeerIdentity)
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    channel: str | None = None
    raw: bool = False
    hold_until: float = 0.0
    want_write: bool = False
    closed: bool = False
    frames_in: int = 0
    frames_out: int = 0
    frames_dropped: int = 0
    replies_dropped: int = 0   # answers not queued: the client does not read them
    parse_errors: int = 0
    errors: dict[str, int] = field(default_factory=dict)        # parse errors by kind
    frames_from: dict[int, int] = field(default_factory=dict)   # frames received, by arbitration key
    bytes_in: int = 0
    bytes_out: int = 0


@dataclass(slots=True)
class BusFrame:
    can_id: int
    is_extended_id: bool
    data: bytes
    sender: BusClient | None
    arrival: float  # monotonic
    bits: int
    key: int = 0


@dataclass(eq=False, slots=True)
class BusChannel:
    name: str
    created: float
    members: list[BusClient] = field(default_factory=list)
    frames_in: int = 0
    frames_out: int = 0
    frames_dropped: int = 0
    bits: int = 0
    window: deque[tuple[float, int]] = field(default_factory=deque)
    window_bits: int = 0
    busload_peak: float = 0.0
    # timing model
    pending: list[BusFrame] = field(default_factory=list)
    in_flight: BusFrame | None = None
    in_flight_end: float = 0.0
    bus_free_at: float = 0.0
    bus_overruns: int = 0
    max_pending: int = 0
    max_queue_delay_s: float = 0.0

    def enqueue(self, frame: BusFrame, max_pending: int) -> bool:
        """Queue ``frame`` for the bus; False (an overrun, the frame dropped) if ``max_pending`` wait already."""
        if len(self.pending) >= max_pending:
            self.bus_overruns += 1
            self.frames_dropped += 1
            return False
        self.pending.append(frame)
        self.max_pending = max(self.max_pending, len(self.pending))
        return True

    def transmissions(self, now: float, bit_time_s: float) -> Iterator[tuple[BusFrame, float]]:
        """Complete the transmissions that ended by ``now`` and start the next winners of arbitration.

        Yields ``(frame, end)`` for each completed transmission; the next one starts only when the
        caller has handled that one and asks for more.
        """
        while True:
            if self.in_flight is not None:
                if self.in_flight_end > now:
                    return
                frame, end = self.in_flight, self.in_flight_end
                self.in_flight = None
                self.bus_free_at = end
                yield frame, end
            if not self.pending:
                return
            self.start_next_transmission(bit_time_s)

    def start_next_transmission(self, bit_time_s: float) -> None:
        """Put the winner of arbitration among the pending frames (there is one) on the free bus."""
        # frames that were waiting when the bus became free arbitrate; lowest key wins
        free_at = self.bus_free_at
        waiting = [f for f in self.pending if f.arrival <= free_at]
        if waiting:
            winner = min(waiting, key=lambda f: f.key)
            start = free_at
        else:
            first = min(f.arrival for f in self.pending)
            winner = min((f for f in self.pending if f.arrival <= first), key=lambda f: f.key)
            start = first
        self.pending.remove(winner)
        self.max_queue_delay_s = max(self.max_queue_delay_s, start - winner.arrival)
        self.in_flight = winner
        self.in_flight_end = start + winner.bits * bit_time_s

    def account_bits(self, t: float, bits: int, busload_window_s: float, bit_time_s: float) -> None:
        """Count ``bits`` put on the bus at ``t`` in the totals, the window and the peak bus load."""
        self.bits += bits
        self.window.append((t, bits))
        self.window_bits += bits
        self.trim_window(t, busload_window_s)
        if t - self.created >= busload_window_s:
            load = self.window_bits * bit_time_s / busload_window_s
            if load > self.busload_peak:
                self.busload_peak = load

    def trim_window(self, now: float, busload_window_s: float) -> None:
        horizon = now - busload_window_s
        window = self.window
        while window and window[0][0] <= horizon:
            self.window_bits -= window.popleft()[1]

    def stats(self, now: float, busload_window_s: float, bit_time_s: float,
              model_timing: bool) -> dict[str, Any]:
        """The channel's entry in the server's stats."""
        elapsed = max(now - self.created, 1e-9)
        self.trim_window(now, busload_window_s)
        window_s = min(busload_window_s, elapsed)
        entry: dict[str, Any] = {
            "clients": len(self.members),
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "frames_dropped": self.frames_dropped,
            "bits": self.bits,
            "busload_mean": self.bits * bit_time_s / elapsed,
            "busload_recent": self.window_bits * bit_time_s / window_s,
            "busload_peak": self.busload_peak,
        }
        if model_timing:
            entry.update(bus_overruns=self.bus_overruns, max_pending=self.max_pending,
                         max_queue_delay_s=self.max_queue_delay_s)
        return entry
