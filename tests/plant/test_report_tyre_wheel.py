"""The report's tyre and wheel model (eqs. 5.4-5.6), the plant's `tyre_wheel_model = 1`.

The tyre forces are checked against eq. 5.4 written out again here in numpy from the report's text;
the wheel rows against eq. 5.5; the FMU against CasADi's evaluation; and standstill, where the
report's form is singular (s and tan(alpha) are 0/0 at V = 0), against what a car does.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant import vehicle_model as vm
from plant.fmu_vehicle import FmuError, VehicleFmu
from plant.vehicle_params import TYRE_WHEEL_MODELS, VehicleParams

REPORT = VehicleParams(tyre_wheel_model=TYRE_WHEEL_MODELS["report"])
I_DW_F, I_DW_R = vm.STATE_NAMES.index("omega_front_radps"), vm.STATE_NAMES.index("omega_rear_radps")


def dugoff_eq_5_4(s: float, tan_a: float, fz: float, mu: float, cx: float, cy: float) -> tuple[float, float]:
    """Eq. 5.4 as printed: (Fx, Fy) with Fx the force of the braking-positive slip s."""
    root = math.sqrt((cx * s) ** 2 + (cy * tan_a) ** 2)
    z = mu * fz * (1 - s) / (2 * root)
    f = z * (2 - z) if z < 1 else 1.0
    g_x = (1.15 - 0.75 * mu) * s ** 2 - (1.63 - 0.75 * mu) * s + 1.5
    g_y = (mu - 1.6) * tan_a + 1.5
    return cx * s / (1 - s) * f * g_x, cy * tan_a / (1 - s) * f * g_y


def smooth_max(a: float) -> float:
    """The documented regularisation of the slip denominators (docs/vehicle_model.md): max(a, v_reg)
    with its corner rounded over 0.1 v_reg."""
    v_reg = REPORT.slip_regularisation_speed_mps
    return 0.5 * (a + v_reg + math.sqrt((a - v_reg) ** 2 + (0.1 * v_reg) ** 2))


def _state(vx, vy, r, delta, omega_f, omega_r):
    """A report-model state with the given wheel spin speeds (it stores Delta omega, eq. 5.6)."""
    p = REPORT
    vxw_f = vx * math.cos(delta) + (vy + p.lf_m * r) * math.sin(delta)
    return np.array([0.0, 0.0, 0.0, vx, vy, r, omega_f - vxw_f / p.wheel_radius_m,
                     omega_r - vx / p.wheel_radius_m, delta])


def _wheel_frame(x):
    p = REPORT
    vx, vy, r, delta = x[3], x[4], x[5], x[8]
    vyf = vy + p.lf_m * r
    return ((vx * math.cos(delta) + vyf * math.sin(delta), -vx * math.sin(delta) + vyf * math.cos(delta)),
            (vx, vy - p.lr_m * r))


def test_tyre_forces_follow_eq_5_4_on_random_states():
    """For positive s and alpha (where the report's g_x(s), g_y(tan a) and the rig's |s|, |tan a|
    agree), each axle's force is eq. 5.4 with Cx, Cy = the axle's stiffness / 1.5, to 1e-9, with s
    and tan(a) from the wheel-frame velocities and the documented denominators."""
    rng = np.random.default_rng(54)
    p, checked, saturated, linear = REPORT, 0, 0, 0
    fz = (p.static_axle_load_front_N, p.static_axle_load_rear_N)
    stiff = ((p.longitudinal_slip_stiffness_front_N, p.cornering_stiffness_front_Npr),
             (p.longitudinal_slip_stiffness_rear_N, p.cornering_stiffness_rear_Npr))
    while checked < 400:
        vx, delta = rng.uniform(3.0, 35.0), rng.uniform(-0.3, 0.3)
        small = rng.random() < 0.5  # half the draws in the tyre's linear range (Z >= 1)
        vy, r = rng.uniform(-1.5, 1.5) * (0.02 if small else 1.0), rng.uniform(-0.4, 0.4) * (0.02 if small else 1.0)
        slips = rng.uniform(0.0, 0.99, 2) * (0.01 if small else 1.0)  # braking slips in [0, 1)
        x0 = _state(vx, vy, r, delta, 0.0, 0.0)
        (vxf, _), (vxr, _) = _wheel_frame(x0)
        x = _state(vx, vy, r, delta, (1 - slips[0]) * vxf / p.wheel_radius_m, (1 - slips[1]) * vxr / p.wheel_radius_m)
        got = vm.axle_forces_dict(x, p)
        for axle, (vxw, vyw) in zip(("front", "rear"), _wheel_frame(x)):
            i = 0 if axle == "front" else 1
            omega = x[I_DW_F + i] + vxw / p.wheel_radius_m
            s = (vxw - p.wheel_radius_m * omega) / smooth_max(max(abs(vxw), abs(p.wheel_radius_m * omega)))
            tan_a = -vyw / smooth_max(abs(vxw))
            if tan_a < 0.0:
                continue  # the report's g_y(tan a) is not symmetric; the mirror case is tested below
            fx_brake, fy = dugoff_eq_5_4(s, tan_a, fz[i], p.friction_coefficient, stiff[i][0] / 1.5, stiff[i][1] / 1.5)
            assert got[f"fx_{axle}_N"] == pytest.approx(-fx_brake, rel=1e-9, abs=1e-6), (axle, s, tan_a)
            assert got[f"fy_{axle}_N"] == pytest.approx(fy, rel=1e-9, abs=1e-6), (axle, s, tan_a)
            z = p.friction_coefficient * fz[i] * (1 - s) / (2 * math.hypot(stiff[i][0] / 1.5 * s, stiff[i][1] / 1.5 * tan_a))
            saturated, linear = saturated + (z < 1), linear + (z >= 1)
            checked += 1
    assert saturated > 50 and linear > 50  # both branches of f(Z) were exercised


def test_small_slip_stiffness_is_table_3_2_and_left_right_are_mirror_images():
    p = REPORT
    alpha = 1e-4
    x = _state(20.0, 0.0, 0.0, 0.0, 20.0 / p.wheel_radius_m, 20.0 / p.wheel_radius_m)
    x[4] = -20.0 * math.tan(alpha)  # rear axle sees tan(a) = 1e-4 (front too: r = 0, delta = 0)
    f = vm.axle_forces_dict(x, p)
    g_y = (p.friction_coefficient - 1.6) * math.tan(alpha) + 1.5
    # to the smooth max in tan(a)'s denominator (7e-6 at 20 m/s)
    assert f["fy_rear_N"] / math.tan(alpha) == pytest.approx(p.cornering_stiffness_rear_Npr * g_y / 1.5, rel=2e-5)
    x_mirror = x.copy()
    x_mirror[4] = -x[4]
    g = vm.axle_forces_dict(x_mirror, p)
    assert g["fy_rear_N"] == -f["fy_rear_N"] and g["fx_rear_N"] == f["fx_rear_N"]


def test_locked_wheel_gives_the_friction_limit_and_is_regular():
    """s = 1 (locked): eq. 5.4's 1/(1 - s) and f(Z) = 2Z cancel; the force is mu Fz g_x(1) (to the
    smooth max's 2e-7 at 15 m/s, which keeps s a hair below 1)."""
    p = REPORT
    x = _state(15.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    f = vm.axle_forces_dict(x, p)
    mu = p.friction_coefficient
    g_x1 = (1.15 - 0.75 * mu) - (1.63 - 0.75 * mu) + 1.5
    assert -f["fx_front_N"] == pytest.approx(mu * p.static_axle_load_front_N * g_x1, rel=1e-6)
    assert np.isfinite(list(f.values())).all()


def test_wheel_rows_are_eq_5_5_on_the_deviated_speed():
    """I Delta omega' = M - Fx R: the state's derivative is the torque balance, and the free-rolling
    start (eq. 5.5: Delta omega_0 = 0) has omega = V / R."""
    p = REPORT
    x0 = vm.initial_state_vector(vx0_mps=12.0, params=p)
    assert x0[I_DW_F] == 0.0 and x0[I_DW_R] == 0.0
    assert vm.outputs_dict(x0, p)["omega_front_radps"] == pytest.approx(12.0 / p.wheel_radius_m)
    x = _state(12.0, 0.1, 0.05, 0.02, 12.5 / p.wheel_radius_m, 11.8 / p.wheel_radius_m)
    drive = 1000.0
    u = np.array([0.02, drive, 0.0])
    xdot = np.asarray(vm.rhs(x, u, vm.param_vector(p))).ravel()
    f = vm.axle_forces_dict(x, p)
    rr = p.rolling_resistance_coeff * p.wheel_radius_m
    m_f = drive * p.drive_share_front - rr * p.static_axle_load_front_N
    m_r = drive * (1 - p.drive_share_front) - rr * p.static_axle_load_rear_N
    assert xdot[I_DW_F] * p.wheel_inertia_front_kgm2 == pytest.approx(m_f - f["fx_front_N"] * p.wheel_radius_m, rel=1e-12)
    assert xdot[I_DW_R] * p.wheel_inertia_rear_kgm2 == pytest.approx(m_r - f["fx_rear_N"] * p.wheel_radius_m, rel=1e-12)


def test_rk4_sub_step_is_stable_in_the_report_model():
    p = REPORT
    for vx, u in ((0.0, (0.0, 0.0, 0.0)), (0.3, (0.0, 0.0, 12000.0)), (5.0, (0.3, 2000.0, 0.0)),
                  (30.0, (0.05, 0.0, 8000.0))):
        x = vm.initial_state_vector(vx0_mps=vx, params=p)
        assert vm.max_stable_substep_s(x, np.array(u), p) > vm.H_MAX_S, (vx, u)


def test_fmu_runs_the_report_model_as_casadi_does(fmu_path):
    """The generated C of the report branch and CasADi's evaluation agree, and it differs from the
    rig's model (so the switch reached the FMU)."""
    p = vm.param_vector(REPORT)
    x = vm.initial_state_vector(vx0_mps=12.0, params=REPORT)
    worst, rig_gap = 0.0, 0.0
    with VehicleFmu(fmu_path, vx0_mps=12.0, params=REPORT) as car, VehicleFmu(fmu_path, vx0_mps=12.0) as rig:
        for k in range(300):
            u = (0.2 * np.sin(0.05 * k), 1500.0 if k < 150 else 0.0, 0.0 if k < 200 else 8000.0)
            y, y_rig = car.step(*u), rig.step(*u)
            x = np.asarray(vm.step(x, u, p)).ravel()
            ref = vm.outputs_dict(x, REPORT)
            worst = max(worst, max(abs(y[n] - ref[n]) / max(1.0, abs(ref[n])) for n in vm.OUTPUT_NAMES))
            rig_gap = max(rig_gap, abs(y["omega_front_radps"] - y_rig["omega_front_radps"]))
    assert worst <= 1e-12
    assert rig_gap > 0.01


def test_fmu_rejects_a_tyre_wheel_model_other_than_0_or_1(fmu_path):
    with pytest.raises(ValueError, match="0 or 1"):
        VehicleParams(tyre_wheel_model=2.0)
    bad = VehicleParams().as_dict()
    bad["tyre_wheel_model"] = 0.5
    params = object.__new__(VehicleParams)
    for k, v in bad.items():
        object.__setattr__(params, k, v)
    with pytest.raises(FmuError, match="tyre_wheel_model = 0.5 must be 0 or 1"):
        VehicleFmu(fmu_path, params=params)


def _run(car, seconds, u):
    return [car.step(*u) for _ in range(int(round(seconds * 100)))]


def test_standstill_where_the_report_form_is_singular(fmu_path):
    """Brake to a stop, hold, pull away, as the rig's model does (test_plant_standstill.py): the
    wheels stop at exactly omega = 0 and stay there while the brake holds, with no creep either way;
    from an all-zero state nothing moves until a torque is applied."""
    with VehicleFmu(fmu_path, vx0_mps=15.0, params=REPORT) as car:
        stopping = _run(car, 3.0, (0.0, 0.0, 12000.0))
        vx = np.array([r["vx_mps"] for r in stopping])
        assert vx[-1] < 1e-3 and np.all(np.diff(vx) <= 1e-12)
        x_stop = stopping[-1]["x_m"]
        holding = _run(car, 3.0, (0.0, 0.0, 12000.0))
        assert max(abs(r["speed_mps"]) for r in holding) < 1e-3
        assert all(r["omega_front_radps"] == 0.0 and r["omega_rear_radps"] == 0.0 for r in holding)
        assert abs(holding[-1]["x_m"] - x_stop) < 1e-4
        pulling = _run(car, 3.0, (0.0, 2000.0, 0.0))
        assert pulling[-1]["vx_mps"] > 3.0 and all(r["omega_front_radps"] >= 0.0 for r in pulling)
        assert np.all(np.isfinite([v for r in stopping + holding + pulling for v in r.values()]))
    with VehicleFmu(fmu_path, params=REPORT) as car:
        idle = _run(car, 1.0, (0.3, 0.0, 0.0))
        assert max(abs(r["x_m"]) + abs(r["y_m"]) + abs(r["omega_front_radps"]) for r in idle) < 1e-9
        assert _run(car, 2.0, (0.0, 1500.0, 0.0))[-1]["speed_mps"] > 1.0


def test_braking_distance_of_the_two_models(fmu_path, plant_report):
    """Printed for docs/vehicle_model.md: 15 m/s to 0 with the wheels locked (12 kN m)."""
    out = {}
    for name, params in (("rig", VehicleParams()), ("report", REPORT)):
        with VehicleFmu(fmu_path, vx0_mps=15.0, params=params) as car:
            rows = _run(car, 4.0, (0.0, 0.0, 12000.0))
        t_stop = next(r["t_s"] for r in rows if r["vx_mps"] < 1e-3)
        out[name] = (rows[-1]["x_m"], t_stop)
    plant_report("[plant] 15 m/s to stop, wheels locked: " + ", ".join(
        f"{k} {d:.2f} m in {t:.2f} s" for k, (d, t) in out.items()))
    # locked: the report's tyre gives mu g_x(1) = 0.9 * 1.02 (front and rear locked alike)
    assert out["report"][0] == pytest.approx(15.0 ** 2 / (2 * 0.9 * 1.02 * 9.81), rel=0.05)


def test_a_scenario_picks_the_model_by_name(tmp_path):
    from runtime.errors import ScenarioError
    from runtime.scenario import TYRE_WHEEL_MODEL_NAMES, load_scenario, scenario_path

    assert set(TYRE_WHEEL_MODEL_NAMES) == set(TYRE_WHEEL_MODELS)
    text = scenario_path("fars145").read_text()
    assert load_scenario("fars145").plant.tyre_wheel_model == "rig"
    good = tmp_path / "report.toml"
    good.write_text(text + '\n[plant]\ntyre_wheel_model = "report"\n')
    assert load_scenario(str(good)).plant.tyre_wheel_model == "report"
    bad = tmp_path / "bad.toml"
    bad.write_text(text + '\n[plant]\ntyre_wheel_model = "pacejka"\n')
    with pytest.raises(ScenarioError, match=r"plant.tyre_wheel_model.*expected one of rig, report, got 'pacejka'"):
        load_scenario(str(bad))
