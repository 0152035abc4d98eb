"""The bird's-eye view: map, paths, conflict zones and footprints at the key moments, with a zoom."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .plotting import COLORS, LEGEND_PT, MOMENT_STYLE, SMALL_PT, new_figure, no_data, title
from .read_run import Moment, RunView, conflict_zones

ZOOM_HALF_M = 12.0
FIG_W_IN = 11.0   # 1210 px: the page shows it at its own size


def rect(x, y, yaw, length, width) -> np.ndarray:
    """Corners (4, 2) of an oriented rectangle: front-left, rear-left, rear-right, front-right."""
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[length / 2, width / 2], [-length / 2, width / 2], [-length / 2, -width / 2],
                      [length / 2, -width / 2]])
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def _closest_points(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The closest pair of points of two disjoint convex polygons (vertex against edge, both ways)."""
    best = (math.inf, a[0], b[0])
    for p_set, q_set, swap in ((a, b, False), (b, a, True)):
        for p in p_set:
            for i in range(len(q_set)):
                q0, q1 = q_set[i], q_set[(i + 1) % len(q_set)]
                e = q1 - q0
                t = float(np.clip(np.dot(p - q0, e) / max(np.dot(e, e), 1e-12), 0.0, 1.0))
                q = q0 + t * e
                d = float(np.hypot(*(p - q)))
                if d < best[0]:
                    best = (d, q, p) if swap else (d, p, q)
    return best[1], best[2]


def draw_map(ax, view: RunView) -> None:
    from matplotlib.patches import Polygon, Rectangle
    m = view.scenario.get("map") or {}
    for lane in m.get("lanes") or ():
        pts = np.asarray(lane.get("centerline_m") or [], dtype=float)
        w = float(lane.get("width_m") or 3.5)
        for p, q in zip(pts[:-1], pts[1:]):
            d = q - p
            n = np.array([-d[1], d[0]]) / max(np.hypot(*d), 1e-9) * w / 2
            ax.add_patch(Polygon([p + n, q + n, q - n, p - n], closed=True, fc="#ececec", ec="none", zorder=0))
        if len(pts):
            ax.plot(pts[:, 0], pts[:, 1], color="#c8c8c8", lw=0.7, ls=(0, (6, 6)), zorder=0.5)
    for inter in m.get("intersections") or ():
        (cx, cy), (sx, sy) = inter["center_m"], inter["size_m"]
        ax.add_patch(Rectangle((cx - sx / 2, cy - sy / 2), sx, sy, fc="#ececec", ec="none", zorder=0))
    signs = [s["position_m"] for s in m.get("stop_signs") or ()]
    if signs:
        ax.plot(*np.array(signs).T, "8", color="#c92a2a", ms=7, ls="none", label="stop sign", zorder=3)
    route = np.asarray((view.scenario.get("ego") or {}).get("route_m") or [], dtype=float)
    if len(route):
        ax.plot(route[:, 0], route[:, 1], color=COLORS["ego"], lw=0.8, ls=":", alpha=0.7, label="ego route", zorder=1)


def draw_footprint(ax, corners: np.ndarray, color: str, filled: bool, z: float) -> None:
    from matplotlib.patches import Polygon
    if filled:
        ax.add_patch(Polygon(corners, closed=True, fc=color, ec="none", alpha=0.35, zorder=z - 0.1))
    ax.add_patch(Polygon(corners, closed=True, fc="none", ec=color, lw=1.3, zorder=z))
    front = (corners[0] + corners[3]) / 2
    centre = corners.mean(axis=0)
    ax.plot([centre[0], front[0]], [centre[1], front[1]], color=color, lw=1.0, zorder=z)


def _moment_poses(view: RunView, m: Moment):
    """(ego footprint or None, [(actor, footprint)]) at a moment, paired as the world pairs them;
    footprints as (x_m, y_m, yaw_rad, length_m, width_m)."""
    ego = None
    if view.ego is not None:
        j = view.ego.index_for_world_tick(m.t_s)
        ego = (view.ego.x_m[j], view.ego.y_m[j], view.ego.yaw_rad[j], *view.ego_size_m)
    acts = []
    for a in view.actors.values():
        tr = a.track
        k = int(np.clip(np.searchsorted(tr.t_s, m.t_s - 1e-6), 0, len(tr.t_s) - 1))
        acts.append((a, (tr.x_m[k], tr.y_m[k], tr.yaw_rad[k], a.length_m, a.width_m)))
    return ego, acts


def _figure_and_axes(view: RunView, allp: np.ndarray):
    """(figure, overview axes, zoom axes or None, lower-left, upper-right limits of the overview)."""
    lo, hi = allp.min(axis=0) - 6.0, allp.max(axis=0) + 6.0
    span = hi - lo
    wide = span[0] > 2.0 * span[1]
    if wide:   # a long straight run: keep the view readable, at least a fifth as high as wide
        pad = max(span[0] / 5.0 - span[1], 0.0) / 2.0
        lo[1], hi[1] = lo[1] - pad, hi[1] + pad
    # the zoom only where there are actors to come close to; stacked under a wide overview
    if not view.actors:
        fig = new_figure(FIG_W_IN, 5.0 if wide else 8.0)
        ax_all, ax_zoom = fig.add_subplot(), None
    elif wide:
        fig = new_figure(FIG_W_IN, 10.0)
        ax_all, ax_zoom = fig.subplots(2, 1, height_ratios=[1.0, 2.0])
    else:
        fig = new_figure(FIG_W_IN, 7.0)
        ax_all, ax_zoom = fig.subplots(1, 2, width_ratios=[1.0, 1.15])
    return fig, ax_all, ax_zoom, lo, hi


def _focus(view: RunView, allp: np.ndarray):
    """The zoom's moment (collision, else minimum distance, else the first intervention), its centre,
    and (ego point, VRU point, distance) of the closest footprints then, or None."""
    from virtual_env.geometry import Footprint, footprint_distance_m
    focus = next((m for key in ("collision", "min_distance", "first_intervention", "first_brake")
                  for m in view.moments if m.key == key), view.moments[-1] if view.moments else None)
    centre = allp.mean(axis=0)
    closest = None
    if focus is not None:
        ego_f, acts = _moment_poses(view, focus)
        if ego_f is not None:
            centre = np.array(ego_f[:2])
            vrus = [(footprint_distance_m(Footprint(*ego_f), Footprint(*f)), f) for a, f in acts if a.is_vru]
            if vrus:
                d, f = min(vrus, key=lambda df: df[0])
                centre = (np.array(ego_f[:2]) + np.array(f[:2])) / 2
                closest = (*_closest_points(rect(*ego_f), rect(*f)), d)
    return focus, centre, closest


def _zone_kind(view: RunView, aid: int) -> str:
    """The kind of VRU a conflict zone belongs to: its colour, on the map and in the legend."""
    return view.actors[aid].kind if aid in view.actors else "bicyclist"


def _draw_run(ax, view: RunView, zones: dict, zoomed: bool) -> None:
    """Map, conflict zones, paths and the footprints at every key moment."""
    from matplotlib.patches import Circle
    draw_map(ax, view)
    for aid, (zx, zy, r) in zones.items():
        ax.add_patch(Circle((zx, zy), r, fc="none", ec=COLORS.get(_zone_kind(view, aid), "#555555"), ls="--", lw=1.0,
                            zorder=1.5))
    if view.ego is not None:
        ax.plot(view.ego.x_m, view.ego.y_m, color=COLORS["ego"], lw=1.8, zorder=2)
    for a in view.actors.values():
        ax.plot(a.track.x_m, a.track.y_m, color=COLORS.get(a.kind, "#555555"), lw=1.4, zorder=2)
    for m in view.moments:
        color = MOMENT_STYLE[m.key]
        ego_f, acts = _moment_poses(view, m)
        if ego_f is not None:
            ego_c = rect(*ego_f)
            draw_footprint(ax, ego_c, color, True, 4)
            if not zoomed:
                ax.annotate(f"{m.t_s:.2f} s", ego_c.max(axis=0), xytext=(3, -8), textcoords="offset points",
                            fontsize=SMALL_PT, color=color, zorder=7, clip_on=True)
        for a, f in acts:
            draw_footprint(ax, rect(*f), color, False, 4.5)


def _frame_zoom(ax, focus: Moment | None, centre: np.ndarray, closest) -> None:
    """The zoom's distance (or contact) mark, limits and title."""
    if closest is not None:
        p, q, d = closest
        if d > 0.0:
            ax.plot([p[0], q[0]], [p[1], q[1]], color=MOMENT_STYLE[focus.key], lw=1.2, ls=":", zorder=6)
            ax.annotate(f"{d:.2f} m", (q + p) / 2, xytext=(8, -4), textcoords="offset points", fontsize=9,
                        color=MOMENT_STYLE[focus.key], zorder=7)
        else:
            ax.annotate("contact", centre, xytext=(28, 6), textcoords="offset points", fontsize=9,
                        color=MOMENT_STYLE[focus.key], zorder=7, fontweight="bold")
    ax.set_xlim(centre[0] - ZOOM_HALF_M, centre[0] + ZOOM_HALF_M)
    ax.set_ylim(centre[1] - ZOOM_HALF_M, centre[1] + ZOOM_HALF_M)
    ax.set_title(f"zoom on the {focus.name}" if focus else "zoom", fontsize=10)


def _legend_handles(view: RunView, zones: dict) -> list:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    handles = [Line2D([], [], color=COLORS["ego"], lw=1.8, label="ego")]
    for kind in sorted({a.kind for a in view.actors.values()}):
        handles.append(Line2D([], [], color=COLORS.get(kind, "#555555"), lw=1.4, label=kind))
    kinds = sorted({_zone_kind(view, aid) for aid in zones})
    for kind in kinds:   # drawn as on the map: dashed, in the colour of the VRU's kind
        handles.append(Line2D([], [], color=COLORS.get(kind, "#555555"), ls="--", lw=1.0,
                              label="conflict zone" if len(kinds) == 1 else f"conflict zone ({kind})"))
    if (view.scenario.get("map") or {}).get("stop_signs"):
        handles.append(Line2D([], [], marker="8", color="#c92a2a", ls="none", label="stop sign"))
    handles.append(Line2D([], [], color=COLORS["ego"], lw=0.8, ls=":", label="ego route"))
    handles += [Patch(fc=MOMENT_STYLE[m.key], ec=MOMENT_STYLE[m.key], alpha=0.6, label=m.label) for m in view.moments]
    handles.append(Patch(fc="none", ec="#333333", label="footprints: ego filled, actors outlined"))
    return handles


def plot_trajectories(view: RunView, out: Path) -> Path:
    zones = conflict_zones(view.config)
    pts = []
    if view.ego is not None:
        pts.append(np.c_[view.ego.x_m, view.ego.y_m])
    for a in view.actors.values():
        pts.append(np.c_[a.track.x_m, a.track.y_m])
    if not pts:
        fig = new_figure(9.0, 4.0)
        no_data(fig.add_subplot(), "no poses in this recording")
        fig.savefig(out)
        return out
    allp = np.vstack(pts)
    fig, ax_all, ax_zoom, lo, hi = _figure_and_axes(view, allp)
    focus, centre, closest = _focus(view, allp)
    for ax, zoomed in ((ax_all, False), (ax_zoom, True)) if ax_zoom is not None else ((ax_all, False),):
        _draw_run(ax, view, zones, zoomed)
        if zoomed:
            _frame_zoom(ax, focus, centre, closest)
        else:
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_title(title(view, "bird's-eye view"), fontsize=10)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x (east) [m]")
        ax.set_ylabel("y (north) [m]")
        ax.grid(True, alpha=0.25)
    # below the axes: to the right it made the image wider than the page, which shrank every text
    fig.legend(handles=_legend_handles(view, zones), loc="outside lower center", ncols=3, fontsize=LEGEND_PT,
               frameon=False)
    fig.savefig(out, bbox_inches="tight", pad_inches=0.1)
    return out
