"""The batch vehicle model is the plant FMU's model: the same outputs on the same inputs."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ecu.interfaces import Decision, Route
from ecu.learning.low_level import Actors, LowLevel
from ecu.learning.vehicle_batch import VehicleBatch
from plant.fmu_vehicle import VehicleFmu
from plant.vehicle_model import OUTPUT_NAMES, STATE_NAMES

TOLERANCE = 1e-9  # absolute, every output in its SI unit (observed: 0, the same C code and flags)


def _manoeuvre(name: str):
    """(initial speed [m/s], inputs (n, 3) per 10 ms step)."""
    t = np.arange(0, 800) * 0.01
    u = np.zeros((len(t), 3))
    if name == "pull_away":        # from rest: full drive for 3 s, then coast
        u[t < 3.0, 1] = 2000.0
        return 0.0, u
    if name == "slalom":           # 0.5 Hz steering sine at 15 m/s with light drive
        u[:, 0] = 0.1 * np.sin(2 * math.pi * 0.5 * t)
        u[:, 1] = 400.0
        return 15.0, u
    if name == "brake_to_stop_and_go":  # hard brake from 20 m/s to a standstill, hold, pull away
        u[t < 5.0, 2] = 12000.0
        u[(t >= 5.0) & (t < 6.0), 2] = 3000.0
        u[t >= 6.0, 1] = 1500.0
        u[t >= 6.0, 0] = 0.2
        return 20.0, u
    raise ValueError(name)


def _compare(fmu_path, v0: float, inputs: np.ndarray, x0=(0.0, 0.0, 0.0)) -> float:
    vb = VehicleBatch(1, backend="c")
    vb.reset(0, x0[0], x0[1], x0[2], v0)
    worst = 0.0
    with VehicleFmu(fmu_path, x0_m=x0[0], y0_m=x0[1], yaw0_rad=x0[2], vx0_mps=v0) as car:
        for k, row in enumerate(inputs):
            y_fmu = car.step(*map(float, row))
            vb.u[0] = row
            y = vb.step()[0]
            diff = max(abs(y_fmu[name] - y[j]) for j, name in enumerate(OUTPUT_NAMES))
            worst = max(worst, diff)
    return worst


@pytest.mark.parametrize("name", ["pull_away", "slalom", "brake_to_stop_and_go"])
def test_open_loop_manoeuvres_agree_with_the_fmu(fmu_path, name):
    v0, inputs = _manoeuvre(name)
    assert _compare(fmu_path, v0, inputs) <= TOLERANCE


def test_brake_manoeuvre_reaches_a_standstill_and_pulls_away():
    v0, inputs = _manoeuvre("brake_to_stop_and_go")
    vb = VehicleBatch(1)
    vb.reset(0, vx0_mps=v0)
    speeds = []
    for row in inputs:
        vb.u[0] = row
        speeds.append(vb.step()[0][OUTPUT_NAMES.index("vx_mps")])
    speeds = np.array(speeds)
    assert np.all(np.abs(speeds[480:600]) < 1e-6)  # held still by the brake
    assert speeds[-1] > 2.0


def test_closed_loop_lane_change_agrees_with_the_fmu(fmu_path):
    """The ECU's controllers drive a lane change on the batch model; the same commands replayed
    into the FMU give the same trajectory."""
    route = Route(np.array([[-100.0, 0.0], [1000.0, 0.0]]), 20.0)
    low = LowLevel(safety=True)
    low.reset(0.0, 0.0, 0.0, 20.0)
    commands = []
    for k in range(600):
        low.tick(route, Decision(20.0, 4.0 if k >= 50 else 0.0), Actors.empty())
        commands.append(low.vehicle.u[0].copy())
    y_end = low.vehicle.y[0].copy()
    assert abs(y_end[OUTPUT_NAMES.index("y_m")] - 4.0) < 0.1  # it did change lanes
    assert _compare(fmu_path, 20.0, np.array(commands)) <= TOLERANCE


def test_a_batch_steps_each_vehicle_as_alone():
    rng = np.random.default_rng(1)
    n = 3
    batch = VehicleBatch(n)
    singles = [VehicleBatch(1) for _ in range(n)]
    for i in range(n):
        batch.reset(i, 0.0, float(i), 0.1 * i, 5.0 * i)
        singles[i].reset(0, 0.0, float(i), 0.1 * i, 5.0 * i)
    for _ in range(100):
        u = np.column_stack((rng.uniform(-0.3, 0.3, n), rng.uniform(0, 2000, n), rng.uniform(0, 2000, n)))
        batch.u[:] = u
        batch.step()
        for i in range(n):
            singles[i].u[0] = u[i]
            singles[i].step()
    for i in range(n):
        np.testing.assert_array_equal(batch.x[i], singles[i].x[0])
        np.testing.assert_array_equal(batch.y[i], singles[i].y[0])


def test_casadi_backend_agrees_with_the_c_backend():
    c, vm_ = VehicleBatch(1, backend="c"), VehicleBatch(1, backend="casadi")
    for b in (c, vm_):
        b.reset(0, vx0_mps=12.0)
    for k in range(60):
        for b in (c, vm_):
            b.u[0] = (0.05, 500.0 if k < 30 else 0.0, 0.0 if k < 30 else 4000.0)
            b.step()
    np.testing.assert_allclose(vm_.y, c.y, rtol=0, atol=1e-8)


def test_set_state_refreshes_the_outputs():
    vb = VehicleBatch(1)
    x = np.zeros(len(STATE_NAMES))
    x[STATE_NAMES.index("x_m")], x[STATE_NAMES.index("vx_mps")] = 12.0, 7.0
    vb.set_state(x, 0)
    assert vb.y[0][OUTPUT_NAMES.index("x_m")] == 12.0
    assert vb.y[0][OUTPUT_NAMES.index("speed_mps")] == 7.0


def test_bad_arguments():
    with pytest.raises(ValueError):
        VehicleBatch(0)
    with pytest.raises(ValueError):
        VehicleBatch(1, backend="gpu")
