"""How well the ECU's LiDAR perception sees the world: position error, recall, detection range per
object class, track latency, false tracks and processing time, against the world's ground truth.

    python benchmarks/perception.py [--scenarios S1,S2,...] [--json FILE]

For every scenario (default: the catalogue's and the occlusion variants) the world runs in this
process with its virtual LiDAR (``virtual_env.lidar``, the scenario's ``[sensor.lidar]``), the ego
driven along its route at the route speed (no controller: the scans, not the braking, are
measured), every scan packed as the wire packs it (``transport.udp_codec.PointCloud``: 1 cm
steps) and handed to the ECU's perception (``ecu.perception``) with the sensor pose the ECU
would use. Every scan is compared with the world's actors at the scan's time:

* an actor is *visible* in a scan when at least ``MIN_POINTS`` returns hit it (the scan's labels)
  within the perception's range;
* the confirmed tracks are matched one to one to the actors in range (Hungarian on centre
  distance, gate ``GATE_M``); position error is the centre distance of a match, velocity error
  the difference of the velocity vectors;
* recall: visible samples with a matching track / visible samples;
* detection range: the sensor's distance to the actor at its first matched track;
* track latency: the time from an actor's first visible scan to its first matched track;
* false tracks: confirmed tracks matched to no actor, per scan, apart those on a map occluder
  (a parked car is a real object, just not a scripted actor).

The per-scan processing time of the perception (and of the scan itself, the world's cost) is
timed with ``time.perf_counter`` around the call: median, p99 and max, with the points per scan.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ecu.lidar_objects import LidarObjectSource   # noqa: E402  (the ECU's own sensor-pose rule)
from ecu.perception import LidarPerception, PerceptionConfig   # noqa: E402
from runtime.scenario import SCENARIO_DIR, load_scenario   # noqa: E402
from transport.udp_codec import PointCloud   # noqa: E402
from virtual_env.actors import Polyline   # noqa: E402
from virtual_env.world import EgoPose, World   # noqa: E402

MIN_POINTS = 3
GATE_M = 2.0
OCCLUDER_MARGIN_M = 1.0
EXTRA = ("fars310_parked_cars", "fars220_corner_buildings", "crosswalk_parked_van")
CLASSES = ("pedestrian", "bicyclist", "vehicle")


def default_scenarios() -> list[str]:
    names = [p.stem for p in sorted(SCENARIO_DIR.glob("*.toml")) if load_scenario(str(p)).catalogue]
    return names + [n for n in EXTRA if n not in names]


def _near_occluder(x: float, y: float, polygons: list[np.ndarray]) -> bool:
    for poly in polygons:
        lo, hi = poly.min(axis=0) - OCCLUDER_MARGIN_M, poly.max(axis=0) + OCCLUDER_MARGIN_M
        if lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]:
            return True
    return False


def run_scenario(name: str) -> dict:
    sc = load_scenario(name)
    sc = dataclasses.replace(sc, sensor=dataclasses.replace(sc.sensor, kind="lidar"))
    world = World(sc, dt_s=0.01, seed=sc.seed)
    cfg = PerceptionConfig()
    perception = LidarPerception(cfg)
    pose_of = LidarObjectSource(sc.sensor.lidar, cfg).sensor_pose
    route = Polyline(sc.ego.route_m)
    s0 = route.project(sc.ego.start.x_m, sc.ego.start.y_m)
    speed = sc.ego.speed_mps
    occluders = [np.array(o.polygon_m) for o in sc.map.occluders]
    frames = int(round(sc.end.duration_s / 0.01))
    samples = {k: {"visible": 0, "matched": 0, "pos_err": [], "vel_err": []} for k in CLASSES}
    first_visible: dict[int, float] = {}
    first_track: dict[int, tuple[float, float]] = {}
    kinds = {a.spec.actor_id: a.spec.kind for a in world.actors}
    false_tracks = static_tracks = scans = 0
    scan_ms, perc_ms, points = [], [], []
    for frame in range(frames + 1):
        t_s = frame * 0.01
        s_m = s0 + speed * t_s
        if s_m > route.length_m:
            break
        x, y, yaw = route.at(s_m)
        world.set_ego(EgoPose(x, y, yaw, speed))
        t0 = time.perf_counter()
        res = world.step(frame, t_s)
        if res.scan is None:
            continue
        scan_ms.append((time.perf_counter() - t0) * 1e3)
        scan = res.scan
        wire = PointCloud.points_of(scan.points_m, scan.ring)
        sx, sy, sz, syaw = pose_of(x, y, yaw)
        t0 = time.perf_counter()
        tracks = perception.process(PointCloud.xyz_m(wire), wire["ring"], (sx, sy, sz, syaw), t_s)
        perc_ms.append((time.perf_counter() - t0) * 1e3)
        points.append(len(wire))
        scans += 1
        hits = dict(zip(*np.unique(scan.label, return_counts=True)))
        actors = []
        for a in world.actors:
            ax, ay, _ = a.pose()
            dist = math.hypot(ax - sx, ay - sy)
            if dist > cfg.max_range_m:
                continue
            vis = int(hits.get(a.spec.actor_id, 0)) >= MIN_POINTS
            actors.append((a.spec.actor_id, ax, ay, *a.velocity(), dist, vis))
            if vis and a.spec.actor_id not in first_visible:
                first_visible[a.spec.actor_id] = t_s
        matched_tracks = set()
        if actors and tracks:
            cost = np.array([[math.hypot(tr.x_m - a[1], tr.y_m - a[2]) for tr in tracks] for a in actors])
            rows, cols = linear_sum_assignment(np.minimum(cost, 1e3))
            for r, c in zip(rows, cols):
                if cost[r, c] > GATE_M:
                    continue
                matched_tracks.add(c)
                aid, ax, ay, avx, avy, dist, vis = actors[r]
                tr = tracks[c]
                k = samples.get(kinds[aid])
                if k is not None and vis:
                    k["matched"] += 1
                    k["pos_err"].append(cost[r, c])
                    k["vel_err"].append(math.hypot(tr.vx_mps - avx, tr.vy_mps - avy))
                if aid not in first_track:
                    first_track[aid] = (t_s, dist)
        for aid, *_rest, vis in actors:
            if vis and kinds[aid] in samples:
                samples[kinds[aid]]["visible"] += 1
        for c, tr in enumerate(tracks):
            if c not in matched_tracks:
                if _near_occluder(tr.x_m, tr.y_m, occluders):
                    static_tracks += 1
                else:
                    false_tracks += 1
    per_actor = []
    for aid, kind in kinds.items():
        per_actor.append({"actor_id": aid, "kind": kind, "first_visible_t_s": first_visible.get(aid),
                          "first_track_t_s": first_track.get(aid, (None,))[0],
                          "first_track_distance_m": first_track.get(aid, (None, None))[1]})
    return {"scenario": name, "scans": scans, "samples": samples, "actors": per_actor,
            "false_tracks": false_tracks, "static_structure_tracks": static_tracks,
            "scan_ms": scan_ms, "perception_ms": perc_ms, "points": points}


def _q(values, q):
    return float(np.quantile(values, q)) if len(values) else None


def _fmt(v, unit="", digits=2):
    return "-" if v is None else f"{v:.{digits}f}{unit}"


def summarise(results: list[dict]) -> dict:
    per_class = {}
    for k in CLASSES:
        vis = sum(r["samples"][k]["visible"] for r in results)
        mat = sum(r["samples"][k]["matched"] for r in results)
        pos = [e for r in results for e in r["samples"][k]["pos_err"]]
        vel = [e for r in results for e in r["samples"][k]["vel_err"]]
        acts = [a for r in results for a in r["actors"] if a["kind"] == k]
        ranges = [a["first_track_distance_m"] for a in acts if a["first_track_distance_m"] is not None]
        lat = [a["first_track_t_s"] - a["first_visible_t_s"] for a in acts
               if a["first_track_t_s"] is not None and a["first_visible_t_s"] is not None]
        per_class[k] = {"actors": len(acts), "tracked": len(ranges), "visible_samples": vis,
                        "recall": mat / vis if vis else None,
                        "position_error_m": {"median": _q(pos, 0.5), "p95": _q(pos, 0.95)},
                        "velocity_error_mps": {"median": _q(vel, 0.5), "p95": _q(vel, 0.95)},
                        "detection_range_m": {"median": _q(ranges, 0.5), "min": min(ranges, default=None),
                                              "max": max(ranges, default=None)},
                        "track_latency_s": {"median": _q(lat, 0.5), "max": max(lat, default=None)}}
    perc = [m for r in results for m in r["perception_ms"]]
    scan = [m for r in results for m in r["scan_ms"]]
    pts = [p for r in results for p in r["points"]]
    scans = sum(r["scans"] for r in results)
    return {"scenarios": len(results), "scans": scans, "classes": per_class,
            "false_tracks_per_scan": sum(r["false_tracks"] for r in results) / scans if scans else None,
            "static_structure_tracks_per_scan": sum(r["static_structure_tracks"] for r in results) / scans
            if scans else None,
            "perception_ms": {"median": _q(perc, 0.5), "p99": _q(perc, 0.99), "max": max(perc, default=None)},
            "scan_ms": {"median": _q(scan, 0.5), "p99": _q(scan, 0.99), "max": max(scan, default=None)},
            "points_per_scan": {"mean": float(np.mean(pts)) if pts else None, "max": max(pts, default=None)}}


def print_summary(s: dict) -> None:
    print(f"\nLiDAR perception over {s['scenarios']} scenarios, {s['scans']} scans "
          f"({_fmt(s['points_per_scan']['mean'], '', 0)} points per scan on average, max {s['points_per_scan']['max']})")
    print("| class | actors (tracked) | recall | position error median / p95 | velocity error median / p95 "
          "| detection range median (min-max) | track latency median / max |")
    print("|---|---|---|---|---|---|---|")
    for k, c in s["classes"].items():
        if not c["actors"]:
            continue
        pe, ve, dr, tl = c["position_error_m"], c["velocity_error_mps"], c["detection_range_m"], c["track_latency_s"]
        print(f"| {k} | {c['actors']} ({c['tracked']}) | {_fmt(c['recall'] and 100 * c['recall'], ' %', 1)} "
              f"| {_fmt(pe['median'], ' m')} / {_fmt(pe['p95'], ' m')} | {_fmt(ve['median'], ' m/s')} / "
              f"{_fmt(ve['p95'], ' m/s')} | {_fmt(dr['median'], ' m', 1)} ({_fmt(dr['min'], '', 1)}-"
              f"{_fmt(dr['max'], ' m', 1)}) | {_fmt(tl['median'], ' s')} / {_fmt(tl['max'], ' s')} |")
    print(f"false tracks per scan: {_fmt(s['false_tracks_per_scan'], '', 3)}; tracks on map occluders "
          f"(parked cars, buildings) per scan: {_fmt(s['static_structure_tracks_per_scan'], '', 3)}")
    p, w = s["perception_ms"], s["scan_ms"]
    print(f"perception per scan: median {_fmt(p['median'], ' ms')}, p99 {_fmt(p['p99'], ' ms')}, max "
          f"{_fmt(p['max'], ' ms')} (the ECU's cycle is 10 ms); the world's scan: median {_fmt(w['median'], ' ms')}, "
          f"p99 {_fmt(w['p99'], ' ms')}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default=None, help="S1,S2,... (default: the catalogue and the occlusion variants)")
    ap.add_argument("--json", type=Path, default=None, help="write the per-scenario results and the summary here")
    args = ap.parse_args(argv)
    names = [n for n in (args.scenarios or "").split(",") if n] or default_scenarios()
    results = []
    t0 = time.monotonic()
    for i, n in enumerate(names, 1):
        r = run_scenario(n)
        results.append(r)
        print(f"[{i}/{len(names)}] {n}: {r['scans']} scans, perception median "
              f"{_fmt(_q(r['perception_ms'], 0.5), ' ms')}, false tracks {r['false_tracks']} "
              f"({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)
    s = summarise(results)
    print_summary(s)
    if args.json:
        slim = [{k: v for k, v in r.items() if k not in ("scan_ms", "perception_ms", "points")} for r in results]
        for r in slim:
            for c in r["samples"].values():
                c.pop("pos_err"), c.pop("vel_err")
        args.json.write_text(json.dumps({"summary": s, "scenarios": slim}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
