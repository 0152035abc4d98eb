"""The run's verdict and counts: ``summary.json`` and the one-screen text at the end of ``rig up``."""
from __future__ import annotations

import math

from transport import udp_codec
from transport.message_table import message_consumers

MAX_VRU_LINES = 5  # the closest ones; the summary must fit one screen


def _link_table(reports: dict) -> dict:
    """Per message: sent (by its sender), received (valid, by its receiver), dropped (the rest)."""
    sent: dict[str, int] = {}
    received: dict[str, int] = {}
    bad: dict[str, int] = {}
    for rep in reports.values():
        for msg, n in rep.get("sent", {}).items():
            sent[msg] = sent.get(msg, 0) + n
        for link in rep.get("links", {}).values():
            for msg, n in link.get("received", {}).items():
                received[msg] = received.get(msg, 0) + n
            for msg, n in link.get("dropped", {}).items():
                bad[msg] = bad.get(msg, 0) + n
    udp_names = {t.NAME for t in udp_codec.DATAGRAM_TYPES.values()}
    from transport.gnss_link import GNSS_MESSAGES
    gnss_names = set(GNSS_MESSAGES.values())
    table: dict[str, dict] = {"can": {}, "udp": {}}
    for msg in sorted(set(sent) | set(received)):
        s, r = sent.get(msg, 0), received.get(msg, 0)
        kind = "udp" if msg in udp_names else "gnss" if msg in gnss_names else "can"
        table.setdefault(kind, {})[msg] = {"sent": s, "received": r, "dropped": s - r,
                                           "invalid": bad.get(msg, 0)}
    return table


def can_bus_load(can_links: dict, sim_s: float, bitrate_bps: int | None = None) -> dict | None:
    """Mean CAN bus load over the simulated time from the frames sent, as a range: without stuff
    bits and with worst-case stuffing (the payloads are not kept to count the real stuff bits)."""
    from transport.can_codec import VehicleCanCodec
    from transport.socketcand_server import DEFAULT_BITRATE_BPS, can_frame_bit_bounds
    if sim_s <= 0 or not can_links:
        return None
    bitrate = bitrate_bps or DEFAULT_BITRATE_BPS
    db = VehicleCanCodec().database
    lo = hi = 0
    for name, c in can_links.items():
        b_lo, b_hi = can_frame_bit_bounds(db.get_message_by_name(name).length)
        lo += c["sent"] * b_lo
        hi += c["sent"] * b_hi
    return {"bitrate_bps": bitrate, "load_min_pct": round(100.0 * lo / (sim_s * bitrate), 1),
            "load_max_pct": round(100.0 * hi / (sim_s * bitrate), 1)}


def _vve_summary(vve: dict, reports: dict, world: dict) -> dict:
    """VVE: the trace, the transform, what the receivers saw, and when the ECU first reacted."""
    ecu = reports.get("ecu", {})
    first = (ecu.get("findings") or {}).get("first_intervention_t_s")
    contact = world.get("collision_t_s")
    if first is None:
        finding = "the ECU never intervened"
    else:
        finding = f"the ECU first intervened (braking) at t={first:.2f} s"
    if contact is not None:
        finding += (f"; on the recorded path the car meets actor {world.get('collision_with')} at t={contact:.2f} s"
                    + (f", {contact - first:.2f} s after that first intervention" if first is not None else ""))
    elif world.get("min_distance_m") is not None:
        finding += f"; the recorded path passes the VRUs at {world['min_distance_m']:.2f} m at the least"
    gnss = reports.get("gnss", {})
    return {"mode": vve["mode"], "trace": vve["trace"], "segment_start_s": round(vve["segment_start_s"], 3),
            "fixes_sent": gnss.get("fixes_sent"), "quality_sent": gnss.get("quality_sent"),
            "ecu": ecu.get("vve"), "transform": vve["transform"], "actors_moved": vve["actors_moved"],
            "first_intervention_t_s": first, "contact_t_s": contact, "finding": finding}


def build_summary(sup, wall_total_s: float) -> dict:
    reports = sup.reports
    world = reports.get("world", {})
    links = _link_table({k: v for k, v in reports.items() if k != "recorder"})
    # VVE replay: the ECU's commands go on the bus for the real car; no rig process receives them
    consumers = message_consumers()
    for msgs in links.values():
        for msg, c in msgs.items():
            if sup.procs and consumers.get(msg) not in sup.procs:
                c.update(received=0, dropped=0, receiver=None)
    recorder = reports.get("recorder")
    sim_s = sup.frames_run * 0.01
    problems: list[str] = []
    if sup.error:
        problems.append(sup.error)
    for name in ("plant", "gnss", "ecu", "world"):
        if name in sup.procs and name not in reports:
            problems.append(f"no final report from {name}")
    recovery = None
    if sup.procs and recorder is None:
        from recorder.recovery import recovery_report
        recovery = recovery_report(sup.run_dir)
        if recovery["complete"]:
            problems.append("the recorder did not report")
        else:
            known = (f"{recovery['recovered']} of {recovery['written']} records written "
                     f"({recovery['recovered_pct']} %)") if recovery["written"] else f"{recovery['recovered']} records"
            problems.append(f"the recorder did not report; run.mcap is unfinished: a stream reader "
                            f"(recorder.recovery.recover_messages) recovers {known}")
    elif recorder and recorder.get("missing"):
        problems.append(f"records missing from run.mcap: {recorder['missing']}")

    pc = sup.scenario.pass_criteria
    min_d = world.get("min_distance_m")
    collision = bool(world.get("collision", False))
    finished = bool(world.get("finished", False))
    lateral = world.get("lateral", {})
    vve = getattr(sup, "vve", None)
    vve_summary = _vve_summary(vve, reports, world) if vve else None
    if problems:
        verdict, reason = "error", "; ".join(problems)
    elif vve and vve["mode"] == "replay":
        # Open loop: the recorded car cannot react, so there is no pass or fail, only what the ECU did.
        verdict, reason = "replayed", vve_summary["finding"]
    elif collision:
        verdict, reason = "fail", f"collision with {world.get('collision_with')} at t={world.get('collision_t_s')} s"
    elif min_d is not None and min_d < pc.min_distance_m:
        verdict, reason = "fail", f"minimum distance {min_d:.2f} m < {pc.min_distance_m} m"
    elif lateral.get("diverged"):
        verdict, reason = "fail", f"the ego diverged from its route (over {sup.scenario.end.diverged_lateral_error_m} m)"
    elif pc.max_lateral_error_m is not None and (lateral.get("max_abs_error_m") or 0.0) > pc.max_lateral_error_m:
        verdict, reason = "fail", (f"maximum lateral error {lateral['max_abs_error_m']:.2f} m > "
                                   f"{pc.max_lateral_error_m} m")
    elif pc.yield_at_crosswalks and any(c.get("entered_while_occupied") for c in world.get("crosswalks", [])):
        c = next(c for c in world["crosswalks"] if c.get("entered_while_occupied"))
        verdict, reason = "fail", (f"the ego entered crosswalk {c['index']} at t={c['entered_occupied_t_s']} s "
                                   "while a pedestrian was on it")
    elif pc.ego_must_finish and not finished:
        verdict, reason = "fail", "the ego did not finish the route in time"
    else:
        met = ["no collision"]
        if min_d is not None:
            met.append(f"minimum distance >= {pc.min_distance_m} m")
        if pc.max_lateral_error_m is not None:
            met.append(f"lateral error <= {pc.max_lateral_error_m} m")
        if pc.yield_at_crosswalks:
            met.append("never on an occupied crosswalk")
        if pc.ego_must_finish:
            met.append("route finished")
        verdict, reason = "pass", ", ".join(met)

    clocks = {n: r.get("clock", {}) for n, r in reports.items() if "clock" in r}
    impairment = {link: st for n, r in reports.items() if n != "recorder"
                  for end in r.get("links", {}).values() for link, st in end.get("impairment", {}).items()}
    e2e = {f"{n}/{msg}": st for n, r in sorted(reports.items()) if n != "recorder"
           for end in r.get("links", {}).values() for msg, st in sorted(end.get("e2e", {}).items())}
    return {
        "scenario": sup.scenario.name, "run_dir": str(sup.run_dir),
        "time_mode": "realtime" if sup.opts.realtime else "lockstep", "safety": sup.opts.safety,
        "verdict": verdict, "reason": reason,
        "error_detected_monotonic_ns": sup.error_detected_ns,
        "collision": collision, "min_distance_m": min_d, "ego_finished": finished,
        "vru": world.get("vru", {}),
        "crosswalks": world.get("crosswalks", []),
        "lateral": lateral,
        "sim_time_s": round(sim_s, 3), "run_wall_time_s": round(sup.wall_s, 3),
        "total_wall_time_s": round(wall_total_s, 3),
        "realtime_factor": round(sim_s / sup.wall_s, 3) if sup.wall_s > 0 else None,
        "deadline_misses": {n: c.get("deadline_misses", 0) for n, c in clocks.items()},
        "slow_process_waits": getattr(sup, "busy_extensions", 0),
        "clocks": clocks,
        "can_bus": sup.can_description,
        "can_bus_load": can_bus_load(links.get("can", {}), sim_s),
        "rate_scale": sup.opts.rate_scale,
        "links": links,
        "impairment": impairment,
        "e2e": e2e,
        "saturated": {f"{n}/{msg}": c for n, r in sorted(reports.items()) if n != "recorder"
                      for end in r.get("links", {}).values() for msg, c in end.get("saturated", {}).items()},
        "foreign": {f"{n}/{kind}": end.get("foreign", 0) for n, r in sorted(reports.items()) if n != "recorder"
                    for kind, end in r.get("links", {}).items()},
        "watchdogs": {n: r["watchdog"] for n, r in reports.items() if "watchdog" in r},
        "totals": {kind: {k: sum(m[k] for m in msgs.values()) for k in ("sent", "received", "dropped")}
                   for kind, msgs in links.items()},
        "recorder": recorder,
        "recording_recovery": recovery,
        "vve": vve_summary,
        "ecu": reports.get("ecu", {}).get("findings", {}),
    }


def format_summary(s: dict) -> str:
    v = s["verdict"].upper()
    d = s["min_distance_m"]
    lines = [
        "=" * 72,
        f" {s['scenario']}  {s['time_mode']}  safety filter {'on' if s['safety'] else 'OFF'}   VERDICT: {v}",
        f" {s['reason']}",
        "-" * 72,
        f" collision: {'YES' if s['collision'] else 'no'}    minimum distance: "
        f"{'-' if d is None else f'{d:.2f} m'}    ego finished: {'yes' if s['ego_finished'] else 'no'}",
    ]
    vve = s.get("vve")
    if vve:
        q = ", ".join(f"{k} {n}" for k, n in (vve.get("quality_sent") or {}).items())
        lines.insert(3, f" VVE {vve['mode']}: {vve['trace']} from {vve['segment_start_s']:.0f} s, "
                        f"{vve['fixes_sent']} fixes sent ({q})" if vve["mode"] == "replay" else f" VVE {vve['mode']}")
        ecu = vve.get("ecu") or {}
        if ecu.get("rtk_fix_lost_episodes"):
            lines.insert(4, f" RTK fix lost {ecu['rtk_fix_lost_episodes']} times (ECU safe state after the timeout)")
    vrus = sorted((s.get("vru") or {}).items(),
                  key=lambda kv: math.inf if kv[1].get("min_distance_m") is None else kv[1]["min_distance_m"])
    num = lambda v, unit: "-" if v is None else f"{v:.2f} {unit}"
    for vid, m in vrus[:MAX_VRU_LINES]:
        lines.append(f"   VRU {vid} ({m.get('kind', '?')}): min distance {num(m.get('min_distance_m'), 'm')}, "
                     f"min TTC {num(m.get('min_ttc_s'), 's')}, time-to-zone gap {num(m.get('min_time_to_zone_gap_s'), 's')}")
    if len(vrus) > MAX_VRU_LINES:
        lines.append(f"   ... and {len(vrus) - MAX_VRU_LINES} more VRUs, further away (all in summary.json)")
    for c in s.get("crosswalks") or []:
        lines.append(f"   crosswalk {c['index']}: occupied for {c['occupied_s']:.1f} s; ego "
                     + ("stopped short of it while occupied" if c["stopped_before"] else "never stopped short of it")
                     + (f"; ON IT WHILE OCCUPIED at t={c['entered_occupied_t_s']} s" if c["entered_while_occupied"]
                        else "; never on it while occupied"))
    lat = s.get("lateral") or {}
    if lat.get("max_abs_error_m") is not None and lat.get("rms_error_m") is not None:
        lines.append(f" lateral error from the route: max {lat['max_abs_error_m']:.3f} m, RMS {lat['rms_error_m']:.3f} m"
                     + ("  DIVERGED" if lat.get("diverged") else ""))
    rtf = s["realtime_factor"]
    lines.append(f" simulated {s['sim_time_s']:.2f} s in {s['run_wall_time_s']:.2f} s"
                 f" (real-time factor {'-' if rtf is None else rtf})")
    if s.get("slow_process_waits"):
        lines.append(f" the machine was overloaded: {s['slow_process_waits']} times a process answered late "
                     f"but was busy, and was given more time")
    misses = s.get("deadline_misses") or {}
    if misses:
        lines.append(" deadline misses: " + ", ".join(f"{n} {c}" for n, c in sorted(misses.items())))
    if s.get("can_bus"):
        lines.append(f" CAN: {s['can_bus']}")
    load = s.get("can_bus_load")
    if load:
        lines.append(f" CAN bus load (simulated time, {load['bitrate_bps'] // 1000} kbit/s): "
                     f"{load['load_min_pct']}-{load['load_max_pct']} %"
                     + ("  OVER CAPACITY: a real bus at this bit rate could not carry it"
                        if load["load_min_pct"] > 100 else ""))
    if (s.get("rate_scale") or 1) > 1:
        lines.append(f" load test: every periodic message sent {s['rate_scale']} times per cycle (--rate-scale)")
    lines.append(f" {'link':<28}{'sent':>9}{'received':>10}{'dropped':>9}")
    for kind in ("can", "udp", "gnss"):
        for msg, c in s["links"].get(kind, {}).items():
            if c["sent"] == 0 and c["received"] == 0:
                continue  # a message nobody in this run sends (VVE replay: the plant's state frames)
            if "receiver" in c:  # nobody in the rig listens (VVE replay: the real car's actuators)
                lines.append(f"  {kind + ' ' + msg:<27}{c['sent']:>9}{'-':>10}{'-':>9}  (for the real car)")
            else:
                lines.append(f"  {kind + ' ' + msg:<27}{c['sent']:>9}{c['received']:>10}{c['dropped']:>9}")
    for link, st in (s.get("impairment") or {}).items():
        lines.append(f"  impairment {link}: {st['spec']}: {st['submitted']} submitted, {st['dropped']} lost, "
                     f"{st['duplicated']} duplicated, {st['reordered']} held back, {st['pending_at_end']} in flight at the end")
    bad = {k: {st: n for st, n in v["counts"].items() if st != "OK"} for k, v in (s.get("e2e") or {}).items()}
    bad = {k: v for k, v in bad.items() if v}
    if s.get("e2e"):
        lines.append("  E2E checks: " + ("every frame and datagram OK" if not bad else
                     "; ".join(f"{k} " + ", ".join(f"{st} {n}" for st, n in v.items()) for k, v in bad.items())))
    if s.get("saturated"):
        lines.append("  sent saturated to the DBC range: " + ", ".join(f"{k} {v}" for k, v in s["saturated"].items()))
    foreign = {k: v for k, v in (s.get("foreign") or {}).items() if v}
    if foreign:
        lines.append("  not from the peer (dropped): " + ", ".join(f"{k} {v}" for k, v in foreign.items()))
    for proc, wd in (s.get("watchdogs") or {}).items():
        if wd.get("safe_state_entries"):
            lines.append(f"  watchdog {proc}: safe state entered {wd['safe_state_entries']} times "
                         f"({wd.get('safe_state_frames', 0)} frames), reasons {wd.get('reasons')}")
    t = s["totals"]
    lines.append(f"  {'CAN frames total':<27}{t['can']['sent']:>9}{t['can']['received']:>10}{t['can']['dropped']:>9}")
    lines.append(f"  {'UDP datagrams total':<27}{t['udp']['sent']:>9}{t['udp']['received']:>10}{t['udp']['dropped']:>9}")
    rec = s.get("recorder") or {}
    if rec:
        lines.append(f" recorded {sum(rec.get('per_topic', {}).values())} records in "
                     f"{len(rec.get('per_topic', {}))} channels -> {s['run_dir']}/run.mcap")
    lines.append("=" * 72)
    return "\n".join(lines)
