r"""Nonlinear single-track (bicycle) vehicle plant with Modified Dugoff tyres and wheel dynamics.

This is the plant of the report's chapter 5 (eq. 5.1-5.6) with two tyre and wheel models, picked by
the parameter tyre_wheel_model: 0, the rig's (written out below, the default), or 1, the report's
own eqs. 5.4-5.6 (``_dugoff_report``, Delta-omega wheel states; docs/vehicle_model.md, "The report's
tyre and wheel model", with every choice the report leaves open). The Functions switch between
the two without evaluating the other. Units: SI throughout (m, s, rad, N, N m, kg); angles in rad.

States x (STATE_NAMES)
    X, Y [m] position of the centre of gravity in the world frame, psi [rad] yaw angle,
    vx, vy [m/s] body-frame velocity of the CG, r [rad/s] yaw rate,
    omega_f, omega_r [rad/s] spin speeds of the front and rear axle's wheels,
    delta [rad] road-wheel steering angle (state of the steering actuator).
Inputs u (INPUT_NAMES), held constant over a step and clamped inside the model
    delta_cmd [rad] in [-steer_max, steer_max], T_drive [N m] in [0, drive_max],
    T_brake [N m] in [0, brake_max] (totals at the wheels; split by drive/brake_share_front).
Parameters p: the VehicleParams fields in declaration order (PARAM_NAMES).

Body dynamics (5.1-5.3), forces per axle, front forces in the wheel frame:
    m (vx' - vy r) = Fxf cos(delta) - Fyf sin(delta) + Fxr - F_aero
    m (vy' + vx r) = Fxf sin(delta) + Fyf cos(delta) + Fyr
    Iz r'          = lf (Fxf sin(delta) + Fyf cos(delta)) - lr Fyr
    X' = vx cos(psi) - vy sin(psi),  Y' = vx sin(psi) + vy cos(psi),  psi' = r
    F_aero = 1/2 rho CdA vx |vx|
Wheel rotation (5.5-5.6), i in {f, r}, with tau_i = T_drive_i - R Fx_i the torque without friction:
    Iw_i omega_i' = tau_i - T_fric_i sign(omega_i)                       omega_i != 0
    Iw_i omega_i' = sign(tau_i) max(|tau_i| - T_fric_i, 0)               omega_i == 0 (Karnopp stiction)
    T_fric_i = T_brake_i + f_r Fz_i R   (brake and rolling resistance act as dry friction)
Steering actuator: first-order lag with angle and rate limits:
    delta' = sat_{+-steer_rate_max}((sat_{+-steer_max}(delta_cmd) - delta) / tau_s)
Static axle loads: Fzf = m g lr / L,  Fzr = m g lf / L,  L = lf + lr.

Wheel-frame velocities:
    front: vxw = vx cos(delta) + (vy + lf r) sin(delta),  vyw = -vx sin(delta) + (vy + lf r) cos(delta)
    rear:  vxw = vx,                                     vyw = vy - lr r
Modified Dugoff tyre (5.4), per axle, with regularised slips:
    D      = smax(|vxw|, v_reg)                      smooth max, so slips are defined at v = 0
    s      = (R omega - vxw) / D                     slip ratio (> 0 driving, -1 locked wheel)
    tan(a) = -vyw / D                                slip angle
    v_s    = sqrt((R omega - vxw)^2 + vyw^2)         sliding speed (= D sqrt(s^2 + tan^2 a))
    mu_eff = mu max(1 - eps_r v_s, MU_FLOOR_FRACTION)
    lambda = mu_eff Fz (1 + s) / (2 sqrt((Cx s)^2 + (Ca tan a)^2))
    f(lambda) = lambda (2 - lambda) for lambda < 1, else 1
    Fx = Cx s / (1 + s) f(lambda),   Fy = Ca tan(a) / (1 + s) f(lambda)
For lambda < 1 the (1 + s) cancels: Fx = Cx s mu_eff Fz (2 - lambda) / (2 sqrt(...)), which is how
it is evaluated, so a locked wheel (s = -1) is regular. 1 + s is floored at 0 inside lambda (a wheel
turning backwards under a forward-moving car slides like a locked one).

Standstill: the friction torques T_fric can stop a wheel but never reverse it. Each RK4 sub-step
freezes every wheel's friction mode at its start (sign(omega_i) of the start state):
- turning (sign != 0): -T_fric sign in all four stages, which is the exact ODE while the wheel
  turns; if the sub-step would carry the wheel through zero it is set to exactly 0 instead;
- stopped (sign == 0): the Karnopp law above in all stages, so the wheel stays exactly at 0 while
  the brake (plus rolling resistance) can hold it, and breaks away smoothly once |tau| > T_fric.
The only approximation is the O(h) timing of a wheel's stop; the rhs Function is the same law
with the mode taken from the current state. With the brake held the wheels are exactly still and
the slip forces pull vx, vy, r to zero monotonically: no chattering, no backwards creep.

Numerics: the stiffest eigenvalue is the wheel-slip mode, about -R^2 Cx / (Iw D), i.e.
-8.3e3 1/s at standstill with the defaults (D = v_reg = 1 m/s); RK4 with h = 0.2 ms gives
|lambda h| = 1.66 < 2.785 (RK4's real stability bound). `stiffest_eigenvalue` checks it.

CasADi Functions (SX, module level):
    rhs(x, u, p) -> xdot                  continuous dynamics (friction mode from sign(omega))
    outputs(x, u, p) -> y                 OUTPUT_NAMES
    substep(x, u, p, h_s) -> x_next       one RK4 sub-step with frozen friction modes
    step(x, u, p) -> x_next               one communication step DT_S = 10 ms (SUBSTEPS sub-steps)
    initial_state(q, p) -> x0             q = (x0_m, y0_m, yaw0_rad, vx0_mps), wheels rolling freely
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from plant.vehicle_params import VehicleParams

from plant.vehicle_signals import (INITIAL_CONDITION_NAMES, INPUT_NAMES, OUTPUT_NAMES, PARAM_NAMES,  # noqa: F401
                                   STATE_NAMES, VARIABLE_DESCRIPTIONS, VARIABLE_UNITS)

DT_S = 0.01  # communication step of `step`
SUBSTEPS = 50  # RK4 sub-steps per communication step
H_MAX_S = DT_S / SUBSTEPS  # 0.2 ms; also the largest sub-step the FMU takes for other step sizes
RK4_STABILITY_BOUND = 2.785  # |lambda h| on the negative real axis

MU_FLOOR_FRACTION = 0.1  # mu_eff never drops below 10 % of mu, however fast the tyre slides
_SMAX_ROUNDING = 0.1  # width of the smooth max's rounding, as a fraction of v_reg
_G_MIN = 1e-9  # N; floor of the combined-slip force sqrt((Cx s)^2 + (Ca tan a)^2)
_ONE_PLUS_S_MIN = 1e-6
# eq. 5.4's friction corrections at zero slip: g_x(0) = g_y(0) = 1.5. The report's C_x, C_y are
# the axle stiffnesses divided by this, so that its tyre's small-slip stiffness is table 3.2's
# (the report gives no C_x, C_y for ch. 5; docs/vehicle_model.md)
REPORT_G0 = 1.5
_TYRE_WHEEL_INDEX = PARAM_NAMES.index("tyre_wheel_model")


def _unpack(p: ca.SX) -> dict[str, ca.SX]:
    return {name: p[i] for i, name in enumerate(PARAM_NAMES)}


def _smooth_max(a: ca.SX, b: ca.SX, width: ca.SX) -> ca.SX:
    """max(a, b) with the corner rounded over `width`; exact to O(width^2 / |a - b|) away from it."""
    return 0.5 * (a + b + ca.sqrt((a - b) ** 2 + width ** 2))


def _clamp(v: ca.SX, lo: ca.SX, hi: ca.SX) -> ca.SX:
    return ca.fmin(ca.fmax(v, lo), hi)


def _dugoff(vxw, vyw, omega, fz, cx, ca_, q) -> tuple[ca.SX, ca.SX]:
    """Modified Dugoff forces (Fx, Fy) of one axle in its wheel frame (eq. 5.4)."""
    v_reg = q["slip_regularisation_speed_mps"]
    radius = q["wheel_radius_m"]
    denom = _smooth_max(ca.fabs(vxw), v_reg, _SMAX_ROUNDING * v_reg)
    v_slip_x = radius * omega - vxw
    s = v_slip_x / denom
    tan_a = -vyw / denom
    v_s = ca.sqrt(v_slip_x ** 2 + vyw ** 2)
    mu_eff = q["friction_coefficient"] * ca.fmax(1.0 - q["dugoff_eps_r_spm"] * v_s, MU_FLOOR_FRACTION)
    g = ca.fmax(ca.sqrt((cx * s) ** 2 + (ca_ * tan_a) ** 2), _G_MIN)
    lam = mu_eff * fz * ca.fmax(1.0 + s, 0.0) / (2.0 * g)
    sat = mu_eff * fz * (2.0 - lam) / (2.0 * g)  # f(lambda) / (1 + s) for lambda < 1
    lin = 1.0 / ca.fmax(1.0 + s, _ONE_PLUS_S_MIN)  # f(lambda) / (1 + s) for lambda >= 1
    k = ca.if_else(lam < 1.0, sat, lin)
    return cx * s * k, ca_ * tan_a * k


def _dugoff_report(vxw, vyw, omega, fz, cx_axle, cy_axle, q) -> tuple[ca.SX, ca.SX]:
    """The report's Modified Dugoff forces (Fx, Fy) of one axle along its wheel frame's x and y.

    eq. 5.4 with s the braking-positive slip in [-1, 1] (s = 1 a locked wheel, s < 0 driving):
        Fx' = Cx s / (1 - s) f(Z) g_x,  Fy = Cy tan(a) / (1 - s) f(Z) g_y,  Fx = -Fx' (Fx' brakes)
        Z = mu Fz (1 - s) / (2 sqrt((Cx s)^2 + (Cy tan a)^2)),  f = Z (2 - Z) if Z < 1 else 1
        g_x = (1.15 - 0.75 mu) s^2 - (1.63 - 0.75 mu) |s| + 1.5,  g_y = (mu - 1.6) |tan a| + 1.5
    Choices (the report is silent on them): g_x and g_y take |s| and |tan a|, so that left and right
    turns are mirror images; g_y is floored at 0 (it would turn negative past |tan a| = 2.1);
    Cx, Cy = the axle's stiffnesses / REPORT_G0; at V = 0, where s and tan a are 0/0, their
    denominators are held at v_reg as in the rig's tyre.
    """
    v_reg = q["slip_regularisation_speed_mps"]
    rounding = _SMAX_ROUNDING * v_reg
    mu = q["friction_coefficient"]
    v_wheel = q["wheel_radius_m"] * omega
    s = _clamp((vxw - v_wheel) / _smooth_max(ca.fmax(ca.fabs(vxw), ca.fabs(v_wheel)), v_reg, rounding), -1.0, 1.0)
    tan_a = -vyw / _smooth_max(ca.fabs(vxw), v_reg, rounding)
    cx, cy = cx_axle / REPORT_G0, cy_axle / REPORT_G0
    g = ca.fmax(ca.sqrt((cx * s) ** 2 + (cy * tan_a) ** 2), _G_MIN)
    z = mu * fz * (1.0 - s) / (2.0 * g)
    sat = mu * fz * (2.0 - z) / (2.0 * g)  # f(Z) / (1 - s) for Z < 1: regular at s = 1 (locked)
    lin = 1.0 / ca.fmax(1.0 - s, _ONE_PLUS_S_MIN)  # f(Z) / (1 - s) for Z >= 1
    k = ca.if_else(z < 1.0, sat, lin)
    g_x = (1.15 - 0.75 * mu) * s ** 2 - (1.63 - 0.75 * mu) * ca.fabs(s) + 1.5
    g_y = ca.fmax((mu - 1.6) * ca.fabs(tan_a) + 1.5, 0.0)
    return -cx * s * k * g_x, cy * tan_a * k * g_y


def _wheel_frame_vx(x: ca.SX, q: dict[str, ca.SX]) -> tuple[ca.SX, ca.SX]:
    """Longitudinal velocity of the front and rear axle in their wheel frames (V_fxf, V_rxr)."""
    vx, vy, r, delta = x[3], x[4], x[5], x[8]
    return vx * ca.cos(delta) + (vy + q["lf_m"] * r) * ca.sin(delta), vx


def _wheel_speeds(x: ca.SX, q: dict[str, ca.SX], report: bool) -> tuple[ca.SX, ca.SX]:
    """(omega_f, omega_r): the states themselves, or in the report's model (eq. 5.6) the deviated
    speeds they hold plus the axle's speed, omega = Delta omega + V_xw / R."""
    if not report:
        return x[6], x[7]
    vxw_f, vxw_r = _wheel_frame_vx(x, q)
    return x[6] + vxw_f / q["wheel_radius_m"], x[7] + vxw_r / q["wheel_radius_m"]


def _static_axle_loads(q: dict[str, ca.SX]) -> tuple[ca.SX, ca.SX]:
    weight, wheelbase = q["mass_kg"] * q["gravity_mps2"], q["lf_m"] + q["lr_m"]
    return weight * q["lr_m"] / wheelbase, weight * q["lf_m"] / wheelbase


def _forces(x: ca.SX, q: dict[str, ca.SX], report: bool = False) -> dict[str, ca.SX]:
    """Tyre and body forces for state x (they do not depend on the inputs); ``report`` picks the
    report's tyre and wheel model (eqs. 5.4-5.6) instead of the rig's."""
    vx, vy, r = x[3], x[4], x[5]
    delta = x[8]
    omega_f, omega_r = _wheel_speeds(x, q, report)
    tyre = _dugoff_report if report else _dugoff
    fzf, fzr = _static_axle_loads(q)
    cd, sd = ca.cos(delta), ca.sin(delta)
    vy_front = vy + q["lf_m"] * r
    fxf, fyf = tyre(vx * cd + vy_front * sd, -vx * sd + vy_front * cd, omega_f, fzf,
                    q["longitudinal_slip_stiffness_front_N"], q["cornering_stiffness_front_Npr"], q)
    fxr, fyr = tyre(vx, vy - q["lr_m"] * r, omega_r, fzr,
                    q["longitudinal_slip_stiffness_rear_N"], q["cornering_stiffness_rear_Npr"], q)
    f_aero = 0.5 * q["air_density_kgpm3"] * q["drag_area_m2"] * vx * ca.fabs(vx)
    front_lat = fxf * sd + fyf * cd
    return {
        "fzf": fzf, "fzr": fzr, "fxf": fxf, "fyf": fyf, "fxr": fxr, "fyr": fyr,
        "fx_body": fxf * cd - fyf * sd + fxr - f_aero,
        "fy_body": front_lat + fyr,
        "mz": q["lf_m"] * front_lat - q["lr_m"] * fyr,
    }


def _actuators(u: ca.SX, q: dict[str, ca.SX]) -> dict[str, ca.SX]:
    """Clamped commands split per axle."""
    steer = _clamp(u[0], -q["steer_max_rad"], q["steer_max_rad"])
    drive = _clamp(u[1], 0.0, q["drive_torque_max_Nm"])
    brake = _clamp(u[2], 0.0, q["brake_torque_max_Nm"])
    return {
        "steer": steer,
        "drive_f": drive * q["drive_share_front"], "drive_r": drive * (1.0 - q["drive_share_front"]),
        "brake_f": brake * q["brake_share_front"], "brake_r": brake * (1.0 - q["brake_share_front"]),
    }


def _friction_torques(act: dict[str, ca.SX], q: dict[str, ca.SX]) -> tuple[ca.SX, ca.SX]:
    """Brake plus rolling-resistance torque per axle (magnitudes; they oppose the wheel's spin)."""
    fzf, fzr = _static_axle_loads(q)
    rr_lever = q["rolling_resistance_coeff"] * q["wheel_radius_m"]
    return act["brake_f"] + rr_lever * fzf, act["brake_r"] + rr_lever * fzr


def _wheel_net_torque(tau_free: ca.SX, t_fric: ca.SX, sign0: ca.SX) -> ca.SX:
    """Net torque on a wheel: Coulomb friction against its spin, Karnopp stiction when stopped.

    sign0 != 0 (turning): tau_free - t_fric * sign0.
    sign0 == 0 (stopped): 0 while |tau_free| <= t_fric, else tau_free minus t_fric towards zero.
    """
    breakaway = ca.sign(tau_free) * ca.fmax(ca.fabs(tau_free) - t_fric, 0.0)
    return ca.if_else(sign0 == 0.0, breakaway, tau_free - t_fric * sign0)


def _dynamics(x: ca.SX, u: ca.SX, p: ca.SX, sign_f: ca.SX, sign_r: ca.SX, report: bool = False) -> ca.SX:
    """xdot with the wheels' friction modes given by sign_i (frozen by the caller in a sub-step).

    The wheel rows are I omega' = M - Fx R (rig) or the report's I Delta omega' = M - Fx R (eq. 5.5),
    the same expression on a different state; M = drive torque - friction torque (Karnopp)."""
    q = _unpack(p)
    psi, vx, vy, r, delta = x[2], x[3], x[4], x[5], x[8]
    frc, act = _forces(x, q, report), _actuators(u, q)
    tf_f, tf_r = _friction_torques(act, q)
    radius = q["wheel_radius_m"]
    steer_rate = _clamp((act["steer"] - delta) / q["steer_time_constant_s"],
                        -q["steer_rate_max_radps"], q["steer_rate_max_radps"])
    net_f = _wheel_net_torque(act["drive_f"] - radius * frc["fxf"], tf_f, sign_f)
    net_r = _wheel_net_torque(act["drive_r"] - radius * frc["fxr"], tf_r, sign_r)
    return ca.vertcat(
        vx * ca.cos(psi) - vy * ca.sin(psi),
        vx * ca.sin(psi) + vy * ca.cos(psi),
        r,
        frc["fx_body"] / q["mass_kg"] + vy * r,
        frc["fy_body"] / q["mass_kg"] - vx * r,
        frc["mz"] / q["yaw_inertia_kgm2"],
        net_f / q["wheel_inertia_front_kgm2"],
        net_r / q["wheel_inertia_rear_kgm2"],
        steer_rate,
    )


def _substep_expr(x: ca.SX, u: ca.SX, p: ca.SX, h: ca.SX, report: bool = False) -> ca.SX:
    """One RK4 sub-step of length h; the wheels' friction modes are frozen at its start."""
    q = _unpack(p)
    omega_f0, omega_r0 = _wheel_speeds(x, q, report)
    sign_f, sign_r = ca.sign(omega_f0), ca.sign(omega_r0)

    def f(xs):
        return _dynamics(xs, u, p, sign_f, sign_r, report)

    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    x1 = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    if report:
        return _report_wheel_stops(x, x1, u, q, sign_f, sign_r)
    # a turning wheel that the step carried through zero stops there instead of reversing;
    # the next sub-step then treats it as stopped (stiction)
    w_f = ca.if_else(sign_f * x1[6] < 0.0, 0.0, x1[6])
    w_r = ca.if_else(sign_r * x1[7] < 0.0, 0.0, x1[7])
    steer = _clamp(x1[8], -q["steer_max_rad"], q["steer_max_rad"])
    return ca.vertcat(x1[0:6], w_f, w_r, steer)


def _report_wheel_stops(x0: ca.SX, x1: ca.SX, u: ca.SX, q: dict[str, ca.SX], sign_f: ca.SX,
                        sign_r: ca.SX) -> ca.SX:
    """The end of a report-model sub-step: a wheel stops (omega = 0, so Delta omega = -V_xw / R)
    where the sub-step carried omega through zero, or where it started stopped and the friction
    torque could hold it. In the Delta-omega form a held wheel's state does not stay put by itself:
    omega = Delta omega + V_xw / R follows the car's speed, so eq. 5.5 with zero net torque would
    turn a braked, stopped wheel backwards as the car slows."""
    radius = q["wheel_radius_m"]
    vxw_f1, vxw_r1 = _wheel_frame_vx(x1, q)
    omega_f1, omega_r1 = x1[6] + vxw_f1 / radius, x1[7] + vxw_r1 / radius
    frc0, act = _forces(x0, q, True), _actuators(u, q)
    tf_f, tf_r = _friction_torques(act, q)
    held_f = ca.logic_and(sign_f == 0.0, ca.fabs(act["drive_f"] - radius * frc0["fxf"]) <= tf_f)
    held_r = ca.logic_and(sign_r == 0.0, ca.fabs(act["drive_r"] - radius * frc0["fxr"]) <= tf_r)
    dw_f = ca.if_else(ca.logic_or(sign_f * omega_f1 < 0.0, held_f), -vxw_f1 / radius, x1[6])
    dw_r = ca.if_else(ca.logic_or(sign_r * omega_r1 < 0.0, held_r), -vxw_r1 / radius, x1[7])
    steer = _clamp(x1[8], -q["steer_max_rad"], q["steer_max_rad"])
    return ca.vertcat(x1[0:6], dw_f, dw_r, steer)


def _outputs_expr(x: ca.SX, p: ca.SX, report: bool = False) -> ca.SX:
    q = _unpack(p)
    frc = _forces(x, q, report)
    omega_f, omega_r = _wheel_speeds(x, q, report)
    return ca.vertcat(
        x[0], x[1], x[2], x[3], x[4], x[5],
        frc["fx_body"] / q["mass_kg"], frc["fy_body"] / q["mass_kg"],
        x[8], omega_f, omega_r,
        ca.sqrt(x[3] ** 2 + x[4] ** 2),
    )


def _by_tyre_wheel_model(name: str, rig: ca.Function, report: ca.Function) -> ca.Function:
    """One Function that calls ``rig`` or ``report`` by p's tyre_wheel_model (argument "p"). The
    switch short-circuits (also in the generated C): only the chosen model is evaluated, and the
    rig's results are bit for bit those of ``rig`` alone."""
    args = [ca.MX.sym(rig.name_in(i), rig.sparsity_in(i)) for i in range(rig.n_in())]
    mode = args[rig.index_in("p")][_TYRE_WHEEL_INDEX]
    out = ca.if_else(mode == 1.0, report(*args), rig(*args), True)
    return ca.Function(name, args, [out], [rig.name_in(i) for i in range(rig.n_in())], [rig.name_out(0)])


def _build_model(report: bool) -> dict[str, ca.Function]:
    """rhs, outputs, substep and step of one tyre and wheel model."""
    nx, nu, npar = len(STATE_NAMES), len(INPUT_NAMES), len(PARAM_NAMES)
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
    h = ca.SX.sym("h_s")
    xup = ["x", "u", "p"]
    cse = {"cse": True}  # merge the subexpressions the four RK4 stages share (~20 % fewer operations)
    suffix = "_report" if report else ""
    omega_f, omega_r = _wheel_speeds(x, _unpack(p), report)
    fns = {
        "rhs": ca.Function(f"vehicle_rhs{suffix}", [x, u, p],
                           [_dynamics(x, u, p, ca.sign(omega_f), ca.sign(omega_r), report)], xup, ["xdot"], cse),
        "outputs": ca.Function(f"vehicle_outputs{suffix}", [x, u, p], [_outputs_expr(x, p, report)], xup, ["y"], cse),
        "substep": ca.Function(f"vehicle_substep{suffix}", [x, u, p, h], [_substep_expr(x, u, p, h, report)],
                               ["x", "u", "p", "h_s"], ["x_next"], cse),
    }
    fns["step"] = make_step(fns["substep"], DT_S, SUBSTEPS, f"vehicle_step{suffix}")
    return fns


def _build() -> dict[str, ca.Function]:
    rig, report = _build_model(False), _build_model(True)
    fns = {name: _by_tyre_wheel_model(f"vehicle_{name}", rig[name], report[name]) for name in rig}
    p = ca.SX.sym("p", len(PARAM_NAMES))
    q = ca.SX.sym("q", len(INITIAL_CONDITION_NAMES))
    rolling = q[3] / p[PARAM_NAMES.index("wheel_radius_m")]
    # rig: wheels rolling freely; the report's: Delta omega_f0 = Delta omega_r0 = 0 (eq. 5.5), the same
    wheel0 = ca.if_else(p[_TYRE_WHEEL_INDEX] == 1.0, 0.0, rolling)
    fns["initial_state"] = ca.Function("vehicle_initial_state", [q, p],
                                       [ca.vertcat(q[0], q[1], q[2], q[3], 0.0, 0.0, wheel0, wheel0, 0.0)],
                                       ["q", "p"], ["x0"])
    fns["rig_step"], fns["report_step"] = rig["step"], report["step"]
    return fns


def make_step(substep_fn: ca.Function, dt_s: float, n_substeps: int, name: str = "vehicle_step") -> ca.Function:
    """A Function step(x, u, p) -> x_next doing n_substeps sub-steps of dt_s / n_substeps.

    Built with fold, so generated C code loops over one sub-step instead of unrolling it.
    """
    if n_substeps < 1 or not dt_s > 0.0:
        raise ValueError(f"need dt_s > 0 and n_substeps >= 1, got {dt_s}, {n_substeps}")
    x, u, p = ca.SX.sym("x", len(STATE_NAMES)), ca.SX.sym("u", len(INPUT_NAMES)), ca.SX.sym("p", len(PARAM_NAMES))
    fixed = ca.Function(f"{name}_substep_fixed", [x, u, p], [substep_fn(x, u, p, dt_s / n_substeps)],
                        {"cse": True})
    xm, um, pm = ca.MX.sym("x", x.shape[0]), ca.MX.sym("u", u.shape[0]), ca.MX.sym("p", p.shape[0])
    return ca.Function(name, [xm, um, pm], [fixed.fold(n_substeps)(xm, um, pm)],
                       ["x", "u", "p"], ["x_next"])


_FUNCTIONS = _build()
rhs: ca.Function = _FUNCTIONS["rhs"]
outputs: ca.Function = _FUNCTIONS["outputs"]
substep: ca.Function = _FUNCTIONS["substep"]
step: ca.Function = _FUNCTIONS["step"]
initial_state: ca.Function = _FUNCTIONS["initial_state"]


# --- numeric helpers (Python side; the FMU uses the generated C of the Functions above) ---------

def param_vector(params: VehicleParams | None = None) -> np.ndarray:
    return np.asarray((params or VehicleParams()).as_vector(), dtype=float)


def initial_state_vector(x0_m: float = 0.0, y0_m: float = 0.0, yaw0_rad: float = 0.0, vx0_mps: float = 0.0,
                         params: VehicleParams | None = None) -> np.ndarray:
    return np.asarray(initial_state([x0_m, y0_m, yaw0_rad, vx0_mps], param_vector(params))).ravel()


def outputs_dict(x: np.ndarray, params: VehicleParams | None = None) -> dict[str, float]:
    y = np.asarray(outputs(x, np.zeros(len(INPUT_NAMES)), param_vector(params))).ravel()
    return dict(zip(OUTPUT_NAMES, map(float, y)))


def _make_rhs_jac() -> ca.Function:
    x, u, p = ca.SX.sym("x", len(STATE_NAMES)), ca.SX.sym("u", len(INPUT_NAMES)), ca.SX.sym("p", len(PARAM_NAMES))
    jacs = []
    for report in (False, True):
        omega_f, omega_r = _wheel_speeds(x, _unpack(p), report)
        # the friction modes are constant within a sub-step: sign() has zero derivative here
        xdot = _dynamics(x, u, p, ca.sign(omega_f), ca.sign(omega_r), report)
        jacs.append(ca.Function("vehicle_rhs_jac", [x, u, p], [ca.jacobian(xdot, x)], ["x", "u", "p"], ["A"]))
    return _by_tyre_wheel_model("vehicle_rhs_jac", *jacs)


rhs_jac: ca.Function = _make_rhs_jac()  # rhs_jac(x, u, p) -> A = d rhs / d x (friction signs held)


def _make_axle_forces() -> ca.Function:
    x, p = ca.SX.sym("x", len(STATE_NAMES)), ca.SX.sym("p", len(PARAM_NAMES))
    fns = []
    for report in (False, True):
        frc = _forces(x, _unpack(p), report)
        fns.append(ca.Function("vehicle_axle_forces", [x, p],
                               [ca.vertcat(frc["fxf"], frc["fyf"], frc["fxr"], frc["fyr"])], ["x", "p"], ["f"]))
    return _by_tyre_wheel_model("vehicle_axle_forces", *fns)


# axle_forces(x, p) -> [Fxf, Fyf, Fxr, Fyr]: each axle's tyre forces along its wheel frame [N]
axle_forces: ca.Function = _make_axle_forces()


def axle_forces_dict(x: np.ndarray, params: VehicleParams | None = None) -> dict[str, float]:
    f = np.asarray(axle_forces(x, param_vector(params))).ravel()
    return dict(zip(("fx_front_N", "fy_front_N", "fx_rear_N", "fy_rear_N"), map(float, f)))


def rhs_jacobian(x: np.ndarray, u: np.ndarray, params: VehicleParams | None = None) -> np.ndarray:
    """d rhs / d x at (x, u) (friction signs held), as a dense array."""
    return np.asarray(rhs_jac(x, u, param_vector(params)))


def stiffest_eigenvalue(x: np.ndarray, u: np.ndarray, params: VehicleParams | None = None) -> complex:
    """Eigenvalue of rhs_jacobian with the largest modulus; |lambda| H_MAX_S must stay below 2.78."""
    eig = np.linalg.eigvals(rhs_jacobian(x, u, params))
    return complex(eig[np.argmax(np.abs(eig))])


def max_stable_substep_s(x: np.ndarray, u: np.ndarray, params: VehicleParams | None = None) -> float:
    lam = abs(stiffest_eigenvalue(x, u, params))
    return math.inf if lam == 0.0 else RK4_STABILITY_BOUND / lam
