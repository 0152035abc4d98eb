"""The scenario's [vve] table: an explicit frame transform and receiver settings, checked on load,
used by prepare_vve, and overridden by the command line."""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from runtime.errors import ScenarioError
from runtime.scenario import SCENARIO_DIR, _Loader
from rig.vve import VveOptions, prepare_vve

CAR_DRIVE = Path(__file__).resolve().parents[1] / "gnss" / "data" / "rtklib-py_demo5_b34f_f.pos"
BASE = tomllib.loads((SCENARIO_DIR / "fars145.toml").read_text())


def _scenario(vve: dict):
    return _Loader("fars145_vve.toml").load({**BASE, "vve": vve})


def test_an_explicit_transform_in_the_scenario_is_used_and_the_command_line_wins():
    sc = _scenario({"datum": [40.1, -105.1, 1500.0], "rotation_deg": 30.0, "offset_m": [5.0, -2.0],
                    "lever_arm_m": [1.2, 0.0, 1.5], "min_quality": "rtk_float", "fix_lost_timeout_s": 0.5})
    _, vve = prepare_vve(sc, VveOptions(trace=CAR_DRIVE), say=lambda *_: None)
    t = vve["transform"]
    assert (t["datum_lat_deg"], t["datum_lon_deg"], t["datum_h_m"]) == (40.1, -105.1, 1500.0)
    assert t["rotation_rad"] == pytest.approx(math.radians(30.0)) and (t["offset_x_m"], t["offset_y_m"]) == (5.0, -2.0)
    assert t["lever_arm_m"] == [1.2, 0.0, 1.5]
    assert vve["min_quality"] == "RTK_FLOAT" and vve["fix_lost_timeout_s"] == 0.5
    _, vve = prepare_vve(sc, VveOptions(trace=CAR_DRIVE, rotation_rad=0.0, offset_m=(0.0, 0.0),
                                        min_quality="single", fix_lost_timeout_s=2.0), say=lambda *_: None)
    assert vve["transform"]["rotation_rad"] == 0.0 and vve["min_quality"] == "SINGLE"
    assert vve["fix_lost_timeout_s"] == 2.0


def test_without_a_vve_table_the_start_pose_maps_onto_the_spawn_pose():
    sc = _Loader("fars145.toml").load(BASE)
    _, vve = prepare_vve(sc, VveOptions(trace=CAR_DRIVE), say=lambda *_: None)
    assert vve["transform"]["lever_arm_m"] == [0.0, 0.0, 0.0] and vve["min_quality"] == "RTK_FIXED"
    assert vve["fix_lost_timeout_s"] == 1.0


@pytest.mark.parametrize("vve, key", [
    ({"datum": [40.0, -105.0]}, "vve.datum"),
    ({"datum": [95.0, 0.0, 0.0]}, "vve.datum"),
    ({"rotation_deg": 10.0}, "vve.offset_m"),
    ({"offset_m": [1.0, 2.0]}, "vve.rotation_deg"),
    ({"lever_arm_m": [1.0, "a", 0.0]}, "vve.lever_arm_m"),
    ({"min_quality": "great"}, "vve.min_quality"),
    ({"fix_lost_timeout_s": -1.0}, "vve.fix_lost_timeout_s"),
    ({"datun": [40.0, -105.0, 0.0]}, "vve.datun"),
])
def test_a_bad_vve_table_names_the_key(vve, key):
    with pytest.raises(ScenarioError, match=f"fars145_vve.toml: {key}"):
        _scenario(vve)
