"""Time plots of the ego's signals: speed, steering, acceleration (nominal, command, actual)."""
from __future__ import annotations

from pathlib import Path

from .plotting import TITLE_PAD_PT, legend_below, mark_time_axes, new_figure, no_data, signal_style, title
from .read_run import RunView
from .recording import Series


def plot_signals(view: RunView, series: list[Series], what: str, ylabel: str, out: Path,
                 scale: float = 1.0) -> Path:
    """One time plot of the given series (times ``scale``), interventions shaded."""
    fig = new_figure(9.0, 3.6)
    ax = fig.add_subplot()
    if not series:
        no_data(ax, f"no {what} in this recording")
    for s in series:
        ax.plot(s.t_s, s.v * scale, label=f"{s.label}  [{s.source}]", **signal_style(s.label))
    pad = TITLE_PAD_PT
    if series:
        pad = mark_time_axes(ax, view)
        legend_below(fig, ax)
    ax.set_ylabel(ylabel)
    ax.set_title(title(view, what), fontsize=10, pad=pad)
    fig.savefig(out)
    return out
