"""``rig report RUN_DIR``: plots and one HTML page of a run, read back from its ``run.mcap``.

The figures follow the seed thesis's figs. 4.16-4.21 and 5.12-5.13. Each is a PNG in the report
folder (default ``RUN_DIR/report/``):

* ``trajectories.png``: bird's-eye view (map frame, ENU, equal axis scaling) of the ego and every
  actor, with the lanes, the ego's route and each VRU's conflict zone, and the footprints (oriented
  rectangles) of the ego and every actor at the key moments: start, first safety intervention (or,
  in a run without one, first brake command), minimum distance, collision, end. Left the whole run,
  right a zoom on the closest approach with the minimum distance drawn between the two footprints.
* ``speed.png``: the plant's speed and the target speed of the ECU's decision layer.
* ``steering.png``: the nominal road-wheel angle (path tracker), the command after the safety
  filter and the plant's actual angle.
* ``acceleration.png``: the nominal acceleration (speed controller), the command after the safety
  filter and the plant's actual longitudinal acceleration.
* ``distance.png``: footprint distance to each VRU, with the 2 m socially acceptable distance
  (the scenario's ``pass.min_distance_m``).
* ``time_to_zone.png``: time to zone of the ego and of each VRU.

Every time plot shades the ticks on which the safety filter changed the nominal command
(``/telemetry/ecu.safety_intervened``) and marks the key moments. With many VRUs only the
``MAX_VRUS_PLOTTED`` closest ones get a curve.

Definitions (as the world computes them, docs/world_metrics.md):

* distance ``d(t)``: the smallest distance between the ego's and the VRU's footprints, 0 when they
  touch (:func:`virtual_env.geometry.footprint_distance_m`). Taken from ``/telemetry/world``
  (``vru<ID>_distance_m``) where the world recorded it; otherwise computed the same way from
  ``/world/actors`` and the ego pose the world used at that tick: the latest ``/udp/EgoState`` sent
  before it (in lockstep exactly the world's input; tests check that both agree).
* time to zone ``TTZ(t)`` of a road user: the time until its footprint, translating at its current
  velocity, first touches the VRU's conflict zone, the disc of radius ``conflict_radius_m`` (scenario)
  centred where the VRU's path crosses the ego's route. 0 while it touches the zone; undefined (not
  drawn) when the road user is stopped or its straight line misses the zone, e.g. an ego that has
  passed it. Taken from ``vru<ID>_ttz_ego_s`` / ``vru<ID>_ttz_vru_s``, otherwise computed with
  :func:`virtual_env.metrics.time_to_zone_s` from the same inputs as the distance. Where the two
  curves cross, ego and VRU would reach the zone together; ``|TTZ_ego - TTZ_vru|`` is the
  time-to-zone gap whose minimum the summary reports.

The recording is read with :func:`rig.recorder.recover_messages`, a stream reader that never seeks,
so the recording of a killed recorder (no MCAP summary section) still reports, up to its last whole
chunk; the page says so. Besides the PNGs the report folder gets ``report.html`` (self-contained:
the images are embedded and also linked), ``report.json`` (the key moments and figures, for
scripts) and ``foxglove_layout.json``, a Foxglove Studio layout for the run whose message paths are
checked against the recording. ``docs/foxglove/vve_rig_layout.json`` is the same layout for
FARS 145, written by ``python -m rig.report --write-docs-layout``.
"""
from __future__ import annotations

import argparse
import base64
import html
import json
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from rig.errors import RigError

MCAP_MAGIC = b"\x89MCAP0\r\n"
MAX_VRUS_PLOTTED = 5          # the closest ones; more curves are unreadable
DEFAULT_PASS_DISTANCE_M = 2.0  # the socially acceptable distance, where the scenario does not say
VRU_KINDS = ("pedestrian", "bicyclist")
DPI = 110
DOCS_LAYOUT = Path(__file__).resolve().parent.parent / "docs" / "foxglove" / "vve_rig_layout.json"
DOCS_LAYOUT_VRU_IDS = (1,)    # FARS 145's bicyclist

# Which recorded values the plots (and the Foxglove layout) show: label -> (topic, field path) sources,
# the first one the recording has wins. The Foxglove layout uses the first source of each.
SPEED = (("actual (plant)", (("/telemetry/plant", "speed_mps"), ("/can/VehicleDynamics", "signals.LongitudinalSpeed"))),
         ("target (ECU decision layer)", (("/telemetry/ecu", "decision_target_speed_mps"),)))
STEERING = (("nominal (path tracker)", (("/telemetry/ecu", "steer_nominal_rad"),)),
            ("command (after the safety filter)", (("/telemetry/ecu", "steer_cmd_rad"),
                                                   ("/can/SteeringCommand", "signals.SteerAngleCmd"))),
            ("actual (plant)", (("/telemetry/plant", "steer_angle_rad"), ("/can/VehicleMotion", "signals.SteerAngle"))))
ACCELERATION = (("nominal (speed controller)", (("/telemetry/ecu", "accel_nominal_mps2"),)),
                ("command (after the safety filter)", (("/telemetry/ecu", "accel_cmd_mps2"),)),
                ("actual (plant)", (("/telemetry/plant", "ax_mps2"), ("/can/VehicleDynamics", "signals.LongAccel"))))
INTERVENING = (("/telemetry/ecu", "safety_intervened"), ("/can/SteeringCommand", "signals.SafetyFilterActive"))
BRAKING = (("/telemetry/ecu", "brake_torque_cmd_Nm"), ("/can/LongitudinalCommand", "signals.BrakeTorqueCmd"))
# The ego pose the world receives (EgoState), else the plant's own.
EGO_POSE = (("/udp/EgoState", ("x_m", "y_m", "yaw_rad", "speed_mps")),
            ("/telemetry/plant", ("x_m", "y_m", "yaw_rad", "speed_mps")))
WORLD = "/telemetry/world"
ACTORS = "/world/actors"
EVENTS = "/events"

COLORS = {"ego": "#1f5fbf", "bicyclist": "#2e9a3a", "pedestrian": "#0c8599", "vehicle": "#6d6d6d"}
MOMENT_STYLE = {"start": "#8a8a8a", "first_intervention": "#f08c00", "first_brake": "#f08c00",
                "min_distance": "#b5179e", "collision": "#d62828", "end": "#222222"}
INTERVENTION_SHADE = "#ffd8a8"
ZOOM_NAMES = {"collision": "collision", "min_distance": "minimum distance", "first_intervention":
              "first safety intervention", "first_brake": "first brake command"}


class ReportError(RigError):
    """The run cannot be reported; the message names the file or folder and what is wrong with it."""


# --- reading the recording -----------------------------------------------------------------------

class Recording:
    """The messages of one ``run.mcap``, per topic in log order; JSON decoded on first use."""

    def __init__(self, path: Path, messages: list[tuple[str, int, bytes]], complete: bool) -> None:
        self.path = path
        self.complete = complete
        self.n_messages = len(messages)
        self._raw: dict[str, list[tuple[int, bytes]]] = {}
        for topic, t_ns, data in messages:
            self._raw.setdefault(topic, []).append((t_ns, data))
        self._decoded: dict[str, list[tuple[float, dict]]] = {}
        self.undecodable = 0

    @property
    def counts(self) -> dict[str, int]:
        return {t: len(v) for t, v in sorted(self._raw.items())}

    def has(self, topic: str) -> bool:
        return topic in self._raw

    def messages(self, topic: str) -> list[tuple[float, dict]]:
        """[(t_s, message)] of a topic; messages that are not JSON objects are skipped and counted."""
        got = self._decoded.get(topic)
        if got is None:
            got = []
            for t_ns, data in self._raw.get(topic, ()):
                try:
                    msg = json.loads(data)
                except (ValueError, UnicodeDecodeError):
                    msg = None
                if isinstance(msg, dict):
                    got.append((t_ns / 1e9, msg))
                else:
                    self.undecodable += 1
            self._decoded[topic] = got
        return got

    @property
    def t_end_s(self) -> float:
        return max((v[-1][0] for v in self._raw.values() if v), default=0) / 1e9


def read_recording(path: Path) -> Recording:
    """Every message of ``path`` without seeking (a recording cut short still reads)."""
    from rig.recorder import recover_messages
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise ReportError(f"{path}: cannot be read: {exc.strerror or exc}") from exc
    if not head:
        raise ReportError(f"{path}: empty file, not an MCAP recording")
    if head != MCAP_MAGIC:
        raise ReportError(f"{path}: not an MCAP recording (the file does not start with the MCAP magic)")
    try:
        messages, complete = recover_messages(path)
    except Exception as exc:  # a damaged file can make the third-party reader raise anything
        raise ReportError(f"{path}: damaged, the MCAP reader gave up: {type(exc).__name__}: {exc}") from exc
    if not messages:
        raise ReportError(f"{path}: holds no readable messages"
                          + ("" if complete else " (the file ends before its first whole chunk)"))
    return Recording(path, messages, complete)


_PATH_TOKEN = re.compile(r"\.(\w+)|\[(\d+)\]|\[(:)\]|\{(\w+)==([^}]*)\}")


def message_path_values(msg, path: str) -> list:
    """The values a Foxglove message path (the part after the topic, e.g. ``.signals.YawRate``,
    ``.actors[:]{actor_id==1}.x_m``, ``.objects[0].x_m``) selects in a decoded message."""
    values, pos = [msg], 0
    while pos < len(path):
        m = _PATH_TOKEN.match(path, pos)
        if m is None:
            raise ValueError(f"message path {path!r}: cannot parse at {path[pos:]!r}")
        pos = m.end()
        name, index, slice_all, fkey, fval = m.groups()
        nxt = []
        for v in values:
            if name is not None and isinstance(v, dict) and name in v:
                nxt.append(v[name])
            elif index is not None and isinstance(v, list) and int(index) < len(v):
                nxt.append(v[int(index)])
            elif slice_all is not None and isinstance(v, list):
                nxt.extend(v)
            elif fkey is not None:
                want = fval.strip().strip("'\"")
                if isinstance(v, dict) and fkey in v and str(v[fkey]) == want:
                    nxt.append(v)
        values = nxt
    return values


def _number(v) -> float:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)):
        return float(v)
    return math.nan


@dataclass
class Series:
    label: str
    t_s: np.ndarray
    v: np.ndarray
    source: str   # "/topic.path"


def _series(rec: Recording, label: str, sources) -> Series | None:
    for topic, path in sources:
        msgs = rec.messages(topic)
        if not msgs:
            continue
        fpath = "." + path
        vals = []
        for _t, m in msgs:
            got = message_path_values(m, fpath)
            vals.append(_number(got[0]) if got else math.nan)
        v = np.array(vals, dtype=float)
        if np.isfinite(v).any():
            return Series(label, np.array([t for t, _ in msgs]), v, f"{topic}{fpath}")
    return None


def _intervals(s: Series | None, threshold: float = 0.5) -> list[tuple[float, float]]:
    """Spans [t_first, t_last + one tick] of consecutive samples at or above ``threshold``."""
    if s is None or len(s.t_s) == 0:
        return []
    on = np.nan_to_num(s.v) >= threshold
    dt = float(np.median(np.diff(s.t_s))) if len(s.t_s) > 1 else 0.01
    out, start = [], None
    for k, flag in enumerate(on):
        if flag and start is None:
            start = s.t_s[k]
        if start is not None and (not flag or k == len(on) - 1):
            end = s.t_s[k] if not flag else s.t_s[k] + dt
            out.append((float(start), float(end)))
            start = None
    return out


# --- the run, as the plots need it -----------------------------------------------------------------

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
    label: str
    t_s: float      # the tick whose poses are drawn
    detail: str = ""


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
        rows = [(t, *(_number(m.get(k)) for k in keys)) for t, m in rec.messages(topic)]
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
        col = lambda key: np.array([_number(d.get(f"vru{vid}_{key}")) for _, d in msgs])
        kind = actors[vid].kind if vid in actors else "VRU"
        dist = col("distance_m")
        has = np.isfinite(dist)
        out[vid] = VruCurves(vid, kind, t[has], dist[has], col("ttz_ego_s")[has], col("ttz_vru_s")[has],
                             "recorded by the world")
    return out


def _conflict_zones(config: dict) -> dict[int, tuple[float, float, float]]:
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
    out = [Moment("start", f"start, t = {t0:.2f} s", float(t0))]
    t_int = _first_at_or_above(intervening, 0.5)
    if t_int is not None:
        out.append(Moment("first_intervention", f"first safety intervention, t = {t_int:.2f} s", t_int))
    else:
        t_brake = _first_at_or_above(braking, 1e-6)
        if t_brake is not None:
            out.append(Moment("first_brake", f"first brake command, t = {t_brake:.2f} s", t_brake))
    collision = next(((t, e) for t, e in view.events if e.get("event") == "collision"), None)
    closest = min((c for c in view.vrus.values() if c.min_index is not None),
                  key=lambda c: c.min_distance_m, default=None)
    if closest is not None:
        k = closest.min_index
        t_min = float(closest.t_s[k])
        if collision is None or abs(t_min - collision[0]) > 0.05:
            out.append(Moment("min_distance", f"minimum distance {closest.distance_m[k]:.2f} m "
                              f"(VRU {closest.actor_id}), t = {t_min:.2f} s", t_min, f"vru {closest.actor_id}"))
    ends_at_collision = False
    if collision is not None:
        t_c, e = collision
        d = e.get("detail") or {}
        t_exact = _number(d.get("t_s"))
        aid = d.get("actor_id", "?")
        who = f"{view.actors[aid].kind} {aid}" if aid in view.actors else f"actor {aid}"
        ends_at_collision = abs(t_end - t_c) <= 0.005
        out.append(Moment("collision", f"collision with {who}, t = {(t_exact if math.isfinite(t_exact) else t_c):.2f} s"
                          + (" (the run ends)" if ends_at_collision else ""), float(t_c), who))
    same_tick = [m for m in out if m.key != "start" and abs(m.t_s - t_end) <= 0.005]
    if same_tick:   # one footprint per tick: the last moment also marks the end
        if not ends_at_collision:
            same_tick[-1].label += " (the recording ends)"
    else:
        out.append(Moment("end", f"end, t = {t_end:.2f} s", float(t_end)))
    return sorted(out, key=lambda m: m.t_s)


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
    vrus = _recorded_vru_curves(rec, actors) if prefer_recorded else {}
    missing = [aid for aid, a in actors.items() if a.is_vru and aid not in vrus]
    if missing and ego is not None:
        zones = _conflict_zones(config)
        if len(missing) <= MAX_VRUS_PLOTTED:
            computed = computed_vru_curves(ego, ego_size, actors, zones, ids=missing, with_ttz=missing)
        else:   # times to zone only for the closest ones, the ones plotted
            computed = computed_vru_curves(ego, ego_size, actors, zones, ids=missing)
            closest = sorted(computed.values(), key=lambda c: math.inf if c.min_distance_m is None else c.min_distance_m)
            ttz_ids = [c.actor_id for c in closest[:MAX_VRUS_PLOTTED]]
            computed.update(computed_vru_curves(ego, ego_size, actors, zones, ids=ttz_ids, with_ttz=ttz_ids))
        vrus.update(computed)
    series = lambda table: [s for s in (_series(rec, label, src) for label, src in table) if s is not None]
    intervening = _series(rec, "safety filter intervening", INTERVENING)
    braking = _series(rec, "brake command", BRAKING)
    view = RunView(run_dir=run_dir, config=config, summary=summary, recording=rec, ego=ego, ego_size_m=ego_size,
                   actors=actors, vrus=dict(sorted(vrus.items())), speed=series(SPEED), steering=series(STEERING),
                   acceleration=series(ACCELERATION), interventions=_intervals(intervening),
                   events=rec.messages(EVENTS), moments=[], warnings=warnings)
    view.moments = _moments(view, intervening, braking)
    if ego is None:
        warnings.append("no ego pose in the recording (/udp/EgoState, /telemetry/plant)")
    return view


# --- plots --------------------------------------------------------------------------------------

def _figure(w_in: float, h_in: float):
    from matplotlib.figure import Figure
    return Figure(figsize=(w_in, h_in), dpi=DPI, layout="constrained")


def _mark_time_axes(ax, view: RunView, moments: bool = True) -> None:
    for k, (a, b) in enumerate(view.interventions):
        ax.axvspan(a, b, color=INTERVENTION_SHADE, alpha=0.6, lw=0, zorder=0,
                   label="safety filter intervening" if k == 0 else None)
    if moments:
        for m in view.moments:
            if m.key in ("start", "end"):
                continue
            ax.axvline(m.t_s, color=MOMENT_STYLE[m.key], lw=1.0, ls="--", zorder=1)
            ax.annotate(m.key.replace("_", " "), (m.t_s, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(2, -2), textcoords="offset points", rotation=90, va="top", ha="left",
                        fontsize=7, color=MOMENT_STYLE[m.key])
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("time [s]")
    if view.moments:
        ax.set_xlim(view.moments[0].t_s, view.moments[-1].t_s)


def _legend_below(fig, ax) -> None:
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 3), fontsize=7, frameon=False)


def _title(view: RunView, what: str) -> str:
    sc = view.scenario.get("name") or (view.summary or {}).get("scenario") or view.run_dir.name
    safety = view.config.get("safety", (view.summary or {}).get("safety"))
    tag = "" if safety is None else ("  (safety filter on)" if safety else "  (safety filter OFF)")
    return f"{sc}: {what}{tag}"


def _no_data(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=11, color="#666666")
    ax.set_xticks([])
    ax.set_yticks([])


def _signal_style(label: str) -> dict:
    if label.startswith(("nominal", "target")):
        return dict(color="#444444", ls="--", lw=1.2)
    if label.startswith("command"):
        return dict(color="#d9480f", lw=1.4)
    return dict(color=COLORS["ego"], lw=1.6)


def plot_signals(view: RunView, series: list[Series], what: str, ylabel: str, out: Path,
                 scale: float = 1.0) -> Path:
    """One time plot of the given series (times ``scale``), interventions shaded."""
    fig = _figure(9.0, 3.6)
    ax = fig.add_subplot()
    if not series:
        _no_data(ax, f"no {what} in this recording")
    for s in series:
        ax.plot(s.t_s, s.v * scale, label=f"{s.label}  [{s.source}]", **_signal_style(s.label))
    if series:
        _mark_time_axes(ax, view)
        _legend_below(fig, ax)
    ax.set_ylabel(ylabel)
    ax.set_title(_title(view, what), fontsize=10)
    fig.savefig(out)
    return out


def plot_distance(view: RunView, out: Path) -> Path:
    fig = _figure(9.0, 3.8)
    ax = fig.add_subplot()
    curves = view.plotted_vrus()
    if not curves:
        _no_data(ax, "no VRUs in this run")
    top = 10.0
    for c in curves:
        color = COLORS.get(c.kind, "#333333")
        ax.plot(c.t_s, c.distance_m, color=color, lw=1.6,
                label=f"VRU {c.actor_id} ({c.kind}), {c.source}" if len(curves) == 1 else f"VRU {c.actor_id} ({c.kind})")
        k = c.min_index
        if k is not None:
            ax.plot(c.t_s[k], c.distance_m[k], "o", color=MOMENT_STYLE["min_distance"], ms=5)
            late = c.t_s[k] > c.t_s[0] + 0.75 * (c.t_s[-1] - c.t_s[0])   # keep the label inside the axes
            ax.annotate(f"min {c.distance_m[k]:.2f} m at {c.t_s[k]:.2f} s", (c.t_s[k], c.distance_m[k]),
                        xytext=(-6 if late else 6, 18), textcoords="offset points", ha="right" if late else "left",
                        fontsize=8, color=MOMENT_STYLE["min_distance"],
                        bbox=dict(fc="white", ec="none", alpha=0.85, pad=1.0))
        top = max(top, float(np.nanmax(c.distance_m)) * 1.05 if np.isfinite(c.distance_m).any() else top)
    if curves:
        clip = 40.0
        clipped = top > clip
        top = min(top, clip)
        ax.axhline(view.pass_distance_m, color="#d62828", lw=1.2, ls="-.",
                   label=f"{view.pass_distance_m:g} m socially acceptable distance")
        _mark_time_axes(ax, view)
        ax.set_ylim(0.0, top)
        _legend_below(fig, ax)
        if clipped:
            ax.text(0.005, 0.98, f"y axis cut at {clip:g} m", transform=ax.transAxes, fontsize=7, va="top",
                    color="#666666")
    ax.set_ylabel("footprint distance [m]")
    ax.set_title(_title(view, "distance from the ego to each VRU"), fontsize=10)
    fig.savefig(out)
    return out


def plot_time_to_zone(view: RunView, out: Path) -> Path:
    fig = _figure(9.0, 3.8)
    ax = fig.add_subplot()
    curves = [c for c in view.plotted_vrus() if np.isfinite(c.ttz_ego_s).any() or np.isfinite(c.ttz_vru_s).any()]
    if not curves:
        _no_data(ax, "no VRU with a conflict zone in this run")
    top = 0.0
    for c in curves:
        color = COLORS.get(c.kind, "#333333")
        ax.plot(c.t_s, c.ttz_ego_s, color=COLORS["ego"], lw=1.6, label=f"ego to the zone of VRU {c.actor_id}")
        ax.plot(c.t_s, c.ttz_vru_s, color=color, lw=1.6, ls="--", label=f"VRU {c.actor_id} ({c.kind}) to its zone")
        for arr in (c.ttz_ego_s, c.ttz_vru_s):
            if np.isfinite(arr).any():
                top = max(top, float(np.nanmax(arr)))
    if curves:
        _mark_time_axes(ax, view)
        ax.set_ylim(0.0, min(max(top * 1.05, 1.0), 15.0))
        _legend_below(fig, ax)
    ax.set_ylabel("time to zone [s]")
    ax.set_title(_title(view, "time to the conflict zone (ego and VRU)"), fontsize=10)
    fig.savefig(out)
    return out


def _rect(x, y, yaw, length, width) -> np.ndarray:
    """Corners (4, 2) of an oriented rectangle: front-left, rear-left, rear-right, front-right."""
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[length / 2, width / 2], [-length / 2, width / 2], [-length / 2, -width / 2],
                      [length / 2, -width / 2]])
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def _closest_points(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The closest pair of points of two disjoint convex polygons (vertex against edge, both ways)."""
    best = (math.inf, a[0], b[0])
    for p_set, q_set, swap in ((a, b, False), (b, a, True)):
        for p in p_set:
            for i in range(len(q_set)):
                q0, q1 = q_set[i], q_set[(i + 1) % len(q_set)]
                e = q1 - q0
                t = float(np.clip(np.dot(p - q0, e) / max(np.dot(e, e), 1e-12), 0.0, 1.0))
                q = q0 + t * e
                d = float(np.hypot(*(p - q)))
                if d < best[0]:
                    best = (d, q, p) if swap else (d, p, q)
    return best[1], best[2]


def _draw_map(ax, view: RunView) -> None:
    from matplotlib.patches import Polygon, Rectangle
    m = view.scenario.get("map") or {}
    for lane in m.get("lanes") or ():
        pts = np.asarray(lane.get("centerline_m") or [], dtype=float)
        w = float(lane.get("width_m") or 3.5)
        for p, q in zip(pts[:-1], pts[1:]):
            d = q - p
            n = np.array([-d[1], d[0]]) / max(np.hypot(*d), 1e-9) * w / 2
            ax.add_patch(Polygon([p + n, q + n, q - n, p - n], closed=True, fc="#ececec", ec="none", zorder=0))
        if len(pts):
            ax.plot(pts[:, 0], pts[:, 1], color="#c8c8c8", lw=0.7, ls=(0, (6, 6)), zorder=0.5)
    for inter in m.get("intersections") or ():
        (cx, cy), (sx, sy) = inter["center_m"], inter["size_m"]
        ax.add_patch(Rectangle((cx - sx / 2, cy - sy / 2), sx, sy, fc="#ececec", ec="none", zorder=0))
    signs = [s["position_m"] for s in m.get("stop_signs") or ()]
    if signs:
        ax.plot(*np.array(signs).T, "8", color="#c92a2a", ms=7, ls="none", label="stop sign", zorder=3)
    route = np.asarray((view.scenario.get("ego") or {}).get("route_m") or [], dtype=float)
    if len(route):
        ax.plot(route[:, 0], route[:, 1], color=COLORS["ego"], lw=0.8, ls=":", alpha=0.7, label="ego route", zorder=1)


def _draw_footprint(ax, corners: np.ndarray, color: str, filled: bool, z: float) -> None:
    from matplotlib.patches import Polygon
    if filled:
        ax.add_patch(Polygon(corners, closed=True, fc=color, ec="none", alpha=0.35, zorder=z - 0.1))
    ax.add_patch(Polygon(corners, closed=True, fc="none", ec=color, lw=1.3, zorder=z))
    front = (corners[0] + corners[3]) / 2
    centre = corners.mean(axis=0)
    ax.plot([centre[0], front[0]], [centre[1], front[1]], color=color, lw=1.0, zorder=z)


def _moment_poses(view: RunView, m: Moment):
    """(ego footprint or None, [(actor, footprint)]) at a moment, paired as the world pairs them;
    footprints as (x_m, y_m, yaw_rad, length_m, width_m)."""
    ego = None
    if view.ego is not None:
        j = view.ego.index_for_world_tick(m.t_s)
        ego = (view.ego.x_m[j], view.ego.y_m[j], view.ego.yaw_rad[j], *view.ego_size_m)
    acts = []
    for a in view.actors.values():
        tr = a.track
        k = int(np.clip(np.searchsorted(tr.t_s, m.t_s - 1e-6), 0, len(tr.t_s) - 1))
        acts.append((a, (tr.x_m[k], tr.y_m[k], tr.yaw_rad[k], a.length_m, a.width_m)))
    return ego, acts


def plot_trajectories(view: RunView, out: Path) -> Path:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch
    zones = _conflict_zones(view.config)
    pts = []
    if view.ego is not None:
        pts.append(np.c_[view.ego.x_m, view.ego.y_m])
    for a in view.actors.values():
        pts.append(np.c_[a.track.x_m, a.track.y_m])
    if not pts:
        fig = _figure(9.0, 4.0)
        _no_data(fig.add_subplot(), "no poses in this recording")
        fig.savefig(out)
        return out
    allp = np.vstack(pts)
    lo, hi = allp.min(axis=0) - 6.0, allp.max(axis=0) + 6.0
    span = hi - lo
    wide = span[0] > 2.0 * span[1]
    if wide:   # a long straight run: keep the view readable, at least a fifth as high as wide
        pad = max(span[0] / 5.0 - span[1], 0.0) / 2.0
        lo[1], hi[1] = lo[1] - pad, hi[1] + pad
    # the zoom only where there are actors to come close to; stacked under a wide overview
    if not view.actors:
        fig = _figure(13.0, 5.0 if wide else 8.0)
        ax_all, ax_zoom = fig.add_subplot(), None
    elif wide:
        fig = _figure(13.0, 10.0)
        ax_all, ax_zoom = fig.subplots(2, 1, height_ratios=[1.0, 2.0])
    else:
        fig = _figure(13.0, 7.0)
        ax_all, ax_zoom = fig.subplots(1, 2, width_ratios=[1.0, 1.15])

    # the zoom: around the closest approach (collision, else minimum distance, else the first intervention)
    focus = next((m for key in ("collision", "min_distance", "first_intervention", "first_brake")
                  for m in view.moments if m.key == key), view.moments[-1] if view.moments else None)
    from virtual_env.geometry import Footprint, footprint_distance_m
    centre = allp.mean(axis=0)
    closest = None   # (ego point, VRU point, distance) at the focus moment
    if focus is not None:
        ego_f, acts = _moment_poses(view, focus)
        if ego_f is not None:
            centre = np.array(ego_f[:2])
            vrus = [(footprint_distance_m(Footprint(*ego_f), Footprint(*f)), f) for a, f in acts if a.is_vru]
            if vrus:
                d, f = min(vrus, key=lambda df: df[0])
                centre = (np.array(ego_f[:2]) + np.array(f[:2])) / 2
                closest = (*_closest_points(_rect(*ego_f), _rect(*f)), d)
    half = 12.0

    for ax, zoomed in ((ax_all, False), (ax_zoom, True)) if ax_zoom is not None else ((ax_all, False),):
        _draw_map(ax, view)
        for aid, (zx, zy, r) in zones.items():
            kind = view.actors[aid].kind if aid in view.actors else "bicyclist"
            ax.add_patch(Circle((zx, zy), r, fc="none", ec=COLORS.get(kind, "#555555"), ls="--", lw=1.0, zorder=1.5))
        if view.ego is not None:
            ax.plot(view.ego.x_m, view.ego.y_m, color=COLORS["ego"], lw=1.8, zorder=2)
        for a in view.actors.values():
            ax.plot(a.track.x_m, a.track.y_m, color=COLORS.get(a.kind, "#555555"), lw=1.4, zorder=2)
        for m in view.moments:
            color = MOMENT_STYLE[m.key]
            ego_f, acts = _moment_poses(view, m)
            if ego_f is not None:
                ego_c = _rect(*ego_f)
                _draw_footprint(ax, ego_c, color, True, 4)
                if not zoomed:
                    ax.annotate(f"{m.t_s:.2f} s", ego_c.max(axis=0), xytext=(3, -8), textcoords="offset points",
                                fontsize=7, color=color, zorder=7, clip_on=True)
            for a, f in acts:
                _draw_footprint(ax, _rect(*f), color, False, 4.5)
        if zoomed:
            if closest is not None:
                p, q, d = closest
                if d > 0.0:
                    ax.plot([p[0], q[0]], [p[1], q[1]], color=MOMENT_STYLE[focus.key], lw=1.2, ls=":", zorder=6)
                    ax.annotate(f"{d:.2f} m", (q + p) / 2, xytext=(8, -4), textcoords="offset points", fontsize=9,
                                color=MOMENT_STYLE[focus.key], zorder=7)
                else:
                    ax.annotate("contact", centre, xytext=(28, 6), textcoords="offset points", fontsize=9,
                                color=MOMENT_STYLE[focus.key], zorder=7, fontweight="bold")
            ax.set_xlim(centre[0] - half, centre[0] + half)
            ax.set_ylim(centre[1] - half, centre[1] + half)
            ax.set_title(f"zoom on the {ZOOM_NAMES.get(focus.key, focus.key)}" if focus else "zoom", fontsize=10)
        else:
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_title(_title(view, "bird's-eye view"), fontsize=10)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x (east) [m]")
        ax.set_ylabel("y (north) [m]")
        ax.grid(True, alpha=0.25)

    handles = [Line2D([], [], color=COLORS["ego"], lw=1.8, label="ego")]
    for kind in sorted({a.kind for a in view.actors.values()}):
        handles.append(Line2D([], [], color=COLORS.get(kind, "#555555"), lw=1.4, label=kind))
    if zones:
        handles.append(Line2D([], [], color="#555555", ls="--", lw=1.0, label="conflict zone"))
    if (view.scenario.get("map") or {}).get("stop_signs"):
        handles.append(Line2D([], [], marker="8", color="#c92a2a", ls="none", label="stop sign"))
    handles.append(Line2D([], [], color=COLORS["ego"], lw=0.8, ls=":", label="ego route"))
    handles += [Patch(fc=MOMENT_STYLE[m.key], ec=MOMENT_STYLE[m.key], alpha=0.6, label=m.label) for m in view.moments]
    handles.append(Patch(fc="none", ec="#333333", label="footprints: ego filled, actors outlined"))
    (ax_zoom or ax_all).legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.savefig(out, bbox_inches="tight", pad_inches=0.1)
    return out


# --- Foxglove layout -------------------------------------------------------------------------------

def _plot_path(topic: str, path: str, label: str) -> dict:
    return {"value": f"{topic}.{path}", "enabled": True, "timestampMethod": "receiveTime", "label": label}


def _plot_panel(title: str, paths: list[dict], **extra) -> dict:
    cfg = {"foxglovePanelTitle": title, "paths": paths, "showLegend": True, "legendDisplay": "floating",
           "showPlotValuesInLegend": True, "showXAxisLabels": True, "showYAxisLabels": True, "isSynced": True,
           "xAxisVal": "timestamp", "sidebarDimension": 240}
    cfg.update(extra)
    return cfg


def _xy_panel(title: str, topic: str, x: str, y: str, label: str) -> dict:
    return _plot_panel(title, [_plot_path(topic, y, label)], xAxisVal="custom",
                       xAxisPath={"value": f"{topic}.{x}", "enabled": True}, isSynced=False,
                       axisScalesMode="lockedScales")


def _mosaic(ids: list[str], direction: str):
    if len(ids) == 1:
        return ids[0]
    return {"first": ids[0], "second": _mosaic(ids[1:], direction), "direction": direction,
            "splitPercentage": round(100.0 / len(ids), 1)}


def foxglove_layout(vru_ids: Sequence[int]) -> dict:
    """A Foxglove Studio layout (import it with Layouts > Import) for a run with these VRUs: plots of
    the ego's speed, steering and acceleration, distance and time to zone per VRU, the /events
    messages, and XY plots (map-less bird's-eye views) of the ego's and each VRU's x/y. The recording
    has no Foxglove scene schemas, so a 3D panel would stay empty: the XY plots stand in for it."""
    first = lambda table: [_plot_path(src[0][0], src[0][1], label) for label, src in table]
    ego_topic, (ex, ey, _yaw, _v) = EGO_POSE[0]
    cfg = {
        "Plot!speed": _plot_panel("ego speed [m/s]", first(SPEED)),
        "Plot!steering": _plot_panel("road-wheel angle [rad]", first(STEERING)),
        "Plot!acceleration": _plot_panel("longitudinal acceleration [m/s^2]; safety filter intervening (1)",
                                         first(ACCELERATION) + [_plot_path(*INTERVENING[0], "safety filter intervening")]),
        "Plot!distance": _plot_panel("footprint distance to each VRU [m]",
                                     [_plot_path(WORLD, f"vru{v}_distance_m", f"VRU {v}") for v in vru_ids]
                                     + [{"value": f"{DEFAULT_PASS_DISTANCE_M:g}", "enabled": True,
                                         "timestampMethod": "receiveTime", "label": "2 m socially acceptable distance"}]),
        "Plot!time_to_zone": _plot_panel("time to zone [s]",
                                         [p for v in vru_ids for p in (
                                             _plot_path(WORLD, f"vru{v}_ttz_ego_s", f"ego to the zone of VRU {v}"),
                                             _plot_path(WORLD, f"vru{v}_ttz_vru_s", f"VRU {v} to its zone"))]),
        "RawMessages!events": {"foxglovePanelTitle": "events", "topicPath": EVENTS, "diffEnabled": False,
                               "diffMethod": "custom", "diffTopicPath": "", "showFullMessageForDiff": False,
                               "expansion": "all"},
        "Plot!xy_ego": _xy_panel("bird's-eye: ego x/y [m]", ego_topic, ex, ey, "ego"),
    }
    for v in vru_ids:
        cfg[f"Plot!xy_vru{v}"] = _xy_panel(f"bird's-eye: VRU {v} x/y [m]", ACTORS,
                                           f"actors[:]{{actor_id=={v}}}.x_m", f"actors[:]{{actor_id=={v}}}.y_m",
                                           f"VRU {v}")
    left = ["Plot!xy_ego"] + [f"Plot!xy_vru{v}" for v in vru_ids] + ["RawMessages!events"]
    right = ["Plot!speed", "Plot!steering", "Plot!acceleration", "Plot!distance", "Plot!time_to_zone"]
    layout = {"first": _mosaic(left, "column"), "second": _mosaic(right, "column"), "direction": "row",
              "splitPercentage": 38}
    return {"configById": cfg, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": layout}


def layout_message_paths(layout: dict) -> list[str]:
    """Every message path a layout reads (plot series, x axes, raw-message topics); not reference lines."""
    out = []
    for cfg in layout["configById"].values():
        for p in cfg.get("paths", ()):
            if not re.fullmatch(r"-?\d+(\.\d*)?", p["value"]):
                out.append(p["value"])
        if cfg.get("xAxisPath"):
            out.append(cfg["xAxisPath"]["value"])
        if cfg.get("topicPath"):
            out.append(cfg["topicPath"])
    return out


def split_message_path(path: str) -> tuple[str, str]:
    """('/topic', '.field...') of a Foxglove message path."""
    m = re.match(r"(/[\w/]+)(.*)$", path)
    if m is None:
        raise ValueError(f"not a message path: {path!r}")
    return m.group(1), m.group(2)


def check_layout(layout: dict, rec: Recording) -> list[str]:
    """What in the layout the recording cannot fill: missing topics, paths that select no number."""
    problems = []
    for path in layout_message_paths(layout):
        topic, rest = split_message_path(path)
        if not rec.has(topic):
            problems.append(f"{path}: topic {topic} is not in the recording")
        elif rest and not any(math.isfinite(_number(v)) for _, m in rec.messages(topic)
                              for v in message_path_values(m, rest)):
            problems.append(f"{path}: selects no number in any {topic} message")
    return problems


def write_docs_layout(path: Path = DOCS_LAYOUT) -> Path:
    """The checked-in layout (FARS 145's VRU set), from the same code as every run's."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(foxglove_layout(DOCS_LAYOUT_VRU_IDS), indent=2) + "\n")
    return path


# --- HTML ---------------------------------------------------------------------------------------

def _fmt(v, unit: str = "", nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}{(' ' + unit) if unit else ''}"
    return f"{v}{(' ' + unit) if unit else ''}"


def _table(rows: list[tuple], header: tuple | None = None) -> str:
    e = lambda x: html.escape(str(x))
    head = "" if header is None else "<tr>" + "".join(f"<th>{e(h)}</th>" for h in header) + "</tr>"
    body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table>{head}{body}</table>"


def _verdict(view: RunView) -> tuple[str, str]:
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
        "verdict": _verdict(view)[0],
        "reason": _verdict(view)[1],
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
    "speed.png": "Ego speed. Shaded: ticks on which the safety filter changed the nominal command.",
    "steering.png": "Road-wheel angle: nominal (path tracker), command after the safety filter, plant's actual.",
    "acceleration.png": "Longitudinal acceleration: nominal (speed controller), command after the safety filter, "
                        "plant's actual.",
    "distance.png": "Footprint distance (smallest distance between the two oriented rectangles) from the ego to "
                    "each VRU, with the socially acceptable distance.",
    "time_to_zone.png": "Time to zone: time until the footprint, moving at its current velocity, touches the VRU's "
                        "conflict zone (0 inside it; not drawn when stopped or heading past it). Where the curves "
                        "cross, ego and VRU would arrive together.",
}


def render_html(view: RunView, pngs: list[Path], layout_file: Path | None, layout_problems: list[str]) -> str:
    s = view.summary or {}
    verdict, reason = _verdict(view)
    kf = key_figures(view)
    e = html.escape
    sc = view.scenario
    name = sc.get("name") or s.get("scenario") or view.run_dir.name
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{e(str(name))} report</title>"
             f"<style>{CSS}</style></head><body>",
             f"<h1>{e(str(name))}: {e(str(sc.get('title', '')))}</h1>",
             f"<p><span class='verdict {e(verdict if verdict in ('pass', 'fail', 'error') else 'unknown')}'>"
             f"VERDICT: {e(verdict.upper())}</span> &nbsp; {e(reason)}</p>"]
    for w in view.warnings:
        parts.append(f"<p class='warn'>{e(w)}</p>")

    hit = next((m for m in view.moments if m.key == "collision"), None)
    rows = [("collision", f"YES, with {hit.detail} at {hit.t_s:.2f} s" if kf["collision"] and hit is not None
             else ("YES" if kf["collision"] else "no")),
            ("minimum distance", _fmt(kf["min_distance_m"], "m")),
            ("ego finished the route", _fmt(kf["ego_finished"])),
            ("safety interventions (ticks)", _fmt(kf["safety_interventions"])),
            ("first safety intervention", _fmt(kf["first_intervention_t_s"], "s"))]
    lat = s.get("lateral") or {}
    if lat.get("max_abs_error_m") is not None:
        rows.append(("lateral error from the route, max / RMS",
                     f"{lat['max_abs_error_m']:.3f} m / {(lat.get('rms_error_m') or 0):.3f} m"))
    if s:
        rows += [("simulated", f"{_fmt(s.get('sim_time_s'), 's')} in {_fmt(s.get('run_wall_time_s'), 's')} "
                               f"(real-time factor {_fmt(s.get('realtime_factor'))})"),
                 ("deadline misses", ", ".join(f"{k} {v}" for k, v in sorted((s.get("deadline_misses") or {}).items())) or "-")]
    parts.append("<div class='grid'><div><h2>Key figures</h2>" + _table(rows) + "</div>")

    meta = [("scenario", f"{name}: {sc.get('description', '')}".strip()),
            ("run folder", str(view.run_dir)),
            ("time mode", view.config.get("time_mode") or s.get("time_mode") or "-"),
            ("safety filter", {True: "on", False: "OFF"}.get(view.config.get("safety", s.get("safety")), "-")),
            ("controllers", _controllers(view)),
            ("seed", _fmt(view.config.get("seed"))),
            ("step", _fmt(view.config.get("dt_s"), "s", 3)),
            ("link impairment", _impairment(view)),
            ("rate scale (load test)", _fmt((view.config.get("options") or {}).get("rate_scale", 1))),
            ("CAN bus", s.get("can_bus") or (view.config.get("can") or {}).get("description") or "-")]
    parts.append("<div><h2>Run</h2>" + _table(meta) + "</div></div>")

    vrows = []
    for vid, c in view.vrus.items():
        sv = (s.get("vru") or {}).get(str(vid)) or {}
        vrows.append((vid, c.kind, _fmt(sv.get("min_distance_m", c.min_distance_m), "m"),
                      _fmt(sv.get("min_distance_t_s", None if c.min_index is None else float(c.t_s[c.min_index])), "s"),
                      _fmt(sv.get("min_ttc_s"), "s"), _fmt(sv.get("min_time_to_zone_gap_s"), "s"),
                      _fmt(sv.get("collision", None)), c.source))
    if vrows:
        vrows.sort(key=lambda r: float(r[2].split()[0]) if r[2] != "-" else math.inf)
        parts.append("<h2>Vulnerable road users</h2>" + _table(
            vrows[:50], ("VRU", "kind", "min distance", "at", "min TTC", "min time-to-zone gap", "collision", "curves")))
        if len(vrows) > 50:
            parts.append(f"<p>... and {len(vrows) - 50} more, further away.</p>")

    links = s.get("links") or {}
    if links:
        lrows = [(kind, msg, c.get("sent"), c.get("received"), c.get("dropped"), c.get("invalid", 0))
                 for kind in ("can", "udp") for msg, c in (links.get(kind) or {}).items()]
        for kind, t in (s.get("totals") or {}).items():
            lrows.append((kind, "total", t.get("sent"), t.get("received"), t.get("dropped"), ""))
        bad = {k: {st: n for st, n in v.get("counts", {}).items() if st != "OK"} for k, v in (s.get("e2e") or {}).items()}
        bad = {k: v for k, v in bad.items() if v}
        parts.append("<h2>Links</h2>" + _table(lrows, ("link", "message", "sent", "received", "dropped", "invalid"))
                     + "<p>E2E checks: " + e("every frame and datagram OK" if s.get("e2e") and not bad else
                                             "; ".join(f"{k} {v}" for k, v in bad.items()) or "-") + "</p>")

    parts.append("<h2>Plots</h2>")
    for p in pngs:
        data = base64.b64encode(p.read_bytes()).decode()
        parts.append(f"<figure><a href='{e(p.name)}'><img src='data:image/png;base64,{data}' alt='{e(p.stem)}'></a>"
                     f"<figcaption><a href='{e(p.name)}'>{e(p.name)}</a>: {e(CAPTIONS.get(p.name, ''))}</figcaption></figure>")

    if view.moments:
        parts.append("<h2>Key moments</h2>" + _table([(m.key.replace("_", " "), f"{m.t_s:.2f} s", m.label)
                                                       for m in view.moments], ("moment", "tick", "")))
    if view.events:
        parts.append("<h2>Events</h2>" + _table(
            [(f"{t:.2f} s", ev.get("source", ""), ev.get("event", ""), json.dumps(ev.get("detail", {})))
             for t, ev in view.events[:200]], ("t", "source", "event", "detail")))

    rec = view.recording
    parts.append("<h2>Recording</h2><p>" + e(f"{rec.path}: {rec.n_messages} messages in {len(rec.counts)} channels, "
                 + ("complete" if rec.complete else "ENDS EARLY (no MCAP summary section), read up to its last whole chunk")
                 + (f"; {rec.undecodable} messages were not JSON and were skipped" if rec.undecodable else "")) + "</p>"
                 + _table(list(rec.counts.items()), ("channel", "messages")))
    if layout_file is not None:
        parts.append(f"<p>Foxglove Studio layout for this run: <a href='{e(layout_file.name)}'>{e(layout_file.name)}</a> "
                     "(open run.mcap in Foxglove, then Layouts &gt; Import).</p>")
        for prob in layout_problems:
            parts.append(f"<p class='warn'>layout: {e(prob)}</p>")
    parts.append(f"<p style='color:#888;font-size:.85em'>written by rig report, {e(time.strftime('%Y-%m-%d %H:%M:%S'))}</p>"
                 "</body></html>")
    return "\n".join(parts)


# --- the command ------------------------------------------------------------------------------------

def report(run_dir: Path, out: Path | None = None, progress: Callable[[str], None] | None = print) -> dict:
    """Writes the report of ``run_dir`` into ``out`` (default ``run_dir/report``) and returns what
    ``report.json`` holds. Raises :class:`ReportError` when the run cannot be read or written."""
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    view = load_run(run_dir)
    rec = view.recording
    say(f"read {rec.path}: {rec.n_messages} messages in {len(rec.counts)} channels"
        + ("" if rec.complete else f" (recording ends early, at t = {rec.t_end_s:.2f} s)"))
    for w in view.warnings:
        say(f"note: {w}")
    out = Path(out) if out is not None else run_dir / "report"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"{out}: cannot create the report folder: {exc.strerror or exc}") from exc

    def wrote(p: Path) -> Path:
        say(f"wrote {p}")
        return p

    try:
        pngs = [wrote(plot_trajectories(view, out / "trajectories.png")),
                wrote(plot_signals(view, view.speed, "ego speed", "speed [m/s]", out / "speed.png")),
                wrote(plot_signals(view, view.steering, "steering", "road-wheel angle [deg]", out / "steering.png",
                                   scale=180.0 / math.pi)),
                wrote(plot_signals(view, view.acceleration, "longitudinal acceleration", "acceleration [m/s^2]",
                                   out / "acceleration.png")),
                wrote(plot_distance(view, out / "distance.png")),
                wrote(plot_time_to_zone(view, out / "time_to_zone.png"))]
        layout = foxglove_layout([c.actor_id for c in view.plotted_vrus()])
        problems = check_layout(layout, rec)
        layout_file = out / "foxglove_layout.json"
        layout_file.write_text(json.dumps(layout, indent=2) + "\n")
        wrote(layout_file)
        for prob in problems:
            say(f"note: foxglove layout: {prob}")
        page = out / "report.html"
        page.write_text(render_html(view, pngs, layout_file, problems), encoding="utf-8")
        wrote(page)
        result = {
            "run_dir": str(run_dir), "report_dir": str(out),
            "recording": {"path": str(rec.path), "complete": rec.complete, "messages": rec.n_messages,
                          "undecodable": rec.undecodable, "t_end_s": rec.t_end_s, "channels": rec.counts},
            "key_figures": key_figures(view),
            "moments": [{"key": m.key, "t_s": m.t_s, "label": m.label} for m in view.moments],
            "vrus": {str(c.actor_id): {"kind": c.kind, "min_distance_m": c.min_distance_m,
                                       "min_distance_t_s": None if c.min_index is None else float(c.t_s[c.min_index]),
                                       "source": c.source} for c in view.vrus.values()},
            "series": {f"{what}: {s.label}": s.source for what, group in
                       (("speed", view.speed), ("steering", view.steering), ("acceleration", view.acceleration))
                       for s in group},
            "interventions_s": view.interventions,
            "layout_problems": problems,
            "warnings": view.warnings,
            "files": [p.name for p in pngs] + [layout_file.name, page.name, "report.json"],
        }
        (out / "report.json").write_text(json.dumps(result, indent=2) + "\n")
        wrote(out / "report.json")
    except OSError as exc:
        raise ReportError(f"{out}: cannot write the report: {exc.strerror or exc}") from exc
    say(f"report of {run_dir} in {time.perf_counter() - t0:.1f} s: open {page}")
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rig.report",
                                 description="rig report RUN_DIR, and the checked-in Foxglove layout")
    ap.add_argument("run_dir", type=Path, nargs="?", help="a run folder (as rig report RUN_DIR)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--write-docs-layout", action="store_true",
                    help=f"write the Foxglove layout for FARS 145 to {DOCS_LAYOUT}")
    args = ap.parse_args(argv)
    if args.write_docs_layout:
        print(f"wrote {write_docs_layout()}")
        if args.run_dir is None:
            return 0
    if args.run_dir is None:
        ap.error("give a run folder or --write-docs-layout")
    try:
        report(args.run_dir, args.out)
    except ReportError as exc:
        print(f"rig report: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
