"""Keep Python's cyclic garbage collector off the frame path.

CPython's collector runs when allocations outnumber frees; every tenth young collection also
walks the middle generation. A forked rig process inherits the supervisor's young and middle
generations (the preloaded numpy, python-can, cantools, fmpy and the rig's modules) and adds its
own links and models to them: its first middle collection, early in the run, took 2.3-3.5 ms of
CPU in the CAN server, plant and ECU, and 3.2 ms in the recorder (fars145, lockstep,
2026-12-25, timed by ``gc.callbacks``), a third of a 10 ms frame. What exists before the loop
starts lives for the whole run, so it goes into the collector's permanent generation
(``gc.freeze()``, the pattern Python's documentation gives for fork without exec): the collector
then walks only what the run itself allocates, and the longest collection was 0.2-1.0 ms.
Objects are still freed by reference counting; only cycles made before the freeze are kept
until the process ends.
"""
from __future__ import annotations

import gc


def freeze_long_lived() -> None:
    """Everything tracked now is never walked by the collector again (before a fork: in the
    child too, whose pages then also stay shared with the parent's)."""
    gc.freeze()
