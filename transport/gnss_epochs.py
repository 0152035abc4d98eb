"""Epochs out of a live GNSS stream: NMEA sentences, or gpsd reports, grouped by the time they carry.

A receiver streams each epoch in parts: NMEA sentences (GGA and RMC carry the epoch's UTC time,
VTG, HDT and THS do not), or gpsd reports (TPV carries the time, ATT does not). A part with a new
time starts a new epoch; an untimed part belongs to the epoch in progress.

Waiting for the next epoch to begin before handing one out would add a whole GNSS period to the
live path's latency, so the assembler learns the epoch's *shape* (the kinds of part one holds)
from each epoch that a new time closed, and from then on hands an epoch out as soon as every kind
of its shape has arrived. A kind that arrives after its epoch went out (a receiver that starts
sending HDT) joins the shape, so the next epochs wait for it; a kind that stops coming leaves it
when an epoch closes without it. A part that repeats the time of an epoch already handed out (a
duplicated datagram, gpsd's second TPV of a cycle) is counted as late and dropped.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EpochPart:
    kind: str                 # "GGA", "RMC", "HDT", ... or "TPV", "ATT"
    time_s: float | None      # the UTC time of day it carries, None for an untimed kind
    value: object             # the parsed sentence or report
    arrival_ns: int           # CLOCK_MONOTONIC when it arrived


class EpochAssembler:
    """``add(part)`` returns the epochs (lists of parts) that the part completed: none or one,
    or two when a new time closes an unfinished epoch and the new part completes its own."""

    def __init__(self) -> None:
        self.shape: frozenset[str] | None = None
        self._parts: list[EpochPart] = []
        self._time: float | None = None
        self._handed_out = False
        self.late_parts = 0       # parts of an epoch that had already been handed out
        self.orphan_parts = 0     # untimed parts before any timed one

    def add(self, part: EpochPart) -> list[list[EpochPart]]:
        out: list[list[EpochPart]] = []
        if part.time_s is not None and part.time_s != self._time:
            if self._time is None:
                self.orphan_parts += len(self._parts)
            elif not self._handed_out:
                self.shape = frozenset(p.kind for p in self._parts)
                out.append(self._parts)
            self._parts, self._time, self._handed_out = [part], part.time_s, False
        elif self._handed_out:
            self.late_parts += 1
            if self.shape is not None and part.kind not in self.shape:
                self.shape = self.shape | {part.kind}
            return out
        else:
            self._parts.append(part)
        if (self._time is not None and not self._handed_out and self.shape is not None
                and self.shape <= {p.kind for p in self._parts}):
            out.append(self._parts)
            self._handed_out = True
        return out

    def flush(self) -> list[list[EpochPart]]:
        """The epoch in progress, if it was not handed out (the stream ended)."""
        if self._time is None or self._handed_out or not self._parts:
            return []
        self._handed_out = True
        return [self._parts]
