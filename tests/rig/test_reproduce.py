"""`rig reproduce`: the report's figures made by the rig, checked, in one table.

The shape criteria are checked on synthetic arrays (both sides of each); `rig reproduce --fast` is
run as a user runs it (real runs, no mocks) and its table read back; an unknown figure is refused
before anything runs.
"""
from __future__ import annotations

import json
import math
import subprocess
import tomllib

import numpy as np
import pytest

from rig.reproduce import FIGURE_IDS, ROWS
from rig.reproduce import criteria as cr
from rig.reproduce.sources import scenario_variant

# ------------------------------------------------------------------------------- shape criteria


def _yaw_with_change(t0, t1, n=3000, t_end=30.0, swing_deg=8.0):
    """A lane change's heading: steady, a swing out and back between t0 and t1, steady again."""
    t = np.linspace(0.0, t_end, n)
    yaw = np.zeros_like(t)
    inside = (t >= t0) & (t <= t1)
    yaw[inside] = np.radians(swing_deg) * np.sin(2 * math.pi * (t[inside] - t0) / (t1 - t0))
    return t, yaw + 0.3   # any start heading


def test_heading_change_window_holds_for_a_change_between_17_and_21_s():
    t, yaw = _yaw_with_change(17.0, 21.0)
    c = cr.heading_change_in_window(t, yaw, (15.0, 23.0))
    assert c.ok, c
    assert 17.0 <= c.numbers["yaw_change_start_s"] < c.numbers["yaw_change_end_s"] <= 21.0


def test_heading_change_window_sees_through_fix_noise_with_its_moving_median():
    """The VVE yaw of a 5 m/s run comes from 10 Hz fixes with 1.5 cm of noise (about +-2 deg): raw,
    the noise alone leaves the 2 deg band; a 1 s moving median keeps the change and drops the noise."""
    t, yaw = _yaw_with_change(17.0, 21.0)
    noisy = yaw + np.radians(1.2) * np.random.default_rng(3).standard_normal(len(t))
    assert not cr.heading_change_in_window(t, noisy, (15.0, 23.0)).ok
    c = cr.heading_change_in_window(t, noisy, (15.0, 23.0), median_s=1.0)
    assert c.ok, c
    assert 16.5 <= c.numbers["yaw_change_start_s"] < c.numbers["yaw_change_end_s"] <= 21.5


def test_heading_change_window_fails_for_an_early_long_or_unfinished_change():
    t, yaw = _yaw_with_change(4.0, 8.0)
    early = cr.heading_change_in_window(t, yaw, (15.0, 23.0))
    assert not early.ok and "not within [15, 23] s" in early.why
    t, yaw = _yaw_with_change(15.5, 22.9)
    long = cr.heading_change_in_window(t, yaw, (15.0, 23.0))
    assert not long.ok and "more than 6 s" in long.why
    t = np.linspace(0.0, 30.0, 3000)
    drifting = cr.heading_change_in_window(t, np.radians(3.0) * np.clip(t - 17.0, 0, None), (15.0, 23.0))  # turns on
    assert not drifting.ok and "not steady" in drifting.why
    assert not cr.heading_change_in_window(t, np.zeros_like(t), (15.0, 23.0)).ok   # no change at all


def test_ttz_classes_and_the_report_criteria_on_both_sides():
    # far apart in time: the ego 8 s from the zone while the pedestrian is in it, then the ego stopped (NaN)
    e = np.array([8.0, 7.0, 6.5, np.nan, np.nan, np.nan])
    v = np.array([0.0, 1.0, 3.0, 2.0, 0.0, 1.0])
    good = cr.ttz_stays_above(e, v, "p")
    assert good.ok and good.numbers["p_both_below_4s"] == 0.0
    assert cr.ttz_gap_mostly_above(e, v, "p").ok
    # both close to the zone at once in one sample of six: an orange point
    bad = cr.ttz_stays_above(np.array([8.0, 3.5, 6.5, np.nan, np.nan, np.nan]), v, "p")
    assert not bad.ok and "both TTZ below 4 s in 16.7 %" in bad.why
    close = cr.ttz_gap_mostly_above(np.array([1.0, 2.0, 4.0, 3.0, 1.0, 9.0]), v, "p")
    assert not close.ok   # gaps 1, 1, 1, 1, 1, 8: one of six above 4 s
    assert cr.ttz_classes(np.array([1.0, 5.0]), np.array([1.5, 5.5])) == \
        {"both_below_2s": 0.5, "both_below_4s": 0.5, "both_below_6s": 1.0}


def test_pid_fails_early_on_both_sides():
    t = np.linspace(0.0, 20.0, 2001)
    fails = cr.pid_fails_early(t, 0.05 * np.exp(0.8 * t), 0.8, 10.0, diverged=True)
    assert fails.ok and fails.numbers["pid_left_lane_t_s"] == pytest.approx(math.log(16) / 0.8, abs=0.02)
    late = cr.pid_fails_early(t, np.where(t > 15.0, 1.0, 0.1), 0.8, 10.0, diverged=False)
    assert not late.ok and "only after 10 s" in late.why
    tracks = cr.pid_fails_early(t, 0.1 * np.sin(t), 0.8, 10.0, diverged=False)
    assert not tracks.ok and tracks.why == "PID alone does not fail"


def test_deviates_and_returns_and_one_closest_approach():
    t = np.linspace(0.0, 10.0, 1001)
    swerve = 3.0 * np.exp(-((t - 5.0) ** 2))
    assert cr.deviates_and_returns(t, swerve, 1.0, 0.3).ok
    assert "deviates at most" in cr.deviates_and_returns(t, 0.2 * swerve, 1.0, 0.3).why
    assert "still" in cr.deviates_and_returns(t, np.where(t > 5, 3.0, swerve), 1.0, 0.3).why
    d = 2.0 + np.abs(t - 4.0) * 3.0
    one = cr.one_closest_approach(t, d, 2.0)
    assert one.ok and one.numbers["min_distance_t_s"] == pytest.approx(4.0)
    two = cr.one_closest_approach(t, np.minimum(d, 2.2 + np.abs(t - 8.0) * 3.0), 2.0)
    assert not two.ok and "2 separate times" in two.why
    assert not cr.one_closest_approach(t, d - 1.0, 2.0).ok   # closer than 2 m


def test_lane_sequences_out_and_back():
    t = np.arange(10.0)
    off = np.array([np.nan, 0, 0, 4, 4, 8, 8, 4, 0, 0])
    seq = cr.lane_sequence(t, off, 4.0)
    assert seq == [(1.0, 0), (3.0, 1), (5.0, 2), (7.0, 1), (8.0, 0)]
    lanes = [lane for _, lane in seq]
    assert cr.out_and_back(lanes, 2) and cr.out_and_back(lanes[1:4], 1)
    assert not cr.out_and_back([1, 2], 1) and not cr.out_and_back([0, 1, 2, 1], 2)


def test_speed_profile_numbers():
    t = np.linspace(0.0, 20.0, 2001)
    v = np.clip(15.0 - np.where(t > 2.0, (t - 2.0) ** 2 * 0.2, 0.0), 0.0, None)   # harder braking at low speed
    p = cr.speed_profile(t, v, 15.0, 1.0)
    assert p["hold_ok"] and p["monotonic"] and p["stop_t_s"] is not None
    assert p["max_decel_low_speed_mps2"] > p["max_decel_high_speed_mps2"]
    p2 = cr.speed_profile(t, np.where((t > 8) & (t < 10), 9.0, v), 15.0, 1.0)
    assert not p2["monotonic"]


# ------------------------------------------------------------------------------- the registry

def test_every_figure_of_the_brief_has_a_row_and_fast_rows_exist():
    want = ["3.10", "3.11", "4.9", "4.10", "4.11", "4.12", "4.13", "4.15", "4.16", "4.17", "4.18", "4.19", "4.20", "4.21", "4.22",
            "4.23", "4.24", "4.3.2", "5.12", "5.13", "5.14", "5.15", "5.16", "5.17"]
    assert FIGURE_IDS == want
    assert len({r.label for r in ROWS}) == len(ROWS)     # each row named once
    assert any(r.fast for r in ROWS) and all(r.not_run or r.check for r in ROWS)


def test_a_scenario_copy_carries_the_report_controller_and_drops_the_shipped_params(tmp_path):
    path = scenario_variant("fig4_16_static_obstacle", tmp_path, "report_hoclf_hocbf_qp", "report")
    doc = tomllib.loads(path.read_text())
    assert doc["ecu"]["safety"] == "report_hoclf_hocbf_qp" and doc["plant"]["tyre_wheel_model"] == "report"
    assert "params" not in doc["ecu"]     # weight_lat_accel is hocbf_qp's, not the report controller's
    from runtime.scenario import SCENARIO_DIR
    assert doc["actors"] == tomllib.loads((SCENARIO_DIR / "fig4_16_static_obstacle.toml").read_text())["actors"]


def test_a_scenario_copy_names_the_agent_whether_or_not_the_file_named_one(tmp_path):
    from runtime.scenario import SCENARIO_DIR
    for name in ("highway2", "highway3_report"):   # policy = "lane2" / no policy key (the slot's default)
        path = scenario_variant(name, tmp_path, decision_policy="lane2_report")
        doc = tomllib.loads(path.read_text())
        orig = tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())
        assert doc["ecu"]["params"]["decision"] == {**orig["ecu"]["params"]["decision"], "policy": "lane2_report"}
        assert doc["ecu"]["params"]["safety"] == orig["ecu"]["params"]["safety"]   # no new safety controller
        assert {k: v for k, v in doc.items() if k != "ecu"} == {k: v for k, v in orig.items() if k != "ecu"}


# ------------------------------------------------------------------------------- the command

def test_an_unknown_figure_is_refused_naming_the_known_ones(tmp_path, rig):
    out = tmp_path / "r"
    p = subprocess.run([*rig.command(), "reproduce", "4.16", "9.99", "--out", str(out)], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2
    assert "unknown figure '9.99'" in p.stderr
    assert all(f in p.stderr for f in FIGURE_IDS)
    assert not out.exists()


def test_out_must_be_new_empty_or_an_earlier_reproduction(tmp_path, rig):
    (tmp_path / "notes.txt").write_text("mine")
    p = subprocess.run([*rig.command(), "reproduce", "--fast", "--out", str(tmp_path)], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2 and "not an earlier reproduction" in p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["notes.txt"]


@pytest.mark.e2e
def test_fast_reproduce_writes_one_table_with_a_row_per_figure(tmp_path, rig):
    out = tmp_path / "repro"
    p = subprocess.run([*rig.command(), "reproduce", "--fast", "--out", str(out)], capture_output=True, text=True,
                       timeout=600)
    print(p.stderr[-4000:])
    assert p.returncode in (0, 1), p.stderr[-3000:]
    doc = json.loads((out / "results.json").read_text())
    table = (out / "table.md").read_text()
    rows = doc["rows"]
    assert [r["figure"] for r in rows] == [r.figure for r in ROWS]       # every figure of the full list
    assert set(r["figure"] for r in rows) == set(FIGURE_IDS)
    fast = {r.label for r in ROWS if r.fast}
    static = {r.label for r in ROWS if r.not_run}     # no counterpart in the rig (or artefact-only) rows
    ran = [r for r in rows if r["agrees"] in ("yes", "no")]
    assert ran and {r["row"] for r in ran} <= fast
    for r in rows:
        assert r["agrees"] in ("yes", "no", "not run")
        assert f"| {r['row']} |" in table
        if r["agrees"] == "not run":
            assert r["why"], r
            if r["row"] not in fast and r["row"] not in static:
                assert r["why"] == "not run (--fast)", r
        else:
            assert r["rig"] and r["source"].startswith(("measured in this run", "read from the shipped artefact"))
            assert r["agrees"] == "yes" or r["why"], r     # a row that does not agree says why
            if r["picture"]:
                assert (out / r["picture"]).stat().st_size > 10_000
    # the artefact rows read the shipped cards; an in-process run and a lockstep run were made
    by_row = {r["row"]: r for r in rows}
    assert by_row["4.11"]["source"].startswith("read from the shipped artefact ecu/policies/grid_report/model_card.json")
    assert by_row["4.11 (loss-q)"]["source"].startswith("read from the shipped artefact ecu/policies/grid_report/learning.csv")
    assert by_row["4.11 (rig-grid)"]["source"].startswith("read from the shipped artefact ecu/policies/grid/model_card.json")
    assert by_row["4.12"]["agrees"] in ("yes", "no") and (out / "figures" / "4.13.png").exists()
    assert by_row["4.10"]["agrees"] in ("yes", "no") and (out / "figures" / "4.10.png").exists()
    lockstep = [r for r in ran if "`rig up" in r["source"]]
    from ecu.controllers import known_controllers
    if "report_hoclf_hocbf_qp" in known_controllers("safety"):
        assert {"4.18", "4.19"} <= {r["row"] for r in lockstep}
        run = out / "runs" / "fig4_18_report_ctrl"
        assert json.loads((run / "summary.json").read_text())["scenario"] == "fig4_18_dynamic_obstacle"
        copy = out / "scenarios" / "fig4_18_dynamic_obstacle__report_hoclf_hocbf_qp__tyre_report.toml"
        assert 'safety = "report_hoclf_hocbf_qp"' in copy.read_text()
    else:
        assert "not in this build" in by_row["4.18"]["why"]
    # the exit code follows the table
    assert p.returncode == (1 if any(r["agrees"] == "no" for r in rows) else 0) == doc["exit_code"]
