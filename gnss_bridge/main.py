"""The GNSS bridge process (VVE live): a real receiver (UDP NMEA, gpsd or a serial port) plays the car.

It stands where the replayer stands in a replay: every fix of the live source
(``transport.gnss_sources``) goes on, the moment it arrives, as one NMEA epoch per datagram to the
ECU and the world (``transport.gnss_link.GnssSender``, with the run's GNSS impairments and
``--gnss-mirror``), with the receiver's own time, quality, satellites and HDOP. It forwards from
the source's reader thread rather than at its own 100 Hz frames, so that the bridge adds no frame
of latency; the frames only release what an impairment held back and record what arrived.

The frame transformation was aligned by the supervisor at set-up (``rig/vve.py``) and is read by
the ECU and the world from the config. A live source runs in real time only: lockstep steps a
simulated clock, and a receiver on a car does not wait for it.

Per fix it keeps when it arrived (CLOCK_MONOTONIC), so that the summary can give the latency from
a datagram's arrival to the ECU's use of it. When the source ends (gpsd or the serial port closed)
the run ends there, and the summary says why.
"""
from __future__ import annotations

import logging
import queue
import sys
import threading

from runtime.errors import RigInitializationError
from runtime.process_loop import RigProcess, process_main
from runtime.run_config import RunConfig
from transport.gnss_link import fix_key, open_gnss_sender
from transport.gnss_sources import LiveFix, SourceError, open_source, parse_source

log = logging.getLogger("gnss")

MAX_ARRIVALS_KEPT = 200_000   # per-fix arrival times for the latency figure (5.5 h at 10 Hz)


class GnssBridgeProcess(RigProcess):
    name = "gnss"

    def __init__(self, cfg: RunConfig) -> None:
        super().__init__(cfg)
        if cfg.time_mode == "lockstep":
            raise RigInitializationError("a live GNSS source runs in real time only (lockstep cannot pace a "
                                         "receiver on a car)")
        live = cfg.options["vve"]["live"]
        try:
            self.source = open_source(parse_source(live["source"], live["allow_network"]))
        except SourceError as exc:
            raise RigInitializationError(str(exc)) from exc
        self._thread_records: "queue.SimpleQueue[tuple[str, int, dict]]" = queue.SimpleQueue()
        self.sender = open_gnss_sender(cfg, self.sent, 
                                        lambda topic, t_ns, data: self._thread_records.put((topic, t_ns, data)))
        self._lock = threading.Lock()          # the sender's impairment queues: reader thread and frames
        self._t0_ns: int | None = None
        self.forwarded = 0
        self.before_start = 0
        self.quality_sent: dict[str, int] = {}
        self.arrival_ns: dict[str, int] = {}
        self.source_ended_t_s: float | None = None
        self.source.on_fix = self._forward
        self.source.start()
        log.info("forwarding %s to the ECU and the world", live["source"])

    def on_start(self, t0_ns: int | None) -> None:
        self._t0_ns = t0_ns

    def _forward(self, live: LiveFix) -> None:
        """On the source's reader thread: one fix on to the ECU and the world, now."""
        if self._t0_ns is None or live.arrival_ns < self._t0_ns:
            self.before_start += 1   # the run has not started: nobody is listening yet
            return
        with self._lock:
            self.sender.send(live.fix, live.arrival_ns - self._t0_ns)
            self.forwarded += 1
            q = live.fix.quality.name
            self.quality_sent[q] = self.quality_sent.get(q, 0) + 1
            if len(self.arrival_ns) < MAX_ARRIVALS_KEPT:
                self.arrival_ns[fix_key(live.fix)] = live.arrival_ns

    def step(self, frame: int, t_s: float, frames_elapsed: int) -> dict:
        t_ns = int(round(t_s * 1e9))
        with self._lock:
            self.sender.pump(t_ns)
        while True:
            try:
                self.record(*self._thread_records.get_nowait())
            except queue.Empty:
                break
        t0 = self._t0_ns or 0
        for arrival_ns, text in self.source.raw_parts():
            self.record("/gnss/live_input", max(0, arrival_ns - t0), {"text": text, "arrival_monotonic_ns": arrival_ns})
        if self.source.ended and self.source_ended_t_s is None:
            self.source_ended_t_s = t_s
            log.warning("t=%.2f s: the live GNSS source ended (%s); the run ends", t_s, self.source.ended)
            self.record("/events", t_ns, {"source": self.name, "event": "gnss_source_ended",
                                          "detail": {"t_s": t_s, "why": self.source.ended}})
        return {"fixes_sent": self.forwarded, "source_ended_t_s": self.source_ended_t_s}

    def report(self) -> dict:
        with self._lock:
            return {"links": {"gnss": self.sender.stats()}, "fixes_sent": self.forwarded,
                    "fixes_before_start": self.before_start, "quality_sent": dict(self.quality_sent),
                    "source": self.source.stats(), "source_ended_t_s": self.source_ended_t_s,
                    "fix_arrival_monotonic_ns": dict(self.arrival_ns)}

    def close(self) -> None:
        self.source.close()
        self.sender.shutdown()


def main(argv: list[str] | None = None) -> int:
    return process_main(GnssBridgeProcess, argv)


if __name__ == "__main__":
    sys.exit(main())
