"""`rig sweep`: a grid of real rig up runs in parallel, with CSV, JSON, Markdown and plots."""
from __future__ import annotations

import csv
import json
import subprocess

import pytest

pytestmark = pytest.mark.e2e


def _sweep(rig, out, *args):
    return subprocess.run([*rig.command(), "sweep", "--scenario", "lane_change", "--out", str(out), "--quiet", *args],
                          capture_output=True, text=True, timeout=900, stdin=subprocess.DEVNULL)


def test_sweep_runs_the_grid_and_writes_tables_and_plots(tmp_path, rig):
    out = tmp_path / "sweep"
    p = _sweep(rig, out, "--delay", "ecu-plant=0,0.4", "--lateral", "pure_pursuit", "--overlay", "0.4")
    assert p.returncode == 0, p.stderr
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [r["delay:ecu-plant"] for r in rows] == ["0", "0.4"]
    assert all(r["verdict"] in ("pass", "fail") for r in rows)
    data = json.loads((out / "results.json").read_text())
    err0, err4 = (d["max_lateral_error_m"] for d in data)
    assert err4 > 2 * err0, "0.4 s of actuation delay must show in pure pursuit's lateral error"
    for d in data:
        s = json.loads((tmp_path / "sweep" / d["run_dir"].split("/")[-1] / "summary.json").read_text())
        assert s["lateral"]["max_abs_error_m"] == d["max_lateral_error_m"]
    table = (out / "table.md").read_text()
    assert table.startswith("| delay:ecu-plant | lateral |") and table.count("\n") == 4
    for png in ("lateral_error_vs_delay.png", "trajectories_delay_0.4s.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sweep_exits_non_zero_when_a_run_errors(tmp_path, rig):
    # options pass the sweep's checks (tests/rig/test_sweep_options.py), but the ECU cannot open
    # its CAN bus: the run itself ends in a rig error
    p = _sweep(rig, tmp_path / "bad", "--delay", "ecu-plant=0", "--up-arg=--can-interface=no_such_interface")
    assert p.returncode == 2
    assert "rig error" in p.stderr
    rows = json.loads((tmp_path / "bad" / "results.json").read_text())
    assert rows[0]["verdict"] == "error" and rows[0]["exit_code"] == 2 and "no_such_interface" in rows[0]["reason"]
