"""Starting the rig's processes by fork from a supervisor that has already imported their modules.

A rig process started as ``python -m plant.main --config ...`` spends 0.25-0.5 s of CPU importing
numpy, python-can, cantools, fmpy and the rig's own modules before it does anything, and a `rig up`
starts four or five of them on two cores: most of its start-up. The supervisor imports their
modules once (:func:`preload`, 0.2 s more than it imports anyway) and forks each process from
itself (:class:`ForkedProcess`), which then runs its module's ``main(argv)`` with nothing left to
import, as though started with ``python -m MODULE ARGV``.

A fork copies only the thread that forks, so it is safe only before the supervisor has any other
thread: before it opens its Zenoh router (whose runtime is threads) or starts a Python thread,
and with numpy's BLAS on one thread (``rig up`` sets ``OPENBLAS_NUM_THREADS=1`` unless it is set).
:func:`fork_refusal` says why a fork is not safe (then the supervisor starts the process with
exec, as before). Forked processes wait at a :class:`StartGate` until the supervisor has opened the
router they connect to. ``VVE_RIG_FORK=0`` turns this off: every process is then exec'd.

Differences from an exec'd process: its command line (``/proc/PID/cmdline``) is the supervisor's,
so whoever must recognise it by that (the CAN bus server names its clients; ``pkill -f plant.main``)
reads the run's table of processes and their PIDs instead (``RUN/processes.json``, written by the
supervisor); its name (``ps -o comm``, ``pgrep rig-plant``) is ``rig-<process>``.
"""
from __future__ import annotations

import importlib
import os
import signal
import subprocess
import sys
import threading
import time
import traceback

from runtime.gc_pauses import freeze_long_lived

OPT_OUT_ENV = "VVE_RIG_FORK"
# the handlers a freshly started Python has (SIGINT raises KeyboardInterrupt; SIGPIPE and SIGXFSZ
# ignored, so that writes raise instead), whatever the parent had set
_FRESH_HANDLERS = ((signal.SIGINT, signal.default_int_handler), (signal.SIGTERM, signal.SIG_DFL),
                   (signal.SIGCHLD, signal.SIG_DFL), (signal.SIGPIPE, signal.SIG_IGN),
                   (signal.SIGXFSZ, signal.SIG_IGN))


def _threads_of_this_process() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return -1


_preloaded = False


def preload(modules) -> None:
    """Import ``modules`` (the processes' ``main`` modules) in this process."""
    global _preloaded
    for m in modules:
        importlib.import_module(m)
    _preloaded = True


def one_blas_thread() -> None:
    """numpy's BLAS on one thread unless set otherwise: OpenBLAS starts a pool of threads when numpy
    is imported, and a process with another thread may not fork (the rig's matrices are far too
    small to share out anyway). Call it before numpy is imported."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def fork_refusal(env=os.environ, preloading: bool = False) -> str | None:
    """Why this process may not fork a rig process now, or None when it may (``preloading``: would
    it, after :func:`preload`)."""
    if env.get(OPT_OUT_ENV, "1") == "0":
        return f"{OPT_OUT_ENV}=0"
    if not hasattr(os, "fork") or not os.path.isdir("/proc/self/task"):
        return "no fork or no /proc here"
    if preloading:
        return None
    if not _preloaded:
        return "the processes' modules were not preloaded"
    if threading.active_count() > 1:
        return f"{threading.active_count() - 1} Python thread(s) running"
    if _threads_of_this_process() != 1:
        return (f"{_threads_of_this_process() - 1} other thread(s) in this process (an open Zenoh session, "
                f"or numpy's BLAS pool: OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')})")
    return None


def _set_thread_name(title: str) -> None:
    """The name ``ps -o comm``, top and ``pgrep NAME`` show (``prctl(PR_SET_NAME)``, 15 bytes): the
    command line stays the supervisor's."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(15, title.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass


class StartGate:
    """A pipe that forked processes wait on until :meth:`open` (or until this process dies)."""

    def __init__(self) -> None:
        self._r, self._w = os.pipe()

    def wait_in_child(self) -> None:
        os.close(self._w)
        while True:
            try:
                if not os.read(self._r, 1):   # end of file: opened (or the supervisor is gone)
                    break
            except InterruptedError:
                continue
        os.close(self._r)

    def open(self) -> None:
        """Let every process forked so far go on (closing the write end is the signal)."""
        for fd in (self._w, self._r):
            try:
                os.close(fd)
            except OSError:
                pass
        self._w = self._r = -1


def fork_main(module: str, argv: list[str], *, stdout_fd: int, stderr_fd: int, env: dict[str, str],
              gate: StartGate | None = None, close_fds=(), title: str | None = None,
              new_session: bool = True, cwd: str | None = None) -> int:
    """Fork a child that runs ``MODULE.main(argv)`` (preloaded: nothing is imported after the fork)
    as ``python -m MODULE ARGV`` would, and return its PID.

    In the child: its own session (``new_session``, as ``start_new_session``), SIGTERM should this
    process die (``child_process.die_with_parent``), stdin from /dev/null and stdout and stderr to
    the given fds, ``env`` as its environment, ``cwd``, a fresh interpreter's signal handlers, ``close_fds`` (the
    parent's sockets it must not hold) closed; then, once ``gate`` opens, ``main(argv)``, and its
    exit code ends the child (never the parent's code after the fork).
    """
    main = importlib.import_module(module).main
    freeze_long_lived()   # the preloaded heap: never walked by the child's collector (runtime.gc_pauses)
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        _child(main, module, argv, stdout_fd, stderr_fd, env, gate, close_fds, title, new_session, cwd)
    return pid


def _child(main, module, argv, stdout_fd, stderr_fd, env, gate, close_fds, title, new_session, cwd) -> None:
    code = 70   # EX_SOFTWARE, should anything below fail before main's own exit code
    try:
        for fd in close_fds:   # the parent's objects of them are never used or freed here
            os.close(fd)
        if title:
            _set_thread_name(title)
        for signum, handler in _FRESH_HANDLERS:
            signal.signal(signum, handler)
        if new_session:
            os.setsid()
        from runtime.child_process import die_with_parent
        die_with_parent()
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.dup2(stdout_fd, 1)
        os.dup2(stderr_fd, 2)
        for fd in {devnull, stdout_fd, stderr_fd} - {0, 1, 2}:
            os.close(fd)
        sys.stdin = open(0, closefd=False)
        sys.stdout = open(1, "w", buffering=1, closefd=False)   # PYTHONUNBUFFERED's line-at-a-time
        sys.stderr = open(2, "w", buffering=1, closefd=False)
        os.environ.clear()
        os.environ.update(env)
        if cwd is not None:
            os.chdir(cwd)
        sys.argv = [module, *argv]
        if gate is not None:
            gate.wait_in_child()
        try:
            rc = main(list(argv))
            code = rc if isinstance(rc, int) else 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - the child must end here, whatever happened
        try:
            traceback.print_exc()
        except BaseException:  # noqa: BLE001
            pass
        code = 70 if code == 0 else code
    finally:
        try:
            import logging
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


class ForkedProcess:
    """A rig process forked from this one (:func:`fork_main`, stdout and stderr to ``log_fd``, its
    own session), with the parts of :class:`subprocess.Popen` the supervisor uses (``pid``,
    ``returncode``, ``poll()``, ``wait(timeout)``)."""

    def __init__(self, module: str, argv: list[str], log_fd: int, env: dict[str, str],
                 gate: StartGate | None = None, close_fds=(), title: str | None = None) -> None:
        self.args = [sys.executable, "-m", module, *argv]   # what an exec'd start would have run
        self.returncode: int | None = None
        self.pid = fork_main(module, argv, stdout_fd=log_fd, stderr_fd=log_fd, env=env, gate=gate,
                             close_fds=close_fds, title=title)

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:   # reaped elsewhere: its status is lost
                self.returncode = 255
                return self.returncode
            if pid == self.pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        delay = 0.0005
        while self.poll() is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(delay)
            delay = min(delay * 2, 0.02)
        return self.returncode
