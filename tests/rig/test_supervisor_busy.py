"""A process that answers late but is busy (running on a loaded machine) is given more time, up to
5 s; one that sleeps (waiting on a starved peer, or deadlocked: the two look the same) up to 2 s;
one that is stopped (SIGSTOP) none."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
import types

import pytest

from rig.supervisor import BUSY_LIMIT_S, WAITING_LIMIT_S, Supervisor


def _state(p: subprocess.Popen) -> tuple[str, int]:
    """(state letter, user + system CPU ticks) of a child's main thread, from /proc."""
    f = open(f"/proc/{p.pid}/task/{p.pid}/stat").read().rsplit(")", 1)[1].split()
    return f[0], int(f[11]) + int(f[12])


def _wait_until(condition, what: str, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"{what} within {timeout_s} s"
        time.sleep(0.01)


@pytest.fixture
def children():
    procs = {
        "busy": subprocess.Popen([sys.executable, "-c", "while True: pass"]),
        "sleeping": subprocess.Popen([sys.executable, "-c", "print('ready', flush=True); import time; time.sleep(60)"],
                                     stdout=subprocess.PIPE, text=True),
        "stopped": subprocess.Popen([sys.executable, "-c", "while True: pass"]),
    }
    try:
        assert procs["sleeping"].stdout.readline() == "ready\n"    # past the interpreter's start-up
        _wait_until(lambda: _state(procs["sleeping"])[0] == "S", "the sleeping child did not go to sleep")
        procs["stopped"].send_signal(signal.SIGSTOP)
        _wait_until(lambda: _state(procs["stopped"])[0] in "Tt", "the stopped child did not stop")
        yield procs
    finally:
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
    assert Supervisor._busy(sup, names, time.monotonic()) >= {"sleeping"}  # first look
    seen = dict(sup._cpu_seen)
    # the busy child has used CPU since the first look (not a fixed sleep: however loaded the machine)
    _wait_until(lambda: _state(children["busy"])[1] > seen["busy"], "the busy child used no CPU")
    assert Supervisor._busy(sup, names, time.monotonic()) == {"busy", "sleeping"}
    assert sup.busy_extensions == 2
    # sleeping for longer than its limit: taken for hung; the busy one still has time
    assert Supervisor._busy(sup, names, time.monotonic() - WAITING_LIMIT_S) == {"busy"}
    # silent for longer than the limit: nobody gets more time
    assert Supervisor._busy(sup, names, time.monotonic() - BUSY_LIMIT_S) == set()
