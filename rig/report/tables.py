"""HTML tables and the formatting of their values, shared by the page's sections."""
from __future__ import annotations

import html


def fmt(v, unit: str = "", nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}{(' ' + unit) if unit else ''}"
    return f"{v}{(' ' + unit) if unit else ''}"


def table(rows: list[tuple], header: tuple | None = None) -> str:
    e = lambda x: html.escape(str(x))
    head = "" if header is None else "<tr>" + "".join(f"<th>{e(h)}</th>" for h in header) + "</tr>"
    body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table>{head}{body}</table>"
