"""A real-time process reports its health every 10 frames' worth of time even when it skips
frames: one that runs at half speed on odd frames never lands on a multiple of 10."""
from __future__ import annotations

import types

from runtime import process_loop
from runtime.process_loop import RigProcess


class _ScriptedClock:
    """The frames a late process gets from its Ratekeeper: every other one, all odd."""

    def __init__(self, rate_hz, t0_ns):
        self.stats = types.SimpleNamespace()
        self.frames = iter(range(1, 400, 2))

    def wait(self):
        return next(self.frames), 2


class _Process(RigProcess):
    name = "late"

    def __init__(self):  # the loop alone: no control plane, no links
        self.dt_s, self.readers, self.stop_requested = 0.01, [], False
        self.cfg = types.SimpleNamespace(options={"rt_priority": 0})   # the loop's shape, on the normal scheduler
        self.health_frames = []

    def _poll_cmd(self):
        return None

    def _end_of_inputs(self, frame):
        pass

    def step(self, frame, t_s, elapsed):
        if frame >= 399:
            self.stop_requested = True
        return {}

    def _pump(self, frame):
        pass

    def _flush_records(self):
        pass

    def _health(self, state, **extra):
        self.health_frames.append(extra["k"])

    def _supervisor_alive(self):
        return True


def test_a_process_on_odd_frames_still_reports_every_ten_frames(monkeypatch):
    monkeypatch.setattr(process_loop, "Ratekeeper", _ScriptedClock)
    p = _Process()
    p._run_realtime(0)
    assert len(p.health_frames) == 40  # frames 1..399: one report per ten frames of time
    gaps = [b - a for a, b in zip(p.health_frames, p.health_frames[1:])]
    assert max(gaps) <= 10
