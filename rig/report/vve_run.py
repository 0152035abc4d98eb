"""A VVE replay run read back: the fixes as the car sent them and as the world placed them, and its numbers.

The real path is the reference point in the local ENU frame about the run's datum, from the fixes as
the car's receiver sent them (/gnss/world: lat/lon/height, course, heading), with the heading chosen as
the receivers choose it (virtual_env.gnss_pose: true heading, else the course over ground above 1 m/s,
else the bearing from the previous fix, else the last one)::

    (e, n)  = geodetic2enu(lat, lon, h; datum) - R(psi) (lx, ly)       psi = pi/2 - heading

The virtual path is each fix as the world placed it (/world/gnss_fix), x = R(theta) (e, n) + t,
yaw = psi + theta, and the world's ego pose of every tick. The transform is rigid, so the two paths
have the same length and the yaws differ by the constant theta: the report checks both.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable

import numpy as np

from .read_run import RunView, Track
from .recording import WORLD, Recording, Series, intervals, number, series_of

if TYPE_CHECKING:
    from virtual_env.frame_transform import FrameTransform

GNSS_REAL = "/gnss/world"         # the fixes as sent to the world: NMEA text and its decoded fields
GNSS_VIRTUAL = "/world/gnss_fix"  # each fix as the world placed it in the virtual world
VVE_EVENTS = ("rtk_fix_lost", "rtk_fix_regained", "safe_state_entered", "safe_state_recovered")


@dataclass
class FixTrack:
    """Poses at the GNSS fixes: ``t_run_s`` the fix epoch in run time, ``t_utc_s`` its UTC time of
    day, ``x_m``/``y_m`` (ENU east/north for the real path, map x/y for the virtual), ``yaw_rad``
    unwrapped (counter-clockwise from +x), quality and heading source names;
    ``t_rec_s`` when it was recorded (sent by the car, or placed by the world)."""
    t_run_s: np.ndarray
    t_utc_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    quality: list[str]
    heading_source: list[str]
    source: str
    t_rec_s: np.ndarray

    def __len__(self) -> int:
        return len(self.t_run_s)


def _path_length_m(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.sum(np.hypot(np.diff(x), np.diff(y)))) if len(x) > 1 else 0.0


@dataclass
class VveView:
    options: dict                   # config.json's options.vve (trace, segment, transform)
    summary: dict                   # summary.json's vve section ({} for a run that did not finish)
    transform: FrameTransform       # the run's, from options.vve
    real: FixTrack | None           # reference point in ENU about the datum; yaw = pi/2 - heading
    virtual: FixTrack | None        # /world/gnss_fix, map frame
    pairs: np.ndarray               # (k, 2) indices [real, virtual] of the same fix (by UTC time)
    ego: Track | None               # the world's ego pose at every tick
    ttc: dict[int, Series]          # /telemetry/world vru<ID>_ttc_s
    accel: list[Series]             # nominal, command
    safe_state: list[tuple[float, float]]
    events: list[tuple[float, dict]]
    first_intervention_t_s: float | None
    contact_t_s: float | None
    contact_tick_t_s: float | None  # the world tick of the collision event
    contact_with: int | None
    t_end_s: float


def _vve_options(view: RunView) -> dict | None:
    vve = (view.config.get("options") or {}).get("vve")
    if isinstance(vve, dict) and vve.get("transform"):
        return vve
    s = (view.summary or {}).get("vve")
    return s if isinstance(s, dict) and s.get("transform") else None


def _real_fixes(rec: Recording, transform: FrameTransform, t0_utc_s: float | None, heading0_rad: float | None) -> FixTrack | None:
    """/gnss/world as the real path (see the section comment); repeated or older epochs skipped, as
    the receivers skip them."""
    from transport.gnss_fix import FixQuality, GnssFix
    from virtual_env.frame_transform import geodetic_to_enu, select_heading
    from virtual_env.gnss_pose import tod_difference_s
    fixes, sent_at = [], []
    for t, m in rec.messages(GNSS_REAL):
        try:
            q = FixQuality[str(m.get("quality"))]
            opt = lambda k: None if m.get(k) is None else float(m[k])
            fix = GnssFix(float(m["t_s"]), float(m["lat_deg"]), float(m["lon_deg"]), opt("height_m"), q,
                          opt("speed_mps"), opt("course_deg"), opt("heading_deg"))
        except (KeyError, TypeError, ValueError):
            continue
        if fixes and tod_difference_s(fix.t_s, fixes[-1].t_s) <= 0.0:
            continue
        fixes.append(fix)
        sent_at.append(t)
    if not fixes:
        return None
    if t0_utc_s is None:   # no config: the first fix was sent at its epoch
        t0_utc_s = fixes[0].t_s - sent_at[0]
    heading = heading0_rad
    headings, sources = [], []
    prev = None
    for f in fixes:
        est = select_heading(f, prev, min_speed_mps=1.0)
        if est.heading_rad is not None:
            heading = est.heading_rad
        headings.append(math.nan if heading is None else heading)
        sources.append(est.source)
        prev = f
    hd = np.array(headings)
    if np.isnan(hd).any() and np.isfinite(hd).any():   # no start heading given: the first one known
        hd[np.isnan(hd)] = hd[np.isfinite(hd)][0]
    psi = np.unwrap(math.pi / 2.0 - hd) if np.isfinite(hd).all() else math.pi / 2.0 - hd
    lat = np.array([f.lat_deg for f in fixes])
    lon = np.array([f.lon_deg for f in fixes])
    h = np.array([transform.datum_h_m if f.height_m is None else f.height_m for f in fixes])
    e, n, _ = geodetic_to_enu(lat, lon, h, transform.datum_lat_deg, transform.datum_lon_deg, transform.datum_h_m)
    lx, ly = transform.lever_arm_m[0], transform.lever_arm_m[1]
    c, s = np.cos(np.nan_to_num(psi)), np.sin(np.nan_to_num(psi))
    e_r, n_r = np.asarray(e) - (c * lx - s * ly), np.asarray(n) - (s * lx + c * ly)
    t_utc = np.array([f.t_s for f in fixes])
    t_run = np.array([tod_difference_s(t, t0_utc_s) for t in t_utc])
    return FixTrack(t_run, t_utc, e_r, n_r, psi, [f.quality.name for f in fixes], sources, GNSS_REAL,
                    np.array(sent_at))


def _virtual_fixes(rec: Recording, t0_utc_s: float | None) -> FixTrack | None:
    from virtual_env.gnss_pose import tod_difference_s
    rows = []
    for t, m in rec.messages(GNSS_VIRTUAL):
        vals = [number(m.get(k)) for k in ("t_fix_utc_s", "x_m", "y_m", "yaw_rad")]
        if all(math.isfinite(v) for v in vals):
            rows.append((t, *vals, str(m.get("quality", "?")), str(m.get("heading_source", "?"))))
    if not rows:
        return None
    if t0_utc_s is None:
        t0_utc_s = rows[0][1] - rows[0][0]
    t_utc = np.array([r[1] for r in rows])
    return FixTrack(np.array([tod_difference_s(t, t0_utc_s) for t in t_utc]), t_utc,
                    np.array([r[2] for r in rows]), np.array([r[3] for r in rows]),
                    np.unwrap(np.array([r[4] for r in rows])), [r[5] for r in rows], [r[6] for r in rows],
                    GNSS_VIRTUAL, np.array([r[0] for r in rows]))


def _world_ego_track(rec: Recording) -> Track | None:
    """The world's ego pose per tick: x/y from /telemetry/world, yaw from /udp/EgoState at the same
    time (in VVE mode the world and the ECU track the same fixes with the same code)."""
    rows = [(t, number(m.get("ego_x_m")), number(m.get("ego_y_m")), number(m.get("ego_speed_mps")))
            for t, m in rec.messages(WORLD)]
    rows = [r for r in rows if math.isfinite(r[1]) and math.isfinite(r[2])]
    yaw_rows = [(t, number(m.get("yaw_rad"))) for t, m in rec.messages("/udp/EgoState")]
    yaw_rows = [r for r in yaw_rows if math.isfinite(r[1])]
    if not rows or not yaw_rows:
        return None
    a = np.array(rows, dtype=float)
    ty = np.array(yaw_rows, dtype=float)
    yaw = np.interp(a[:, 0], ty[:, 0], np.unwrap(ty[:, 1]))
    return Track(a[:, 0], a[:, 1], a[:, 2], yaw, a[:, 3], source=f"{WORLD} ego_x_m/ego_y_m, /udp/EgoState yaw_rad")


def load_vve(view: RunView) -> VveView | None:
    """The VVE part of a run, or None for a run that is not a VVE run."""
    opts = _vve_options(view)
    if opts is None:
        return None
    from virtual_env.frame_transform import transform_from_options
    rec = view.recording
    transform = transform_from_options(opts)
    t0 = number(opts.get("utc_tod_at_start_s"))
    t0 = t0 if math.isfinite(t0) else None
    h0 = number(opts.get("start_heading_rad"))
    real = _real_fixes(rec, transform, t0, h0 if math.isfinite(h0) else None)
    virtual = _virtual_fixes(rec, t0)
    pairs = np.zeros((0, 2), dtype=int)
    if real is not None and virtual is not None:
        at = {round(float(t), 3): k for k, t in enumerate(virtual.t_utc_s)}
        pairs = np.array([(i, at[round(float(t), 3)]) for i, t in enumerate(real.t_utc_s)
                          if round(float(t), 3) in at], dtype=int).reshape(-1, 2)
    msgs = rec.messages(WORLD)
    keys = set().union(*(d.keys() for _, d in msgs)) if msgs else set()
    ttc = {}
    for vid in sorted(int(m.group(1)) for m in (re.fullmatch(r"vru(\d+)_ttc_s", k) for k in keys) if m):
        s = series_of(rec, f"VRU {vid}", ((WORLD, f"vru{vid}_ttc_s"),))
        if s is not None:
            ttc[vid] = s
    vs = (view.summary or {}).get("vve") or {}
    first = number(vs.get("first_intervention_t_s"))
    if not math.isfinite(first):
        first = next((m.t_s for m in view.moments if m.key == "first_intervention"), math.nan)
    collision = next(((t, e) for t, e in view.events if e.get("event") == "collision"), None)
    contact = number(vs.get("contact_t_s"))
    if not math.isfinite(contact) and collision is not None:
        contact = number((collision[1].get("detail") or {}).get("t_s"))
        if not math.isfinite(contact):
            contact = collision[0]
    with_id = (collision[1].get("detail") or {}).get("actor_id") if collision is not None else None
    safe = series_of(rec, "ECU safe state", (("/telemetry/ecu", "safe_state"),))
    return VveView(options=opts, summary=vs, transform=transform, real=real, virtual=virtual, pairs=pairs,
                   ego=_world_ego_track(rec), ttc=ttc,
                   accel=[s for s in view.acceleration if not s.label.startswith("actual")],
                   safe_state=intervals(safe),
                   events=[(t, e) for t, e in view.events if e.get("event") in VVE_EVENTS],
                   first_intervention_t_s=first if math.isfinite(first) else None,
                   contact_t_s=contact if math.isfinite(contact) else None,
                   contact_tick_t_s=None if collision is None else float(collision[0]),
                   contact_with=with_id if isinstance(with_id, int) else None, t_end_s=rec.t_end_s)


def _sample_at(s: Series, t_s: float, tol_s: float = 0.006) -> float | None:
    """The value of the sample recorded at ``t_s`` (the nearest within ``tol_s``), None if there is none."""
    if len(s.t_s) == 0:
        return None
    k = int(np.argmin(np.abs(s.t_s - t_s)))
    if abs(s.t_s[k] - t_s) > tol_s or not math.isfinite(s.v[k]):
        return None
    return float(s.v[k])


def _counts(names: Iterable[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for n in names:
        out[n] = out.get(n, 0) + 1
    return out


def vve_figures(view: RunView, vv: VveView) -> dict:
    """The VVE numbers of report.json (``vve``) and of the page's VVE table."""
    t = vv.transform
    first, contact = vv.first_intervention_t_s, vv.contact_t_s
    ttc_by_vru = {vid: (None if first is None else _sample_at(s, first)) for vid, s in vv.ttc.items()}
    finite = {vid: v for vid, v in ttc_by_vru.items() if v is not None}
    # the VRU the ECU reacted to: the one it is about to meet, else the one with the shortest TTC
    vid = vv.contact_with if vv.contact_with in finite else min(finite, key=finite.get, default=None)
    acc = {s.label.split()[0]: s for s in vv.accel}
    at_first = lambda label: None if first is None or label not in acc else _sample_at(acc[label], first)
    cmd = acc.get("command")
    out = {
        "mode": vv.options.get("mode", vv.summary.get("mode")),
        "trace": vv.options.get("trace", vv.summary.get("trace")),
        "segment_start_s": vv.options.get("segment_start_s", vv.summary.get("segment_start_s")),
        "utc_tod_at_start_s": vv.options.get("utc_tod_at_start_s"),
        "transform": {"datum_lat_deg": t.datum_lat_deg, "datum_lon_deg": t.datum_lon_deg, "datum_h_m": t.datum_h_m,
                      "rotation_rad": t.rotation_rad, "rotation_deg": math.degrees(t.rotation_rad),
                      "offset_x_m": t.offset_x_m, "offset_y_m": t.offset_y_m, "lever_arm_m": list(t.lever_arm_m)},
        "actors_moved": vv.options.get("actors_moved", vv.summary.get("actors_moved")),
        "fixes_sent": len(vv.real) if vv.real is not None else 0,
        "fixes_placed": len(vv.virtual) if vv.virtual is not None else 0,
        "quality_sent": _counts(vv.real.quality) if vv.real is not None else {},
        "quality_placed": _counts(vv.virtual.quality) if vv.virtual is not None else {},
        "heading_sources": _counts(vv.virtual.heading_source) if vv.virtual is not None else {},
        "first_intervention_t_s": first,
        "contact_t_s": contact,
        "contact_with": vv.contact_with,
        "time_before_contact_s": None if first is None or contact is None else contact - first,
        "ttc_vru_id": vid,
        "ttc_at_first_intervention_s": None if vid is None else finite[vid],
        "ttc_at_first_intervention_by_vru_s": {str(k): v for k, v in ttc_by_vru.items()},
        "min_ttc_s": {str(k): (float(np.nanmin(s.v)) if np.isfinite(s.v).any() else None) for k, s in vv.ttc.items()},
        "accel_cmd_at_first_intervention_mps2": at_first("command"),
        "accel_nominal_at_first_intervention_mps2": at_first("nominal"),
        "min_accel_cmd_mps2": float(np.nanmin(cmd.v)) if cmd is not None and np.isfinite(cmd.v).any() else None,
        "events": [{"t_s": t_ev, "event": e.get("event"), "detail": e.get("detail", {})} for t_ev, e in vv.events],
        "finding": vv.summary.get("finding"),
    }
    if len(vv.pairs) >= 2:
        r, v = vv.real, vv.virtual
        ir, iv = vv.pairs[:, 0], vv.pairs[:, 1]
        lr, lv = _path_length_m(r.x_m[ir], r.y_m[ir]), _path_length_m(v.x_m[iv], v.y_m[iv])
        d = v.yaw_rad[iv] - r.yaw_rad[ir]
        rot = t.rotation_rad
        d = rot + (d - rot + math.pi) % (2.0 * math.pi) - math.pi   # the same turn, whatever the unwrapping
        dev = np.degrees(np.abs(d - rot))
        out.update({
            "fixes_paired": len(vv.pairs),
            "real_path_length_m": lr, "virtual_path_length_m": lv,
            "path_length_difference_pct": 100.0 * abs(lv - lr) / lr if lr > 0 else None,
            "yaw_difference_mean_deg": float(np.degrees(np.nanmean(d))),
            "yaw_difference_max_deviation_deg": float(np.nanmax(dev)) if np.isfinite(dev).any() else None,
        })
    return out
