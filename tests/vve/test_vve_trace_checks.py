"""A trace that cannot carry a run fails at set-up, before any process starts, naming what is
wrong; one with glitches is cleaned and says so; one that ends early ends the run and says so
(issue 12: each stumble on a copy of a real RTKLIB drive)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from virtual_env.trace_segment import drop_glitches
from transport.gnss_trace import read_rtklib_pos


CAR_DRIVE = Path(__file__).resolve().parents[1] / "gnss" / "data" / "rtklib-py_demo5_b34f_f.pos"
START_S = 2571.0  # seconds into the drive: the car is moving at about 9.6 m/s


def _copy(tmp_path: Path, edit) -> Path:
    lines = CAR_DRIVE.read_text().split("\n")
    data = [i for i, line in enumerate(lines) if line and not line.startswith("%")]
    edit(lines, data)
    out = tmp_path / "drive.pos"
    out.write_text("\n".join(lines))
    return out


def _set_column(lines, i, col, value):
    cols = lines[i].split()
    cols[col] = value
    lines[i] = "  ".join(cols)


def test_a_plain_gps_trace_under_the_default_minimum_quality_fails_at_set_up(tmp_path, rig):
    def single(lines, data):
        for i in data:
            _set_column(lines, i, 5, "5")   # Q = 5: single point positioning
    trace = _copy(tmp_path, single)
    run = rig.up(tmp_path / "run", "--scenario", "fars145", "--vve", "--trace", str(trace),
                 "--trace-start", str(START_S), "--quiet")
    assert run.returncode == 2
    assert "every fix of the selected trace segment is below --gnss-min-quality rtk_fixed" in run.stderr
    assert "--gnss-min-quality single" in run.stderr and not (tmp_path / "run").exists()


@pytest.mark.e2e
def test_a_partly_degraded_trace_warns_with_the_share(tmp_path, rig):
    def some_float(lines, data):
        for k in range(int(START_S) + 3, int(START_S) + 6):
            _set_column(lines, data[k], 5, "2")
    trace = _copy(tmp_path, some_float)
    run = rig.up(tmp_path / "run", "--scenario", "fars145", "--vve", "--trace", str(trace),
                 "--trace-start", str(START_S), "--quiet")
    assert run.returncode == 0, run.stderr[-2000:]
    assert "warning: 3 of " in run.stderr and "below --gnss-min-quality rtk_fixed" in run.stderr


def test_a_datum_far_from_the_trace_is_an_error(tmp_path, rig):
    run = rig.up(tmp_path / "run", "--scenario", "fars145", "--vve", "--trace", str(CAR_DRIVE),
                 "--trace-start", str(START_S), "--vve-datum", "40.0,-70.0,0", "--quiet")
    assert run.returncode == 2 and "km from the trace's first fix" in run.stderr and "--vve-datum" in run.stderr


def test_glitches_are_dropped_and_counted():
    fixes, _ = read_rtklib_pos(CAR_DRIVE)
    null_island = fixes[0].__class__(**{**fixes[0].__dict__, "lat_deg": 0.0, "lon_deg": 0.0})
    jump = fixes[50].__class__(**{**fixes[50].__dict__, "lat_deg": fixes[50].lat_deg + 0.01})  # 1.1 km in 1 s
    trace = [null_island, *fixes[1:50], jump, *fixes[51:100]]
    kept, glitches = drop_glitches(trace)
    assert len(kept) == 98 and len(glitches) == 2
    assert "km from the trace" in glitches[0]["why"] and "jump" in glitches[1]["why"]
    assert drop_glitches(fixes[:100])[1] == []   # a real drive has none


@pytest.mark.e2e
def test_a_null_island_glitch_is_dropped_with_a_warning_not_replayed(tmp_path, rig):
    def glitch(lines, data):
        for k in (0, int(START_S) + 2):   # the file's first fix, and one inside the segment
            _set_column(lines, data[k], 2, "0.000000000")
            _set_column(lines, data[k], 3, "0.000000000")
    trace = _copy(tmp_path, glitch)
    run = rig.up(tmp_path / "run", "--scenario", "fars145", "--vve", "--trace", str(trace),
                 "--trace-start", str(START_S), "--quiet")
    assert run.returncode == 0, run.stderr[-2000:]
    assert "dropped 2 glitch fix(es)" in run.stderr
    s = run.summary
    assert s["min_distance_m"] < 100.0 and s["lateral"]["max_abs_error_m"] < 5.0, s["min_distance_m"]
    cfg = json.loads((run.out / "config.json").read_text())
    assert cfg["options"]["vve"]["glitches"]["count"] == 2


@pytest.mark.e2e
def test_a_trace_that_ends_before_the_scenario_ends_the_run_and_says_so(tmp_path, rig):
    def cut(lines, data):
        del lines[data[int(START_S) + 8]:]   # 8 s of drive after the start; lane_change runs 20 s
    trace = _copy(tmp_path, cut)
    run = rig.up(tmp_path / "run", "--scenario", "lane_change", "--vve", "--trace", str(trace),
                 "--trace-start", str(START_S), "--quiet")
    assert "the run ends when the trace runs out" in run.stderr
    assert run.returncode == 0, run.stderr[-2000:]
    s = run.summary
    assert "the GNSS trace ran out at t=" in s["reason"], s["reason"]
    assert 7.0 < s["sim_time_s"] < 8.0 and not s["lateral"].get("diverged"), s["sim_time_s"]


@pytest.mark.e2e
def test_the_crosswalk_moves_onto_the_replayed_path_with_its_pedestrians(tmp_path, rig):
    run = rig.up(tmp_path / "run", "--scenario", "crosswalk", "--vve", "--trace", str(CAR_DRIVE),
                 "--trace-start", str(START_S), "--quiet")
    assert run.returncode == 0, run.stderr[-2000:]
    s = run.summary
    assert len(s["vve"]["map_moved"]["crosswalks"]) == 1
    assert "1 crosswalk(s) moved onto the replayed path" in run.stdout
    # the recorded car (it cannot react) drives over the moved crossing while it is occupied: the
    # finding is about a crossing on its path, not one it never reaches
    cw = s["crosswalks"][0]
    assert cw["occupied_s"] > 5.0 and cw["entered_while_occupied"], cw
