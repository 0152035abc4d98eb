"""What a figure's check reads: the results of its sources, each run read back once (summary, recording, report)."""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .criteria import Check
from .sources import Result


@dataclass
class Outcome:
    """A figure row's result: the rig's value (words), where it comes from, and the check."""
    rig: str
    source: str
    check: Check


class RunData:
    """One ``rig up`` run of this invocation, read back lazily: ``summary.json``, the recording
    (``rig.report.load_run``) and, when a figure wants a picture, its ``rig report``."""

    def __init__(self, out: Path, command: str = "") -> None:
        self.out = Path(out)
        self.command = command
        self._summary: dict | None = None
        self._view = None
        self._lock = threading.Lock()

    @property
    def summary(self) -> dict:
        if self._summary is None:
            import json
            self._summary = json.loads((self.out / "summary.json").read_text())
        return self._summary

    @property
    def view(self):
        with self._lock:
            if self._view is None:
                from rig.report import load_run
                self._view = load_run(self.out)
            return self._view

    def series(self, topic: str, key: str) -> tuple[np.ndarray, np.ndarray]:
        """(t_s, value) of one recorded field (NaN where a message lacks it)."""
        from rig.report.recording import number
        msgs = self.view.recording.messages(topic)
        return (np.array([t for t, _ in msgs], float), np.array([number(m.get(key)) for _, m in msgs], float))

    def lateral_error(self) -> tuple[np.ndarray, np.ndarray]:
        """The world's lateral error of the ego from its route, every world tick."""
        return self.series("/telemetry/world", "ego_lateral_error_m")

    def plot(self, name: str, dest: Path) -> Path:
        """The ``rig report`` figure ``name`` (trajectories.png, speed.png, steering.png, distance.png,
        time_to_zone.png, vve_paths.png, vve_yaw.png) of this run, drawn by rig/report's own plotting
        into ``dest`` (only the figure asked for; ``rig report RUN_DIR`` makes the whole report)."""
        import math as _math
        from rig import report as rp
        view = self.view
        simple = {"trajectories.png": lambda: rp.plot_trajectories(view, dest),
                  "distance.png": lambda: rp.plot_distance(view, dest),
                  "time_to_zone.png": lambda: rp.plot_time_to_zone(view, dest),
                  "speed.png": lambda: rp.plot_signals(view, view.speed, "ego speed", "speed [m/s]", dest),
                  "steering.png": lambda: rp.plot_signals(view, view.steering, "steering", "road-wheel angle [deg]",
                                                          dest, scale=180.0 / _math.pi)}
        if name in simple:
            return simple[name]()
        vv = rp.load_vve(view)
        if vv is None:
            raise ValueError(f"{self.out} is not a VVE run: no {name}")
        return {"vve_paths.png": rp.plot_vve_paths, "vve_yaw.png": rp.plot_vve_yaw}[name](view, vv, dest)

    def safety_outcome(self) -> str:
        s = self.summary
        d = s.get("min_distance_m")
        dist = "no VRU" if d is None else f"min distance {d:.2f} m"
        return (f"verdict {s.get('verdict')}, {'COLLISION' if s.get('collision') else 'no collision'}, {dist}, "
                f"route {'finished' if s.get('ego_finished') else 'NOT finished'}")


class Context:
    """The results of every source of this invocation, by key."""

    def __init__(self, out: Path, results: dict[str, Result], retrain: bool = False) -> None:
        self.out = out
        self.results = results
        self.retrain = retrain
        self._runs: dict[str, RunData] = {}

    def has(self, key: str) -> bool:
        r = self.results.get(key)
        return r is not None and r.ok

    def result(self, key: str) -> Result:
        return self.results[key]

    def data(self, key: str):
        return self.results[key].data

    def run(self, key: str) -> RunData:
        if key not in self._runs:
            r = self.results[key]
            self._runs[key] = RunData(r.out, r.extra.get("command", ""))
        return self._runs[key]

    def folder(self, path: Path) -> RunData:
        """A run folder that is not a source of its own (one run of a sweep)."""
        key = str(path)
        if key not in self._runs:
            self._runs[key] = RunData(Path(path))
        return self._runs[key]


def fmt(x: float | None, unit: str = "", digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}{(' ' + unit) if unit else ''}"
