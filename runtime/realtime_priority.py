"""Real-time scheduling for the threads that keep a deadline (``rig up --realtime``).

In the lab the ECU is a MicroAutobox and the plant a real-time target: nothing else runs on
their cores. On a shared machine a 100 Hz loop under the normal scheduler (SCHED_OTHER) waits
behind any busy process for its slice, and under two busy loops the ECU at ``--rate-scale 10``
(1.8 ms of CPU a frame) missed 2.6 to 6.6 times as many deadlines as a bare loop beside it. So
in real time each stepping process's loop thread, and the CAN bus server's, asks the kernel for
SCHED_FIFO at a modest priority (:data:`DEFAULT_PRIORITY`; kernel threads that handle interrupts
run at 50), the way cyclictest and ROS 2's real-time guides do. Zenoh's and the recorder's
threads stay where they are. Lockstep never asks: it has no deadlines, only a barrier.

A thread at real-time priority that never sleeps would starve everything of normal priority on
its core, and this kernel does not throttle real-time threads
(``/proc/sys/kernel/sched_rt_runtime_us`` equals the period). So the process also sets
RLIMIT_RTTIME: a thread that runs :data:`RT_BUDGET_US` without blocking gets SIGXCPU, and the
handler here drops it back to SCHED_OTHER, says so in the log, and the process's report shows it
(``scheduling`` ... "demoted"). Where the process may not raise its priority (not root, no
CAP_SYS_NICE, RLIMIT_RTPRIO 0) it runs as before and the report says why.
"""
from __future__ import annotations

import logging
import os
import resource
import signal
import threading

log = logging.getLogger(__name__)

DEFAULT_PRIORITY = 10        # SCHED_FIFO 1..99; 0 means stay on the normal scheduler
RT_BUDGET_US = 200_000       # CPU time without a blocking call before a thread is demoted

_state: dict = {"tid": None, "who": "", "demoted": False}


def _demote(_signum, _frame) -> None:
    tid = _state["tid"]
    if tid is None or _state["demoted"]:
        return
    try:
        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        return
    _state["demoted"] = True
    log.warning("%s ran %.1f s without sleeping at real-time priority: back on the normal scheduler "
                "for the rest of the run", _state["who"], RT_BUDGET_US / 1e6)


def install_demotion() -> None:
    """The SIGXCPU handler that demotes a thread over its budget; from the main thread (Python
    runs signal handlers there), before any thread calls :func:`raise_to_realtime`."""
    signal.signal(signal.SIGXCPU, _demote)


def raise_to_realtime(priority: int, who: str) -> str:
    """Put the calling thread on SCHED_FIFO at ``priority`` (0: leave it); the words for the
    report: what the thread runs at, and why not where it cannot."""
    if priority <= 0:
        return "normal (SCHED_OTHER): real-time priority off (--rt-priority 0)"
    if not hasattr(os, "sched_setscheduler") or not hasattr(resource, "RLIMIT_RTTIME"):
        return "normal (SCHED_OTHER): this system has no SCHED_FIFO"
    if threading.current_thread() is threading.main_thread():
        install_demotion()
    elif signal.getsignal(signal.SIGXCPU) is not _demote:
        # SIGXCPU's default action ends the process: no real-time priority without the handler
        return "normal (SCHED_OTHER): no SIGXCPU handler installed (runtime.realtime_priority.install_demotion)"
    try:
        _soft, hard = resource.getrlimit(resource.RLIMIT_RTTIME)
        budget = RT_BUDGET_US if hard == resource.RLIM_INFINITY else min(RT_BUDGET_US, hard)
        resource.setrlimit(resource.RLIMIT_RTTIME, (budget, hard))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        return f"normal (SCHED_OTHER): the kernel refused SCHED_FIFO {priority} ({exc})"
    _state.update(tid=threading.get_native_id(), who=who, demoted=False)
    return f"SCHED_FIFO {priority}"


def scheduling_report(words: str) -> str:
    """``words`` from :func:`raise_to_realtime`, with the demotion if one happened since."""
    return words + ("; demoted to SCHED_OTHER after running "
                    f"{RT_BUDGET_US / 1e6:.1f} s without sleeping" if _state["demoted"] else "")
