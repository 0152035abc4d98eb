"""A run folder (config.json, summary.json, run.mcap) read into the arrays the report plots."""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from .recording import (ACCELERATION, ACTORS, BRAKING, EGO_POSE, EVENTS, INTERVENING, SPEED, STEERING, WORLD,
                        Recording, ReportError, Series, intervals, number, read_recording, series_of)

MAX_VRUS_PLOTTED = 5          # the closest ones; more curves are unreadable
DEFAULT_PASS_DISTANCE_M = 2.0  # the socially acceptable distance, where the scenario does not say
VRU_KINDS = ("pedestrian", "bicyclist")
MOMENT_NAMES = {"start": "start", "first_intervention": "first safety intervention",
                "first_brake": "first brake command", "min_distance": "minimum distance", "collision": "collision",
                "end": "end"}


@dataclass
class Track:
    """Poses over time: t_s, x_m, y_m, yaw_rad, speed_mps (arrays of one length)."""
    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    speed_mps: np.ndarray
    source: str = ""

    def index_for_world_tick(self, t_s: float) -> int:
        """The pose the world used at tick ``t_s``: the latest one sent before it (else the first)."""
        return max(int(np.searchsorted(self.t_s, t_s - 1e-6, side="left")) - 1, 0)


@dataclass
class Actor:
    actor_id: int
    kind: str
    length_m: float
    width_m: float
    track: Track
    active: np.ndarray

    @property
    def is_vru(self) -> bool:
        return self.kind in VRU_KINDS


@dataclass
class VruCurves:
    """Distance and times to zone of one VRU, as the world computes them (docs/world_metrics.md).

    Distance: the smallest distance between the ego's and the VRU's footprints, 0 when they touch.
    Time to zone of a road user: the time until its footprint, translating at its current velocity,
    first touches the VRU's conflict zone (a disc of ``conflict_radius_m`` where the VRU's path crosses
    the ego's route); 0 inside it, NaN when stopped or its straight line misses the zone."""
    actor_id: int
    kind: str
    t_s: np.ndarray
    distance_m: np.ndarray
    ttz_ego_s: np.ndarray
    ttz_vru_s: np.ndarray
    source: str  # "recorded by the world" or "computed from /world/actors and /udp/EgoState"

    @property
    def min_index(self) -> int | None:
        if not np.isfinite(self.distance_m).any():
            return None
        return int(np.nanargmin(self.distance_m))

    @property
    def min_distance_m(self) -> float | None:
        k = self.min_index
        return None if k is None else float(self.distance_m[k])


@dataclass
class Moment:
    key: str        # start, first_intervention, first_brake, min_distance, collision, end
    label: str      # name, numbers and time, for the legend
    t_s: float      # the tick whose poses are drawn
    detail: str = ""   # who: "vru 1", "bicyclist 1"
    note: str = ""     # what happened, without the name and the time (the table has them in their own columns)

    @property
    def name(self) -> str:
        return MOMENT_NAMES.get(self.key, self.key.replace("_", " "))


@dataclass
class RunView:
    run_dir: Path
    config: dict
    summary: dict | None
    recording: Recording
    ego: Track | None
    ego_size_m: tuple[float, float]
    actors: dict[int, Actor]
    vrus: dict[int, VruCurves]
    speed: list[Series]
    steering: list[Series]
    acceleration: list[Series]
    interventions: list[tuple[float, float]]
    events: list[tuple[float, dict]]
    moments: list[Moment]
    warnings: list[str] = field(default_factory=list)

    @property
    def scenario(self) -> dict:
        return self.config.get("scenario") or {}

    @property
    def pass_distance_m(self) -> float:
        pc = self.scenario.get("pass_criteria") or {}
        return float(pc.get("min_distance_m") or DEFAULT_PASS_DISTANCE_M)

    def plotted_vrus(self) -> list[VruCurves]:
        """The closest VRUs, at most ``MAX_VRUS_PLOTTED``, closest first."""
        ranked = sorted(self.vrus.values(),
                        key=lambda c: math.inf if c.min_distance_m is None else c.min_distance_m)
        return ranked[:MAX_VRUS_PLOTTED]


def _read_json(path: Path, warnings: list[str]) -> dict | None:
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        warnings.append(f"{path.name} ignored: {exc}")
        return None
    if not isinstance(d, dict):
        warnings.append(f"{path.name} ignored: not a JSON object")
        return None
    return d


def _ego_track(rec: Recording) -> Track | None:
    for topic, keys in EGO_POSE:
        rows = [(t, *(number(m.get(k)) for k in keys)) for t, m in rec.messages(topic)]
        rows = [r for r in rows if all(math.isfinite(v) for v in r[1:4])]
        if rows:
            a = np.array(rows, dtype=float)
            return Track(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], source=topic)
    return None


def _actors(rec: Recording) -> dict[int, Actor]:
    rows: dict[int, list] = {}
    meta: dict[int, tuple[str, float, float]] = {}
    for t, m in rec.messages(ACTORS):
        for a in m.get("actors") or ():
            try:
                aid = int(a["actor_id"])
                row = (t, float(a["x_m"]), float(a["y_m"]), float(a["yaw_rad"]), float(a.get("speed_mps", 0.0)),
                       1.0 if a.get("active", True) else 0.0)
            except (KeyError, TypeError, ValueError):
                continue
            rows.setdefault(aid, []).append(row)
            meta[aid] = (str(a.get("kind", "?")), float(a.get("length_m") or 0.5), float(a.get("width_m") or 0.5))
    out = {}
    for aid in sorted(rows):
        arr = np.array(rows[aid], dtype=float)
        kind, length, width = meta[aid]
        out[aid] = Actor(aid, kind, length, width, Track(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4], ACTORS),
                         arr[:, 5] > 0.5)
    return out


def _recorded_vru_curves(rec: Recording, actors: dict[int, Actor]) -> dict[int, VruCurves]:
    msgs = rec.messages(WORLD)
    keys = set().union(*(d.keys() for _, d in msgs))
    ids = sorted(int(m.group(1)) for m in (re.fullmatch(r"vru(\d+)_distance_m", k) for k in keys) if m)
    out = {}
    t = np.array([t for t, _ in msgs])
    for vid in ids:
        col = lambda key: np.array([number(d.get(f"vru{vid}_{key}")) for _, d in msgs])
        kind = actors[vid].kind if vid in actors else "VRU"
        dist = col("distance_m")
        has = np.isfinite(dist)
        out[vid] = VruCurves(vid, kind, t[has], dist[has], col("ttz_ego_s")[has], col("ttz_vru_s")[has],
                             "recorded by the world")
    return out


def conflict_zones(config: dict) -> dict[int, tuple[float, float, float]]:
    """(x_m, y_m, radius_m) of each VRU's conflict zone, as the world builds it from the scenario."""
    from virtual_env.actors import Polyline, crossing_point
    sc = config.get("scenario") or {}
    try:
        route = Polyline(sc["ego"]["route_m"])
        out = {}
        for a in sc.get("actors") or ():
            if a.get("kind") in VRU_KINDS:
                x, y = crossing_point(Polyline(a["path_m"]), route)
                out[int(a["actor_id"])] = (x, y, float(a.get("conflict_radius_m", 2.5)))
        return out
    except (KeyError, TypeError, ValueError, IndexError):
        return {}


def computed_vru_curves(ego: Track, ego_size_m: tuple[float, float], actors: dict[int, Actor],
                        zones: dict[int, tuple[float, float, float]], ids: Iterable[int] | None = None,
                        with_ttz: Iterable[int] = ()) -> dict[int, VruCurves]:
    """Distance (and, for ``with_ttz``, time to zone) of each VRU, computed as the world computes it
    from the actors' recorded poses and the ego pose the world used at each tick."""
    from virtual_env.geometry import Footprint, footprint_distance_m
    from virtual_env.metrics import DiscZone, time_to_zone_s
    with_ttz = set(with_ttz)
    out = {}
    for aid, a in actors.items():
        if not a.is_vru or (ids is not None and aid not in ids):
            continue
        tr = a.track
        zone = DiscZone(*zones[aid]) if aid in zones else None
        dist, ttz_e, ttz_v = (np.full(len(tr.t_s), np.nan) for _ in range(3))
        for k, t in enumerate(tr.t_s):
            if t <= ego.t_s[0]:
                continue   # the world has no ego pose yet
            j = ego.index_for_world_tick(t)
            efp = Footprint(ego.x_m[j], ego.y_m[j], ego.yaw_rad[j], *ego_size_m)
            vfp = Footprint(tr.x_m[k], tr.y_m[k], tr.yaw_rad[k], a.length_m, a.width_m)
            dist[k] = footprint_distance_m(efp, vfp)
            if zone is not None and aid in with_ttz:
                ev = (ego.speed_mps[j] * math.cos(ego.yaw_rad[j]), ego.speed_mps[j] * math.sin(ego.yaw_rad[j]))
                vv = (tr.speed_mps[k] * math.cos(tr.yaw_rad[k]), tr.speed_mps[k] * math.sin(tr.yaw_rad[k]))
                ttz_e[k] = time_to_zone_s(zone, efp, ev)
                ttz_v[k] = time_to_zone_s(zone, vfp, vv)
        ok = np.isfinite(dist)
        clean = lambda x: np.where(np.isfinite(x), x, np.nan)[ok]
        out[aid] = VruCurves(aid, a.kind, tr.t_s[ok], dist[ok], clean(ttz_e), clean(ttz_v),
                             f"computed from {ACTORS} and {ego.source}")
    return out


def _first_at_or_above(s: Series | None, threshold: float) -> float | None:
    if s is None:
        return None
    hit = np.nonzero(np.nan_to_num(s.v) >= threshold)[0]
    return float(s.t_s[hit[0]]) if len(hit) else None


def _moments(view: RunView, intervening: Series | None, braking: Series | None) -> list[Moment]:
    t0 = min((a.track.t_s[0] for a in view.actors.values()), default=None)
    if view.ego is not None:
        t0 = view.ego.t_s[0] if t0 is None else min(t0, view.ego.t_s[0])
    if t0 is None:
        return []
    ends = [a.track.t_s[-1] for a in view.actors.values()]
    if view.ego is not None:
        ends.append(view.ego.t_s[-1])
    t_end = max(ends)
    out = [Moment("start", f"start, t = {t0:.2f} s", float(t0), note="the first recorded pose")]
    t_int = _first_at_or_above(intervening, 0.5)
    if t_int is not None:
        out.append(Moment("first_intervention", f"first safety intervention, t = {t_int:.2f} s", t_int,
                          note="the safety filter first changed the nominal command"))
    else:
        t_brake = _first_at_or_above(braking, 1e-6)
        if t_brake is not None:
            out.append(Moment("first_brake", f"first brake command, t = {t_brake:.2f} s", t_brake,
                              note="the ECU first commanded a brake torque (no safety intervention)"))
    collision = next(((t, e) for t, e in view.events if e.get("event") == "collision"), None)
    closest = min((c for c in view.vrus.values() if c.min_index is not None),
                  key=lambda c: c.min_distance_m, default=None)
    if closest is not None:
        k = closest.min_index
        t_min = float(closest.t_s[k])
        if collision is None or abs(t_min - collision[0]) > 0.05:
            out.append(Moment("min_distance", f"minimum distance {closest.distance_m[k]:.2f} m "
                              f"(VRU {closest.actor_id}), t = {t_min:.2f} s", t_min, f"vru {closest.actor_id}",
                              note=f"{closest.distance_m[k]:.2f} m between the ego and VRU {closest.actor_id} "
                                   f"({closest.kind})"))
    ends_at_collision = False
    if collision is not None:
        t_c, e = collision
        d = e.get("detail") or {}
        t_exact = number(d.get("t_s"))
        aid = d.get("actor_id", "?")
        who = f"{view.actors[aid].kind} {aid}" if aid in view.actors else f"actor {aid}"
        ends_at_collision = abs(t_end - t_c) <= 0.005
        out.append(Moment("collision", f"collision with {who}, t = {(t_exact if math.isfinite(t_exact) else t_c):.2f} s"
                          + (" (the run ends)" if ends_at_collision else ""), float(t_c), who,
                          note=f"the ego touched {who}" + ("; the run ends" if ends_at_collision else "")))
    same_tick = [m for m in out if m.key != "start" and abs(m.t_s - t_end) <= 0.005]
    if same_tick:   # one footprint per tick: the last moment also marks the end
        if not ends_at_collision:
            same_tick[-1].label += " (the recording ends)"
            same_tick[-1].note += "; the recording ends"
    else:
        out.append(Moment("end", f"end, t = {t_end:.2f} s", float(t_end), note="the last recorded pose"))
    return sorted(out, key=lambda m: m.t_s)


def _vru_curves(config: dict, rec: Recording, ego: Track | None, ego_size: tuple[float, float],
                actors: dict[int, Actor], prefer_recorded: bool) -> dict[int, VruCurves]:
    """The world's recorded curves where there are some, else computed from the poses."""
    vrus = _recorded_vru_curves(rec, actors) if prefer_recorded else {}
    missing = [aid for aid, a in actors.items() if a.is_vru and aid not in vrus]
    if missing and ego is not None:
        zones = conflict_zones(config)
        if len(missing) <= MAX_VRUS_PLOTTED:
            computed = computed_vru_curves(ego, ego_size, actors, zones, ids=missing, with_ttz=missing)
        else:   # times to zone only for the closest ones, the ones plotted
            computed = computed_vru_curves(ego, ego_size, actors, zones, ids=missing)
            closest = sorted(computed.values(), key=lambda c: math.inf if c.min_distance_m is None else c.min_distance_m)
            ttz_ids = [c.actor_id for c in closest[:MAX_VRUS_PLOTTED]]
            computed.update(computed_vru_curves(ego, ego_size, actors, zones, ids=ttz_ids, with_ttz=ttz_ids))
        vrus.update(computed)
    return dict(sorted(vrus.items()))


def load_run(run_dir: Path, prefer_recorded: bool = True) -> RunView:
    """Everything the report shows of one run folder. ``prefer_recorded=False`` computes the VRU
    distances and times to zone from the actors and the ego pose even where the world recorded them."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise ReportError(f"{run_dir}: no such run folder")
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: not a folder (give the run's folder, the one that holds run.mcap)")
    mcap = run_dir / "run.mcap"
    if not mcap.is_file():
        raise ReportError(f"{mcap}: no run.mcap in this folder; is {run_dir} a run folder of rig up?")
    warnings: list[str] = []
    config = _read_json(run_dir / "config.json", warnings) or {}
    if not config:
        warnings.append("no config.json: no map, route or conflict zones; ego footprint of default size")
    summary = _read_json(run_dir / "summary.json", warnings)
    if summary is None:
        warnings.append("no summary.json: the run did not finish, so there is no verdict; "
                        "the figures come from the recording")
    rec = read_recording(mcap)
    if not rec.complete:
        warnings.append(f"the recording ends early (no MCAP summary section; a recorder that was stopped "
                        f"or killed): {rec.n_messages} messages recovered, up to t = {rec.t_end_s:.2f} s")

    ego_spec = (config.get("scenario") or {}).get("ego") or {}
    ego_size = (float(ego_spec.get("length_m") or 4.8), float(ego_spec.get("width_m") or 1.9))
    ego = _ego_track(rec)
    actors = _actors(rec)
    vrus = _vru_curves(config, rec, ego, ego_size, actors, prefer_recorded)
    series = lambda table: [s for s in (series_of(rec, label, src) for label, src in table) if s is not None]
    intervening = series_of(rec, "safety filter intervening", INTERVENING)
    braking = series_of(rec, "brake command", BRAKING)
    view = RunView(run_dir=run_dir, config=config, summary=summary, recording=rec, ego=ego, ego_size_m=ego_size,
                   actors=actors, vrus=vrus, speed=series(SPEED), steering=series(STEERING),
                   acceleration=series(ACCELERATION), interventions=intervals(intervening),
                   events=rec.messages(EVENTS), moments=[], warnings=warnings)
    view.moments = _moments(view, intervening, braking)
    if ego is None:
        warnings.append("no ego pose in the recording (/udp/EgoState, /telemetry/plant)")
    return view
