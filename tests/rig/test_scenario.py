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


# --- the LiDAR (issue 17): sensor kind, the scanner's settings, heights ----------------------------------
def test_sensor_kind_and_lidar_settings_load_and_round_trip(tmp_path):
    s = load_scenario("fars145")
    assert s.sensor.kind == "ideal" and s.sensor.lidar.channels == 16 and s.actors[0].height_m == 1.75
    text = FARS145.replace("rate_hz = 20.0", 'rate_hz = 20.0\nkind = "lidar"\n\n[sensor.lidar]\nchannels = 32\n'
                           "horizontal_resolution_deg = 0.2\nmount_z_m = 2.1\nrecord_every_scans = 5", 1)
    s = load_scenario(_write(tmp_path, text))
    assert s.sensor.kind == "lidar"
    assert (s.sensor.lidar.channels, s.sensor.lidar.horizontal_resolution_deg, s.sensor.lidar.mount_z_m,
            s.sensor.lidar.record_every_scans) == (32, 0.2, 2.1, 5)
    assert Scenario.from_dict(s.to_dict()) == s
    heights = [o.height_m for o in load_scenario("fars220_corner_buildings").map.occluders]
    assert heights == [10.0, 10.0] and load_scenario("fars310_parked_cars").map.occluders[0].height_m == 1.5


@pytest.mark.parametrize("lidar, key, words", [
    ("channels = 0", "sensor.lidar.channels", "an integer in [1, 256]"),
    ("channels = 1.5", "sensor.lidar.channels", "an integer"),
    ("lowest_elevation_deg = 20.0", "sensor.lidar.lowest_elevation_deg", "must be <= highest_elevation_deg"),
    ("range_m = 400.0", "sensor.lidar.range_m", "<= 300"),
    ("rate_hz = 7.0", "sensor.lidar.rate_hz", "divide the 100 Hz"),
    ("dropout_probability = 2.0", "sensor.lidar.dropout_probability", "probability"),
    ("mount_z_m = -1.0", "sensor.lidar.mount_z_m", "above the ground"),
    ("horizontal_resolution_deg = 0.001\nchannels = 128", "sensor.lidar", "500,000"),
    ("beams = 16", "sensor.lidar.beams", "unknown key"),
])
def test_bad_lidar_settings_are_named(tmp_path, lidar, key, words):
    text = FARS145.replace("rate_hz = 20.0", f'rate_hz = 20.0\nkind = "lidar"\n\n[sensor.lidar]\n{lidar}', 1)
    with pytest.raises(ScenarioError) as e:
        load_scenario(_write(tmp_path, text))
    assert key in str(e.value) and words in str(e.value), str(e.value)


def test_unknown_sensor_kind_is_named(tmp_path):
    text = FARS145.replace("rate_hz = 20.0", 'rate_hz = 20.0\nkind = "radar"', 1)
    with pytest.raises(ScenarioError, match=r"sensor.kind: expected one of ideal, lidar, got 'radar'"):
        load_scenario(_write(tmp_path, text))


def test_the_ecus_prediction_model_is_checked(tmp_path):
    assert load_scenario("fars145").ecu.prediction == "cv"
    text = FARS145.replace("\n[ecu]\n", '\n[ecu]\nprediction = "ctrv"\nprediction_horizon_s = 1.5\n', 1)
    s = load_scenario(_write(tmp_path, text))
    assert (s.ecu.prediction, s.ecu.prediction_horizon_s) == ("ctrv", 1.5) and Scenario.from_dict(s.to_dict()) == s
    for bad, words in (('prediction = "kalman"', "ecu.prediction: expected one of cv, ctrv"),
                       ("prediction_horizon_s = 0.0", "ecu.prediction_horizon_s: must be > 0"),
                       ("prediction_horizon_s = 30.0", "ecu.prediction_horizon_s: must be <= 10 s")):
        with pytest.raises(ScenarioError, match=words):
            load_scenario(_write(tmp_path, FARS145.replace("\n[ecu]\n", f"\n[ecu]\n{bad}\n", 1)))
