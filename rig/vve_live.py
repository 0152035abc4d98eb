"""VVE live set-up: wait for a live receiver's first good fix and first heading, to align the frames on.

``rig up --vve --gnss SOURCE`` aligns the virtual world on the real car the way a replay aligns it
on a trace's first fix: the car's position at its first fix of at least ``--gnss-min-quality``,
and the heading it then has, are mapped onto the scenario's ego spawn pose (``rig/vve.py``). The
heading is the receiver's true heading (HDT, a dual-antenna receiver), else its course over ground
once it moves at 1 m/s, else the bearing from that first fix to the first good fix 2 m away, so
a car that stands still has none until it rolls. The wait prints what it has seen every few
seconds and ends with an error that says what was missing.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

from runtime.errors import VveError
from transport.gnss_fix import FixQuality, GnssFix
from transport.gnss_sources import LiveGnssSource
from virtual_env.frame_transform import bearing_rad

MIN_COURSE_SPEED_MPS = 1.0
HEADING_TRACK_M = 2.0
PROGRESS_EVERY_S = 3.0
MIN_EPOCHS_FOR_RATE = 3


@dataclass(frozen=True)
class LiveAlignment:
    fix: GnssFix                 # the first good fix: the car's position at alignment
    heading_rad: float | None    # ENU heading (clockwise from north), None when not waited for
    heading_source: str          # "true heading (HDT)", "course over ground", "bearing over 2.3 m", ...
    rate_hz: float               # the receiver's epoch rate, from the epochs seen
    epochs_seen: int
    waited_s: float


def _heading(f0: GnssFix, f: GnssFix) -> tuple[float, str] | None:
    if f.heading_deg is not None:
        return math.radians(f.heading_deg), "true heading (HDT)"
    if (f.speed_mps or 0.0) >= MIN_COURSE_SPEED_MPS and f.course_deg is not None:
        return math.radians(f.course_deg), "course over ground"
    bearing, dist = bearing_rad(f0, f)
    if dist >= HEADING_TRACK_M:
        return bearing, f"bearing over {dist:.1f} m"
    return None


def _rate_hz(times: list[float]) -> float:
    steps = sorted(b - a for a, b in zip(times, times[1:]) if b > a)
    if not steps:
        return 1.0
    return 1.0 / steps[len(steps) // 2]


def wait_for_alignment(source: LiveGnssSource, min_quality: FixQuality, need_heading: bool,
                       wait_s: float, say=print) -> LiveAlignment:
    """Read ``source`` (started, without ``on_fix``) until it gives a fix of ``min_quality`` or
    better, a heading (when ``need_heading``) and enough epochs to know its rate."""
    url = source.spec.url
    t_start = time.monotonic()
    next_say = t_start + PROGRESS_EVERY_S
    first: GnssFix | None = None
    heading: tuple[float, str] | None = None
    times: list[float] = []
    best = FixQuality.NONE
    while True:
        now = time.monotonic()
        waited = now - t_start
        if first is not None and (heading is not None or not need_heading) and len(times) >= MIN_EPOCHS_FOR_RATE:
            return LiveAlignment(first, heading[0] if heading else None, heading[1] if heading else "explicit transform",
                                 _rate_hz(times), len(times), waited)
        if source.ended:
            raise VveError(f"the live GNSS source ended while the rig waited for a fix: {source.ended}")
        if waited > wait_s:
            raise VveError(_why_not_aligned(source, first, best, min_quality, wait_s))
        if now >= next_say:
            state = ("no fix at or above the minimum quality yet" if first is None else
                     "have the first good fix; no heading yet: drive off slowly" if need_heading and heading is None
                     else "have the first good fix; measuring the epoch rate")
            say(f"VVE live: waiting for {url}: {len(times)} epochs so far, best quality {best.name.lower()}; {state}")
            next_say = now + PROGRESS_EVERY_S
        live = source.get(timeout=0.2)
        if live is None:
            continue
        f = live.fix
        times.append(f.t_s)
        best = max(best, f.quality)
        if f.quality < min_quality:
            continue
        if first is None:
            first = f
        if need_heading and heading is None:
            heading = _heading(first, f)


def _why_not_aligned(source: LiveGnssSource, first: GnssFix | None, best: FixQuality,
                     min_quality: FixQuality, wait_s: float) -> str:
    st = source.stats()
    seen = ", ".join(f"{k} {v}" for k, v in st.items() if isinstance(v, int) and v)
    url = source.spec.url
    if not st.get("fixes"):
        hint = ("datagrams came only from other senders (first: " + st["first_foreign_sender"] + "); name the "
                "receiver with ?from=ADDR" if st.get("first_foreign_sender") else "is the receiver sending to it?")
        return f"no GNSS fix from {url} within {wait_s:g} s ({seen or 'nothing arrived'}): {hint}"
    if first is None:
        return (f"{st['fixes']} fixes from {url} within {wait_s:g} s, none at or above --gnss-min-quality "
                f"{min_quality.name.lower()} (the best: {best.name.lower()}); wait for the RTK fix, or give "
                f"--gnss-min-quality {best.name.lower()}")
    return (f"no heading from {url} within {wait_s:g} s: the car has not moved {HEADING_TRACK_M:g} m since its "
            "first good fix and the receiver sends no true heading (HDT); drive off slowly once the rig "
            "waits, or give the transform with --vve-rotation-deg and --vve-offset")
