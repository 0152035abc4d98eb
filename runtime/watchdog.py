"""Input watchdog with an explicit safe state and an explicit recovery (pure; no I/O).

A process feeds it, each frame, which of its inputs are stale (no new data beyond the allowed
number of periods, as the link's freshness says). Any stale input puts it into the safe state
at once; it leaves the safe state only after every input has been fresh for ``recover_frames``
frames in a row, so a flickering link cannot toggle the vehicle in and out of braking.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field


@dataclass
class InputWatchdog:
    recover_frames: int = 10
    safe: bool = False
    fresh_run: int = 0
    safe_state_entries: int = 0
    safe_state_frames: int = 0
    reasons: Counter = field(default_factory=Counter)

    def update(self, stale: dict[str, bool]) -> str | None:
        """One frame; returns "entered" or "recovered" on a transition, else None."""
        bad = [n for n, s in stale.items() if s]
        if bad:
            self.fresh_run = 0
            if not self.safe:
                self.safe = True
                self.safe_state_entries += 1
                self.reasons.update(bad)
                self.safe_state_frames += 1
                return "entered"
        else:
            self.fresh_run += 1
            if self.safe and self.fresh_run >= self.recover_frames:
                self.safe = False
                return "recovered"
        if self.safe:
            self.safe_state_frames += 1
        return None

    def summary(self) -> dict:
        return {"safe_now": self.safe, "safe_state_entries": self.safe_state_entries,
                "safe_state_frames": self.safe_state_frames, "reasons": dict(self.reasons)}
