"""One clock interface for real time and lockstep (STYLE 4, like openpilot's Ratekeeper).

Real time: absolute deadlines on CLOCK_MONOTONIC from a start instant shared by every process
(the supervisor hands it out), so the processes' frames line up. A loop that wakes more than a
period late has missed deadlines: the frames it skipped are counted, and simulated time stays
with the wall clock (the plant integrates across the gap). Lateness is kept for the summary, as
a histogram of 10 us bins (an hour at 100 Hz would otherwise be a list of 360 000 floats per
process: the soak's memory growth), so its median and p99 are exact to 10 us and its max exact.
Lockstep: the supervisor's ticks are the clock; nothing is ever late.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np


LATENESS_BIN_NS = 10_000            # 10 us
LATENESS_BINS = 10_000              # up to 100 ms; later (within a period, see Ratekeeper) in the last bin


@dataclass
class ClockStats:
    frames: int = 0
    deadline_misses: int = 0      # frames whose deadline passed before the loop was ready for them
    lateness_hist: np.ndarray = field(default_factory=lambda: np.zeros(LATENESS_BINS, dtype=np.int64))
    lateness_max_ns: int = 0

    def add_lateness(self, late_ns: int) -> None:
        late_ns = max(0, int(late_ns))
        self.lateness_hist[min(late_ns // LATENESS_BIN_NS, LATENESS_BINS - 1)] += 1
        self.lateness_max_ns = max(self.lateness_max_ns, late_ns)

    def _quantile_ms(self, q: float) -> float:
        n = int(self.lateness_hist.sum())
        if n == 0:
            return 0.0
        i = int(np.searchsorted(np.cumsum(self.lateness_hist), q * n, side="left"))
        return min((i + 0.5) * LATENESS_BIN_NS, self.lateness_max_ns) / 1e6   # the bin's middle

    def summary(self) -> dict:
        return {"frames": self.frames, "deadline_misses": self.deadline_misses,
                "deadline_miss_rate": self.deadline_misses / max(1, self.frames + self.deadline_misses),
                "lateness_median_ms": self._quantile_ms(0.5),
                "lateness_p99_ms": self._quantile_ms(0.99),
                "lateness_max_ms": self.lateness_max_ns / 1e6}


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
        self.stats.add_lateness(late_ns)
        elapsed = nxt - self.frame
        self.frame = nxt
        self.stats.frames += 1
        return self.frame, elapsed

    def remaining_s(self) -> float:
        """Time left before the next frame's deadline (negative when late)."""
        return (self.t0_ns + (self.frame + 1) * self.period_ns - time.monotonic_ns()) / 1e9


def process_start_monotonic() -> float:
    """When this process started, on time.monotonic()'s clock (to the kernel's 10 ms tick): the
    interpreter's own start-up counts, which a time taken at the first line of code would miss.
    CLOCK_BOOTTIME and /proc's start time count from boot; CLOCK_MONOTONIC only differs by time
    suspended, which a running process did not spend."""
    try:
        with open("/proc/self/stat", "rb") as f:
            start_ticks = int(f.read().rsplit(b")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return time.monotonic()
    age_s = time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    return time.monotonic() - max(0.0, age_s)
