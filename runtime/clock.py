"""One clock interface for real time and lockstep (STYLE 4, like openpilot's Ratekeeper).

Real time: absolute deadlines on CLOCK_MONOTONIC from a start instant shared by every process
(the supervisor hands it out), so the processes' frames line up. A loop that wakes more than a
period late has missed deadlines: the frames it skipped are counted, and simulated time stays
with the wall clock (the plant integrates across the gap). Lateness is kept for the summary.
Lockstep: the supervisor's ticks are the clock; nothing is ever late.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class ClockStats:
    frames: int = 0
    deadline_misses: int = 0      # frames whose deadline passed before the loop was ready for them
    lateness_s: list = field(default_factory=list)

    def summary(self) -> dict:
        lat = np.asarray(self.lateness_s) if self.lateness_s else np.zeros(1)
        return {"frames": self.frames, "deadline_misses": self.deadline_misses,
                "deadline_miss_rate": self.deadline_misses / max(1, self.frames + self.deadline_misses),
                "lateness_median_ms": float(np.median(lat) * 1e3),
                "lateness_p99_ms": float(np.percentile(lat, 99) * 1e3),
                "lateness_max_ms": float(lat.max() * 1e3)}


class Ratekeeper:
    """Paces a loop at ``rate_hz`` with absolute deadlines starting at ``t0_ns`` (monotonic)."""

    def __init__(self, rate_hz: float, t0_ns: int | None = None) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.period_ns = int(round(1e9 / rate_hz))
        self.t0_ns = time.monotonic_ns() if t0_ns is None else t0_ns
        self.frame = -1
        self.stats = ClockStats()

    def wait(self) -> tuple[int, int]:
        """Sleep to the next frame's deadline; returns (frame, frames_elapsed since the last call)."""
        nxt = self.frame + 1
        deadline = self.t0_ns + nxt * self.period_ns
        now = time.monotonic_ns()
        if now < deadline:
            time.sleep((deadline - now) / 1e9)
            now = time.monotonic_ns()
        elif self.frame >= 0:
            # The previous frame overran (or the process was frozen): this deadline is missed,
            # and so is every later one that has passed too; those frames are skipped.
            self.stats.deadline_misses += 1
        late_ns = now - deadline
        skipped = late_ns // self.period_ns
        if skipped > 0:
            self.stats.deadline_misses += int(skipped)
            nxt += int(skipped)
            late_ns -= skipped * self.period_ns
        self.stats.lateness_s.append(max(0, late_ns) / 1e9)
        elapsed = nxt - self.frame
        self.frame = nxt
        self.stats.frames += 1
        return self.frame, elapsed

    def remaining_s(self) -> float:
        """Time left before the next frame's deadline (negative when late)."""
        return (self.t0_ns + (self.frame + 1) * self.period_ns - time.monotonic_ns()) / 1e9
