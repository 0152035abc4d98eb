"""runtime.bytecode_cache: where PYTHONDONTWRITEBYTECODE turns Python's bytecode cache off, the rig's
processes keep theirs in the rig's cache folder, never beside the sources."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from runtime.bytecode_cache import child_env

ROOT = Path(__file__).resolve().parents[2]


def test_a_child_gets_the_rig_cache_instead_of_none(tmp_path):
    env = child_env({"PYTHONDONTWRITEBYTECODE": "1", "VVE_RIG_CACHE": str(tmp_path), "PATH": "/bin"})
    assert "PYTHONDONTWRITEBYTECODE" not in env and env["PYTHONPYCACHEPREFIX"].startswith(str(tmp_path))
    assert child_env({"PATH": "/bin"}) == {"PATH": "/bin"}                  # Python's own cache is on
    kept = {"PYTHONDONTWRITEBYTECODE": "1", "PYTHONPYCACHEPREFIX": "/elsewhere"}
    assert child_env(kept) == kept                                          # the user's prefix stays
    off = {"PYTHONDONTWRITEBYTECODE": "1", "VVE_RIG_BYTECODE_CACHE": "0"}
    assert child_env(off) == off


def test_a_process_that_uses_it_writes_bytecode_to_the_cache_only(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "some_module.py").write_text("VALUE = 42\n")
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from runtime.bytecode_cache import use_in_this_process; "
            "use_in_this_process(); import some_module; print(some_module.VALUE)")
    env = {"PYTHONDONTWRITEBYTECODE": "1", "VVE_RIG_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT),
           "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code, str(src)], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "42"
    assert not (src / "__pycache__").exists()
    assert list((tmp_path / "cache" / "pycache").rglob("some_module*.pyc")), "no bytecode in the rig's cache"
