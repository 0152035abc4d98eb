"""The object-list sensor's detection model (issue 17): velocity noise, misses, misclassifications,
false positives and detection latency with jitter; seeded, and drawing nothing when ideal."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from runtime.scenario import load_scenario
from virtual_env.geometry import Footprint
from virtual_env.sensor import CLASSIFIED_KINDS, PHANTOM_ID_BASE, VirtualSensor
from virtual_env.world import EgoPose, World

EGO = Footprint(0.0, 0.0, 0.0, 4.8, 1.9)
WALKERS = [(i + 1, "pedestrian", Footprint(10.0 + 2 * i, 0.0, 0.0, 0.5, 0.5), 1.0, 0.5) for i in range(20)]


def _frames(sensor: VirtualSensor, n: int = 400):
    return [sensor.detect(EGO, WALKERS) for _ in range(n)]


def test_the_ideal_sensor_draws_nothing_and_reports_the_truth():
    rng = np.random.default_rng(5)
    state = rng.bit_generator.state
    out = VirtualSensor(rng=rng).detect(EGO, WALKERS)
    assert rng.bit_generator.state == state          # lockstep runs of ideal scenarios stay as they were
    assert [(o.object_id, o.kind, o.vx_mps, o.vy_mps) for o in out] == [(i + 1, "pedestrian", 1.0, 0.5)
                                                                        for i in range(20)]


def test_velocity_noise_has_the_asked_spread_and_misclassifications_the_asked_share():
    frames = _frames(VirtualSensor(velocity_noise_std_mps=0.3, misclassification_probability=0.1, seed=1))
    dv = np.array([(o.vx_mps - 1.0, o.vy_mps - 0.5) for f in frames for o in f])
    assert abs(dv.mean()) < 0.02 and dv.std() == pytest.approx(0.3, rel=0.05)
    kinds = [o.kind for f in frames for o in f]
    wrong = sum(k != "pedestrian" for k in kinds) / len(kinds)
    assert wrong == pytest.approx(0.1, abs=0.01) and set(kinds) == set(CLASSIFIED_KINDS)


def test_false_positives_come_at_the_asked_rate_inside_range_and_field_of_view():
    sensor = VirtualSensor(range_m=60.0, fov_deg=120.0, false_positives_per_s=2.0, frame_period_s=0.05, seed=2)
    frames = [sensor.detect(EGO, []) for _ in range(2000)]          # 100 s
    phantoms = [o for f in frames for o in f]
    assert all(o.object_id >= PHANTOM_ID_BASE for o in phantoms)
    assert len({o.object_id for o in phantoms}) == len(phantoms) == sensor.false_positives
    assert len(phantoms) == pytest.approx(200, rel=0.2)              # 2 per second
    sx, sy, _ = sensor.sensor_pose(EGO)
    for o in phantoms:
        r, b = math.hypot(o.x_m - sx, o.y_m - sy), math.atan2(o.y_m - sy, o.x_m - sx)
        assert 2.0 <= r <= 60.0 and abs(b) <= math.radians(60.0) + 1e-9


def test_the_same_seed_gives_the_same_detections():
    make = lambda: VirtualSensor(detection_probability=0.8, position_noise_std_m=0.2, velocity_noise_std_mps=0.2,
                                 misclassification_probability=0.05, false_positives_per_s=1.0, seed=9)
    assert _frames(make(), 100) == _frames(make(), 100)


def _world_with(**sensor) -> World:
    sc = load_scenario("crosswalk")
    return World(dataclasses.replace(sc, sensor=dataclasses.replace(sc.sensor, **sensor)), seed=3)


def _object_lists(world: World, ticks: int = 300) -> list[tuple[float, list]]:
    out = []
    for k in range(ticks):
        world.set_ego(EgoPose(1.75, -20.0, math.pi / 2, 0.0))
        t = 0.01 * (k + 1)
        step = world.step(k + 1, t)
        if step.detections is not None:
            out.append((t, step.detections))
    return out


def test_latency_delays_each_frame_and_the_jitter_never_reorders_them():
    ideal = _object_lists(_world_with())
    late = _object_lists(_world_with(latency_s=0.12))
    assert [round(t - 0.12, 6) for t, _ in late] == [round(t, 6) for t, _ in ideal[:len(late)]]
    assert [d for _, d in late] == [d for _, d in ideal[:len(late)]]   # the same frames, 120 ms later
    jit = _object_lists(_world_with(latency_s=0.05, latency_jitter_s=0.08))
    times = [t for t, _ in jit]
    assert times == sorted(times) and len(jit) < len(ideal)            # in order; frames that came due together: the newest
    assert min(t for t, d in jit if d) >= min(t for t, d in ideal if d) + 0.05 - 1e-9   # at least the latency


def test_the_world_summary_counts_false_positives_and_keeps_them_out_of_first_sight():
    world = _world_with(false_positives_per_s=5.0)
    _object_lists(world)
    s = world.summary()
    assert s["false_positives"] > 0
    assert all(int(k) < PHANTOM_ID_BASE for k in s["vru"]) and all(k < PHANTOM_ID_BASE for k in world.first_detected)
