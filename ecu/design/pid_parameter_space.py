"""Parameter-space design of the speed-scheduled PID path-tracking controller (seed ch. 3, eq. 3.1-3.2).

Offline design code; the ECU only reads :data:`GAIN_TABLE` (through :func:`gains_at`) and the
model functions. ``python -m ecu.design.pid_parameter_space`` runs the design and prints the new
table; ``--write`` puts it into this module (the generated block below), ``--check`` exits 1 when
the shipped table differs, ``--markdown`` prints the shipped table for the docs. Units: SI,
angles in rad, gains from metres of preview error to rad of steer. The model (eq. 3.1) is in
``ecu.design.lateral_model``, the D-stability region, the closed loop and its parameter-space
boundaries in ``ecu.design.d_stability``; both are re-exported here.

Model (eq. 3.1): linear single-track vehicle at constant speed V with linear tyres, plus the path
error kinematics at the preview distance l_s = K V (K = ``preview_time_s``, floored at
``preview_min_m``). States x = [beta, r, dpsi, y_s]: side-slip angle at the CG [rad], yaw rate
[rad/s], heading error to the path [rad], lateral deviation of the preview point from the path
tangent [m] (left positive); input delta_f [rad]; disturbance rho_ref, the path curvature [1/m]:

    beta' = -(Cf + Cr)/(m V) beta + (-1 + (Cr lr - Cf lf)/(m V^2)) r + Cf/(m V) delta_f
    r'    =  (Cr lr - Cf lf)/Iz beta - (Cf lf^2 + Cr lr^2)/(Iz V) r + Cf lf / Iz delta_f
    dpsi' =  r - V rho_ref
    y_s'  =  V beta + l_s r + V dpsi - l_s V rho_ref

Cf, Cr are per axle. The last line is y_s = y + l_s dpsi differentiated (y the CG's lateral error,
y' = V (beta + dpsi)); the seed writes the same model with the curvature entering the heading row.
G(s) = y_s / delta_f = N(s) / (s^2 D(s)) has relative degree 2 and, for l_s > 0, minimum-phase zeros.

Controller (eq. 3.2): delta_f = -C(s) y_s with the filtered PID
C(s) = Kp + Ki / s + Kd s / (tau_d s + 1). Closed-loop characteristic polynomial

    p(s) = s^2 D(s) s (tau_d s + 1) + N(s) (Kd s^2 + Kp s (tau_d s + 1) + Ki (tau_d s + 1)),

affine in (Kp, Ki) for a fixed Kd: the parameter-space approach maps the boundary of a region
Gamma of the s-plane into the (Kp, Ki) plane.

D-stability region Gamma(V) (:class:`DStabilityRegion`): every closed-loop pole s satisfies
  Re s <= -sigma(V)         sigma(V) = 1.0 1/s min(1, V / 10 m/s): above 10 m/s every mode decays
                            at least as e^-t; below, the decay is required per distance travelled
                            (e^-1 per 10 m), since the loop gain falls as V^2 and a fixed time
                            constant would need very large gains at walking pace; and
  damping >= zeta_min       zeta_min = 0.6: a sector of half-angle acos(0.6) = 53 deg about the
                            negative real axis (overshoot of a dominant pair below 10 %).
No outer circle: the chassis poles (-6.7 .. -94 1/s at 30 .. 5 m/s) and the derivative filter pole
-1/tau_d = -20 1/s are hardly moved by the loop and lie inside the sector; the 100 Hz
discretisation is checked by the controller tests. Boundaries of Gamma mapped by
:func:`boundary_curves`: the real-root boundary (s = -sigma), the complex-root boundary along
Re s = -sigma up to the sector, and along the sector ray s = rho (-zeta + j sqrt(1 - zeta^2)).

Gain scheduling in normalised gains: the loop gain of G(s) grows as V^2 / L, so the design works
with kp_n = Kp V^2 / L, ki_n = Ki V^2 / L, kd_n = Kd V^2 / L (:func:`gain_scale`), whose admissible
regions change slowly with speed; the ECU interpolates them linearly in V (:func:`gains_at`).

Design (:func:`design_gain_table`), for each scheduled speed V_i (5 .. 30 m/s):
  1. the normalised (kp_n, ki_n) plane is gridded logarithmically (``gain_min`` .. ``gain_max``,
     ``grid_points`` per axis); a point is admissible when all poles lie in Gamma at V_i and at the
     interval midpoints (V_{i-1} + V_i)/2 and (V_i + V_{i+1})/2 (at the ends +- half of the adjacent
     step), so the interpolated gains stay D-stable between table entries (tested on a 0.25 m/s grid);
  2. kd_n is one of ``kd_candidates`` (0, 0.5, 1, 2 s); the slice with the largest admissible area
     is kept (the most room for what the design does not model);
  3. the chosen point is the admissible point with the smallest gains -- the smallest
     (kp_n / kp_c)^2 + (ki_n / ki_c)^2, where (kp_c, ki_c) is the region's low-gain corner (the
     smallest admissible kp_n and the smallest admissible ki_n) -- that is still ``margin`` (10 %)
     inside: the box kp_n (1 +- margin) x ki_n (1 +- margin) is D-stable at all three speeds. Small
     gains, as the seed advises: the least actuator activity and the most delay margin the region
     allows. Even so the region forces a fast loop (gain crossover 5-11 rad/s, phase margin
     58-81 deg), whose delay margin is 0.10-0.20 s: the delay-free design alone cannot take the
     seed's 0.3 s.

The table records, per speed, the preview distance, the normalised and physical gains, the
low-gain corner, the spectral abscissa and smallest damping of the closed loop, and the delay
margin of the PID loop alone (min over the gain crossovers of phase margin / crossover frequency).
"""
from __future__ import annotations

import argparse
import pprint
import re
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ecu.design.d_stability import (SPEC, DesignSpec, DStabilityRegion, admissible_mask, boundary_curves,
                                    closed_loop_polynomial, closed_loop_poles, delay_margin_s, gain_grid,
                                    gain_scale)
from ecu.design.lateral_model import (VEHICLE, LateralVehicle, path_tracking_model, sideslip_per_curvature_m,
                                      steer_to_preview_error_tf, steer_to_yaw_rate_tf)


# ---------------------------------------------------------------------------------------------
# the design
# ---------------------------------------------------------------------------------------------
def _check_speeds(speeds) -> np.ndarray:
    v = np.asarray(speeds, dtype=float)
    if v.ndim != 1 or len(v) < 2 or np.any(v <= 0) or np.any(np.diff(v) <= 0):
        raise ValueError("scheduled speeds must be > 0 and strictly increasing (at least two)")
    return v


def robust_speeds(speeds, i: int) -> tuple[float, float, float]:
    """V_i and the interval midpoints around it (at the ends: V_i -+ half the adjacent step)."""
    v = _check_speeds(speeds)
    lo = 0.5 * (v[i - 1] + v[i]) if i > 0 else v[i] - 0.5 * (v[1] - v[0])
    hi = 0.5 * (v[i] + v[i + 1]) if i < len(v) - 1 else v[i] + 0.5 * (v[-1] - v[-2])
    return float(max(lo, 0.5 * v[i])), float(v[i]), float(hi)


def _round(x: float, digits: int = 6) -> float:
    return float(f"{x:.{digits}g}")


def _design_speed(i: int, spec: DesignSpec) -> dict:
    speeds = robust_speeds(spec.speeds_mps, i)
    v = speeds[1]
    grid = gain_grid(spec)
    kp_n, ki_n = np.meshgrid(grid, grid)

    def dstable(sp: float, kp: np.ndarray, ki: np.ndarray, kd: float) -> np.ndarray:
        sc = gain_scale(sp, spec)
        return spec.region.contains(closed_loop_poles(sp, kp * sc, ki * sc, kd * sc, spec), sp)

    best = None
    for kd_n in spec.kd_candidates:
        ok = np.ones_like(kp_n, dtype=bool)
        for sp in speeds:
            ok &= dstable(sp, kp_n, ki_n, kd_n)
        area = int(ok.sum())
        if area and (best is None or area > best[0]):
            best = (area, kd_n, ok)
    if best is None:
        raise RuntimeError(f"no D-stable (Kp, Ki) on the grid at {v} m/s for any Kd candidate")
    area, kd_n, ok = best
    kp_lo, ki_lo = float(kp_n[ok].min()), float(ki_n[ok].min())
    m = spec.margin
    cand_kp, cand_ki = kp_n[ok], ki_n[ok]
    order = np.lexsort((cand_ki, cand_kp, (cand_kp / kp_lo) ** 2 + (cand_ki / ki_lo) ** 2))
    cand_kp, cand_ki = cand_kp[order], cand_ki[order]
    chosen = None
    for start in range(0, len(cand_kp), 64):  # cheapest first; stop at the first point with margin
        kp_c, ki_c = cand_kp[start:start + 64], cand_ki[start:start + 64]
        inside = np.ones(len(kp_c), dtype=bool)
        for sp in speeds:
            for fp, fi in ((1 - m, 1 - m), (1 - m, 1 + m), (1 + m, 1 - m), (1 + m, 1 + m)):
                inside &= dstable(sp, kp_c * fp, ki_c * fi, kd_n)
        if inside.any():
            j = int(np.argmax(inside))
            chosen = (float(kp_c[j]), float(ki_c[j]))
            break
    if chosen is None:
        raise RuntimeError(f"no admissible point {m:.0%} inside the region at {v} m/s")
    sc = gain_scale(v, spec)
    kp, ki, kd = chosen[0] * sc, chosen[1] * sc, kd_n * sc
    poles = closed_loop_poles(v, kp, ki, kd, spec)
    abscissa, damping = spec.region.margin(poles)
    return {
        "speed_mps": _round(v), "preview_m": _round(spec.preview_m(v)),
        "kp_normalised": _round(chosen[0]), "ki_normalised_1ps": _round(chosen[1]),
        "kd_normalised_s": _round(kd_n),
        "kp_radpm": _round(kp), "ki_radpms": _round(ki), "kd_rads_pm": _round(kd),
        "kp_corner_normalised": _round(kp_lo), "ki_corner_normalised_1ps": _round(ki_lo),
        "admissible_grid_points": area,
        "spectral_abscissa_1ps": _round(abscissa, 4), "min_damping": _round(damping, 4),
        "delay_margin_s": _round(delay_margin_s(v, kp, ki, kd, spec), 4),
    }


def design_gain_table(spec: DesignSpec = SPEC) -> dict:
    """The gain table for ``spec`` (a JSON-like dict: the spec, then one row per speed)."""
    _check_speeds(spec.speeds_mps)
    rows = [_design_speed(i, spec) for i in range(len(spec.speeds_mps))]
    s = asdict(spec)
    return {
        "spec": {
            "preview_time_s": s["preview_time_s"], "preview_min_m": s["preview_min_m"],
            "derivative_filter_s": s["derivative_filter_s"], "sigma_1ps": spec.region.sigma_1ps,
            "zeta_min": spec.region.zeta_min, "full_decay_speed_mps": spec.region.full_decay_speed_mps, "kd_candidates_s": list(spec.kd_candidates),
            "gain_range": [spec.gain_min, spec.gain_max], "grid_points": spec.grid_points,
            "margin": spec.margin, "vehicle": s["vehicle"],
        },
        "rows": rows,
    }


# --- BEGIN GENERATED GAIN TABLE (python -m ecu.design.pid_parameter_space --write) ---
GAIN_TABLE: dict = {'spec': {'preview_time_s': 0.5,
          'preview_min_m': 2.0,
          'derivative_filter_s': 0.05,
          'sigma_1ps': 1.0,
          'zeta_min': 0.6,
          'full_decay_speed_mps': 10.0,
          'kd_candidates_s': [0.0, 0.5, 1.0, 2.0],
          'gain_range': [0.1, 300.0],
          'grid_points': 97,
          'margin': 0.1,
          'vehicle': {'mass_kg': 3000.0,
                      'yaw_inertia_kgm2': 5113.0,
                      'cornering_stiffness_front_Npr': 300000.0,
                      'cornering_stiffness_rear_Npr': 300000.0,
                      'lf_m': 2.0,
                      'lr_m': 2.0,
                      'steer_max_rad': 0.7}},
 'rows': [{'speed_mps': 5.0,
           'preview_m': 2.5,
           'kp_normalised': 5.95361,
           'ki_normalised_1ps': 5.47723,
           'kd_normalised_s': 0.0,
           'kp_radpm': 0.952578,
           'ki_radpms': 0.876356,
           'kd_rads_pm': 0.0,
           'kp_corner_normalised': 4.26482,
           'ki_corner_normalised_1ps': 3.32078,
           'admissible_grid_points': 710,
           'spectral_abscissa_1ps': -0.7341,
           'min_damping': 0.8422,
           'delay_margin_s': 0.2045},
          {'speed_mps': 7.5,
           'preview_m': 3.75,
           'kp_normalised': 9.81976,
           'ki_normalised_1ps': 12.6113,
           'kd_normalised_s': 0.5,
           'kp_radpm': 0.698294,
           'ki_radpms': 0.896805,
           'kd_rads_pm': 0.0355556,
           'kp_corner_normalised': 7.0343,
           'ki_corner_normalised_1ps': 7.64611,
           'admissible_grid_points': 442,
           'spectral_abscissa_1ps': -0.9871,
           'min_damping': 0.7767,
           'delay_margin_s': 0.1682},
          {'speed_mps': 10.0,
           'preview_m': 5.0,
           'kp_normalised': 11.6022,
           'ki_normalised_1ps': 17.6052,
           'kd_normalised_s': 0.5,
           'kp_radpm': 0.464088,
           'ki_radpms': 0.704208,
           'kd_rads_pm': 0.02,
           'kp_corner_normalised': 8.31114,
           'ki_corner_normalised_1ps': 10.6738,
           'admissible_grid_points': 318,
           'spectral_abscissa_1ps': -1.124,
           'min_damping': 0.744,
           'delay_margin_s': 0.1514},
          {'speed_mps': 12.5,
           'preview_m': 6.25,
           'kp_normalised': 12.6113,
           'ki_normalised_1ps': 19.1364,
           'kd_normalised_s': 0.5,
           'kp_radpm': 0.32285,
           'ki_radpms': 0.489892,
           'kd_rads_pm': 0.0128,
           'kp_corner_normalised': 9.81976,
           'ki_corner_normalised_1ps': 12.6113,
           'admissible_grid_points': 269,
           'spectral_abscissa_1ps': -1.167,
           'min_damping': 0.7323,
           'delay_margin_s': 0.1461},
          {'speed_mps': 15.0,
           'preview_m': 7.5,
           'kp_normalised': 13.7082,
           'ki_normalised_1ps': 19.1364,
           'kd_normalised_s': 0.5,
           'kp_radpm': 0.243702,
           'ki_radpms': 0.340203,
           'kd_rads_pm': 0.00888889,
           'kp_corner_normalised': 9.81976,
           'ki_corner_normalised_1ps': 11.6022,
           'admissible_grid_points': 226,
           'spectral_abscissa_1ps': -1.149,
           'min_damping': 0.7502,
           'delay_margin_s': 0.1405},
          {'speed_mps': 17.5,
           'preview_m': 8.75,
           'kp_normalised': 14.9005,
           'ki_normalised_1ps': 20.8008,
           'kd_normalised_s': 0.5,
           'kp_radpm': 0.194619,
           'ki_radpms': 0.271684,
           'kd_rads_pm': 0.00653061,
           'kp_corner_normalised': 10.6738,
           'ki_corner_normalised_1ps': 12.6113,
           'admissible_grid_points': 207,
           'spectral_abscissa_1ps': -1.175,
           'min_damping': 0.7489,
           'delay_margin_s': 0.1328},
          {'speed_mps': 20.0,
           'preview_m': 10.0,
           'kp_normalised': 16.1965,
           'ki_normalised_1ps': 22.61,
           'kd_normalised_s': 0.5,
           'kp_radpm': 0.161965,
           'ki_radpms': 0.2261,
           'kd_rads_pm': 0.005,
           'kp_corner_normalised': 11.6022,
           'ki_corner_normalised_1ps': 13.7082,
           'admissible_grid_points': 171,
           'spectral_abscissa_1ps': -1.197,
           'min_damping': 0.7496,
           'delay_margin_s': 0.1247},
          {'speed_mps': 22.5,
           'preview_m': 11.25,
           'kp_normalised': 17.6052,
           'ki_normalised_1ps': 24.5765,
           'kd_normalised_s': 0.5,
           'kp_radpm': 0.139103,
           'ki_radpms': 0.194185,
           'kd_rads_pm': 0.00395062,
           'kp_corner_normalised': 12.6113,
           'ki_corner_normalised_1ps': 14.9005,
           'admissible_grid_points': 147,
           'spectral_abscissa_1ps': -1.217,
           'min_damping': 0.7518,
           'delay_margin_s': 0.1163},
          {'speed_mps': 25.0,
           'preview_m': 12.5,
           'kp_normalised': 19.1364,
           'ki_normalised_1ps': 26.7141,
           'kd_normalised_s': 0.5,
           'kp_radpm': 0.122473,
           'ki_radpms': 0.17097,
           'kd_rads_pm': 0.0032,
           'kp_corner_normalised': 14.9005,
           'ki_corner_normalised_1ps': 16.1965,
           'admissible_grid_points': 121,
           'spectral_abscissa_1ps': -1.236,
           'min_damping': 0.7554,
           'delay_margin_s': 0.1078},
          {'speed_mps': 30.0,
           'preview_m': 15.0,
           'kp_normalised': 20.8008,
           'ki_normalised_1ps': 26.7141,
           'kd_normalised_s': 1.0,
           'kp_radpm': 0.0924482,
           'ki_radpms': 0.118729,
           'kd_rads_pm': 0.00444444,
           'kp_corner_normalised': 16.1965,
           'ki_corner_normalised_1ps': 17.6052,
           'admissible_grid_points': 92,
           'spectral_abscissa_1ps': -1.21,
           'min_damping': 0.6851,
           'delay_margin_s': 0.1041}]}
# --- END GENERATED GAIN TABLE ---


def gains_at(speed_mps: float, table: dict | None = None) -> tuple[float, float, float]:
    """(Kp, Ki, Kd) at ``speed_mps``: the normalised gains interpolated linearly in speed (held
    beyond the table's ends), times L / V^2 with V clamped to the table's speed range."""
    table = GAIN_TABLE if table is None else table
    rows = table["rows"]
    v = np.array([r["speed_mps"] for r in rows])
    s = min(max(float(speed_mps), float(v[0])), float(v[-1]))
    sc = table["spec"]["vehicle"]["lf_m"] + table["spec"]["vehicle"]["lr_m"]
    sc /= s * s
    return (float(np.interp(s, v, [r["kp_normalised"] for r in rows])) * sc,
            float(np.interp(s, v, [r["ki_normalised_1ps"] for r in rows])) * sc,
            float(np.interp(s, v, [r["kd_normalised_s"] for r in rows])) * sc)


def spec_from_table(table: dict | None = None) -> DesignSpec:
    """The :class:`DesignSpec` the table was made with (for the model the controllers use)."""
    table = GAIN_TABLE if table is None else table
    s = table["spec"]
    return DesignSpec(
        speeds_mps=tuple(r["speed_mps"] for r in table["rows"]), preview_time_s=s["preview_time_s"],
        preview_min_m=s["preview_min_m"], derivative_filter_s=s["derivative_filter_s"],
        region=DStabilityRegion(s["sigma_1ps"], s["zeta_min"], s["full_decay_speed_mps"]), kd_candidates=tuple(s["kd_candidates_s"]),
        gain_min=s["gain_range"][0], gain_max=s["gain_range"][1], grid_points=s["grid_points"],
        margin=s["margin"], vehicle=LateralVehicle(**s["vehicle"]))


def format_table(table: dict) -> str:
    """The table as Markdown (for docs/path_tracking.md)."""
    head = ("| V [m/s] | l_s [m] | Kp [rad/m] | Ki [rad/(m s)] | Kd [rad s/m] | normalised (kp, ki, kd) "
            "| low-gain corner (kp, ki) | max Re s [1/s] | min damping | delay margin, PID alone [s] |")
    lines = [head, "|" + "---|" * 10]
    for r in table["rows"]:
        lines.append(f"| {r['speed_mps']:g} | {r['preview_m']:g} | {r['kp_radpm']:.4g} | {r['ki_radpms']:.4g} | "
                     f"{r['kd_rads_pm']:.4g} | ({r['kp_normalised']:.4g}, {r['ki_normalised_1ps']:.4g}, "
                     f"{r['kd_normalised_s']:.3g}) | ({r['kp_corner_normalised']:.4g}, "
                     f"{r['ki_corner_normalised_1ps']:.4g}) | {r['spectral_abscissa_1ps']:.3g} | "
                     f"{r['min_damping']:.3g} | {r['delay_margin_s']:.3g} |")
    return "\n".join(lines)


_BLOCK = re.compile(r"(# --- BEGIN GENERATED GAIN TABLE[^\n]*\n)(.*?)(# --- END GENERATED GAIN TABLE ---)", re.S)


def _render(table: dict) -> str:
    return "GAIN_TABLE: dict = " + pprint.pformat(table, width=110, sort_dicts=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ecu.design.pid_parameter_space",
                                 description="Parameter-space PID design. Without options: run the design and "
                                             "print the new gain table.")
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--write", action="store_true", help="run the design and write GAIN_TABLE into this module")
    group.add_argument("--check", action="store_true", help="exit 1 when the shipped table differs from a new design")
    group.add_argument("--markdown", action="store_true", help="print the shipped table as Markdown")
    args = ap.parse_args(argv)
    if args.markdown:
        print(format_table(GAIN_TABLE))
        return 0
    table = design_gain_table(SPEC)
    if args.check:
        same = table == GAIN_TABLE
        print("gain table up to date" if same else "gain table differs from a new design; run with --write")
        return 0 if same else 1
    if args.write:
        path = Path(__file__)
        src = path.read_text()
        new, n = _BLOCK.subn(lambda mt: mt.group(1) + _render(table) + mt.group(3), src)
        if n != 1:
            print("generated block markers not found", file=sys.stderr)
            return 2
        path.write_text(new)
        print(f"wrote {len(table['rows'])} rows to {path}")
        return 0
    print(_render(table))
    return 0


# with the model (ecu.design.lateral_model) and the closed loop (ecu.design.d_stability) re-exported
__all__ = ["LateralVehicle", "VEHICLE", "path_tracking_model", "steer_to_yaw_rate_tf", "sideslip_per_curvature_m",
           "steer_to_preview_error_tf", "DStabilityRegion", "DesignSpec", "SPEC", "closed_loop_polynomial",
           "closed_loop_poles", "gain_scale", "gain_grid", "admissible_mask", "boundary_curves", "delay_margin_s",
           "robust_speeds", "design_gain_table", "GAIN_TABLE", "gains_at", "spec_from_table", "format_table", "main"]


if __name__ == "__main__":
    sys.exit(main())
