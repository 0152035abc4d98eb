"""`rig catalogue`: each scenario with the safety layer off and on, the finding and the table."""
from __future__ import annotations

import json
import subprocess

import pytest

from rig.catalogue import catalogue_scenarios, finding


def _row(name, safety, verdict, collision=False, d=None):
    return {"scenario": name, "safety": safety, "verdict": verdict, "collision": collision, "min_distance_m": d,
            "reason": verdict}


def test_the_finding_needs_a_threat_without_and_a_pass_with_the_safety_layer():
    rows = [_row("a", False, "fail", True, 0.0), _row("a", True, "pass", d=4.0),
            _row("b", False, "pass", d=5.0), _row("b", True, "pass", d=5.0),        # no threat
            _row("c", False, "fail", False, 1.2), _row("c", True, "fail", d=1.5),   # not survived
            _row("d", False, "error"), _row("d", True, "pass", d=3.0)]
    f = finding(rows)
    assert f["a"] == (True, "holds")
    assert not f["b"][0] and "no threat" in f["b"][1]
    assert not f["c"][0] and "with the safety layer: fail" in f["c"][1]
    assert not f["d"][0]


def test_the_catalogue_lists_the_marked_scenarios():
    names = catalogue_scenarios()
    assert {"fars145", "crosswalk"} <= set(names) and "load100" not in names and "lane_change" not in names


@pytest.mark.e2e
def test_rig_catalogue_runs_both_ways_and_writes_the_table(tmp_path, rig):
    out = tmp_path / "cat"
    p = subprocess.run([*rig.command(), "catalogue", "--scenarios", "fars145,lane_change", "--out", str(out),
                        "--quiet"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 1, p.stderr[-2000:]  # lane_change has no VRU: no threat without the safety layer
    table = (out / "table.md").read_text()
    assert "| fars145 | collision, 0.00 m | pass, 4.05 m | holds |" in table
    assert "| lane_change |" in table and "DOES NOT hold" in table
    rows = json.loads((out / "results.json").read_text())
    assert len(rows) == 4 and {r["safety"] for r in rows} == {False, True}
