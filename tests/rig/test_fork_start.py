"""runtime.fork_start: a rig process forked from the supervisor runs its module's main(argv) as an
exec'd one would (its log, environment, exit code, session), waits at the start gate, and the
supervisor refuses to fork once a thread runs (a fork keeps only the forking thread)."""
from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from runtime import fork_start
from runtime.fork_start import ForkedProcess, StartGate, fork_refusal, preload

MODULE = '''
import gc, os, signal, sys, time
def main(argv):
    out = argv[0]
    if "gc" in argv:
        with open(out, "w") as f:
            f.write(f"{gc.get_freeze_count()} {len(gc.get_objects())}")
        return 0
    fresh = (signal.getsignal(signal.SIGINT) is signal.default_int_handler
             and signal.getsignal(signal.SIGPIPE) == signal.SIG_IGN)   # as a fresh interpreter has them
    with open(out, "w") as f:
        f.write(" ".join([os.environ.get("FORK_TEST", "-"), str(os.getsid(0) == os.getpid()),
                          str(sys.stdin.read() == ""), str(fresh), *argv[1:]]))
    print("to stdout", flush=True)
    print("to stderr", file=sys.stderr, flush=True)
    if "exit3" in argv:
        raise SystemExit(3)
    if "crash" in argv:
        raise RuntimeError("the child crashed")
    if "sleep" in argv:
        time.sleep(60)
    return 0
'''


@pytest.fixture
def child_module(tmp_path, monkeypatch):
    pkg = tmp_path / "forkpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "main.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    preload(["forkpkg.main"])
    return "forkpkg.main"


def _start(tmp_path, module, *args, gate=None):
    log = open(tmp_path / "child.log", "wb")
    try:
        return ForkedProcess(module, [str(tmp_path / "out.txt"), *args], log.fileno(),
                             dict(os.environ, FORK_TEST="env-seen"), gate, title="rig-test")
    finally:
        log.close()


def test_a_forked_process_runs_main_with_its_argv_env_log_and_own_session(tmp_path, child_module):
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)   # whatever the parent has set
    try:
        p = _start(tmp_path, child_module, "a", "b")
    finally:
        signal.signal(signal.SIGINT, previous)
    assert p.wait(timeout=30) == 0 and p.poll() == 0
    assert (tmp_path / "out.txt").read_text() == "env-seen True True True a b"
    assert (tmp_path / "child.log").read_text().splitlines() == ["to stdout", "to stderr"]
    assert p.args[1:3] == ["-m", child_module]
    assert "FORK_TEST" not in os.environ   # the parent's environment is not touched


def test_the_child_never_walks_the_heap_it_inherited(tmp_path, child_module):
    """runtime.gc_pauses: what the child inherits is in the collector's permanent generation
    (a middle collection of it took 2.3-3.5 ms in a rig process, early in the run)."""
    inherited = len(gc.get_objects())
    assert _start(tmp_path, child_module, "gc").wait(timeout=30) == 0
    frozen, walked = map(int, (tmp_path / "out.txt").read_text().split())
    assert frozen > 0.9 * inherited and walked < frozen / 10


def test_exit_codes_a_crash_and_a_signal_are_reported_as_popen_would(tmp_path, child_module):
    assert _start(tmp_path, child_module, "exit3").wait(timeout=30) == 3
    crashed = _start(tmp_path, child_module, "crash")
    assert crashed.wait(timeout=30) == 70
    assert "RuntimeError: the child crashed" in (tmp_path / "child.log").read_text()
    sleeper = _start(tmp_path, child_module, "sleep")
    with pytest.raises(subprocess.TimeoutExpired):
        sleeper.wait(timeout=0.05)
    assert open(f"/proc/{sleeper.pid}/comm").read().strip() == "rig-test"
    os.killpg(sleeper.pid, signal.SIGKILL)   # its own process group, as start_new_session gives
    assert sleeper.wait(timeout=30) == -signal.SIGKILL


def test_a_gated_process_starts_only_when_the_gate_opens(tmp_path, child_module):
    gate = StartGate()
    p = _start(tmp_path, child_module, "gated", gate=gate)
    deadline = time.monotonic() + 30
    while open(f"/proc/{p.pid}/stat").read().rsplit(")", 1)[1].split()[0] != "S":   # waiting at the gate
        assert time.monotonic() < deadline
        time.sleep(0.01)
    assert p.poll() is None and not (tmp_path / "out.txt").exists()
    gate.open()
    assert p.wait(timeout=30) == 0
    assert (tmp_path / "out.txt").read_text().endswith("gated")


def test_no_fork_with_a_thread_running_or_when_turned_off(child_module, monkeypatch):
    assert fork_refusal(env={fork_start.OPT_OUT_ENV: "0"}) == "VVE_RIG_FORK=0"
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        assert "thread(s) running" in fork_refusal(env={})
    finally:
        stop.set()
        t.join()
    monkeypatch.setattr(fork_start, "_preloaded", False)
    assert fork_refusal(env={}) == "the processes' modules were not preloaded"
    assert fork_refusal(env={}, preloading=True) is None
