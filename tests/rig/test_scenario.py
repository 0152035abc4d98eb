"""Scenario files load, validate with errors that name file and key, and survive the supervisor's round trip."""
import pytest

from runtime.errors import ScenarioError
from runtime.scenario import SCENARIO_DIR, Scenario, list_scenarios, load_scenario

FARS145 = (SCENARIO_DIR / "fars145.toml").read_text()


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_every_shipped_scenario_loads_and_round_trips():
    scenarios = list_scenarios()
    assert "fars145" in {s.name for s in scenarios}
    for s in scenarios:
        assert Scenario.from_dict(s.to_dict()) == s


def test_fars145_has_a_bicyclist_crossing_the_route():
    s = load_scenario("fars145")
    (bike,) = s.actors
    assert bike.kind == "bicyclist"
    assert s.map.stop_signs and s.map.stop_signs[0].lane_id == "eastbound"
    assert s.pass_criteria.min_distance_m == 2.0


@pytest.mark.parametrize("old, new, key, words", [
    ("speed_mps = 10.0\n\n[[actors]]", "speed_mps = 'fast'\n\n[[actors]]", "ego.speed_mps", "finite number"),
    ("kind = \"bicyclist\"", "kind = \"unicorn\"", "actors[0].kind", "expected one of"),
    ("duration_s = 25.0", "duraton_s = 25.0", "end.duraton_s", "did you mean 'duration_s'"),
    ("rate_hz = 20.0", "rate_hz = 30.0", "sensor.rate_hz", "divide the 100 Hz"),
    ("lane = \"eastbound\"", "lane = \"nowhere\"", "map.stop_signs[0].lane", "no lane 'nowhere'"),
    ("route = [[1.75, -150.0], [1.75, 150.0]]", "route = [[1.75, -150.0]]", "ego.route", "at least 2 points"),
    ("route = [[1.75, -150.0], [1.75, 150.0]]", "route = [[1.75, -150.0], [1.75]]", "ego.route[1]", "point [x_m, y_m]"),
    ("[end]\nduration_s = 25.0", "[end]\nduration_s = -1.0", "end.duration_s", "must be > 0"),
    ("ego_must_finish = true", "ego_must_finish = true\nyield_at_crosswalks = 1", "pass.yield_at_crosswalks", "expected true or false"),
])
def test_errors_name_file_key_and_expectation(tmp_path, old, new, key, words):
    assert old in FARS145
    path = _write(tmp_path, FARS145.replace(old, new, 1))
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    msg = str(e.value)
    assert msg.startswith(path) and key in msg and words in msg, msg


def test_missing_table_and_broken_toml(tmp_path):
    with pytest.raises(ScenarioError, match=r"ego: missing; expected a table"):
        load_scenario(_write(tmp_path, FARS145.split("[ego]")[0]))
    with pytest.raises(ScenarioError, match="is not valid TOML"):
        load_scenario(_write(tmp_path, FARS145 + "\n[[[oops"))


def test_unknown_scenario_name_lists_the_known_ones():
    with pytest.raises(ScenarioError, match="fars145"):
        load_scenario("no_such_scenario")


# --- occluders and the sensor's occlusion (issue 17) ---------------------------------------------------
def test_occluders_load_as_boxes_or_polygons_and_occlusion_is_off_unless_asked():
    s = load_scenario("fars310_parked_cars")
    assert s.sensor.occlusion and s.sensor.min_visible_fraction == 0.25
    assert len(s.map.occluders) == 6 and s.map.occluders[0].name == "parked car 1"
    xs = sorted(round(x, 6) for x, _ in s.map.occluders[0].polygon_m)
    assert xs == [3.7, 3.7, 5.5, 5.5]     # 1.8 m wide, centred 4.6 m: along the kerb
    b = load_scenario("fars220_corner_buildings").map.occluders
    assert [o.name for o in b] == ["building south-east", "building north-east"] and len(b[0].polygon_m) == 4
    assert not load_scenario("fars310").sensor.occlusion and not load_scenario("fars310").map.occluders


@pytest.mark.parametrize("occluder, key, words", [
    ('{ name = "van" }', "map.occluders[0]", "either box"),
    ('{ name = "van", box = { x_m = 1.0, y_m = 2.0, length_m = 4.0 } }', "map.occluders[0].box.width_m", "missing"),
    ('{ name = "van", box = { x_m = 1.0, y_m = 2.0, length_m = -4.0, width_m = 2.0 } }',
     "map.occluders[0].box.length_m", "must be > 0"),
    ('{ name = "wall", polygon = [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]] }', "map.occluders[0].polygon", "no area"),
    ('{ name = "wall", polygon = [[0.0, 0.0], [1.0, 1.0]] }', "map.occluders[0].polygon", "at least 3 corners"),
    ('{ name = "wall", polygon = [[0.0, 0.0], [1.0, 1.0], [1.0, "x"]] }', "map.occluders[0].polygon[2]",
     "point [x_m, y_m]"),
    ('{ name = "wall", polygon = [[0, 0], [1, 0], [1, 1]], colour = "red" }', "map.occluders[0].colour",
     "unknown key"),
])
def test_bad_occluders_are_named(tmp_path, occluder, key, words):
    text = FARS145.replace("[map]\n", f"[map]\noccluders = [{occluder}]\n", 1)
    with pytest.raises(ScenarioError) as e:
        load_scenario(_write(tmp_path, text))
    assert key in str(e.value) and words in str(e.value), str(e.value)


def test_min_visible_fraction_must_be_a_share(tmp_path):
    text = FARS145.replace("rate_hz = 20.0", "rate_hz = 20.0\nocclusion = true\nmin_visible_fraction = 1.5", 1)
    with pytest.raises(ScenarioError, match=r"sensor.min_visible_fraction: must be in \(0, 1\]"):
        load_scenario(_write(tmp_path, text))
