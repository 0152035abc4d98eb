"""Compiled bytecode for the rig's own processes where the environment turns Python's cache off.

With ``PYTHONDONTWRITEBYTECODE`` set (as on this project's CI machines, to keep ``__pycache__``
folders out of source trees), every process compiles every module of the rig it imports from
source at each start: 0.3-0.5 s of a `rig up`'s start-up there, in each of its six processes. The
rig then keeps that bytecode in its own cache folder instead (``PYTHONPYCACHEPREFIX`` =
``$VVE_RIG_CACHE/pycache``, else ``~/.cache/vve-rig/pycache``): no source tree gets a
``__pycache__`` folder, and every start after the first is warm. A ``PYTHONPYCACHEPREFIX`` already
set is left as it is, and ``VVE_RIG_BYTECODE_CACHE=0`` turns this off.
"""
from __future__ import annotations

import os
import sys

from runtime.native_build import cache_dir

OPT_OUT_ENV = "VVE_RIG_BYTECODE_CACHE"


def _wanted(env) -> bool:
    return bool(env.get("PYTHONDONTWRITEBYTECODE")) and not env.get("PYTHONPYCACHEPREFIX") \
        and env.get(OPT_OUT_ENV, "1") != "0"


def use_in_this_process() -> None:
    """From now on, this process's imports read and write the rig's bytecode cache."""
    if sys.dont_write_bytecode and sys.pycache_prefix is None and _wanted(os.environ):
        sys.pycache_prefix = str(cache_dir("pycache"))
        sys.dont_write_bytecode = False


def child_env(env: dict[str, str]) -> dict[str, str]:
    """``env`` for a rig process started with it: the rig's bytecode cache instead of none."""
    if not _wanted(env):
        return env
    env = dict(env)
    del env["PYTHONDONTWRITEBYTECODE"]
    env["PYTHONPYCACHEPREFIX"] = str(cache_dir("pycache", env))   # the child's own cache setting
    return env
