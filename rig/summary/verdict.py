"""The run's verdict and its reason: what went wrong with the rig itself, else the scenario's
pass criteria in order (collision, distance, divergence, lateral error, crosswalks, finishing)."""
from __future__ import annotations

from recorder.recovery import recovery_report


def rig_problems(sup, reports: dict, recorder: dict | None) -> tuple[list[str], dict | None]:
    """What makes the run an error (a process's failure, a missing report, an unfinished
    recording), and the recovery of ``run.mcap`` when the recorder did not report."""
    problems: list[str] = []
    if sup.error:
        problems.append(sup.error)
    for name in ("plant", "gnss", "ecu", "world"):
        if name in sup.procs and name not in reports:
            problems.append(f"no final report from {name}")
    recovery = None
    if sup.procs and recorder is None:
        recovery = recovery_report(sup.run_dir)
        if recovery.get("missing"):
            problems.append("the recorder did not report and wrote no run.mcap")
        elif recovery["complete"]:
            problems.append("the recorder did not report")
        else:
            known = (f"{recovery['recovered']} of {recovery['written']} records written "
                     f"({recovery['recovered_pct']} %)") if recovery["written"] else f"{recovery['recovered']} records"
            problems.append(f"the recorder did not report; run.mcap is unfinished: a stream reader "
                            f"(recorder.recovery.recover_messages) recovers {known}")
    elif recorder and recorder.get("missing"):
        problems.append(f"records missing from run.mcap: {recorder['missing']}")
    if recorder and recorder.get("bad_batches"):
        problems.append(f"the recorder dropped {recorder['bad_batches']} malformed record batches")
    if recorder and recorder.get("candump_unreadable"):
        problems.append(f"{recorder['candump_unreadable']} CAN records without a readable frame id and data: "
                        f"in run.mcap, not in can.log")
    return problems, recovery


def actor_name(world: dict, actor_id) -> str:
    """"VRU 1 (bicyclist)" for an actor the world measured, else "actor 1"."""
    m = (world.get("vru") or {}).get(str(actor_id)) or (world.get("vru") or {}).get(actor_id)
    return f"VRU {actor_id} ({m['kind']})" if m and m.get("kind") else f"actor {actor_id}"


def vve_summary(vve: dict, reports: dict, world: dict, frame_s: float) -> dict:
    """VVE: the trace, the transform, what the receivers saw, and when the ECU first reacted."""
    ecu = reports.get("ecu", {})
    findings = ecu.get("findings") or {}
    first = findings.get("first_intervention_t_s")
    safe_t = findings.get("first_safe_state_t_s")
    contact = world.get("collision_t_s")
    acted = []
    if first is not None:
        acted.append(f"the ECU first intervened (braking) at t={first:.2f} s")
    if safe_t is not None:
        frames = ((ecu.get("watchdog") or {}).get("safe_state_frames") or 0)
        why = ", ".join(findings.get("first_safe_state_reasons") or []) or "?"
        acted.append(f"the ECU {'also ' if acted else ''}held its safe state (braking, steering held) from "
                     f"t={safe_t:.2f} s for {frames * frame_s:.2f} s in all (first because: {why})")
    finding = "; ".join(acted) if acted else "the ECU never intervened"
    first = first if first is not None else safe_t
    if contact is not None:
        finding += (f"; on the recorded path the car meets {actor_name(world, world.get('collision_with'))} "
                    f"at t={contact:.2f} s"
                    + (f", {contact - first:.2f} s after that first intervention" if first is not None else ""))
    elif world.get("min_distance_m") is not None:
        finding += f"; the recorded path passes the VRUs at {world['min_distance_m']:.2f} m at the least"
    if world.get("gnss_trace_ended_t_s") is not None:
        finding += (f"; the GNSS trace ran out at t={world['gnss_trace_ended_t_s']:.2f} s, before the scenario's "
                    "end, so the run ended there")
    gnss = reports.get("gnss", {})
    if gnss.get("source_ended_t_s") is not None:
        finding += (f"; the live GNSS source ended at t={gnss['source_ended_t_s']:.2f} s "
                    f"({(gnss.get('source') or {}).get('ended')}), so the run ended there")
    seg = vve.get("segment_start_s")
    out = {"mode": vve["mode"], "trace": vve["trace"], "segment_start_s": None if seg is None else round(seg, 3),
           "fixes_sent": gnss.get("fixes_sent"), "quality_sent": gnss.get("quality_sent"),
           "ecu": {k: v for k, v in (ecu.get("vve") or {}).items() if k != "fix_use_monotonic_ns"},
           "transform": vve["transform"], "actors_moved": vve["actors_moved"],
           "map_moved": vve.get("map_moved"),
           "first_intervention_t_s": first, "contact_t_s": contact, "finding": finding}
    if vve["mode"] == "live":
        out["live"] = {"source": vve["live"]["source"], "alignment": vve["alignment"],
                       "source_stats": gnss.get("source"), "fixes_before_start": gnss.get("fixes_before_start"),
                       "source_ended_t_s": gnss.get("source_ended_t_s"),
                       "arrival_to_ecu_use_ms": arrival_to_use_ms(gnss.get("fix_arrival_monotonic_ns") or {},
                                                                  (ecu.get("vve") or {}).get("fix_use_monotonic_ns") or {})}
    return out


def arrival_to_use_ms(arrival_ns: dict[str, int], use_ns: dict[str, int]) -> dict:
    """VVE live: from a fix's arrival at the bridge to the ECU's first use of it, over the fixes
    both saw (one host, one CLOCK_MONOTONIC): count, median, p99 and max in milliseconds."""
    lat = sorted((use_ns[k] - a) / 1e6 for k, a in arrival_ns.items() if k in use_ns)
    if not lat:
        return {"fixes": 0, "median": None, "p99": None, "max": None}
    pick = lambda q: round(lat[min(len(lat) - 1, int(q * (len(lat) - 1) + 0.5))], 3)  # noqa: E731
    return {"fixes": len(lat), "median": pick(0.5), "p99": pick(0.99), "max": round(lat[-1], 3)}


def _failed_criterion(scenario, world: dict) -> str | None:
    """The first pass criterion the run broke, as the reason, or None."""
    pc = scenario.pass_criteria
    min_d = world.get("min_distance_m")
    lateral = world.get("lateral", {})
    if world.get("collision"):
        t = world.get("collision_t_s")
        return (f"collision with {actor_name(world, world.get('collision_with'))}"
                + ("" if t is None else f" at t={t:.2f} s"))
    if min_d is not None and min_d < pc.min_distance_m:
        return f"minimum distance {min_d:.2f} m < {pc.min_distance_m} m"
    if lateral.get("diverged"):
        return f"the ego diverged from its route (over {scenario.end.diverged_lateral_error_m} m)"
    if pc.max_lateral_error_m is not None and (lateral.get("max_abs_error_m") or 0.0) > pc.max_lateral_error_m:
        return f"maximum lateral error {lateral['max_abs_error_m']:.2f} m > {pc.max_lateral_error_m} m"
    entered = [c for c in world.get("crosswalks", []) if c.get("entered_while_occupied")]
    if pc.yield_at_crosswalks and entered:
        c = entered[0]
        return (f"the ego entered crosswalk {c['index']} at t={c['entered_occupied_t_s']:.2f} s "
                "while a pedestrian was on it")
    if pc.ego_must_finish and not world.get("finished", False):
        return "the ego did not finish the route in time"
    return None


def _criteria_met(scenario, world: dict) -> str:
    pc = scenario.pass_criteria
    met = ["no collision"]
    if world.get("min_distance_m") is not None:
        met.append(f"minimum distance >= {pc.min_distance_m} m")
    if pc.max_lateral_error_m is not None:
        met.append(f"lateral error <= {pc.max_lateral_error_m} m")
    if pc.yield_at_crosswalks:
        met.append("never on an occupied crosswalk")
    if pc.ego_must_finish:
        met.append("route finished")
    return ", ".join(met)


def verdict_and_reason(scenario, world: dict, problems: list[str], vve_finding: dict | None,
                       replay: bool) -> tuple[str, str]:
    """("error" | "replayed" | "fail" | "pass", the reason in words)."""
    if problems:
        return "error", "; ".join(problems)
    if replay:
        # Open loop: the recorded car cannot react, so there is no pass or fail, only what the ECU did.
        return "replayed", vve_finding["finding"]
    # VVE live: the real car drove the scenario, so its criteria hold; what the ECU did goes beside them
    also = f"; {vve_finding['finding']}" if vve_finding and vve_finding["mode"] == "live" else ""
    failed = _failed_criterion(scenario, world)
    if failed is not None:
        return "fail", failed + also
    return "pass", _criteria_met(scenario, world) + also
