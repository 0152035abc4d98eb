"""The safety figures of each VRU: footprint distance and time to the conflict zone over time, and
the time-to-zone classes of the seed report's TTZ plots (figs. 5.13 and 5.15).

``plot_time_to_zone_classes`` (``time_to_zone_classes.png``, beside ``time_to_zone.png``, which is
unchanged): one panel per plotted VRU, the ego's TTZ on x against the VRU's on y, one circle per
world tick coloured by its class (``virtual_env.metrics.ttz_class``: red both < 2 s, orange both
< 4 s, blue both < 6 s, grey none), over the shaded squares where "both TTZ < 2 / 4 / 6 s" holds.
The report's classes are about both times at once, so the TTZ plane (where each class is a square
at the origin) shows them as they are defined; the diagonal is a zone gap of 0 (both arrive together).
Ticks on which either TTZ is undefined (stopped, heading past the zone) have no point in the plane and
are class "none"; the legend counts every tick of each class, as summary.json's ``ttz_class_ticks``.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from virtual_env.metrics import TTZ_BLUE_S, TTZ_CLASSES, TTZ_ORANGE_S, TTZ_RED_S, ttz_class

from .plotting import (COLORS, MOMENT_STYLE, SMALL_PT, TITLE_PAD_PT, legend_below, mark_time_axes, new_figure, no_data,
                       title)
from .read_run import RunView


def plot_distance(view: RunView, out: Path) -> Path:
    fig = new_figure(9.0, 3.8)
    ax = fig.add_subplot()
    curves = view.plotted_vrus()
    if not curves:
        no_data(ax, "no VRUs in this run")
    top, pad = 10.0, TITLE_PAD_PT
    for c in curves:
        color = COLORS.get(c.kind, "#333333")
        ax.plot(c.t_s, c.distance_m, color=color, lw=1.6,
                label=f"VRU {c.actor_id} ({c.kind}), {c.source}" if len(curves) == 1 else f"VRU {c.actor_id} ({c.kind})")
        k = c.min_index
        if k is not None:
            ax.plot(c.t_s[k], c.distance_m[k], "o", color=MOMENT_STYLE["min_distance"], ms=5)
            late = c.t_s[k] > c.t_s[0] + 0.75 * (c.t_s[-1] - c.t_s[0])   # keep the label inside the axes
            ax.annotate(f"min {c.distance_m[k]:.2f} m at {c.t_s[k]:.2f} s", (c.t_s[k], c.distance_m[k]),
                        xytext=(-6 if late else 6, 18), textcoords="offset points", ha="right" if late else "left",
                        fontsize=SMALL_PT, color=MOMENT_STYLE["min_distance"],
                        bbox=dict(fc="white", ec="none", alpha=0.85, pad=1.0))
        top = max(top, float(np.nanmax(c.distance_m)) * 1.05 if np.isfinite(c.distance_m).any() else top)
    if curves:
        clip = 40.0
        clipped = top > clip
        top = min(top, clip)
        ax.axhline(view.pass_distance_m, color="#d62828", lw=1.2, ls="-.",
                   label=f"{view.pass_distance_m:g} m socially acceptable distance")
        pad = mark_time_axes(ax, view)
        ax.set_ylim(0.0, top)
        legend_below(fig, ax)
        if clipped:
            ax.text(0.005, 0.98, f"y axis cut at {clip:g} m", transform=ax.transAxes, fontsize=SMALL_PT, va="top",
                    color="#666666")
    ax.set_ylabel("footprint distance [m]")
    ax.set_title(title(view, "distance from the ego to each VRU"), fontsize=10, pad=pad)
    fig.savefig(out)
    return out


def plot_time_to_zone(view: RunView, out: Path) -> Path:
    fig = new_figure(9.0, 3.8)
    ax = fig.add_subplot()
    curves = [c for c in view.plotted_vrus() if np.isfinite(c.ttz_ego_s).any() or np.isfinite(c.ttz_vru_s).any()]
    if not curves:
        no_data(ax, "no VRU with a conflict zone in this run")
    top, pad = 0.0, TITLE_PAD_PT
    for c in curves:
        color = COLORS.get(c.kind, "#333333")
        ax.plot(c.t_s, c.ttz_ego_s, color=COLORS["ego"], lw=1.6, label=f"ego to the zone of VRU {c.actor_id}")
        ax.plot(c.t_s, c.ttz_vru_s, color=color, lw=1.6, ls="--", label=f"VRU {c.actor_id} ({c.kind}) to its zone")
        for arr in (c.ttz_ego_s, c.ttz_vru_s):
            if np.isfinite(arr).any():
                top = max(top, float(np.nanmax(arr)))
    if curves:
        pad = mark_time_axes(ax, view)
        ax.set_ylim(0.0, min(max(top * 1.05, 1.0), 15.0))
        legend_below(fig, ax)
    ax.set_ylabel("time to zone [s]")
    ax.set_title(title(view, "time to the conflict zone (ego and VRU)"), fontsize=10, pad=pad)
    fig.savefig(out)
    return out


TTZ_CLASS_COLORS = {"red": "#e03131", "orange": "#f08c00", "blue": "#1c7ed6", "none": "#adb5bd"}
TTZ_CLASS_LABELS = {"red": f"both TTZ < {TTZ_RED_S:g} s (very urgent)", "orange": f"both < {TTZ_ORANGE_S:g} s",
                    "blue": f"both < {TTZ_BLUE_S:g} s", "none": "none of these"}
TTZ_PLANE_MAX_S = 10.0   # axes of the TTZ plane; points beyond are drawn on its edge


def plot_time_to_zone_classes(view: RunView, out: Path) -> Path:
    from matplotlib.patches import Rectangle
    curves = [c for c in view.plotted_vrus() if np.isfinite(c.ttz_ego_s).any() or np.isfinite(c.ttz_vru_s).any()]
    n = max(len(curves), 1)
    ncols = min(n, 3)
    nrows = math.ceil(n / ncols)
    fig = new_figure(9.0, 3.6 * nrows + 0.9)
    axes = [fig.add_subplot(nrows, ncols, k + 1) for k in range(n)]
    if not curves:
        no_data(axes[0], "no VRU with a conflict zone in this run")
        axes[0].set_title(title(view, "time-to-zone classes"), fontsize=10, pad=TITLE_PAD_PT)
        fig.savefig(out)
        return out
    lim = TTZ_PLANE_MAX_S
    totals = dict.fromkeys(TTZ_CLASSES, 0)
    for ax, c in zip(axes, curves):
        for bound, cls in ((TTZ_BLUE_S, "blue"), (TTZ_ORANGE_S, "orange"), (TTZ_RED_S, "red")):
            ax.add_patch(Rectangle((0.0, 0.0), bound, bound, fc=TTZ_CLASS_COLORS[cls], alpha=0.10, ec="none"))
        ax.plot([0.0, lim], [0.0, lim], color="#666666", lw=0.9, ls=":", label="equal TTZ (zone gap 0)")
        classes = np.array([ttz_class(e, v) for e, v in zip(c.ttz_ego_s, c.ttz_vru_s)])
        both = np.isfinite(c.ttz_ego_s) & np.isfinite(c.ttz_vru_s)
        for cls in reversed(TTZ_CLASSES):   # the urgent ones on top
            k = (classes == cls)
            totals[cls] += int(k.sum())
            pts = k & both
            if pts.any():
                ax.scatter(np.minimum(c.ttz_ego_s[pts], lim), np.minimum(c.ttz_vru_s[pts], lim), s=14,
                           facecolors="none", edgecolors=TTZ_CLASS_COLORS[cls], linewidths=0.9)
        counts = ", ".join(f"{cls} {int((classes == cls).sum())}" for cls in TTZ_CLASSES)
        ax.set_xlim(0.0, lim)
        ax.set_ylim(0.0, lim)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("ego's time to zone [s]")
        ax.set_ylabel(f"VRU {c.actor_id}'s time to zone [s]")
        ax.set_title(f"VRU {c.actor_id} ({c.kind}): ticks {counts}", fontsize=9)
    for cls in TTZ_CLASSES:   # legend entries, with the run's counts over all panels
        axes[0].scatter([], [], s=30, facecolors="none", edgecolors=TTZ_CLASS_COLORS[cls], linewidths=1.2,
                        label=f"{TTZ_CLASS_LABELS[cls]}: {totals[cls]} ticks")
    fig.suptitle(title(view, "time-to-zone classes (seed figs. 5.13, 5.15)"), fontsize=10)
    legend_below(fig, axes[0])
    fig.savefig(out)
    return out
