"""A process that answers late but is busy (running on a loaded machine) is given more time; one
that is stopped (SIGSTOP) or stuck sleeping is not."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
import types

import pytest

from rig.supervisor import BUSY_LIMIT_S, Supervisor


@pytest.fixture
def children():
    procs = {
        "busy": subprocess.Popen([sys.executable, "-c", "while True: pass"]),
        "sleeping": subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"]),
        "stopped": subprocess.Popen([sys.executable, "-c", "while True: pass"]),
    }
    time.sleep(0.3)
    procs["stopped"].send_signal(signal.SIGSTOP)
    time.sleep(0.1)
    yield procs
    for p in procs.values():
        p.send_signal(signal.SIGCONT)
        p.kill()
        p.wait()


def _supervisor(procs):
    ns = types.SimpleNamespace(procs=procs, _cpu_seen={}, busy_extensions=0)
    ns._main_thread = lambda n: Supervisor._main_thread(ns, n)
    return ns


def test_only_the_busy_process_gets_more_time(children):
    sup = _supervisor(children)
    names = list(children)
    Supervisor._busy(sup, names, time.monotonic())  # first look
    time.sleep(0.3)
    assert Supervisor._busy(sup, names, time.monotonic()) == {"busy"}
    assert sup.busy_extensions == 2
    # silent for longer than the limit: nobody gets more time
    assert Supervisor._busy(sup, names, time.monotonic() - BUSY_LIMIT_S) == set()
