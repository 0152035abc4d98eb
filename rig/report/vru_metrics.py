"""The safety figures of each VRU over time: footprint distance and time to the conflict zone."""
from __future__ import annotations

from pathlib import Path

import numpy as np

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
