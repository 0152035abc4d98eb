"""What every figure of the report shares: colours, the figure itself, titles, time axes, legends."""
from __future__ import annotations

from .read_run import RunView

DPI = 110
COLORS = {"ego": "#1f5fbf", "bicyclist": "#2e9a3a", "pedestrian": "#0c8599", "vehicle": "#6d6d6d"}
MOMENT_STYLE = {"start": "#8a8a8a", "first_intervention": "#f08c00", "first_brake": "#f08c00",
                "min_distance": "#b5179e", "collision": "#d62828", "end": "#222222"}
INTERVENTION_SHADE = "#ffd8a8"
# Sizes in points, read on the page at about the PNG's own size (the page is 1250 px wide at most).
LEGEND_PT = 9.0
LABEL_PT = 9.0            # the names of the marks above a time plot
SMALL_PT = 8.5            # notes inside the axes
TITLE_PAD_PT = 6.0        # matplotlib's own
ROW_PT = 12.0             # one row of mark labels
CHAR_WIDTH_EM = 0.55      # DejaVu Sans, lower case, on average


def new_figure(w_in: float, h_in: float):
    from matplotlib.figure import Figure
    return Figure(figsize=(w_in, h_in), dpi=DPI, layout="constrained")


def label_marks(ax, marks: list[tuple[float, str, str]], xlim: tuple[float, float]) -> float:
    """Names of vertical marks ``(t_s, text, colour)`` in a strip above the axes, so that no label
    lies on the curves or on the shaded intervals; labels that would overlap go one row up.
    Returns the title pad (points) that clears the strip."""
    x0, x1 = xlim
    width_pt = ax.figure.get_figwidth() * 72.0 * 0.85   # about the axes' width; the layout comes later
    rows: list[float] = []   # right end of the last label of each row, in points from the left
    for t, text, color in sorted(marks):
        w = len(text) * LABEL_PT * CHAR_WIDTH_EM
        xc = (t - x0) / max(x1 - x0, 1e-9) * width_pt
        if xc - w / 2 < 0:           # near an end of the axis: the label runs inwards from the line
            ha, left = "left", xc
        elif xc + w / 2 > width_pt:
            ha, left = "right", xc - w
        else:
            ha, left = "center", xc - w / 2
        row = next((k for k, end in enumerate(rows) if end + 6.0 <= left), len(rows))
        if row == len(rows):
            rows.append(0.0)
        rows[row] = left + w
        ax.annotate(text, (t, 1.0), xycoords=("data", "axes fraction"), xytext=(0, 2 + row * ROW_PT),
                    textcoords="offset points", ha=ha, va="bottom", fontsize=LABEL_PT, color=color,
                    annotation_clip=False)
    return TITLE_PAD_PT + len(rows) * ROW_PT


def mark_time_axes(ax, view: RunView, moments: bool = True) -> float:
    """Shades the interventions and marks the key moments; returns the title pad (see :func:`label_marks`)."""
    for k, (a, b) in enumerate(view.interventions):
        ax.axvspan(a, b, color=INTERVENTION_SHADE, alpha=0.6, lw=0, zorder=0,
                   label="safety filter intervening" if k == 0 else None)
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("time [s]")
    if not view.moments:
        return TITLE_PAD_PT
    xlim = (view.moments[0].t_s, view.moments[-1].t_s)
    ax.set_xlim(*xlim)
    marks = [m for m in view.moments if moments and m.key not in ("start", "end")]
    for m in marks:
        ax.axvline(m.t_s, color=MOMENT_STYLE[m.key], lw=1.0, ls="--", zorder=1)
    return label_marks(ax, [(m.t_s, m.key.replace("_", " "), MOMENT_STYLE[m.key]) for m in marks], xlim)


def legend_columns(fig, labels: list[str], most: int = 3) -> int:
    """As many columns (up to ``most``) as fit the figure's width: a legend wider than the figure is cut."""
    col_pt = max((len(t) for t in labels), default=0) * LEGEND_PT * CHAR_WIDTH_EM + 3.5 * LEGEND_PT
    fit = int(fig.get_figwidth() * 72.0 * 0.95 // max(col_pt, 1.0))
    return max(1, min(len(labels), most, fit))


def legend_below(fig, ax) -> None:
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=legend_columns(fig, labels), fontsize=LEGEND_PT,
               frameon=False)


def title(view: RunView, what: str) -> str:
    sc = view.scenario.get("name") or (view.summary or {}).get("scenario") or view.run_dir.name
    safety = view.config.get("safety", (view.summary or {}).get("safety"))
    tag = "" if safety is None else ("  (safety filter on)" if safety else "  (safety filter OFF)")
    return f"{sc}: {what}{tag}"


def no_data(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=11, color="#666666")
    ax.set_xticks([])
    ax.set_yticks([])


def signal_style(label: str) -> dict:
    if label.startswith(("nominal", "target")):
        return dict(color="#444444", ls="--", lw=1.2)
    if label.startswith("command"):
        return dict(color="#d9480f", lw=1.4)
    if label.startswith("desired"):
        return dict(color="#9c36b5", ls="-.", lw=1.4)
    return dict(color=COLORS["ego"], lw=1.6)
