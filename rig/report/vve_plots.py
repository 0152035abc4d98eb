"""The VVE figures: real and virtual path (seed thesis fig. 5.16), yaw history (fig. 5.17), the ECU's reaction."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .plotting import (COLORS, INTERVENTION_SHADE, LEGEND_PT, MOMENT_STYLE, SMALL_PT, TITLE_PAD_PT, label_marks,
                       legend_columns, new_figure, no_data, signal_style, title)
from .read_run import MAX_VRUS_PLOTTED, RunView, Track
from .recording import WORLD
from .trajectories import draw_footprint, draw_map, rect
from .vve_run import GNSS_REAL, GNSS_VIRTUAL, FixTrack, VveView, vve_figures

QUALITY_COLORS = {"RTK_FIXED": "#2b8a3e", "RTK_FLOAT": "#f08c00"}
LOW_QUALITY_COLOR = "#d62828"     # below RTK float: DGPS, single, none
REAL_COLOR = "#7048e8"
TTC_TOP_S = 10.0                  # the TTC axis ends here; larger TTCs are not a threat
SAFE_STATE_SHADE = "#ffc9c9"
VVE_PNGS = ("vve_paths.png", "vve_yaw.png", "vve_reaction.png")


def _quality_color(q: str) -> str:
    return QUALITY_COLORS.get(q, LOW_QUALITY_COLOR)


def _square_limits(x: np.ndarray, y: np.ndarray, margin_m: float, min_ratio: float = 0.45):
    """Axis limits around the points, the shorter side at least ``min_ratio`` of the longer."""
    lo = np.array([np.nanmin(x), np.nanmin(y)]) - margin_m
    hi = np.array([np.nanmax(x), np.nanmax(y)]) + margin_m
    span = hi - lo
    need = min_ratio * span.max()
    for k in (0, 1):
        if span[k] < need:
            pad = (need - span[k]) / 2.0
            lo[k], hi[k] = lo[k] - pad, hi[k] + pad
    return (lo[0], hi[0]), (lo[1], hi[1])


def _start_arrow(ax, x: float, y: float, yaw: float, color: str, label: str, length_m: float = 6.0) -> None:
    ax.annotate("", (x + length_m * math.cos(yaw), y + length_m * math.sin(yaw)), (x, y),
                arrowprops=dict(arrowstyle="-|>", color=color, lw=1.8), zorder=8)
    ax.plot(x, y, "o", ms=7, mfc="white", mec=color, mew=2.0, zorder=8.5, label=label)


def _fix_markers(ax, tr: FixTrack, z: float = 5.0) -> None:
    colors = [_quality_color(q) for q in tr.quality]
    ax.scatter(tr.x_m, tr.y_m, s=22, c=colors, edgecolors="white", linewidths=0.6, zorder=z)


def _tick_index(track: Track, t_s: float) -> int:
    """The sample recorded at the tick ``t_s`` (the latest at or before it)."""
    return int(np.clip(np.searchsorted(track.t_s, t_s + 1e-6, side="right") - 1, 0, len(track.t_s) - 1))


def _draw_real(ax, vv: VveView, fx: dict) -> None:
    """Left of fig. 5.16: the recorded path in local ENU about the datum."""
    t, r = vv.transform, vv.real
    if r is None or len(r) == 0:
        no_data(ax, f"no GNSS fixes ({GNSS_REAL}) in this recording")
    else:
        ax.plot(r.x_m, r.y_m, color=REAL_COLOR, lw=1.8, zorder=3)
        _fix_markers(ax, r)
        _start_arrow(ax, r.x_m[0], r.y_m[0], r.yaw_rad[0], REAL_COLOR, "start")
        ax.plot(0.0, 0.0, "+", color="#222222", ms=12, mew=1.5, zorder=9)
        ax.annotate(f"datum {t.datum_lat_deg:.7f}, {t.datum_lon_deg:.7f}, {t.datum_h_m:.1f} m", (0.0, 0.0),
                    xytext=(6, -14), textcoords="offset points", fontsize=SMALL_PT, color="#222222")
        ax.annotate(f"{r.t_run_s[-1]:.1f} s", (r.x_m[-1], r.y_m[-1]), xytext=(4, 6), textcoords="offset points",
                    fontsize=SMALL_PT, color=REAL_COLOR)
        (x0, x1), (y0, y1) = _square_limits(np.r_[r.x_m, 0.0], np.r_[r.y_m, 0.0], 6.0, min_ratio=0.6)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        if "real_path_length_m" in fx:
            ax.text(0.02, 0.02, f"{len(r)} fixes, path {fx['real_path_length_m']:.2f} m", transform=ax.transAxes,
                    fontsize=SMALL_PT, color=REAL_COLOR, bbox=dict(fc="white", ec="none", alpha=0.85))
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.grid(True, alpha=0.25)
    ax.set_title("real world: the recorded path (local ENU about the datum)", fontsize=10)


def _virtual_paths(ax, view: RunView, vv: VveView) -> tuple[list, list]:
    """The virtual ego (every tick and at the fixes) and the actors; the points drawn, for the limits."""
    v, ego = vv.virtual, vv.ego
    pts_x, pts_y = [], []
    if ego is not None:
        ax.plot(ego.x_m, ego.y_m, color=COLORS["ego"], lw=1.8, zorder=3)
        pts_x.append(ego.x_m)
        pts_y.append(ego.y_m)
    if v is not None and len(v):
        ax.plot(v.x_m, v.y_m, color=COLORS["ego"], lw=0.8, ls="--", alpha=0.8, zorder=3.2)
        _fix_markers(ax, v)
        pts_x.append(v.x_m)
        pts_y.append(v.y_m)
        _start_arrow(ax, v.x_m[0], v.y_m[0], v.yaw_rad[0], COLORS["ego"], "start")
    for a in view.actors.values():
        ax.plot(a.track.x_m, a.track.y_m, color=COLORS.get(a.kind, "#555555"), lw=1.4, zorder=2)
        pts_x.append(a.track.x_m)
        pts_y.append(a.track.y_m)
    return pts_x, pts_y


def _vve_moments(vv: VveView) -> list[tuple[str, float, str]]:
    """(style key, tick, label) of the first intervention and of contact, where the run has them."""
    return [(key, ts, label) for key, ts, label in
            (("first_intervention", vv.first_intervention_t_s, "first intervention"),
             ("collision", vv.contact_tick_t_s, "contact")) if ts is not None]


def _virtual_footprints(ax, view: RunView, vv: VveView) -> None:
    ego = vv.ego
    for key, ts, label in _vve_moments(vv):
        color = MOMENT_STYLE[key]
        if ego is not None:
            j = _tick_index(ego, ts)
            corners = rect(ego.x_m[j], ego.y_m[j], ego.yaw_rad[j], *view.ego_size_m)
            draw_footprint(ax, corners, color, True, 6)
            ax.annotate(f"{label} {ts:.2f} s", corners.max(axis=0), xytext=(4, -4), textcoords="offset points",
                        fontsize=SMALL_PT, color=color, zorder=9)
        for a in view.actors.values():
            k = _tick_index(a.track, ts)
            draw_footprint(ax, rect(a.track.x_m[k], a.track.y_m[k], a.track.yaw_rad[k], a.length_m, a.width_m),
                           color, False, 6.5)


def _transform_text(vv: VveView, fx: dict) -> str:
    t = vv.transform
    text = (f"x = R(θ)·(e, n) + t,  yaw = ψ + θ\nθ = {math.degrees(t.rotation_rad):.2f}° ({t.rotation_rad:.4f} rad)\n"
            f"t = ({t.offset_x_m:.2f}, {t.offset_y_m:.2f}) m")
    if any(t.lever_arm_m):
        text += f"\nlever arm {tuple(round(c, 3) for c in t.lever_arm_m)} m"
    if "virtual_path_length_m" in fx:
        text += (f"\npath at the fixes {fx['virtual_path_length_m']:.2f} m "
                 f"(real {fx['real_path_length_m']:.2f} m)")
    return text


def _draw_virtual(ax, view: RunView, vv: VveView, fx: dict) -> None:
    """Right of fig. 5.16: the same path in the virtual world, with the map, actors and footprints."""
    draw_map(ax, view)
    pts_x, pts_y = _virtual_paths(ax, view, vv)
    _virtual_footprints(ax, view, vv)
    if pts_x:
        (x0, x1), (y0, y1) = _square_limits(np.concatenate(pts_x), np.concatenate(pts_y), 8.0, min_ratio=0.8)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
    else:
        no_data(ax, f"no virtual ego pose ({GNSS_VIRTUAL}, {WORLD}) in this recording")
    ax.text(0.02, 0.02, _transform_text(vv, fx), transform=ax.transAxes, fontsize=SMALL_PT, va="bottom", ha="left",
            zorder=10, bbox=dict(fc="white", ec="#bbbbbb", alpha=0.92))
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.grid(True, alpha=0.25)
    ax.set_title("virtual world: the same path after the rigid transform", fontsize=10)


def _paths_legend_handles(view: RunView, vv: VveView) -> list:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    r, v = vv.real, vv.virtual
    handles = [Line2D([], [], color=REAL_COLOR, lw=1.8, label=f"real path ({GNSS_REAL})"),
               Line2D([], [], color=COLORS["ego"], lw=1.8, label="virtual ego, every tick"),
               Line2D([], [], color=COLORS["ego"], lw=0.8, ls="--", label=f"virtual ego at the fixes ({GNSS_VIRTUAL})")]
    qualities = sorted({*(r.quality if r is not None else ()), *(v.quality if v is not None else ())},
                       key=lambda q: (q not in QUALITY_COLORS, q))
    handles += [Line2D([], [], marker="o", ls="none", color=_quality_color(q), label=f"fix {q}") for q in qualities]
    handles.append(Line2D([], [], marker="o", ls="none", mfc="white", mec="#444444", mew=2, label="start pose"))
    for kind in sorted({a.kind for a in view.actors.values()}):
        handles.append(Line2D([], [], color=COLORS.get(kind, "#555555"), lw=1.4, label=kind))
    if (view.scenario.get("map") or {}).get("stop_signs"):
        handles.append(Line2D([], [], marker="8", color="#c92a2a", ls="none", label="stop sign"))
    if (view.scenario.get("ego") or {}).get("route_m"):
        handles.append(Line2D([], [], color=COLORS["ego"], lw=0.8, ls=":", label="ego route (the replayed path)"))
    handles += [Patch(fc=MOMENT_STYLE[key], ec=MOMENT_STYLE[key], alpha=0.6,
                      label=f"footprints at the {label}, {ts:.2f} s") for key, ts, label in _vve_moments(vv)]
    return handles


def plot_vve_paths(view: RunView, vv: VveView, out: Path) -> Path:
    """Fig. 5.16: left the real path in the real world (ENU about the datum), right the virtual path
    in the virtual world with the map, the actors and the footprints at the first intervention and
    at contact."""
    fig = new_figure(12.0, 6.8)   # 1320 px; wider, the page shrank its text
    ax_r, ax_v = fig.subplots(1, 2, width_ratios=[1.0, 1.0])
    fx = vve_figures(view, vv)
    _draw_real(ax_r, vv, fx)
    _draw_virtual(ax_v, view, vv, fx)
    handles = _paths_legend_handles(view, vv)
    ncols = legend_columns(fig, [h.get_label() for h in handles], most=4)
    fig.legend(handles=handles, loc="outside lower center", ncols=ncols, fontsize=LEGEND_PT, frameon=False)
    fig.suptitle(title(view, "VVE: real path and virtual path"), fontsize=11)
    fig.savefig(out)
    return out


def _mark_vve_times(ax, vv: VveView, labels: bool = True) -> float:
    """Lines at the first intervention and at contact, named above the axes; returns the title pad."""
    marks = [(key, ts, label) for key, ts, label in
             (("first_intervention", vv.first_intervention_t_s, "first intervention"),
              ("collision", vv.contact_t_s, "contact")) if ts is not None]
    for key, ts, _label in marks:
        ax.axvline(ts, color=MOMENT_STYLE[key], lw=1.1, ls="--", zorder=1)
    if not labels:
        return TITLE_PAD_PT
    return label_marks(ax, [(ts, label, MOMENT_STYLE[key]) for key, ts, label in marks], _time_range(vv))


def _time_range(vv: VveView) -> tuple[float, float]:
    return 0.0, max(vv.t_end_s, 1.0)


def plot_vve_yaw(view: RunView, vv: VveView, out: Path) -> Path:
    """Fig. 5.17: the real ENU yaw (pi/2 - heading) and the virtual yaw, unwrapped, and their difference."""
    fig = new_figure(9.5, 6.0)
    ax, ax_d = fig.subplots(2, 1, sharex=True, height_ratios=[1.6, 1.0])
    r, v, ego = vv.real, vv.virtual, vv.ego
    rot_deg = math.degrees(vv.transform.rotation_rad)
    if r is None and v is None:
        no_data(ax, "no GNSS fixes in this recording")
    deg = np.degrees
    if r is not None:
        ax.plot(r.t_run_s, deg(r.yaw_rad), "o-", color=REAL_COLOR, lw=1.6, ms=4,
                label="real: ENU yaw = 90° - heading (course/heading of /gnss/world)")
        ax.plot(r.t_run_s, deg(r.yaw_rad) + rot_deg, ":", color=REAL_COLOR, lw=1.2,
                label=f"real + θ ({rot_deg:.2f}°)")
    if ego is not None:
        yaw = ego.yaw_rad
        if v is not None:   # unwrapped onto the same turn as the yaws at the fixes
            turns = np.round((np.interp(v.t_run_s[0], ego.t_s, yaw) - v.yaw_rad[0]) / (2 * math.pi))
            yaw = yaw - 2 * math.pi * turns
        ax.plot(ego.t_s, deg(yaw), color=COLORS["ego"], lw=1.0, alpha=0.8, label="virtual ego yaw, every tick (/udp/EgoState)")
    if v is not None:
        ax.plot(v.t_run_s, deg(v.yaw_rad), "s", color=COLORS["ego"], ms=5, mfc="none", mew=1.4,
                label=f"virtual yaw at the fixes ({GNSS_VIRTUAL})")
    ax.set_ylabel("yaw [deg] (unwrapped)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=LEGEND_PT, loc="center right")
    fx = vve_figures(view, vv)
    if len(vv.pairs):
        ir, iv = vv.pairs[:, 0], vv.pairs[:, 1]
        d = v.yaw_rad[iv] - r.yaw_rad[ir]
        d = vv.transform.rotation_rad + (d - vv.transform.rotation_rad + math.pi) % (2 * math.pi) - math.pi
        ax_d.plot(v.t_run_s[iv], deg(d), "o-", color="#495057", lw=1.2, ms=4, label="virtual - real, at each fix")
        ax_d.axhline(rot_deg, color="#d9480f", lw=1.0, ls="--", label=f"transform rotation θ = {rot_deg:.3f}°")
        dev = fx.get("yaw_difference_max_deviation_deg") or 0.0
        half = max(0.25, 2.0 * dev)
        ax_d.set_ylim(rot_deg - half, rot_deg + half)
        ax_d.text(0.01, 0.05, f"mean {fx['yaw_difference_mean_deg']:.3f}°, largest deviation from θ {dev:.4f}°",
                  transform=ax_d.transAxes, fontsize=SMALL_PT, bbox=dict(fc="white", ec="none", alpha=0.85))
        ax_d.legend(fontsize=LEGEND_PT, loc="upper right")
    else:
        no_data(ax_d, "no fix both sent and placed")
    pad = _mark_vve_times(ax, vv)
    _mark_vve_times(ax_d, vv, labels=False)
    ax.set_title(title(view, "VVE: yaw angle history, real and virtual"), fontsize=10, pad=pad)
    ax_d.set_ylabel("difference [deg]")
    ax_d.set_xlabel("time [s] (fix epochs in run time)")
    ax_d.grid(True, alpha=0.3)
    ax_d.set_xlim(*_time_range(vv))
    fig.savefig(out)
    return out


def _shade_reaction(ax, ax_q, view: RunView, vv: VveView) -> None:
    """The interventions on the top axes, the ECU's safe state on both."""
    for k, (a, b) in enumerate(view.interventions):
        ax.axvspan(a, b, color=INTERVENTION_SHADE, alpha=0.6, lw=0, zorder=0,
                   label="safety filter intervening" if k == 0 else None)
    for k, (a, b) in enumerate(vv.safe_state):
        for axis in (ax, ax_q):
            axis.axvspan(a, b, fc=SAFE_STATE_SHADE, ec="#c92a2a", hatch="//", alpha=0.5, lw=0, zorder=0,
                         label="ECU safe state" if k == 0 and axis is ax else None)


def _draw_ttc(ax, view: RunView, vv: VveView):
    """The time to collision to the closest VRUs on a second y axis, which it returns."""
    ax2 = ax.twinx()
    ranked = sorted(vv.ttc.items(), key=lambda kv: np.nanmin(kv[1].v) if np.isfinite(kv[1].v).any() else math.inf)
    for vid, s in ranked[:MAX_VRUS_PLOTTED]:
        kind = view.actors[vid].kind if vid in view.actors else "VRU"
        ax2.plot(s.t_s, s.v, color=COLORS.get(kind, "#333333"), lw=1.5, ls="-.", label=f"TTC to VRU {vid} ({kind})")
    ax2.set_ylim(0.0, TTC_TOP_S)
    ax2.set_ylabel(f"time to collision [s] (axis cut at {TTC_TOP_S:g} s)")
    return ax2


def _first_intervention_note(ax, ax2, vv: VveView, fx: dict) -> None:
    """The box with the TTC, the time left to contact and the command at the first intervention."""
    first, ttc = fx["first_intervention_t_s"], fx["ttc_at_first_intervention_s"]
    if first is None:
        ax.text(0.01, 0.04, "the safety filter never intervened", transform=ax.transAxes, fontsize=SMALL_PT)
        return
    text = f"first intervention t = {first:.2f} s"
    if ttc is not None:
        ax2.plot(first, ttc, "o", color=MOMENT_STYLE["first_intervention"], ms=7, zorder=9)
        text += f"\nTTC to VRU {fx['ttc_vru_id']}: {ttc:.2f} s"
    if fx["time_before_contact_s"] is not None:
        text += f"\ncontact at t = {fx['contact_t_s']:.2f} s, {fx['time_before_contact_s']:.2f} s later"
    a_cmd = fx["accel_cmd_at_first_intervention_mps2"]
    if a_cmd is not None:
        text += f"\ncommand {a_cmd:.2f} m/s^2 (nominal {fx['accel_nominal_at_first_intervention_mps2'] or math.nan:.2f})"
    anchor = (first, ttc if ttc is not None and ttc < TTC_TOP_S else 0.5 * TTC_TOP_S)
    left = first > 0.6 * max(vv.t_end_s, 1.0)
    ax2.annotate(text, anchor, xytext=(-12 if left else 12, 24), textcoords="offset points", fontsize=SMALL_PT,
                 ha="right" if left else "left", color=MOMENT_STYLE["first_intervention"], zorder=10,
                 bbox=dict(fc="white", ec=MOMENT_STYLE["first_intervention"], alpha=0.92),
                 arrowprops=dict(arrowstyle="-", color=MOMENT_STYLE["first_intervention"], lw=0.8))


def _draw_fix_qualities(ax, ax_q, vv: VveView) -> None:
    """When the car's receiver sent each fix and when the world placed it, and the VVE events."""
    rows = [(1.0, "sent", vv.real), (0.0, "placed", vv.virtual)]
    for y, _name, tr in rows:
        if tr is not None and len(tr):
            ax_q.scatter(tr.t_rec_s, np.full(len(tr), y), c=[_quality_color(q) for q in tr.quality], s=30,
                         marker="s", edgecolors="none", zorder=3)
    for t_ev, e in vv.events:
        name = e.get("event", "")
        color = "#c92a2a" if name in ("rtk_fix_lost", "safe_state_entered") else "#2b8a3e"
        for axis in (ax, ax_q):
            axis.axvline(t_ev, color=color, lw=1.0, ls=":", zorder=2)
        ax_q.annotate(name.replace("_", " "), (t_ev, 0.5), xytext=(2, 0), textcoords="offset points", fontsize=SMALL_PT,
                      color=color, rotation=90, va="center", ha="left")
    ax_q.set_yticks([0.0, 1.0], ["placed (world)", "sent (car)"])
    ax_q.set_ylim(-0.6, 1.6)
    ax_q.set_ylabel("GNSS fix", fontsize=SMALL_PT)
    ax_q.grid(True, axis="x", alpha=0.3)
    ax_q.set_xlabel("time [s]")
    ax_q.set_xlim(*_time_range(vv))


def _reaction_legend(fig, ax, ax2, vv: VveView) -> None:
    from matplotlib.lines import Line2D
    qualities = sorted({*(vv.real.quality if vv.real else ()), *(vv.virtual.quality if vv.virtual else ())},
                       key=lambda q: (q not in QUALITY_COLORS, q))
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    hq = [Line2D([], [], marker="s", ls="none", color=_quality_color(q), label=f"fix {q}") for q in qualities]
    if vv.events:
        hq.append(Line2D([], [], color="#c92a2a", ls=":", label="RTK fix lost / safe state entered"))
    labels = l1 + l2 + [h.get_label() for h in hq]
    fig.legend(h1 + h2 + hq, labels, loc="outside lower center", ncols=legend_columns(fig, labels),
               fontsize=LEGEND_PT, frameon=False)


def plot_vve_reaction(view: RunView, vv: VveView, out: Path) -> Path:
    """When the ECU first braked against the time to collision, with the fix qualities and the
    RTK-fix and safe-state events."""
    fig = new_figure(10.0, 5.6)
    ax, ax_q = fig.subplots(2, 1, sharex=True, height_ratios=[3.4, 1.0])
    fx = vve_figures(view, vv)
    _shade_reaction(ax, ax_q, view, vv)
    if not vv.accel:
        no_data(ax, "no ECU acceleration command in this recording")
    for s in vv.accel:
        ax.plot(s.t_s, s.v, label=f"{s.label}  [{s.source}]", **signal_style(s.label))
    ax.set_ylabel("acceleration [m/s^2]")
    ax.grid(True, alpha=0.3)
    ax2 = _draw_ttc(ax, view, vv)
    pad = _mark_vve_times(ax, vv)
    _mark_vve_times(ax_q, vv, labels=False)
    _first_intervention_note(ax, ax2, vv, fx)
    _draw_fix_qualities(ax, ax_q, vv)
    _reaction_legend(fig, ax, ax2, vv)
    ax.set_title(title(view, "VVE: the ECU's reaction against the time to collision"), fontsize=10, pad=pad)
    fig.savefig(out)
    return out
