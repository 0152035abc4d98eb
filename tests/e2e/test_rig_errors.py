"""What a user sees when something is wrong: one clear message and exit code 2."""
from __future__ import annotations

import subprocess

import pytest

from runtime.scenario import SCENARIO_DIR

pytestmark = pytest.mark.e2e


def test_malformed_scenario_gives_one_clear_error_and_exit_2(tmp_path, rig):
    bad = tmp_path / "broken.toml"
    bad.write_text((SCENARIO_DIR / "fars145.toml").read_text().replace("speed_mps = 5.0", "speed_mps = -5.0"))
    run = rig.up(tmp_path / "out", "--scenario", str(bad))
    assert run.returncode == 2
    assert f"{bad}: actors[0].speed_mps: must be > 0, got -5.0" in run.stderr
    assert "Traceback" not in run.stderr


def test_unknown_controller_is_a_scenario_error(tmp_path, rig):
    bad = tmp_path / "ctrl.toml"
    bad.write_text((SCENARIO_DIR / "fars145.toml").read_text().replace('lateral = "pure_pursuit"', 'lateral = "magic"'))
    run = rig.up(tmp_path / "out", "--scenario", str(bad))
    assert run.returncode == 2
    assert "ecu.lateral: unknown controller 'magic'" in run.stderr
    assert "pure_pursuit" in run.stderr


def test_unknown_scenario_name(tmp_path, rig):
    run = rig.up(tmp_path / "out", "--scenario", "fars999")
    assert run.returncode == 2 and "no scenario named 'fars999'" in run.stderr


def test_rig_scenarios_lists_fars145(rig):
    p = subprocess.run([*rig.command(), "scenarios"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "fars145" in p.stdout
