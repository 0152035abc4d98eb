"""Real-time scheduling of the loops with deadlines (runtime.realtime_priority), on the real kernel.

Each case runs in a child process: a thread at SCHED_FIFO must not outlive its test.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _child(code: str, timeout_s: float = 60.0) -> dict:
    """Run ``code`` (which prints one JSON line last) in a fresh interpreter; its output."""
    p = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                       timeout=timeout_s, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert p.returncode == 0, p.stderr[-3000:]
    return {**json.loads(p.stdout.strip().splitlines()[-1]), "stderr": p.stderr}


def _fifo_permitted() -> bool:
    return _child("""
        import json, os
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1)); ok = True
        except OSError:
            ok = False
        print(json.dumps({"ok": ok}))
    """)["ok"]


FIFO = pytest.mark.skipif(not _fifo_permitted(), reason="this process may not use SCHED_FIFO here "
                                                      "(not root, no CAP_SYS_NICE, RLIMIT_RTPRIO 0)")


def test_priority_zero_leaves_the_thread_on_the_normal_scheduler():
    out = _child("""
        import json, os
        from runtime.realtime_priority import raise_to_realtime
        words = raise_to_realtime(0, "t")
        print(json.dumps({"words": words, "policy": os.sched_getscheduler(0)}))
    """)
    assert out["policy"] == os.SCHED_OTHER and "off" in out["words"]


@FIFO
def test_a_loop_thread_gets_fifo_and_one_that_never_sleeps_is_demoted():
    out = _child("""
        import json, os, resource, time
        from runtime.realtime_priority import RT_BUDGET_US, raise_to_realtime, scheduling_report
        words = raise_to_realtime(10, "the spinner")
        raised = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
                  resource.getrlimit(resource.RLIMIT_RTTIME)[0])
        for _ in range(20):          # a 100 Hz loop that sleeps every frame keeps its priority
            time.sleep(0.01)
        kept = os.sched_getscheduler(0)
        t = time.monotonic()
        # a thread that never sleeps, until the kernel's SIGXCPU has it demoted (or 50 budgets
        # of wall time: a thread at SCHED_FIFO gets its CPU even beside busy loops)
        while os.sched_getscheduler(0) == os.SCHED_FIFO and time.monotonic() - t < 50 * RT_BUDGET_US / 1e6:
            pass
        print(json.dumps({"words": words, "raised": raised, "kept": kept,
                          "after": os.sched_getscheduler(0), "report": scheduling_report(words)}))
    """)
    assert out["words"] == "SCHED_FIFO 10"
    assert out["raised"] == [os.SCHED_FIFO, 10, 200_000] and out["kept"] == os.SCHED_FIFO
    assert out["after"] == os.SCHED_OTHER, "a spinning real-time thread would starve its core"
    assert "demoted" in out["report"] and "the spinner ran 0.2 s without sleeping" in out["stderr"]


@FIFO
def test_another_thread_needs_the_main_threads_handler_and_only_it_is_raised():
    out = _child("""
        import json, os, threading
        from runtime.realtime_priority import install_demotion, raise_to_realtime
        got = {}
        def loop(key):
            got[key] = (raise_to_realtime(10, "bus"), os.sched_getscheduler(0))
        t = threading.Thread(target=loop, args=("without",)); t.start(); t.join()
        install_demotion()
        t = threading.Thread(target=loop, args=("with",)); t.start(); t.join()
        print(json.dumps({**got, "main": os.sched_getscheduler(0)}))
    """)
    assert out["without"][1] == os.SCHED_OTHER and "no SIGXCPU handler" in out["without"][0]
    assert out["with"] == ["SCHED_FIFO 10", os.SCHED_FIFO]
    assert out["main"] == os.SCHED_OTHER


@pytest.mark.skipif(os.geteuid() != 0, reason="dropping to an unprivileged user needs root")
def test_a_process_that_may_not_is_told_why_and_runs_as_before():
    out = _child("""
        import json, os, resource
        from runtime.realtime_priority import raise_to_realtime   # before: nobody may not read it
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        os.setgid(65534); os.setuid(65534)   # nobody: no CAP_SYS_NICE
        words = raise_to_realtime(10, "t")
        print(json.dumps({"words": words, "policy": os.sched_getscheduler(0)}))
    """)
    assert out["policy"] == os.SCHED_OTHER
    assert out["words"].startswith("normal (SCHED_OTHER): the kernel refused SCHED_FIFO 10")
