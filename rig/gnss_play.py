"""``rig gnss-play TRACE --to udp://HOST:PORT``: a recorded trace played as a live receiver would stream it.

For trying the live VVE path (``rig up --vve --gnss ...``) without a car, or feeding gpsd: each
epoch goes out as one UDP datagram when its time comes (the trace's own spacing, ``--speed``
times faster). An NMEA log goes out as it was recorded, sentence for sentence (all of an epoch's
lines, also those the rig does not read, such as GSA or GLL); RTKLIB ``.pos`` and UBX go out as the
rig's NMEA (``transport.gnss_link.GnssSender``: GGA, RMC, VTG, HDT), with the trace's own quality,
satellites, HDOP and date. Loopback destinations only.
"""
from __future__ import annotations

import time
from pathlib import Path

from runtime.errors import RigError
from transport import nmea
from transport.gnss_fix import SECONDS_PER_DAY
from transport.gnss_link import GnssSender
from transport.gnss_trace import trace_format
from transport.udp_link import UdpEndpoint, is_loopback
from virtual_env.trace_segment import load_trace


def nmea_epochs(path: Path) -> list[tuple[float, bytes]]:
    """An NMEA log's epochs as recorded: (UTC time of day, the epoch's lines joined by CRLF).
    A new GGA/RMC time starts an epoch; lines that are not sentences ('#' comments, JSON) are left out."""
    epochs: list[tuple[float, list[bytes]]] = []
    for raw in path.read_bytes().splitlines():
        line = raw.strip()
        if not line.startswith(b"$"):
            continue
        try:
            s = nmea.parse_sentence(line)
            t = s.time_s if isinstance(s, (nmea.GGA, nmea.RMC)) else None
        except nmea.NmeaError:
            t = None   # a type the rig does not read, or damaged: sent as recorded
        if t is not None and (not epochs or epochs[-1][0] != t):
            epochs.append((t, []))
        if epochs:
            epochs[-1][1].append(line)
    return [(t, b"".join(l + b"\r\n" for l in lines)) for t, lines in epochs]


def play(trace: Path, dest: tuple[str, int], start_s: float = 0.0, duration_s: float | None = None,
         speed: float = 1.0, say=print) -> int:
    """Play ``trace`` to ``dest`` in real time; returns the epochs sent."""
    if not is_loopback(dest[0]):
        raise RigError(f"gnss-play --to {dest[0]}: only a loopback address (127.0.0.0/8, ::1) is allowed")
    if not speed > 0:
        raise RigError(f"gnss-play --speed must be > 0, got {speed}")
    endpoint = UdpEndpoint(("127.0.0.1", 0), dest)
    if trace_format(trace) == "nmea":   # the reader's own choice of format
        epochs = nmea_epochs(trace)
        send = lambda item: endpoint.send(item)  # noqa: E731
        what = "as recorded"
    else:
        fixes, _stats = load_trace(trace)
        sender = GnssSender({"out": endpoint}, {}, lambda *_: None)
        epochs = [(f.t_s, f) for f in fixes]
        send = lambda item: sender.send(item, 0)  # noqa: E731
        what = "as the rig's NMEA"
    if not epochs:
        raise RigError(f"gnss-play: {trace} holds no epochs")
    t_first = epochs[0][0]
    rel = [((t - t_first) % SECONDS_PER_DAY, item) for t, item in epochs]
    rel = [(t - start_s, item) for t, item in rel if t >= start_s - 1e-6
           and (duration_s is None or t - start_s <= duration_s + 1e-6)]
    say(f"gnss-play: {len(rel)} epochs of {trace} to udp://{dest[0]}:{dest[1]}, {what}, at {speed:g}x")
    t0 = time.monotonic()
    sent = 0
    try:
        for t, item in rel:
            delay = t0 + t / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            send(item)
            sent += 1
    finally:
        endpoint.shutdown()
    say(f"gnss-play: sent {sent} epochs in {time.monotonic() - t0:.1f} s")
    return sent
