"""Where the rig writes: output folders that never overwrite a run, a user's files or tracked files.

``rig up``, ``rig train``, ``rig eval`` and ``rig report`` write only into a folder that is new or
empty, or (``--replace``) one that holds an earlier output of the same kind, whose contents are
then removed first, never mixed. Nothing is ever written over a file git tracks.
"""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from runtime.errors import RigError

# What marks a folder as an earlier output of each kind (any one of the names).
MARKERS = {
    "run": ("config.json", "summary.json", "run.mcap"),
    "report": ("report.html", "report.json"),
    "training run": ("model_card.json", "policy.npz", "episodes.csv"),
    "evaluation": ("eval_cbf.json", "eval_no_cbf.json"),
    "sweep": ("results.json", "results.csv"),
    "catalogue": ("results.json", "table.md"),
}


class OutputError(RigError):
    """An output folder or file that the rig must not write to, with what to do instead."""


def tracked_files(path: Path) -> list[str]:
    """The files under ``path`` (or ``path`` itself) that git tracks; [] outside a work tree."""
    path = Path(path).resolve()
    probe = path if path.is_dir() else path.parent
    while not probe.exists():
        probe = probe.parent
    try:
        res = subprocess.run(["git", "-C", str(probe), "ls-files", "--", str(path)],
                             capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return []
    return res.stdout.split() if res.returncode == 0 else []


def _refuse_tracked(path: Path, option: str) -> None:
    tracked = tracked_files(path)
    if tracked:
        more = f" (and {len(tracked) - 3} more)" if len(tracked) > 3 else ""
        raise OutputError(f"{option} {path}: would overwrite files tracked by git: "
                          f"{', '.join(tracked[:3])}{more}; choose another folder")


def check_output_dir(path: Path, kind: str, replace: bool = False, option: str = "--out") -> None:
    """Refuse ``path`` unless it is absent or empty, or ``replace`` and it holds an earlier ``kind``
    output; nothing is created or removed here (see :func:`make_output_dir`)."""
    path = Path(path)
    _refuse_tracked(path, option)
    if not path.exists():
        return
    if not path.is_dir():
        raise OutputError(f"{option} {path}: exists and is not a folder")
    contents = sorted(p.name for p in path.iterdir())
    if not contents:
        return
    ours = any((path / m).exists() for m in MARKERS[kind])
    if not ours:
        shown = ", ".join(contents[:4]) + (", ..." if len(contents) > 4 else "")
        raise OutputError(f"{option} {path}: the folder is not empty and is not an earlier {kind} "
                          f"({shown}); choose a new or empty folder")
    if not replace:
        raise OutputError(f"{option} {path}: holds an earlier {kind}; add --replace to remove it and "
                          "write the new one, or choose another folder")


def make_output_dir(path: Path, kind: str, replace: bool = False, option: str = "--out") -> Path:
    """:func:`check_output_dir`, then the folder, emptied of an earlier output when ``replace``."""
    path = Path(path)
    check_output_dir(path, kind, replace, option)
    if path.is_dir() and any(path.iterdir()):
        for child in path.iterdir():
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    path.mkdir(parents=True, exist_ok=True)
    return path


def check_output_file(path: Path, replace: bool = False, option: str = "--out") -> None:
    """Refuse to write ``path`` over a tracked file, or over any existing file without ``replace``."""
    path = Path(path)
    _refuse_tracked(path, option)
    if path.exists() and not replace:
        raise OutputError(f"{option} {path}: exists; add --replace to overwrite it, or choose another file")
