"""The one-screen text at the end of ``rig up``, from ``summary.json``'s dict, one section a function."""
from __future__ import annotations

import math

MAX_VRU_LINES = 5  # the closest ones; the summary must fit one screen
RULE = 72


def _num(v, unit: str) -> str:
    return "-" if v is None else f"{v:.2f} {unit}"


def safety_words(on: bool, controller: str | None) -> str:
    """"safety filter on", "safety filter OFF" (--no-safety), or, when the scenario itself has none
    (``[ecu] safety = "none"``), "no safety filter (scenario)"."""
    if not on:
        return "safety filter OFF"
    return "no safety filter (scenario)" if controller == "none" else "safety filter on"


def _head(s: dict) -> list[str]:
    d = s["min_distance_m"]
    lines = [
        "=" * RULE,
        f" {s['scenario']}  {s['time_mode']}  {safety_words(s['safety'], s.get('safety_controller'))}   "
        f"VERDICT: {s['verdict'].upper()}",
        f" {s['reason']}",
    ]
    if (s.get("plant") or {}).get("tyre_wheel_model", "rig") != "rig":
        lines.append(" plant: the report's Modified Dugoff tyre and Delta-omega wheel model (eqs. 5.4-5.6)")
    lines += _vve(s.get("vve"))
    lines += ["-" * RULE,
              f" collision: {'YES' if s['collision'] else 'no'}    minimum distance: "
              f"{'-' if d is None else f'{d:.2f} m'}    ego finished: {'yes' if s['ego_finished'] else 'no'}"]
    return lines


def _vve(vve: dict | None) -> list[str]:
    if not vve:
        return []
    if vve["mode"] == "replay":
        q = ", ".join(f"{k} {n}" for k, n in (vve.get("quality_sent") or {}).items())
        lines = [f" VVE {vve['mode']}: {vve['trace']} from {vve['segment_start_s']:.0f} s, "
                 f"{vve['fixes_sent']} fixes sent ({q})"]
    elif vve["mode"] == "live":
        live = vve["live"]
        al, lat = live["alignment"], live["arrival_to_ecu_use_ms"]
        q = ", ".join(f"{k} {n}" for k, n in (vve.get("quality_sent") or {}).items())
        lines = [f" VVE live: {live['source']}, {vve['fixes_sent']} fixes forwarded ({q}); aligned after "
                 f"{al['waited_s']:.1f} s, heading from the {al['heading_source']}"]
        if lat["fixes"]:
            lines.append(f" VVE live: arrival to the ECU's use {lat['median']:.2f} ms median, {lat['p99']:.2f} ms p99 "
                         f"({lat['fixes']} fixes)")
    else:
        lines = [f" VVE {vve['mode']}"]
    mm = vve.get("map_moved")
    if mm:
        lines.append(f" VVE map: {len(mm['crosswalks'])} crosswalk(s) moved onto the replayed path with the actors; "
                     f"{', '.join(mm['not_moved'])} not moved")
    ecu = vve.get("ecu") or {}
    if ecu.get("rtk_fix_lost_episodes"):
        lines.append(f" RTK fix lost {ecu['rtk_fix_lost_episodes']} times (ECU safe state after the timeout)")
    return lines


def _first_detected(first: dict | None, occlusion: bool | None) -> str:
    """When the VRU first entered the object list (how far away), said where the sensor occludes."""
    if not occlusion:
        return ""
    if first is None:
        return "; NEVER in the object list (occluded or out of view)"
    text = f"; first in the object list at t={first['t_s']:.2f} s, {first['distance_m']:.1f} m away"
    if first.get("spells", 1) > 1:
        text += (f", hidden and seen again {first['spells'] - 1} times, last from t={first['since_t_s']:.2f} s, "
                 f"{first['since_distance_m']:.1f} m away")
    return text


def _vrus_and_crosswalks(s: dict) -> list[str]:
    vrus = sorted((s.get("vru") or {}).items(),
                  key=lambda kv: math.inf if kv[1].get("min_distance_m") is None else kv[1]["min_distance_m"])
    lines = [f"   VRU {vid} ({m.get('kind', '?')}): min distance {_num(m.get('min_distance_m'), 'm')}, "
             f"min TTC {_num(m.get('min_ttc_s'), 's')}, time-to-zone gap {_num(m.get('min_time_to_zone_gap_s'), 's')}"
             # the object sensor's first sight; with the LiDAR the ECU's tracks have no actor ids
             + _first_detected(m.get("first_detected"), s.get("occlusion")
                               and (s.get("sensor") or {}).get("kind") != "lidar")
             for vid, m in vrus[:MAX_VRU_LINES]]
    if len(vrus) > MAX_VRU_LINES:
        lines.append(f"   ... and {len(vrus) - MAX_VRU_LINES} more VRUs, further away (all in summary.json)")
    sensor = s.get("sensor") or {}
    if sensor.get("kind") == "lidar" and not sensor.get("perception"):
        lines.append("   sensor: LiDAR; no report from the ECU's perception")
    elif sensor.get("kind") == "lidar":
        li, pe = sensor.get("lidar") or {}, sensor.get("perception") or {}
        ms, cpu = pe.get("processing_ms") or {}, pe.get("processing_cpu_ms") or {}
        lines.append(f"   sensor: LiDAR {li.get('channels')} x {li.get('azimuths')} rays at {li.get('rate_hz'):g} Hz, "
                     f"{li.get('scans')} scans; the ECU's perception of {pe.get('scans')} scans "
                     f"({pe.get('mean_points_per_scan')} points each): {_num(ms.get('median'), 'ms')} median, "
                     f"{_num(ms.get('p99'), 'ms')} p99, {_num(ms.get('max'), 'ms')} max (CPU "
                     f"{_num(cpu.get('median'), 'ms')} median, {_num(cpu.get('p99'), 'ms')} p99); up to "
                     f"{pe.get('max_objects')} objects"
                     + "".join(f"; {pe[k]} {k.replace('_', ' ')}" for k in ("incomplete_scans", "scans_without_pose",
                                                                          "bad_points") if pe.get(k)))
    if s.get("sensor_model"):
        m = s["sensor_model"]
        lines.append("   sensor model: " + ", ".join(f"{k} {v:g}" for k, v in m.items() if k != "false_positives")
                     + f"; {m['false_positives']} false positives")
    for c in s.get("crosswalks") or []:
        lines.append(f"   crosswalk {c['index']}: occupied for {c['occupied_s']:.1f} s; ego "
                     + ("stopped short of it while occupied" if c["stopped_before"] else "never stopped short of it")
                     + (f"; ON IT WHILE OCCUPIED at t={c['entered_occupied_t_s']:.2f} s" if c["entered_while_occupied"]
                        else "; never on it while occupied"))
    return lines


def _tracking_and_time(s: dict) -> list[str]:
    lines = []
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
    if s.get("time_mode") == "realtime" and s.get("scheduling"):
        lines.append(" scheduling: " + ", ".join(f"{n} {w}" for n, w in sorted(s["scheduling"].items())))
    return lines


def _can_bus(s: dict) -> list[str]:
    lines = []
    hosts = (s.get("deployment") or {}).get("hosts") or {}
    if hosts:
        lines.append(" hosts: " + ", ".join(f"{p} {h['host']} ({h['address']})" for p, h in hosts.items()
                                             if p != "canbus"))
    if s.get("can_bus"):
        lines.append(f" CAN: {s['can_bus']}")
    members = s.get("can_bus_members")
    if members:
        strangers = members["strangers"]
        lines.append(f" CAN bus members: {', '.join(members['own']) or 'none of the rig'}"
                     + (f"; {len(strangers)} STRANGER(S)" if strangers else "; no stranger"))
        for st in strangers[:5]:
            ids = ", ".join(f"0x{i} x{n}" for i, n in sorted((st.get("frames_from") or {}).items()))
            lines.append(f"   {st['name']}: sent {st.get('frames_from_total') or 0} frames{' (' + ids + ')' if ids else ''}, "
                         f"received {st.get('frames_to') or 0}")
    load = s.get("can_bus_load")
    if load:
        lines.append(f" CAN bus load (simulated time, {load['bitrate_bps'] // 1000} kbit/s): "
                     f"{load['load_min_pct']}-{load['load_max_pct']} %"
                     + ("  OVER CAPACITY: a real bus at this bit rate could not carry it"
                        if load["load_min_pct"] > 100 else ""))
    if (s.get("rate_scale") or 1) > 1:
        lines.append(f" load test: every periodic message sent {s['rate_scale']} times per cycle (--rate-scale)")
    return lines


def _link_rows(s: dict) -> list[str]:
    lines = [f" {'link':<28}{'sent':>9}{'received':>10}{'dropped':>9}"]
    for kind in ("can", "udp", "gnss"):
        for msg, c in s["links"].get(kind, {}).items():
            if c["sent"] == 0 and c["received"] == 0:
                continue  # a message nobody in this run sends (VVE replay: the plant's state frames)
            if "receiver" in c:  # nobody in the rig listens (VVE replay: the real car's actuators)
                lines.append(f"  {kind + ' ' + msg:<27}{c['sent']:>9}{'-':>10}{'-':>9}  (for outside the rig)")
            else:
                extra = f"  (+{c['extra']} from another node)" if c.get("extra") else ""
                lines.append(f"  {kind + ' ' + msg:<27}{c['sent']:>9}{c['received']:>10}{c['dropped']:>9}{extra}")
    for link, st in (s.get("impairment") or {}).items():
        lines.append(f"  impairment {link}: {st['spec']}: {st['submitted']} submitted, {st['dropped']} lost, "
                     f"{st['duplicated']} duplicated, {st['reordered']} held back, {st['pending_at_end']} in flight at the end")
    return lines


def _checks(s: dict) -> list[str]:
    lines = []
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
    barrier = s.get("lockstep_barrier") or {}
    if barrier.get("foreign_datagrams") or barrier.get("ticks_resent"):
        lines.append(f"  lockstep barrier ({barrier['carrier']}): {barrier['foreign_datagrams']} datagrams not from a "
                     f"member (dropped), {barrier['ticks_resent']} ticks sent again")
    for proc, wd in (s.get("watchdogs") or {}).items():
        if wd.get("safe_state_entries"):
            lines.append(f"  watchdog {proc}: safe state entered {wd['safe_state_entries']} times "
                         f"({wd.get('safe_state_frames', 0)} frames), reasons {wd.get('reasons')}")
    return lines


def _totals_and_recording(s: dict) -> list[str]:
    t = s["totals"]
    lines = [f"  {'CAN frames total':<27}{t['can']['sent']:>9}{t['can']['received']:>10}{t['can']['dropped']:>9}",
             f"  {'UDP datagrams total':<27}{t['udp']['sent']:>9}{t['udp']['received']:>10}{t['udp']['dropped']:>9}"]
    rec = s.get("recorder") or {}
    if rec:
        lines.append(f" recorded {sum(rec.get('per_topic', {}).values())} records in "
                     f"{len(rec.get('per_topic', {}))} channels -> {s['run_dir']}/run.mcap")
    return lines + ["=" * RULE]


SECTIONS = (_head, _vrus_and_crosswalks, _tracking_and_time, _can_bus, _link_rows, _checks, _totals_and_recording)


def format_summary(s: dict) -> str:
    return "\n".join(line for section in SECTIONS for line in section(s))
