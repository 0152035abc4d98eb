"""Building the rig's C libraries once and caching them: the FMU, the vehicle batch library, the
exact QP solver and the CasADi-generated code all go through here.

Every cache entry lives under :func:`cache_dir` (``$VVE_RIG_CACHE/<kind>``, else
``~/.cache/vve-rig/<kind>``) in a folder named by a hash of what its bytes depend on (sources,
compiler version, :data:`CFLAGS`); :func:`build_once` builds it under a lock, so parallel runs and
tests build an entry once.
"""
from __future__ import annotations

import fcntl
import functools
import logging
import os
import subprocess
from pathlib import Path
from typing import Callable, Sequence

CACHE_ENV = "VVE_RIG_CACHE"
CC = os.environ.get("CC", "gcc")
# -ffp-contract=off: no fused multiply-adds, so the C code computes what CasADi's own evaluation does;
# -fno-math-errno: sqrt inlined and sin/cos pairs fused into sincos (nothing here reads errno)
CFLAGS = ("-O2", "-shared", "-fPIC", "-std=c99", "-fvisibility=hidden", "-ffp-contract=off", "-fno-math-errno",
           "-DCASADI_SYMBOL_EXPORT=", "-Wall", "-Wno-unused-variable", "-Wno-unused-function")
log = logging.getLogger(__name__)


class NativeBuildError(RuntimeError):
    """A C library could not be compiled (no compiler, or the compiler failed)."""


@functools.lru_cache(maxsize=None)
def compiler_version() -> str:
    try:
        out = subprocess.run([CC, "--version"], check=True, capture_output=True, text=True,
                             env={**os.environ, "LC_ALL": "C"})
        machine = subprocess.run([CC, "-dumpmachine"], check=True, capture_output=True, text=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        raise NativeBuildError(f"C compiler {CC!r} is not usable: {exc}") from exc
    return out.stdout.strip() + "\n" + machine.stdout.strip()


def cache_dir(kind: str, env=None) -> Path:
    """The rig's cache folder for ``kind`` (fmu, vehicle_batch, qp2d, casadi, pycache):
    ``$VVE_RIG_CACHE/<kind>``, else ``~/.cache/vve-rig/<kind>`` (``env``: another environment than
    this process's, a child's)."""
    base = (os.environ if env is None else env).get(CACHE_ENV)
    return (Path(base) if base else Path.home() / ".cache" / "vve-rig") / kind


def build_once(target: Path, build: Callable[[Path], None]) -> Path:
    """``target``, built first with ``build(target)`` unless it exists: under a lock file in its
    folder, so that concurrent processes (parallel rig runs, tests) build a cache entry once."""
    if target.is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target.parent / ".lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not target.is_file():  # another process may have built it while we waited
                build(target)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return target


def compile_shared_library(work: Path, sources: Sequence[str], output: str, label: str,
                           extra_flags: Sequence[str] = ()) -> Path:
    """Compile C ``sources`` (in ``work``) into the shared library ``work / output`` with the
    build's compiler and flags; returns its path. Compiler warnings are logged."""
    cmd = [CC, *CFLAGS, *extra_flags, "-I.", *sources, "-o", output, "-lm"]
    try:
        res = subprocess.run(cmd, cwd=work, capture_output=True, text=True, env={**os.environ, "LC_ALL": "C"})
    except OSError as exc:
        raise NativeBuildError(f"cannot run {CC}: {exc}") from exc
    if res.returncode != 0:
        raise NativeBuildError(f"compiling {label} failed ({' '.join(cmd)}):\n{res.stderr}")
    if res.stderr.strip():
        log.warning("compiler warnings while building %s:\n%s", label, res.stderr)
    return work / output
