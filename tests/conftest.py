"""Shared helpers: end-to-end runs of `rig up`, launched as a user launches them (the installed `rig` command),
through the same runner as `rig sweep` and `rig catalogue` (rig.runner)."""
from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest

from rig.runner import Run, rig_command, run_up, start_up


def rig_up(out: Path, *args: str, timeout_s: float = 600) -> Run:
    """`rig up --out OUT ARGS` to its end: exit code, stdout, stderr, wall time and `.summary`."""
    return run_up(out, *args, timeout_s=timeout_s)


def rig_processes_of(out: Path) -> list[str]:
    """Command lines of live processes that belong to the run in ``out``."""
    needle = str(out.resolve())
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if needle in cmdline and "pytest" not in cmdline:
            found.append(f"{pid}: {cmdline}")
    return found


def rig_start(out: Path, *args: str) -> subprocess.Popen:
    """`rig up --quiet --out OUT ARGS` in the background, for tests that act on a run while it goes."""
    return start_up(out, "--quiet", *args)


def rig_wait_running(p: subprocess.Popen, out: Path, min_bytes: int = 100_000, timeout_s: float = 120) -> None:
    """Until the run's recording holds ``min_bytes`` (the processes are stepping)."""
    deadline = time.monotonic() + timeout_s
    mcap = out / "run.mcap"
    while not mcap.exists() or mcap.stat().st_size < min_bytes:
        assert p.poll() is None, p.communicate()
        assert time.monotonic() < deadline, "the run did not get going"
        time.sleep(0.02)


@pytest.fixture(scope="session")
def rig():
    """The helpers above, for the test modules (conftest modules are not imported directly)."""
    import types
    return types.SimpleNamespace(up=rig_up, processes_of=rig_processes_of, command=rig_command,
                                 start=rig_start, wait_running=rig_wait_running)


@pytest.fixture(scope="session")
def runs_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("rig_runs")


@pytest.fixture(scope="session")
def fars145_safe(runs_dir) -> Run:
    return rig_up(runs_dir / "fars145_safe", "--scenario", "fars145")


@pytest.fixture(scope="session")
def fars145_unsafe(runs_dir) -> Run:
    return rig_up(runs_dir / "fars145_unsafe", "--scenario", "fars145", "--no-safety")
