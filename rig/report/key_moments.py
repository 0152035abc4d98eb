"""The page's "Key moments" and "Events" tables: one row each, one named column per field."""
from __future__ import annotations

import json

from .read_run import RunView
from .tables import table

MAX_EVENTS_SHOWN = 200
MAX_DETAIL_COLUMNS = 8   # more distinct detail fields go into one "other fields" column


def moments_html(view: RunView) -> list[str]:
    if not view.moments:
        return []
    rows = [(m.name, f"{m.t_s:.2f} s", m.note or "-") for m in view.moments]
    return ["<h2>Key moments</h2>" + table(rows, ("moment", "tick", "what happened"))]


def detail_value(v) -> str:
    """One field of an event's detail as the page shows it: numbers to the millisecond or millimetre."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}".rstrip("0").rstrip(".")
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=True)
    return str(v)


def _detail_fields(d) -> dict:
    if d is None:
        return {}
    return d if isinstance(d, dict) else {"detail": d}


def events_html(view: RunView) -> list[str]:
    """Each event a row: time, source, event, then a column per field of the details, named by it."""
    if not view.events:
        return []
    shown = view.events[:MAX_EVENTS_SHOWN]
    details = [_detail_fields(ev.get("detail")) for _, ev in shown]
    fields = list(dict.fromkeys(k for d in details for k in d))
    columns, rest = fields[:MAX_DETAIL_COLUMNS], fields[MAX_DETAIL_COLUMNS:]
    rows = []
    for (t, ev), d in zip(shown, details):
        row = [f"{t:.2f} s", ev.get("source", ""), ev.get("event", "")]
        row += [detail_value(d[k]) if k in d else "" for k in columns]
        if rest:
            row.append("; ".join(f"{k}: {detail_value(d[k])}" for k in rest if k in d))
        rows.append(tuple(row))
    header = ("tick", "source", "event", *columns) + (("other fields",) if rest else ())
    parts = ["<h2>Events</h2>" + table(rows, header)]
    if len(view.events) > MAX_EVENTS_SHOWN:
        parts.append(f"<p>... and {len(view.events) - MAX_EVENTS_SHOWN} more events, in run.mcap (/events).</p>")
    return parts
