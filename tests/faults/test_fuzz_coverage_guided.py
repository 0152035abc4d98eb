"""Coverage-guided fuzzing of every decoder (atheris, libFuzzer), CI-sized.

``fuzzing/fuzz_decoders.py`` fuzzes each decoder in its own subprocess (fuzzing/README.md). The
deep run, 100,000 inputs per decoder, is a documented command outside CI (README, "Faults, bad
input and safe states"):

    pip install atheris==3.0.0
    python fuzzing/fuzz_decoders.py all --runs 100000

Here every target gets a few thousand inputs with a fixed seed and must finish without a crash;
the inputs that once crashed a decoder (fuzzing/regressions/TARGET/) are replayed, which needs
no atheris. Without atheris the fuzzing tests skip and say so.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
HARNESS = REPO / "fuzzing" / "fuzz_decoders.py"
REGRESSIONS = REPO / "fuzzing" / "regressions"
PREREQUISITE = "pip install atheris==3.0.0"

# Inputs per target in CI: a few thousand each (fewer where one input costs more), about 45 s in
# all on the 2-core CI machine.
CI_RUNS = {"can": 3000, "udp": 5000, "nmea": 3000, "nmea_log": 2000, "gnss_live": 2000, "pos": 2000,
           "ubx": 3000, "gpsd": 3000, "scenario": 1500, "socketcand": 2000}

try:
    import atheris  # noqa: F401
    HAVE_ATHERIS = True
except ImportError:
    HAVE_ATHERIS = False


def _run(*args: str, env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(HARNESS), *args], capture_output=True, text=True,
                          cwd=REPO, env=env, timeout=timeout)


def test_every_decoder_target_is_run_in_ci():
    listed = [line.split()[0] for line in _run("--list").stdout.splitlines() if line.strip()]
    assert sorted(listed) == sorted(CI_RUNS)


@pytest.mark.skipif(not HAVE_ATHERIS, reason=f"atheris is not installed ({PREREQUISITE})")
@pytest.mark.parametrize("target", list(CI_RUNS))
def test_coverage_guided_fuzzing_finds_no_crash(target):
    runs = CI_RUNS[target]
    proc = _run(target, "--runs", str(runs), "--seed", "1")
    row = next((line for line in proc.stdout.splitlines() if line.startswith(f"{target} ")), "")
    print(f"\n[fuzz] {row}")
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    m = re.match(rf"{target}\s+([\d,]+)\s+([\d.]+)\s+\S+\s+([\d,]+)\s+([\d,]+)", row)
    assert m, out
    assert int(m.group(1).replace(",", "")) == runs, out
    assert int(m.group(3).replace(",", "")) > 0 and int(m.group(4).replace(",", "")) > 0, out   # cov, ft


@pytest.mark.parametrize("target", sorted(p.name for p in REGRESSIONS.iterdir() if p.is_dir()))
def test_inputs_that_once_crashed_a_decoder_are_answered(target):
    files = sorted(str(p) for p in (REGRESSIONS / target).iterdir())
    assert files
    proc = _run(target, "--replay", *files, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.count(": no crash") == len(files)


def test_without_atheris_the_harness_names_its_one_prerequisite(tmp_path):
    (tmp_path / "atheris.py").write_text("raise ImportError('atheris hidden by the test')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")]))}
    proc = _run("can", "--runs", "10", env=env, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert PREREQUISITE in proc.stderr
