"""The report's one HTML page: verdict, key figures, run settings, VRUs, links, VVE, plots, moments, events."""
from __future__ import annotations

import base64
import html
import json
import math
import time
from pathlib import Path

from .key_moments import events_html, moments_html
from .read_run import RunView
from .tables import fmt, table

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:1.5em auto;max-width:1250px;color:#222;padding:0 1em}
h1{font-size:1.5em;margin-bottom:.2em} h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ddd}
.verdict{display:inline-block;padding:.35em .9em;border-radius:4px;color:#fff;font-weight:700;font-size:1.2em}
.pass{background:#2b8a3e}.fail{background:#c92a2a}.error{background:#e67700}.unknown{background:#868e96}
table{border-collapse:collapse;margin:.5em 0;font-size:.92em} td,th{border:1px solid #ddd;padding:.25em .6em;text-align:left}
th{background:#f5f5f5} .warn{color:#a61e4d} figure{margin:1em 0} figcaption{font-size:.9em;color:#555;max-width:1000px}
img{max-width:100%;border:1px solid #eee} .grid{display:flex;gap:2em;flex-wrap:wrap} code{font-size:.9em}
"""

CAPTIONS = {
    "trajectories.png": "Bird's-eye view, equal axis scaling. Lines: the ego's and each actor's path; dotted: the "
                        "ego's route; dashed circles: the VRUs' conflict zones. Footprints (ego filled, actors "
                        "outlined, a stroke to the front) at the key moments, coloured as in the legend. Right: zoom "
                        "on the closest approach, with the footprint distance drawn between the closest points.",
    "speed.png": "Ego speed. Shaded: ticks on which the safety filter changed the nominal command. Dash-dotted "
                 "(a run whose decision follows a desired braking profile when it stops): that profile's speed.",
    "steering.png": "Road-wheel angle: nominal (path tracker), command after the safety filter, plant's actual.",
    "acceleration.png": "Longitudinal acceleration: nominal (speed controller), command after the safety filter, "
                        "plant's actual.",
    "distance.png": "Footprint distance (smallest distance between the two oriented rectangles) from the ego to "
                    "each VRU, with the socially acceptable distance.",
    "time_to_zone.png": "Time to zone: time until the footprint, moving at its current velocity, touches the VRU's "
                        "conflict zone (0 inside it; not drawn when stopped or heading past it). Where the curves "
                        "cross, ego and VRU would arrive together.",
    "time_to_zone_classes.png": "Time-to-zone classes of the seed report's TTZ plots (figs. 5.13, 5.15): each world "
                                "tick a circle at (ego's TTZ, VRU's TTZ), red when both are below 2 s (very "
                                "urgent), orange below 4 s, blue below 6 s, grey otherwise (shaded: the squares "
                                "where each holds; dotted: equal times, a zone gap of 0). Ticks with a TTZ undefined "
                                "(stopped, heading past the zone) have no circle and count as none.",
}

VVE_CAPTIONS = {
    "vve_paths.png": "Fig. 5.16 of the seed thesis: left the path the car drove in the real world (its GNSS fixes, "
                     "local ENU east/north about the datum, markers coloured by fix quality), right the same path "
                     "in the virtual world after the run's rigid transform (rotation θ, offset t), with the map, "
                     "the actors' trajectories and the footprints at the ECU's first intervention and at contact.",
    "vve_yaw.png": "Fig. 5.17: yaw angle history. Real ENU yaw = 90° - heading (the fixes' true heading, else the "
                   "course over ground, as the receivers choose), and the virtual ego's yaw, both unwrapped. Below, "
                   "their difference at every fix: the transform's constant rotation θ.",
    "vve_reaction.png": "The ECU's acceleration command (after the safety filter) and the nominal one, the safety "
                        "filter's interventions shaded, and the time to collision to each VRU (right axis). Below, "
                        "the quality of every fix as the car sent it and as the world placed it, with the RTK-fix "
                        "and safe-state events.",
}


def verdict(view: RunView) -> tuple[str, str]:
    s = view.summary
    if s is None:
        return "unknown", "no summary.json: the run did not finish, so rig up gave no verdict"
    return str(s.get("verdict", "unknown")), str(s.get("reason", ""))


def key_figures(view: RunView) -> dict:
    """The figures the page and report.json show, from summary.json where it exists, else the recording."""
    s = view.summary or {}
    collision_ev = next((e for _, e in view.events if e.get("event") == "collision"), None)
    dists = [c.min_distance_m for c in view.vrus.values() if c.min_distance_m is not None]
    return {
        "verdict": verdict(view)[0],
        "reason": verdict(view)[1],
        "collision": s.get("collision", collision_ev is not None),
        "collision_with": (collision_ev or {}).get("detail", {}).get("actor_id") if collision_ev else None,
        "min_distance_m": s.get("min_distance_m", min(dists) if dists else None),
        "min_distance_in_recording_m": min(dists) if dists else None,
        "ego_finished": s.get("ego_finished", any(e.get("event") == "ego_finished" for _, e in view.events)),
        "safety_interventions": (s.get("ecu") or {}).get("safety_interventions"),
        "first_intervention_t_s": next((m.t_s for m in view.moments if m.key == "first_intervention"), None),
    }


def _controllers(view: RunView) -> str:
    ecu = view.scenario.get("ecu") or {}
    return ", ".join(f"{k} {ecu[k]}" for k in ("decision", "lateral", "longitudinal", "safety") if k in ecu) or "-"


def _impairment(view: RunView) -> str:
    st = (view.summary or {}).get("impairment") or {}
    if st:
        return "; ".join(f"{link}: {v.get('spec', v)}" for link, v in st.items())
    cfg = (view.config.get("options") or {}).get("impairment") or {}
    return "; ".join(f"{link}: {json.dumps(v, sort_keys=True)}" for link, v in cfg.items()) or "none"


def _name(view: RunView) -> str:
    return str(view.scenario.get("name") or (view.summary or {}).get("scenario") or view.run_dir.name)


def _head(view: RunView) -> list[str]:
    """Title, verdict and the warnings."""
    e = html.escape
    name, (v, reason) = _name(view), verdict(view)
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{e(name)} report</title>"
             f"<style>{CSS}</style></head><body>",
             f"<h1>{e(name)}: {e(str(view.scenario.get('title', '')))}</h1>",
             f"<p><span class='verdict {e(v if v in ('pass', 'fail', 'error') else 'unknown')}'>"
             f"VERDICT: {e(v.upper())}</span> &nbsp; {e(reason)}</p>"]
    return parts + [f"<p class='warn'>{e(w)}</p>" for w in view.warnings]


def _key_figures_html(view: RunView) -> list[str]:
    s, kf = view.summary or {}, key_figures(view)
    hit = next((m for m in view.moments if m.key == "collision"), None)
    rows = [("collision", f"YES, with {hit.detail} at {hit.t_s:.2f} s" if kf["collision"] and hit is not None
             else ("YES" if kf["collision"] else "no")),
            ("minimum distance", fmt(kf["min_distance_m"], "m")),
            ("ego finished the route", fmt(kf["ego_finished"])),
            ("safety interventions (ticks)", fmt(kf["safety_interventions"])),
            ("first safety intervention", fmt(kf["first_intervention_t_s"], "s"))]
    lat = s.get("lateral") or {}
    if lat.get("max_abs_error_m") is not None:
        rows.append(("lateral error from the route, max / RMS",
                     f"{lat['max_abs_error_m']:.3f} m / {(lat.get('rms_error_m') or 0):.3f} m"))
    if s:
        rows += [("simulated", f"{fmt(s.get('sim_time_s'), 's')} in {fmt(s.get('run_wall_time_s'), 's')} "
                               f"(real-time factor {fmt(s.get('realtime_factor'))})"),
                 ("deadline misses", ", ".join(f"{k} {v}" for k, v in sorted((s.get("deadline_misses") or {}).items())) or "-")]
    return ["<div class='grid'><div><h2>Key figures</h2>" + table(rows, ("figure", "value")) + "</div>"]


def _run_html(view: RunView) -> list[str]:
    s, sc, cfg = view.summary or {}, view.scenario, view.config
    meta = [("scenario", f"{_name(view)}: {sc.get('description', '')}".strip()),
            ("run folder", str(view.run_dir)),
            ("time mode", cfg.get("time_mode") or s.get("time_mode") or "-"),
            ("safety filter", {True: "on", False: "OFF"}.get(cfg.get("safety", s.get("safety")), "-")),
            ("controllers", _controllers(view)),
            ("seed", fmt(cfg.get("seed"))),
            ("step", fmt(cfg.get("dt_s"), "s", 3)),
            ("link impairment", _impairment(view)),
            ("rate scale (load test)", fmt((cfg.get("options") or {}).get("rate_scale", 1))),
            ("CAN bus", s.get("can_bus") or (cfg.get("can") or {}).get("description") or "-")]
    return ["<div><h2>Run</h2>" + table(meta, ("setting", "value")) + "</div></div>"]


def _vrus_html(view: RunView) -> list[str]:
    s = view.summary or {}
    vrows = []
    for vid, c in view.vrus.items():
        sv = (s.get("vru") or {}).get(str(vid)) or {}
        vrows.append((vid, c.kind, fmt(sv.get("min_distance_m", c.min_distance_m), "m"),
                      fmt(sv.get("min_distance_t_s", None if c.min_index is None else float(c.t_s[c.min_index])), "s"),
                      fmt(sv.get("min_ttc_s"), "s"), fmt(sv.get("min_time_to_zone_gap_s"), "s"),
                      fmt(sv.get("collision", None)), c.source))
    if not vrows:
        return []
    vrows.sort(key=lambda r: float(r[2].split()[0]) if r[2] != "-" else math.inf)
    parts = ["<h2>Vulnerable road users</h2>" + table(
        vrows[:50], ("VRU", "kind", "min distance", "at", "min TTC", "min time-to-zone gap", "collision", "curves"))]
    if len(vrows) > 50:
        parts.append(f"<p>... and {len(vrows) - 50} more, further away.</p>")
    return parts


def _links_html(view: RunView) -> list[str]:
    """Sent, received and dropped per CAN frame and UDP datagram, and the E2E checks."""
    s = view.summary or {}
    links = s.get("links") or {}
    if not links:
        return []
    lrows = [(kind, msg, c.get("sent"), c.get("received"), c.get("dropped"), c.get("invalid", 0))
             for kind in ("can", "udp") for msg, c in (links.get(kind) or {}).items()]
    for kind, t in (s.get("totals") or {}).items():
        lrows.append((kind, "total", t.get("sent"), t.get("received"), t.get("dropped"), ""))
    bad = {k: {st: n for st, n in v.get("counts", {}).items() if st != "OK"} for k, v in (s.get("e2e") or {}).items()}
    bad = {k: v for k, v in bad.items() if v}
    return ["<h2>Links</h2>" + table(lrows, ("link", "message", "sent", "received", "dropped", "invalid"))
            + "<p>E2E checks: " + html.escape("every frame and datagram OK" if s.get("e2e") and not bad else
                                              "; ".join(f"{k} {v}" for k, v in bad.items()) or "-") + "</p>"]


def _figures_html(pngs: list[Path], captions: dict[str, str]) -> list[str]:
    """Each PNG embedded (the page stands alone) and linked."""
    e = html.escape
    parts = []
    for p in pngs:
        data = base64.b64encode(p.read_bytes()).decode()
        parts.append(f"<figure><a href='{e(p.name)}'><img src='data:image/png;base64,{data}' alt='{e(p.stem)}'></a>"
                     f"<figcaption><a href='{e(p.name)}'>{e(p.name)}</a>: {e(captions.get(p.name, ''))}"
                     "</figcaption></figure>")
    return parts


def _vve_rows(fx: dict) -> list[tuple]:
    t = fx["transform"]
    q = lambda d: ", ".join(f"{k} {n}" for k, n in d.items()) or "-"
    moved = "; ".join(f"actor {a['actor_id']}: conflict point ({a['conflict_point_m'][0]:.2f}, "
                      f"{a['conflict_point_m'][1]:.2f}) m, {a['distance_travelled_m']:.1f} m along the path, "
                      f"turned {math.degrees(a['rotation_rad']):.2f}°" for a in fx.get("actors_moved") or ()) or "none"
    start = fx.get("segment_start_s")
    tod = fx.get("utc_tod_at_start_s")
    tod_txt = "" if tod is None else time.strftime(" (UTC %H:%M:%S)", time.gmtime(tod))
    rows = [("trace", fx.get("trace") or "-"),
            ("segment start", (f"{start:.1f} s into the trace" if isinstance(start, (int, float)) else "-") + tod_txt),
            ("fixes", f"{fx['fixes_sent']} sent by the car, {fx['fixes_placed']} placed in the virtual world"),
            ("qualities", f"sent: {q(fx['quality_sent'])}; placed: {q(fx['quality_placed'])}"),
            ("heading from", q(fx["heading_sources"])),
            ("transform", f"datum {t['datum_lat_deg']:.7f}°, {t['datum_lon_deg']:.7f}°, {t['datum_h_m']:.2f} m; "
                          f"rotation {t['rotation_deg']:.3f}° ({t['rotation_rad']:.5f} rad); "
                          f"offset ({t['offset_x_m']:.3f}, {t['offset_y_m']:.3f}) m; lever arm {t['lever_arm_m']} m"),
            ("actors moved", moved)]
    if "real_path_length_m" in fx:
        rows.append(("path length at the fixes", f"real {fx['real_path_length_m']:.3f} m, virtual "
                     f"{fx['virtual_path_length_m']:.3f} m ({fx['path_length_difference_pct']:.4f} %)"))
        rows.append(("yaw difference virtual - real", f"{fx['yaw_difference_mean_deg']:.3f}° (largest deviation "
                     f"{fx['yaw_difference_max_deviation_deg']:.4f}°)"))
    rows += [("first intervention", fmt(fx["first_intervention_t_s"], "s")),
             ("TTC at the first intervention", "-" if fx["ttc_at_first_intervention_s"] is None else
              f"{fx['ttc_at_first_intervention_s']:.2f} s (VRU {fx['ttc_vru_id']})"),
             ("contact", "none" if fx["contact_t_s"] is None else
              f"{fx['contact_t_s']:.2f} s" + ("" if fx["contact_with"] is None else f" with actor {fx['contact_with']}")),
             ("time from the first intervention to contact", fmt(fx["time_before_contact_s"], "s")),
             ("RTK-fix and safe-state events", "; ".join(f"{ev['t_s']:.2f} s {ev['event']}" for ev in fx["events"])
              or "none"),
             ("finding", fx.get("finding") or "-")]
    return rows


def _vve_html(fx: dict, pngs: list[Path]) -> list[str]:
    return (["<h2>VVE: the recorded car in the virtual world</h2>", table(_vve_rows(fx), ("quantity", "value"))]
            + _figures_html(pngs, VVE_CAPTIONS))


def _recording_html(view: RunView, layout_file: Path | None, layout_problems: list[str]) -> list[str]:
    """The recording's channels, and the Foxglove layout with what of it the recording cannot fill."""
    e = html.escape
    rec = view.recording
    parts = ["<h2>Recording</h2><p>" + e(f"{rec.path}: {rec.n_messages} messages in {len(rec.counts)} channels, "
             + ("complete" if rec.complete else "ENDS EARLY (no MCAP summary section), read up to its last whole chunk")
             + (f"; {rec.undecodable} messages were not JSON and were skipped" if rec.undecodable else "")) + "</p>"
             + table(list(rec.counts.items()), ("channel", "messages"))]
    if layout_file is not None:
        parts.append(f"<p>Foxglove Studio layout for this run: <a href='{e(layout_file.name)}'>{e(layout_file.name)}</a> "
                     "(open run.mcap in Foxglove, then Layouts &gt; Import).</p>")
        for prob in layout_problems:
            parts.append(f"<p class='warn'>layout: {e(prob)}</p>")
    return parts


def render_html(view: RunView, pngs: list[Path], layout_file: Path | None, layout_problems: list[str],
                vve: tuple[dict, list[Path]] | None = None) -> str:
    """The page; ``vve`` (a VVE run's figures and PNGs) adds the VVE section."""
    parts = _head(view) + _key_figures_html(view) + _run_html(view) + _vrus_html(view) + _links_html(view)
    if vve is not None:
        parts += _vve_html(*vve)
    parts += ["<h2>Plots</h2>"] + _figures_html(pngs, CAPTIONS)
    parts += moments_html(view) + events_html(view) + _recording_html(view, layout_file, layout_problems)
    parts.append(f"<p style='color:#888;font-size:.85em'>written by rig report, "
                 f"{html.escape(time.strftime('%Y-%m-%d %H:%M:%S'))}</p></body></html>")
    return "\n".join(parts)
