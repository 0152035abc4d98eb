"""Claims the README makes about the code, checked against the code."""
from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _oldest_claimed() -> tuple[int, int]:
    spec = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"]
    m = re.fullmatch(r">=\s*(\d+)\.(\d+)", spec.strip())
    assert m, f"requires-python {spec!r} is not of the form >=X.Y"
    return int(m.group(1)), int(m.group(2))


def test_the_readme_and_pyproject_claim_the_same_oldest_python():
    major, minor = _oldest_claimed()
    assert f"Python {major}.{minor}+ on Linux" in (ROOT / "README.md").read_text()


def test_this_interpreter_is_one_the_project_claims():
    assert sys.version_info[:2] >= _oldest_claimed()
    print(f"[claims] Python {sys.version_info[0]}.{sys.version_info[1]}; oldest claimed "
          "%d.%d" % _oldest_claimed())
