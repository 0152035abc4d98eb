"""``VVE_RIG_PROFILE=DIR``: a developer's view of where a process's CPU goes.

Each rig process (the stepping ones, the recorder, the CAN bus server) runs its working thread
under cProfile, timed by that thread's CPU time (a wait for a tick, a frame or a socket costs
nothing), and leaves ``DIR/<name>.prof`` for ``python -m pstats``. Without the variable nothing
is profiled and nothing changes.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable, TypeVar

PROFILE_ENV = "VVE_RIG_PROFILE"
T = TypeVar("T")


def profiled(name: str, fn: Callable[[], T]) -> T:
    """``fn()``, under cProfile when ``VVE_RIG_PROFILE`` names a folder (then ``DIR/<name>.prof``)."""
    profile_dir = os.environ.get(PROFILE_ENV)
    if not profile_dir:
        return fn()
    import cProfile
    prof = cProfile.Profile(time.thread_time)
    try:
        return prof.runcall(fn)
    finally:
        Path(profile_dir).mkdir(parents=True, exist_ok=True)
        prof.dump_stats(str(Path(profile_dir) / f"{name}.prof"))
