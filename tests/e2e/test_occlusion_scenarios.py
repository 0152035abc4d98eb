"""Occlusion in the rig (issue 17): the scenario variants with parked cars, corner buildings and a
parked van, each run as a user runs it with the sensor's occlusion on and with ``--occlusion off``
(the ideal object list): the summary says when the VRU first entered the object list, and behind
the parked cars the safety layer no longer holds."""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.e2e


def _first(run) -> dict:
    (vru,) = run.summary["vru"].values()
    return vru["first_detected"]


def test_fars310_behind_parked_cars_is_seen_late_and_collides_where_the_ideal_sensor_passes(tmp_path, rig):
    occluded = rig.up(tmp_path / "on", "--scenario", "fars310_parked_cars")
    ideal = rig.up(tmp_path / "off", "--scenario", "fars310_parked_cars", "--occlusion", "off")
    assert ideal.returncode == 0 and ideal.summary["verdict"] == "pass", ideal.stdout[-2000:]
    assert occluded.summary["occlusion"] and occluded.summary["occluders"] == 6 and not ideal.summary["occlusion"]
    assert occluded.summary["verdict"] == "fail" and occluded.summary["collision"], occluded.stdout[-2000:]
    seen, always = _first(occluded), _first(ideal)
    # the ideal sensor has it in the object list without a break from its first sight; behind the
    # parked cars it is lost and seen for good only once it rides out, a few metres ahead
    assert always["spells"] == 1
    assert seen["spells"] >= 2 and seen["since_t_s"] > always["t_s"] + 3.0 and seen["since_distance_m"] < 20.0
    assert "first in the object list" in occluded.stdout and "hidden and seen again" in occluded.stdout


@pytest.mark.parametrize("scenario", ["fars220_corner_buildings", "crosswalk_parked_van"])
def test_buildings_and_a_van_delay_the_first_sight_and_the_safety_layer_still_holds(tmp_path, rig, scenario):
    occluded = rig.up(tmp_path / "on", "--scenario", scenario)
    ideal = rig.up(tmp_path / "off", "--scenario", scenario, "--occlusion", "off")
    for run in (occluded, ideal):
        assert run.returncode == 0 and run.summary["verdict"] == "pass", run.stdout[-2000:]
    late, early = _first(occluded), _first(ideal)
    assert late["since_t_s"] > early["t_s"] + 1.0 and late["since_distance_m"] < early["distance_m"]
    assert occluded.summary["min_distance_m"] < ideal.summary["min_distance_m"]   # closer, but >= 2 m


def test_a_noisy_late_sensor_is_reproducible_in_lockstep(tmp_path, rig):
    """The detection model's settings per scenario ([sensor]); two lockstep runs with the same seed
    send the same object lists (phantoms, noise, misses and the delay included)."""
    import json
    from recorder.recovery import recover_messages
    from runtime.scenario import SCENARIO_DIR
    text = (SCENARIO_DIR / "fars145.toml").read_text().replace("rate_hz = 20.0", (
        "rate_hz = 20.0\ndetection_probability = 0.9\nposition_noise_std_m = 0.15\nvelocity_noise_std_mps = 0.2\n"
        "misclassification_probability = 0.05\nfalse_positives_per_s = 1.0\nlatency_s = 0.08\n"
        "latency_jitter_s = 0.04"), 1)
    path = tmp_path / "fars145_noisy.toml"
    path.write_text(text)
    runs = [rig.up(tmp_path / f"r{k}", "--scenario", str(path)) for k in range(2)]
    lists = []
    for run in runs:
        assert run.returncode in (0, 1), run.stdout[-2000:]
        m = run.summary["sensor_model"]
        assert m["latency_s"] == 0.08 and m["false_positives"] > 0 and "sensor model:" in run.stdout
        recs, _ = recover_messages(run.out / "run.mcap")
        lists.append([(t, json.loads(d)) for topic, t, d in recs if topic == "/udp/ObjectList"])
    assert lists[0] == lists[1] and len(lists[0]) > 100
    assert runs[0].summary["sensor_model"] == runs[1].summary["sensor_model"]
