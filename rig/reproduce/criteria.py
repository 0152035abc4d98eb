"""Shape criteria: what the report says a curve does, as a check on arrays (no runs, no files).

The report gives numbers for few of its figures; for the others it describes a shape ("the heading
changes between about 17 s and 21 s", "PID alone fails in a very early stage"). Each function here
turns one such description into a stated, checkable criterion on the arrays a run records, and
returns a :class:`Check`: whether it holds, the measured value in words, and, when it does not hold,
why. Times are in seconds, distances in metres, angles in radians unless a name says otherwise.
NaN means "not defined at this sample" (a time to zone of a road user that never reaches the zone).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Check:
    """One criterion on one run: ``ok``, the measured ``value`` (words), ``why`` it failed ("" if
    ok) and the numbers behind it (for results.json)."""
    ok: bool
    value: str
    why: str = ""
    numbers: dict = field(default_factory=dict)


def all_of(*checks: Check) -> Check:
    """Every part holds; the values joined, and the reasons of the parts that do not."""
    numbers: dict = {}
    for c in checks:
        numbers.update(c.numbers)
    return Check(all(c.ok for c in checks), "; ".join(c.value for c in checks),
                 "; ".join(c.why for c in checks if not c.ok), numbers)


def moving_median(t: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """Each sample's median over the samples within +-window_s / 2 of it (edges: what there is)."""
    lo = np.searchsorted(t, t - 0.5 * window_s, side="left")
    hi = np.searchsorted(t, t + 0.5 * window_s, side="right")
    return np.array([np.median(x[a:b]) for a, b in zip(lo, hi)])


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi)."""
    return (np.asarray(a, float) + math.pi) % (2.0 * math.pi) - math.pi


def first_time_above(t: np.ndarray, x: np.ndarray, level: float) -> float | None:
    """The first time ``|x| > level``, or None."""
    hit = np.nonzero(np.abs(np.nan_to_num(np.asarray(x, float))) > level)[0]
    return float(np.asarray(t)[hit[0]]) if len(hit) else None


def change_interval(t: np.ndarray, angle_rad: np.ndarray, threshold_rad: float,
                    baseline_s: float = 1.0) -> tuple[float, float] | None:
    """[first, last] time at which ``angle`` is more than ``threshold_rad`` away from its starting
    value (the median over the first ``baseline_s``); None when it never is."""
    t = np.asarray(t, float)
    a = np.unwrap(np.asarray(angle_rad, float))
    base = float(np.median(a[t <= t[0] + baseline_s]))
    idx = np.nonzero(np.abs(a - base) > threshold_rad)[0]
    if not len(idx):
        return None
    return float(t[idx[0]]), float(t[idx[-1]])


def heading_change_in_window(t: np.ndarray, yaw_rad: np.ndarray, window_s: tuple[float, float],
                             threshold_deg: float = 2.0, max_duration_s: float = 6.0,
                             settle_s: float = 1.0, median_s: float = 0.0) -> Check:
    """Fig. 5.17's "the heading remains relatively stable, except for a significant change between
    approximately 17 s and 21 s; after the lane change it stabilizes again": the yaw leaves
    ``threshold_deg`` about its start value only inside ``window_s`` (the change starts and ends in
    it), the change lasts at most ``max_duration_s``, and over the last ``settle_s`` of the run the
    yaw moves by less than ``threshold_deg`` (steady again). With ``median_s`` > 0 the yaw is first
    a moving median over that long (a yaw from position fixes carries their noise: at 5 m/s and
    1.5 cm per fix, 10 Hz, about +-2 deg)."""
    t = np.asarray(t, float)
    yaw = np.unwrap(np.asarray(yaw_rad, float))
    if median_s > 0.0 and len(t) > 1:
        yaw = moving_median(t, yaw, median_s)
    thr = math.radians(threshold_deg)
    span = change_interval(t, yaw, thr)
    tail = yaw[t >= t[-1] - settle_s]
    steady = bool(len(tail) and float(np.ptp(tail)) < thr)
    nums = {"yaw_change_start_s": None if span is None else span[0],
            "yaw_change_end_s": None if span is None else span[1],
            "yaw_steady_at_end": steady, "run_end_s": float(t[-1])}
    if span is None:
        return Check(False, f"the yaw never leaves +-{threshold_deg:g} deg of its start value",
                     "no heading change at all", nums)
    a, b = span
    value = (f"yaw more than {threshold_deg:g} deg off its start value from {a:.1f} s to {b:.1f} s "
             f"({b - a:.1f} s){', steady at the end' if steady else ', still changing at the end'}")
    why = []
    if not (window_s[0] <= a and b <= window_s[1]):
        why.append(f"the change ({a:.1f}-{b:.1f} s) is not within [{window_s[0]:g}, {window_s[1]:g}] s")
    if b - a > max_duration_s:
        why.append(f"it lasts {b - a:.1f} s, more than {max_duration_s:g} s")
    if not steady:
        why.append("the heading is not steady at the end")
    return Check(not why, value, "; ".join(why), nums)


def ttz_classes(ttz_ego_s: np.ndarray, ttz_vru_s: np.ndarray) -> dict[str, float]:
    """Share of samples in each of the report's time-to-zone classes (figs. 5.13, 5.15): both the
    vehicle's and the VRU's TTZ below 2 s (red), below 4 s (orange), below 6 s (blue). A NaN (the
    road user does not reach the zone on its present course) is never below a bound."""
    e = np.asarray(ttz_ego_s, float)
    v = np.asarray(ttz_vru_s, float)
    n = max(len(e), 1)
    both = lambda s: float(np.sum((np.nan_to_num(e, nan=np.inf) < s) & (np.nan_to_num(v, nan=np.inf) < s)) / n)
    return {"both_below_2s": both(2.0), "both_below_4s": both(4.0), "both_below_6s": both(6.0)}


def ttz_stays_above(ttz_ego_s: np.ndarray, ttz_vru_s: np.ndarray, name: str = "VRU") -> Check:
    """Fig. 5.13's "the TTZ correspondence ... consistently remains above 4 seconds and often exceeds
    6 seconds": no sample with both TTZs below 4 s (no red or orange point), and at least half the
    samples not both below 6 s."""
    c = ttz_classes(ttz_ego_s, ttz_vru_s)
    value = (f"{name}: both TTZ < 4 s in {100 * c['both_below_4s']:.1f} % of the samples, "
             f"< 6 s in {100 * c['both_below_6s']:.1f} %")
    why = []
    if c["both_below_4s"] > 0.0:
        why.append(f"{name}: both TTZ below 4 s in {100 * c['both_below_4s']:.1f} % of the samples "
                   f"(below 2 s: {100 * c['both_below_2s']:.1f} %)")
    if c["both_below_6s"] > 0.5:
        why.append(f"{name}: both below 6 s in more than half the samples")
    return Check(not why, value, "; ".join(why), {f"{name}_{k}": v for k, v in c.items()})


def ttz_gap_share(ttz_ego_s: np.ndarray, ttz_vru_s: np.ndarray, gap_s: float = 4.0) -> float:
    """Share of samples with |TTZ_vehicle - TTZ_VRU| > ``gap_s``; a sample where either road user
    does not reach the zone (NaN) counts as a gap larger than any bound."""
    e = np.asarray(ttz_ego_s, float)
    v = np.asarray(ttz_vru_s, float)
    gap = np.abs(e - v)
    big = np.where(np.isfinite(gap), gap > gap_s, True)
    return float(np.mean(big)) if len(big) else 0.0


def ttz_gap_mostly_above(ttz_ego_s: np.ndarray, ttz_vru_s: np.ndarray, name: str = "VRU",
                         gap_s: float = 4.0, share: float = 0.5) -> Check:
    """Fig. 5.15's "the TTZ difference between the pedestrian and the vehicle is also larger than
    4 seconds most of time": the gap exceeds ``gap_s`` in more than ``share`` of the samples."""
    s = ttz_gap_share(ttz_ego_s, ttz_vru_s, gap_s)
    value = f"{name}: TTZ gap > {gap_s:g} s in {100 * s:.1f} % of the samples"
    return Check(s > share, value, "" if s > share else f"{name}: only {100 * s:.1f} % (needs > {100 * share:g} %)",
                 {f"{name}_ttz_gap_share": s})


def deviates_and_returns(t: np.ndarray, lateral_error_m: np.ndarray, min_deviation_m: float,
                         return_tol_m: float, tail_s: float = 1.0) -> Check:
    """Figs. 4.16, 4.18: "the vehicle changes its trajectory to avoid ... while still tracking the
    desired path after passing the obstacle": the largest |lateral error from the route| is at least
    ``min_deviation_m``, and over the last ``tail_s`` of the run it is at most ``return_tol_m``."""
    t = np.asarray(t, float)
    e = np.abs(np.nan_to_num(np.asarray(lateral_error_m, float)))
    peak = float(e.max()) if len(e) else 0.0
    t_peak = float(t[int(np.argmax(e))]) if len(e) else math.nan
    end = float(e[t >= t[-1] - tail_s].max()) if len(e) else math.inf
    why = []
    if peak < min_deviation_m:
        why.append(f"it deviates at most {peak:.2f} m from the route (needs >= {min_deviation_m:g} m)")
    if end > return_tol_m:
        why.append(f"at the end it is still {end:.2f} m off the route (needs <= {return_tol_m:g} m)")
    return Check(not why, f"largest deviation {peak:.2f} m at {t_peak:.1f} s, {end:.3f} m at the end",
                 "; ".join(why), {"max_deviation_m": peak, "max_deviation_t_s": t_peak, "end_deviation_m": end})


def pid_fails_early(t: np.ndarray, lateral_error_m: np.ndarray, lane_limit_m: float, by_s: float,
                    diverged: bool) -> Check:
    """Fig. 3.10's "with the same PID controller, the tracking operation will fail in very early
    stage without the CDOB": PID alone at the delay leaves its lane (|error| > ``lane_limit_m``) or
    diverges, and it does so by ``by_s``."""
    t_out = first_time_above(t, lateral_error_m, lane_limit_m)
    nums = {"pid_left_lane_t_s": t_out, "pid_diverged": bool(diverged)}
    if t_out is None and not diverged:
        return Check(False, "PID alone stays in its lane", "PID alone does not fail", nums)
    value = (f"PID alone leaves its lane (|e| > {lane_limit_m:g} m) at {t_out:.2f} s" if t_out is not None
             else "PID alone diverges") + (", then diverges (the run ends)" if diverged and t_out is not None else "")
    ok = t_out is not None and t_out <= by_s
    return Check(ok, value, "" if ok else f"it fails only after {by_s:g} s", nums)


def crossings_below(t: np.ndarray, d: np.ndarray, level: float) -> int:
    """How often ``d`` goes from above ``level`` to at or below it (NaNs skipped)."""
    d = np.asarray(d, float)
    d = d[np.isfinite(d)]
    below = d <= level
    return int(np.sum(below[1:] & ~below[:-1]) + (1 if len(below) and below[0] else 0))


def one_closest_approach(t: np.ndarray, distance_m: np.ndarray, floor_m: float, band_m: float = 1.0) -> Check:
    """Fig. 4.19: the distance falls to one minimum and grows again, and that minimum stays above
    ``floor_m``: the curve enters the band [min, min + ``band_m``] once, and min >= ``floor_m``."""
    t = np.asarray(t, float)
    d = np.asarray(distance_m, float)
    ok_d = np.isfinite(d)
    if not ok_d.any():
        return Check(False, "no distance recorded", "no distance recorded")
    k = int(np.nanargmin(d))
    dmin, tmin = float(d[k]), float(t[k])
    n = crossings_below(t, d, dmin + band_m)
    why = []
    if dmin < floor_m:
        why.append(f"the minimum {dmin:.2f} m is below {floor_m:g} m")
    if n != 1:
        why.append(f"the distance comes within {band_m:g} m of its minimum {n} separate times")
    return Check(not why, f"minimum {dmin:.2f} m at {tmin:.2f} s; {n} approach(es) within {band_m:g} m of it",
                 "; ".join(why), {"min_distance_m": dmin, "min_distance_t_s": tmin, "approaches": n})


def time_in_window(t_s: float | None, window_s: tuple[float, float], what: str) -> Check:
    if t_s is None:
        return Check(False, f"no {what}", f"no {what}")
    ok = window_s[0] <= t_s <= window_s[1]
    return Check(ok, f"{what} at {t_s:.2f} s", "" if ok else f"{what} at {t_s:.2f} s, not in "
                 f"[{window_s[0]:g}, {window_s[1]:g}] s", {"t_s": t_s})


def lane_sequence(t: np.ndarray, offset_m: np.ndarray, lane_width_m: float,
                  start_lane: int = 0) -> list[tuple[float, int]]:
    """[(t, lane)] at every change of the decided lane (lane = round(offset / width) + start_lane),
    beginning with the first decided lane; NaN samples (before the first decision) skipped."""
    out: list[tuple[float, int]] = []
    for tt, off in zip(np.asarray(t, float), np.asarray(offset_m, float)):
        if not math.isfinite(off):
            continue
        lane = int(round(off / lane_width_m)) + start_lane
        if not out or out[-1][1] != lane:
            out.append((float(tt), lane))
    return out


def out_and_back(lanes: list[int], steps: int) -> bool:
    """Whether the lane sequence holds ``steps`` consecutive changes one way, then ``steps`` back to
    the lane it left (fig. 4.23: one down, one back up; fig. 4.24: two down, two back up)."""
    for i in range(len(lanes) - 2 * steps):
        seg = lanes[i:i + 2 * steps + 1]
        d = seg[1] - seg[0]
        if d not in (-1, 1):
            continue
        want = [seg[0] + d * k for k in range(steps + 1)] + [seg[0] + d * (steps - k) for k in range(1, steps + 1)]
        if seg == want:
            return True
    return False


def speed_profile(t: np.ndarray, v: np.ndarray, start_mps: float, hold_s: float, rise_tol_mps: float = 0.3,
                  stop_mps: float = 0.1) -> dict:
    """Numbers of a braking run's speed: how long it holds within 0.5 m/s of ``start_mps``, the
    largest rise above the lowest speed so far (a braking profile that is not monotonic), whether
    and when it stops, and the largest deceleration below and above half the start speed."""
    t = np.asarray(t, float)
    v = np.asarray(v, float)
    ok = np.isfinite(v)
    t, v = t[ok], v[ok]
    below = np.nonzero(v < start_mps - 0.5)[0]
    held = float(t[below[0]] - t[0]) if len(below) else float(t[-1] - t[0])
    rise = float(np.max(v - np.minimum.accumulate(v))) if len(v) else 0.0
    stop = np.nonzero(v <= stop_mps)[0]
    t_stop = float(t[stop[0]]) if len(stop) else None
    dv = -np.gradient(v, t) if len(v) > 2 else np.zeros_like(v)
    # a 0.25 s moving mean: the plant's speed at 100 Hz, not its noise
    k = max(1, int(round(0.25 / max(float(np.median(np.diff(t))), 1e-3)))) if len(t) > 1 else 1
    dv = np.convolve(dv, np.ones(k) / k, mode="same")
    low = v < 0.5 * start_mps
    moving = v > stop_mps
    decel_low = float(np.max(dv[low & moving])) if np.any(low & moving) else 0.0
    decel_high = float(np.max(dv[~low])) if np.any(~low) else 0.0
    return {"hold_s": held, "max_rise_mps": rise, "stop_t_s": t_stop, "final_speed_mps": float(v[-1]),
            "max_decel_low_speed_mps2": decel_low, "max_decel_high_speed_mps2": decel_high,
            "hold_ok": held >= hold_s, "monotonic": rise <= rise_tol_mps}
