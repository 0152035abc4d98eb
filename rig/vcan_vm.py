"""``rig vcan-run``: run a command inside a User-Mode Linux kernel that has SocketCAN ``vcan0``.

Where the host kernel has no SocketCAN (this CI machine, many containers), Debian's
``user-mode-linux`` package still gives one: ``linux.uml`` is a Linux kernel that runs as an
ordinary process, with ``can``, ``can-raw``, ``can-dev`` and ``vcan`` as modules. It boots with the
host's file system as its root (``hostfs``), so the command sees the same files, interpreter and
checkout as the caller, and writes where the caller can read it.

:func:`vcan_run` writes an init script into a new temporary folder, boots the kernel with that
script as ``init``, and the script mounts ``/proc``, ``/sys`` and a tmpfs on ``/dev/shm`` (Zenoh
needs POSIX shared memory), loads the CAN modules with ``insmod``, brings up ``lo`` and ``vcan0``,
then runs the command in the caller's folder with the caller's environment, writes its exit code
into the folder and powers off. The command's standard output and error go to two files in that
folder, which the host copies to its own stdout and stderr as they grow (hostfs writes are
visible on the host at once), so the output streams. ``PYTHONUNBUFFERED=1`` is set for the
command unless the caller set it, since its output is a file and not a terminal.

Exit code: the command's, or :data:`EXIT_TIMEOUT` (124) when ``timeout_s`` ran out (the kernel is
killed), or :data:`EXIT_VM_ERROR` (125) when the kernel or the set-up inside it failed, or the
kernel stopped before the command finished; each of those says what happened on stderr.

The guest has one CPU and is slower than the host; its ``/proc`` is its own (the supervisor's
process watchdog reads the guest's processes, which is what it should read).
"""
from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Sequence

__all__ = ["CAN_MODULES", "EXIT_TIMEOUT", "EXIT_VM_ERROR", "INSTALL_HINT", "UmlSetup", "VcanVmError",
           "find_uml", "vcan_run"]

UML_KERNEL = "linux.uml"
MODULES_ROOT = Path("/usr/lib/uml/modules")
# in load order: can-raw needs can, vcan needs can-dev (modinfo -F depends)
CAN_MODULES = ("can", "can-raw", "can-dev", "vcan")
MODULE_SUFFIXES = (".ko", ".ko.xz", ".ko.zst", ".ko.gz")
INSTALL_HINT = "install user-mode-linux and kmod: ./install.sh as root"
EXIT_TIMEOUT = 124
EXIT_VM_ERROR = 125
DEFAULT_MEM = "3G"
DEFAULT_TIMEOUT_S = 1800.0
# mounted inside the guest over the host's view of these, so hostfs files there are not shared
_GUEST_ONLY = ("/proc", "/sys", "/dev")
# the guest's own shell values, not the caller's
_ENV_SKIP = {"PWD", "OLDPWD", "SHLVL", "_", "RIG_VCAN_DIR", "RIG_VCAN_POWEROFF"}
_POLL_S = 0.05


class VcanVmError(RuntimeError):
    """The UML kernel, its modules or a tool is missing, or the kernel did not do its job."""


@dataclass(frozen=True)
class UmlSetup:
    kernel: Path            # linux.uml
    version: str            # its `uname -r`
    modules: tuple[Path, ...]  # CAN_MODULES, in load order
    insmod: Path
    ip: Path


def _tool(name: str, package: str) -> Path:
    found = shutil.which(name) or next(
        (p for p in (f"/usr/sbin/{name}", f"/sbin/{name}", f"/usr/bin/{name}") if os.access(p, os.X_OK)), None)
    if not found:
        raise VcanVmError(f"{name} not found ({package}); {INSTALL_HINT}")
    return Path(os.path.abspath(found))  # not resolved: insmod is kmod under the name insmod


def _kernel_version(kernel: Path) -> str | None:
    try:
        p = subprocess.run([str(kernel), "--version"], capture_output=True, text=True, timeout=20,
                           stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired):
        return None
    words = p.stdout.split()
    return words[0] if p.returncode == 0 and words else None


def _modules_dir(kernel: Path, modules_root: Path) -> tuple[str, Path]:
    version = _kernel_version(kernel)
    if version and (modules_root / version).is_dir():
        return version, modules_root / version
    dirs = sorted(d for d in modules_root.iterdir() if d.is_dir()) if modules_root.is_dir() else []
    if len(dirs) == 1:
        return dirs[0].name, dirs[0]
    said = f"{kernel} --version says {version!r}; " if version else ""
    raise VcanVmError(f"no module folder for the UML kernel under {modules_root} ({said}found "
                      f"{[d.name for d in dirs]}); {INSTALL_HINT}")


def _find_module(root: Path, name: str) -> Path:
    for suffix in MODULE_SUFFIXES:
        hits = sorted(root.rglob(name + suffix))
        if hits:
            return hits[0]
    raise VcanVmError(f"UML kernel module {name} not found under {root} (looked for "
                      f"{', '.join(name + s for s in MODULE_SUFFIXES)}); {INSTALL_HINT}")


def find_uml(modules_root: Path = MODULES_ROOT) -> UmlSetup:
    """The UML kernel, its version, the CAN modules and the tools; :class:`VcanVmError` naming
    what is missing otherwise."""
    found = shutil.which(UML_KERNEL) or (f"/usr/bin/{UML_KERNEL}" if os.access(f"/usr/bin/{UML_KERNEL}", os.X_OK)
                                         else None)
    if not found:
        raise VcanVmError(f"{UML_KERNEL} not found (Debian package user-mode-linux); {INSTALL_HINT}")
    kernel = Path(found).resolve()
    version, mdir = _modules_dir(kernel, modules_root)
    modules = tuple(_find_module(mdir, m) for m in CAN_MODULES)
    return UmlSetup(kernel, version, modules, _tool("insmod", "Debian package kmod"),
                    _tool("ip", "Debian package iproute2"))


def _shared_path(path: Path, what: str) -> Path:
    """``path`` if the guest sees the host's file there (hostfs), else VcanVmError."""
    path = path.resolve()
    for top in _GUEST_ONLY:
        if path == Path(top) or Path(top) in path.parents:
            raise VcanVmError(f"{what} {path} is under {top}, which the UML guest mounts for itself, "
                              "so the guest would not see the host's files there")
    return path


def _q(value: str | os.PathLike) -> str:
    return shlex.quote(str(value))


def init_script(setup: UmlSetup, work: Path, command: Sequence[str], cwd: Path,
                env: dict[str, str]) -> str:
    """The guest's init (PID 1): set up /proc, /sys, /dev/shm, CAN and vcan0, run the command."""
    w = _q(work)
    lines = [
        "#!/bin/sh",
        "# written by `rig vcan-run` (rig/vcan_vm.py); the UML kernel runs it as init",
        f"RIG_VCAN_DIR={w}",
        "# found now, with the kernel's default PATH, before the caller's PATH replaces it",
        "RIG_VCAN_POWEROFF=$(command -v poweroff)",
        "# poweroff -f; the kernel's own (sysrq o) if that did not stop it; PID 1 exiting ends it too",
        'off() { sync; ${RIG_VCAN_POWEROFF:-poweroff} -f; echo o > /proc/sysrq-trigger; sleep 30; exit 1; }',
        'fail() { echo "$*" > "$RIG_VCAN_DIR/setup_error"; off; }',
        "mount -t proc proc /proc || fail 'mount -t proc proc /proc failed'",
        "mount -t sysfs sysfs /sys || fail 'mount -t sysfs sysfs /sys failed'",
        "# Zenoh needs POSIX shared memory (otherwise: Unable to create POSIX shm segment)",
        "mkdir -p /dev/shm && mount -t tmpfs -o mode=1777 tmpfs /dev/shm || fail 'mount tmpfs on /dev/shm failed'",
    ]
    for m in setup.modules:
        lines.append(f"{_q(setup.insmod)} {_q(m)} 2>>\"$RIG_VCAN_DIR/setup_log\" || "
                     f"fail {_q(f'insmod {m} failed:')} \"$(cat \"$RIG_VCAN_DIR/setup_log\")\"")
    ip = _q(setup.ip)
    lines += [
        f"{ip} link set lo up || fail 'ip link set lo up failed'",
        f"{ip} link add dev vcan0 type vcan && {ip} link set up vcan0 || fail 'could not create and bring up vcan0'",
        "# the caller's environment",
    ]
    lines += [f"export {k}={_q(v)}" for k, v in sorted(env.items())
              if k.isidentifier() and k not in _ENV_SKIP and "\0" not in v]
    lines += [
        f"cd {_q(cwd)} || fail {_q(f'cannot cd to {cwd}')}",
        'uname -r > "$RIG_VCAN_DIR/started"',
        " ".join(_q(a) for a in command) + ' < /dev/null > "$RIG_VCAN_DIR/stdout" 2> "$RIG_VCAN_DIR/stderr"',
        'echo $? > "$RIG_VCAN_DIR/rc.tmp" && mv "$RIG_VCAN_DIR/rc.tmp" "$RIG_VCAN_DIR/rc"',
        "off",
    ]
    return "\n".join(lines) + "\n"


class _Follow(threading.Thread):
    """Copies what a file gets to ``sink`` as it grows, until told to stop (then drains it)."""

    def __init__(self, path: Path, sink: IO[bytes]) -> None:
        super().__init__(daemon=True)
        self.path, self.sink, self.done, self.pos = path, sink, threading.Event(), 0

    def _copy(self) -> None:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.pos)
                data = f.read()
        except OSError:
            return
        if data:
            self.pos += len(data)
            try:
                self.sink.write(data)
                self.sink.flush()
            except (OSError, ValueError):
                pass

    def run(self) -> None:
        while not self.done.wait(_POLL_S):
            self._copy()
        self._copy()

    def finish(self) -> None:
        self.done.set()
        self.join(10)


def _say(msg: str) -> None:
    print(f"vcan-run: {msg}", file=sys.stderr, flush=True)


def _tail(path: Path, n: int = 15) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return "(no console output)"
    return "\n".join("  " + line for line in lines[-n:]) or "(no console output)"


def _kill(proc: subprocess.Popen) -> None:
    """The kernel and its host processes: they are one process group, the one we started."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        pass


def vcan_run(command: Sequence[str], *, timeout_s: float | None = DEFAULT_TIMEOUT_S, mem: str = DEFAULT_MEM,
             cwd: Path | None = None, env: dict[str, str] | None = None,
             stdout: IO[bytes] | None = None, stderr: IO[bytes] | None = None,
             setup: UmlSetup | None = None) -> int:
    """Run ``command`` inside a UML kernel with ``vcan0`` up; return its exit code (module doc)."""
    if not command:
        raise ValueError("vcan-run needs a command: rig vcan-run -- CMD ARGS...")
    t0 = time.monotonic()
    setup = setup or find_uml()
    cwd = _shared_path(cwd or Path.cwd(), "the current folder")
    env = dict(os.environ if env is None else env)
    env.setdefault("PYTHONUNBUFFERED", "1")
    out_sink = stdout or sys.stdout.buffer
    err_sink = stderr or sys.stderr.buffer
    work = _shared_path(Path(tempfile.mkdtemp(prefix="rig-vcan-run-")), "the temporary folder")
    try:
        (work / "uml").mkdir()
        script = work / "init.sh"
        script.write_text(init_script(setup, work, command, cwd, env))
        script.chmod(0o700)
        for name in ("stdout", "stderr"):
            (work / name).touch()
        console = work / "console.log"
        argv = [str(setup.kernel), f"mem={mem}", "root=/dev/root", "rootfstype=hostfs", "rootflags=/", "rw",
                f"init={script}", "con=null", "con0=fd:0,fd:1", f"uml_dir={work / 'uml'}", "quiet"]
        with open(console, "wb") as log:
            try:
                # the kernel's memory file goes where UML puts it: /dev/shm where that is tmpfs
                # (else TMPDIR or /tmp, with a warning on the console)
                proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                        start_new_session=True)
            except OSError as exc:
                raise VcanVmError(f"could not start {setup.kernel}: {exc}") from exc
        follows = [_Follow(work / "stdout", out_sink), _Follow(work / "stderr", err_sink)]
        for f in follows:
            f.start()
        started_at = None

        def notice_start() -> float | None:
            if (work / "started").exists():
                version = (work / "started").read_text().strip() or setup.version
                now = time.monotonic()
                _say(f"UML kernel {version} up with vcan0 in {now - t0:.1f} s; running {shlex.join(command)} in {cwd}")
                return now
            return None

        deadline = None if timeout_s is None else t0 + timeout_s
        try:
            while proc.poll() is None:
                if started_at is None:
                    started_at = notice_start()
                if deadline is not None and time.monotonic() > deadline:
                    _kill(proc)
                    for f in follows:
                        f.finish()
                    where = "the command was still running" if started_at else "the kernel had not started the command"
                    _say(f"timed out after {timeout_s:g} s (--timeout): {where}; killed the UML kernel "
                         f"(exit {EXIT_TIMEOUT}). Last console lines:\n{_tail(console)}")
                    return EXIT_TIMEOUT
                time.sleep(_POLL_S)
        except KeyboardInterrupt:
            _kill(proc)
            for f in follows:
                f.finish()
            _say("interrupted; killed the UML kernel")
            return 130
        for f in follows:
            f.finish()
        if started_at is None:  # a command quicker than one look
            started_at = notice_start()
        wall = time.monotonic() - t0
        if (work / "setup_error").exists():
            _say(f"the set-up inside the UML kernel failed: {(work / 'setup_error').read_text().strip()} "
                 f"(exit {EXIT_VM_ERROR}, {wall:.1f} s)")
            return EXIT_VM_ERROR
        try:
            rc = int((work / "rc").read_text().strip())
        except (OSError, ValueError):
            what = "before it started the command" if started_at is None else "while the command was running"
            _say(f"the UML kernel stopped {what} (linux.uml exit code {proc.returncode}, after {wall:.1f} s); "
                 f"no exit code from the command (exit {EXIT_VM_ERROR}). Last console lines:\n{_tail(console)}")
            return EXIT_VM_ERROR
        ran = f", command and power-off {time.monotonic() - started_at:.1f} s" if started_at else ""
        _say(f"command exited {rc}; {wall:.1f} s wall (kernel boot {(started_at or t0) - t0:.1f} s{ran})")
        return rc
    finally:
        shutil.rmtree(work, ignore_errors=True)
