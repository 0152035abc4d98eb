"""The run's verdict and counts: ``summary.json`` and the one-screen text at the end of ``rig up``.

:func:`build_summary` puts together the parts: the link counts and checks (``links``), the verdict
and its reason (``verdict``); :func:`format_summary` (``text``) writes the one screen.
"""
from __future__ import annotations

from rig.summary.bus_members import actuation_problems, bus_members
from rig.summary.links import can_bus_load, link_checks, link_table, mark_unreceived
from rig.summary.text import format_summary, safety_words
from rig.summary.verdict import rig_problems, verdict_and_reason, vve_summary

__all__ = ["build_summary", "format_summary", "can_bus_load", "safety_words"]


def _timing(sup, sim_s: float, wall_total_s: float, reports: dict, members: dict | None) -> dict:
    clocks = {n: r.get("clock", {}) for n, r in reports.items() if "clock" in r}
    return {
        "sim_time_s": round(sim_s, 3), "run_wall_time_s": round(sup.wall_s, 3),
        "total_wall_time_s": round(wall_total_s, 3),
        # from the start of `rig up` (the interpreter's own start-up included) to lockstep tick 0
        # (real time: frame 0, which the supervisor sets 0.3 s after the start command)
        "startup_wall_time_s": (round(sup.first_tick_mono - sup.started_mono, 3)
                                if getattr(sup, "first_tick_mono", None) is not None else None),
        # forked from the supervisor (its imports shared: runtime.fork_start) or exec'd, and why
        "process_start": {"forked": sorted(n for n, b in getattr(sup, "started_by", {}).items() if b == "fork"),
                          "execed": sorted(n for n, b in getattr(sup, "started_by", {}).items() if b == "exec"),
                          "exec_because": getattr(sup, "fork_refused", None)},
        "realtime_factor": round(sim_s / sup.wall_s, 3) if sup.wall_s > 0 else None,
        "deadline_misses": {n: c.get("deadline_misses", 0) for n, c in clocks.items()},
        "slow_process_waits": getattr(sup, "busy_extensions", 0),
        # CPU time per frame in the run phase, every process (all threads) and the supervisor: where
        # the machine's cores go, against the frames' own work in clocks.*.step_cpu_time_us
        "run_cpu_per_frame_ms": ({n: round(1e3 * c / sup.frames_run, 3) for n, c in sup.run_cpu_s.items()}
                                 if getattr(sup, "run_cpu_s", None) and sup.frames_run else None),
        "clocks": clocks,
        # real time: what each loop with a deadline ran at (runtime.realtime_priority)
        "scheduling": {**{n: r["scheduling"] for n, r in reports.items() if r.get("scheduling")},
                       **({"canbus": members["scheduling"]} if (members or {}).get("scheduling") else {})},
    }


def _deployment(sup) -> dict:
    """Where the processes ran (``--deployment``), host and address per process."""
    dep = getattr(sup, "deployment", None)
    if dep is None or not dep.hosts:
        return {"source": "loopback (one host)", "hosts": {}}
    return {"source": dep.source, "leaves_loopback": dep.leaves_loopback,
            "hosts": {p: {"host": dep.host_of(p).name, "address": dep.address_of(p)}
                      for p in [*sup.procs, "supervisor"]}}


def _sensor_model(spec, world: dict) -> dict | None:
    """The detection model's settings where any is not ideal, and the false positives it made."""
    from runtime.scenario import DETECTION_MODEL_FIELDS, SensorSpec
    ideal = SensorSpec()
    set_ = {k: getattr(spec, k) for k in DETECTION_MODEL_FIELDS if getattr(spec, k) != getattr(ideal, k)}
    return {**set_, "false_positives": world.get("false_positives", 0)} if set_ else None


def _sensor(spec, reports: dict) -> dict:
    """Which sensor made the ECU's object list; with the LiDAR its scanner and the ECU's perception."""
    if spec.kind != "lidar":
        return {"kind": spec.kind}
    li = spec.lidar
    return {"kind": "lidar",
            "lidar": {"channels": li.channels, "azimuths": round(li.horizontal_fov_deg / li.horizontal_resolution_deg),
                      "rate_hz": li.rate_hz, "range_m": li.range_m, "scans": reports.get("world", {}).get("lidar_scans")},
            "perception": reports.get("ecu", {}).get("perception")}


def build_summary(sup, wall_total_s: float) -> dict:
    """``summary.json`` of the run the supervisor ``sup`` ran (its reports, options and timing)."""
    reports = sup.reports
    world = reports.get("world", {})
    links = link_table({k: v for k, v in reports.items() if k != "recorder"})
    mark_unreceived(links, set(sup.procs))
    recorder = reports.get("recorder")
    sim_s = sup.frames_run * sup.dt_s
    problems, recovery = rig_problems(sup, reports, recorder)
    checks = link_checks(reports, links)
    members = bus_members(sup.run_dir)
    problems += actuation_problems(members, checks["e2e"], checks["impairment"])
    vve = getattr(sup, "vve", None)
    vve_part = vve_summary(vve, reports, world, sup.dt_s) if vve else None
    verdict, reason = verdict_and_reason(sup.scenario, world, problems, vve_part,
                                         replay=bool(vve and vve["mode"] == "replay"))
    return {
        "scenario": sup.scenario.name, "run_dir": str(sup.run_dir),
        "time_mode": "realtime" if sup.opts.realtime else "lockstep", "safety": sup.opts.safety,
        "safety_controller": sup.scenario.ecu.safety if sup.opts.safety else "none",
        "plant": {"tyre_wheel_model": sup.scenario.plant.tyre_wheel_model},
        "verdict": verdict, "reason": reason,
        "error_detected_monotonic_ns": sup.error_detected_ns,
        "collision": bool(world.get("collision", False)), "min_distance_m": world.get("min_distance_m"),
        "ego_finished": bool(world.get("finished", False)),
        "vru": world.get("vru", {}),
        "occlusion": bool(world.get("occlusion")), "occluders": world.get("occluders", 0),
        "sensor_model": _sensor_model(sup.scenario.sensor, world),
        "sensor": _sensor(sup.scenario.sensor, reports),
        "crosswalks": world.get("crosswalks", []),
        "lateral": world.get("lateral", {}),
        **_timing(sup, sim_s, wall_total_s, reports, members),
        "can_bus": sup.can_description,
        "can_bus_members": members,
        "deployment": _deployment(sup),
        "can_bus_load": can_bus_load(links.get("can", {}), sim_s),
        "rate_scale": sup.opts.rate_scale,
        "links": links,
        "impairment": checks["impairment"],
        "e2e": checks["e2e"],
        "saturated": checks["saturated"],
        "foreign": checks["foreign"],
        "lockstep_barrier": _barrier(sup),
        "watchdogs": {n: r["watchdog"] for n, r in reports.items() if "watchdog" in r},
        "totals": checks["totals"],
        "recorder": recorder,
        "recording_recovery": recovery,
        "vve": vve_part,
        "ecu": reports.get("ecu", {}).get("findings", {}),
    }


def _barrier(sup) -> dict | None:
    """Lockstep: what carried the ticks (runtime.lockstep_barrier), datagrams dropped as not from
    a member, ticks sent again after a loss."""
    b = getattr(sup, "barrier", None)
    if b is None:
        return None
    return {"carrier": b.kind, "foreign_datagrams": b.foreign, "ticks_resent": b.resent}
