"""A process that answers late but is busy (running on a loaded machine) is given more time, up to
5 s; one that sleeps (waiting on a starved peer, or deadlocked: the two look the same) up to 2 s,
or up to 5 s while its other threads use CPU; one that is stopped (SIGSTOP) none. Each process's
silence is its own."""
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
        # the main thread waits (state S) on a thread that works, as a Zenoh publish waits on Zenoh's
        "waiting_on_work": subprocess.Popen(
            [sys.executable, "-c", "import threading\ndef spin():\n    while True: pass\n"
             "t = threading.Thread(target=spin); t.start(); print('ready', flush=True); t.join()"],
            stdout=subprocess.PIPE, text=True),
    }
    try:
        for name in ("sleeping", "waiting_on_work"):
            assert procs[name].stdout.readline() == "ready\n"    # past the interpreter's start-up
            _wait_until(lambda: _state(procs[name])[0] == "S", f"the {name} child's main thread did not go to sleep")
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


def _process_ticks(p: subprocess.Popen) -> int:
    f = open(f"/proc/{p.pid}/stat").read().rsplit(")", 1)[1].split()
    return int(f[11]) + int(f[12])


def test_only_the_busy_process_gets_more_time(children):
    sup = _supervisor(children)
    names = ["busy", "sleeping", "stopped"]
    assert Supervisor._busy(sup, names, time.monotonic()) >= {"sleeping"}  # first look
    seen = dict(sup._cpu_seen)
    # the busy child has used CPU since the first look (not a fixed sleep: however loaded the machine)
    _wait_until(lambda: _state(children["busy"])[1] > seen["busy"][0], "the busy child used no CPU")
    assert Supervisor._busy(sup, names, time.monotonic()) == {"busy", "sleeping"}
    assert sup.busy_extensions == 2
    # sleeping for longer than its limit: taken for hung; the busy one still has time
    assert Supervisor._busy(sup, names, time.monotonic() - WAITING_LIMIT_S) == {"busy"}
    # silent for longer than the limit: nobody gets more time
    assert Supervisor._busy(sup, names, time.monotonic() - BUSY_LIMIT_S) == set()


def test_each_process_is_judged_by_its_own_silence(children):
    """The soak's failure: the world silent 2.5 s (busy) made the ECU, silent 0.5 s and asleep,
    look silent for 2.5 s too, past the sleeping limit."""
    sup = _supervisor(children)
    now = time.monotonic()
    since = {"busy": now - (WAITING_LIMIT_S + 0.5), "sleeping": now - 0.5, "stopped": now - 0.5}
    assert Supervisor._busy(sup, list(since), since) == {"busy", "sleeping"}


def test_a_sleeping_main_thread_whose_other_threads_work_gets_the_busy_limit(children):
    sup = _supervisor(children)
    names = ["waiting_on_work", "sleeping"]
    Supervisor._busy(sup, names, time.monotonic())  # first look
    seen = dict(sup._cpu_seen)
    _wait_until(lambda: _process_ticks(children["waiting_on_work"]) > seen["waiting_on_work"][1],
                "the worker thread used no CPU")
    past_waiting = time.monotonic() - (WAITING_LIMIT_S + 0.5)
    assert Supervisor._busy(sup, names, past_waiting) == {"waiting_on_work"}
    assert Supervisor._busy(sup, names, time.monotonic() - BUSY_LIMIT_S) == set()
