"""fars145 on the report's tyre and wheel model (eqs. 5.4-5.6, `[plant] tyre_wheel_model = "report"`)."""
from __future__ import annotations

from runtime.scenario import scenario_path


def test_fars145_on_the_report_plant_passes_and_says_which_model(runs_dir, rig, tmp_path):
    scenario = tmp_path / "fars145_report_plant.toml"
    scenario.write_text(scenario_path("fars145").read_text() + '\n[plant]\ntyre_wheel_model = "report"\n')
    run = rig.up(runs_dir / "fars145_report_plant", "--scenario", str(scenario))
    assert run.returncode == 0, run.stdout + run.stderr
    s = run.summary
    assert s["plant"] == {"tyre_wheel_model": "report"}
    assert s["verdict"] == "pass" and not s["collision"] and s["min_distance_m"] >= 2.0
    assert s["ecu"]["safety_interventions"] > 0
    assert "Delta-omega wheel model" in run.stdout
