"""The GNSS replayer process (the real car's RTK receiver, VVE mode): a recorded trace as NMEA over UDP.

Every fix of the run's trace segment goes out, when its time comes (per lockstep tick, or on the
real-time clock), as one NMEA 0183 epoch (GGA, RMC, VTG, and HDT when the trace has a true
heading) in one UDP datagram to the ECU and to the world, with the fix quality the trace recorded
(RTK fixed, float, DGPS, single). Fix i is due ``t_i - t_0`` seconds into the run; the NMEA carries
the fix's own UTC time of day, so receivers know how old it is. The set-up (segment, transform,
UTC start) was fixed by the supervisor (``rig/vve.py``) and is read from the config.
"""
from __future__ import annotations

import logging
import sys

from runtime.process_loop import RigProcess, process_main
from runtime.run_config import RunConfig
from transport.gnss_link import open_gnss_sender
from virtual_env.trace_segment import segment_fixes

log = logging.getLogger("gnss")


class GnssReplayerProcess(RigProcess):
    name = "gnss"

    def __init__(self, cfg: RunConfig) -> None:
        super().__init__(cfg)
        vve = cfg.options["vve"]
        self.fixes = segment_fixes(vve)
        self.t0_tod_s = self.fixes[0].t_s
        self.sender = open_gnss_sender(cfg, self.sent, self.record)
        self.next_index = 0
        self.quality_sent: dict[str, int] = {}
        log.info("replaying %d fixes from %s", len(self.fixes), vve["trace"])

    def step(self, frame: int, t_s: float, frames_elapsed: int) -> dict:
        t_ns = int(round(t_s * 1e9))
        while self.next_index < len(self.fixes):
            fix = self.fixes[self.next_index]
            due_s = (fix.t_s - self.t0_tod_s) % 86_400.0
            if due_s > t_s + 1e-6:
                break
            self.sender.send(fix, t_ns)
            self.quality_sent[fix.quality.name] = self.quality_sent.get(fix.quality.name, 0) + 1
            self.next_index += 1
        self.sender.pump(t_ns)
        return {"fixes_sent": self.next_index}

    def report(self) -> dict:
        return {"links": {"gnss": self.sender.stats()}, "fixes_sent": self.next_index,
                "fixes_in_trace_segment": len(self.fixes), "quality_sent": self.quality_sent}

    def close(self) -> None:
        self.sender.shutdown()


def main(argv: list[str] | None = None) -> int:
    return process_main(GnssReplayerProcess, argv)


if __name__ == "__main__":
    sys.exit(main())
