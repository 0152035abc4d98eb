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

A VVE replay run (``rig up --vve --trace FILE``: ``options.vve`` in config.json, a ``vve`` section in
summary.json) gets three more figures and a "VVE" section on the page (table and figures), and
``report.json`` a ``vve`` object (see :func:`vve_figures`); other runs' reports are unchanged:

* ``vve_paths.png`` (the seed thesis's fig. 5.16): left the real path in the real world, the fixes
  the car sent (``/gnss/world``) in local ENU about the run's datum; right the virtual path in the
  virtual world, each fix as the world placed it (``/world/gnss_fix``) and the world's ego pose of
  every tick, with the map, the actors and the footprints at the first intervention and at
  contact; the start pose in both, the transform's rotation and offset written in.
* ``vve_yaw.png`` (fig. 5.17): the real ENU yaw (``pi/2 - heading``, from the fixes' heading or
  course) and the virtual yaw, unwrapped, and their difference at every fix: the constant rotation.
* ``vve_reaction.png``: the ECU's acceleration command and the nominal one, the interventions
  shaded, the time to collision to each VRU (``/telemetry/world`` ``vru<ID>_ttc_s``) on a second
  axis, the TTC at the first intervention and the time left to contact; below, the quality of
  every fix as sent and as placed, and the ``rtk_fix_lost`` / ``safe_state_*`` events.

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

The recording is read with :func:`recorder.recovery.recover_messages`, a stream reader that never seeks,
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
from typing import TYPE_CHECKING, Callable, Iterable, Sequence

import numpy as np

from runtime.errors import RigError

if TYPE_CHECKING:
    from virtual_env.frame_transform import FrameTransform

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
    from recorder.recovery import recover_messages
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


# --- VVE runs: the recorded car in the virtual world (seed thesis figs. 5.16-5.17) -----------------
#
# A VVE replay run (``rig up --vve --trace FILE``, options["vve"] in config.json) gets three more
# figures. The real path is the reference point in the local ENU frame about the run's datum,
# from the fixes as the car's receiver sent them (/gnss/world: lat/lon/height, course, heading),
# with the heading chosen as the receivers choose it (virtual_env.gnss_pose: true heading, else the
# course over ground above 1 m/s, else the bearing from the previous fix, else the last one):
#
#     (e, n)  = geodetic2enu(lat, lon, h; datum) - R(psi) (lx, ly)       psi = pi/2 - heading
#
# The virtual path is each fix as the world placed it (/world/gnss_fix), x = R(theta) (e, n) + t,
# yaw = psi + theta, and the world's ego pose of every tick (/telemetry/world ego_x_m/ego_y_m, yaw
# from /udp/EgoState, the ECU's tracker of the same fixes). The transform is rigid, so the two paths
# have the same length and the yaws differ by the constant theta: the report checks both.

GNSS_REAL = "/gnss/world"         # the fixes as sent to the world: NMEA text and its decoded fields
GNSS_VIRTUAL = "/world/gnss_fix"  # each fix as the world placed it in the virtual world
VVE_EVENTS = ("rtk_fix_lost", "rtk_fix_regained", "safe_state_entered", "safe_state_recovered")
QUALITY_COLORS = {"RTK_FIXED": "#2b8a3e", "RTK_FLOAT": "#f08c00"}
LOW_QUALITY_COLOR = "#d62828"     # below RTK float: DGPS, single, none
REAL_COLOR = "#7048e8"
TTC_TOP_S = 10.0                  # the TTC axis ends here; larger TTCs are not a threat
SAFE_STATE_SHADE = "#ffc9c9"
VVE_PNGS = ("vve_paths.png", "vve_yaw.png", "vve_reaction.png")


def _quality_color(q: str) -> str:
    return QUALITY_COLORS.get(q, LOW_QUALITY_COLOR)


@dataclass
class FixTrack:
    """Poses at the GNSS fixes: ``t_run_s`` the fix epoch in run time, ``t_utc_s`` its UTC time of
    day, ``x_m``/``y_m`` (ENU east/north for the real path, map x/y for the virtual), ``yaw_rad``
    unwrapped (counter-clockwise from +x), quality and heading source names;
    ``t_rec_s`` when it was recorded (sent by the car, or placed by the world)."""
    t_run_s: np.ndarray
    t_utc_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    quality: list[str]
    heading_source: list[str]
    source: str
    t_rec_s: np.ndarray

    def __len__(self) -> int:
        return len(self.t_run_s)


def _path_length_m(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.sum(np.hypot(np.diff(x), np.diff(y)))) if len(x) > 1 else 0.0


@dataclass
class VveView:
    options: dict                   # config.json's options.vve (trace, segment, transform)
    summary: dict                   # summary.json's vve section ({} for a run that did not finish)
    transform: FrameTransform       # the run's, from options.vve
    real: FixTrack | None           # reference point in ENU about the datum; yaw = pi/2 - heading
    virtual: FixTrack | None        # /world/gnss_fix, map frame
    pairs: np.ndarray               # (k, 2) indices [real, virtual] of the same fix (by UTC time)
    ego: Track | None               # the world's ego pose at every tick
    ttc: dict[int, Series]          # /telemetry/world vru<ID>_ttc_s
    accel: list[Series]             # nominal, command
    safe_state: list[tuple[float, float]]
    events: list[tuple[float, dict]]
    first_intervention_t_s: float | None
    contact_t_s: float | None
    contact_tick_t_s: float | None  # the world tick of the collision event
    contact_with: int | None
    t_end_s: float


def _vve_options(view: RunView) -> dict | None:
    vve = (view.config.get("options") or {}).get("vve")
    if isinstance(vve, dict) and vve.get("transform"):
        return vve
    s = (view.summary or {}).get("vve")
    return s if isinstance(s, dict) and s.get("transform") else None


def _real_fixes(rec: Recording, transform: FrameTransform, t0_utc_s: float | None, heading0_rad: float | None) -> FixTrack | None:
    """/gnss/world as the real path (see the section comment); repeated or older epochs skipped, as
    the receivers skip them."""
    from transport.gnss_fix import FixQuality, GnssFix
    from virtual_env.frame_transform import geodetic_to_enu, select_heading
    from virtual_env.gnss_pose import tod_difference_s
    fixes, sent_at = [], []
    for t, m in rec.messages(GNSS_REAL):
        try:
            q = FixQuality[str(m.get("quality"))]
            opt = lambda k: None if m.get(k) is None else float(m[k])
            fix = GnssFix(float(m["t_s"]), float(m["lat_deg"]), float(m["lon_deg"]), opt("height_m"), q,
                          opt("speed_mps"), opt("course_deg"), opt("heading_deg"))
        except (KeyError, TypeError, ValueError):
            continue
        if fixes and tod_difference_s(fix.t_s, fixes[-1].t_s) <= 0.0:
            continue
        fixes.append(fix)
        sent_at.append(t)
    if not fixes:
        return None
    if t0_utc_s is None:   # no config: the first fix was sent at its epoch
        t0_utc_s = fixes[0].t_s - sent_at[0]
    heading = heading0_rad
    headings, sources = [], []
    prev = None
    for f in fixes:
        est = select_heading(f, prev, min_speed_mps=1.0)
        if est.heading_rad is not None:
            heading = est.heading_rad
        headings.append(math.nan if heading is None else heading)
        sources.append(est.source)
        prev = f
    hd = np.array(headings)
    if np.isnan(hd).any() and np.isfinite(hd).any():   # no start heading given: the first one known
        hd[np.isnan(hd)] = hd[np.isfinite(hd)][0]
    psi = np.unwrap(math.pi / 2.0 - hd) if np.isfinite(hd).all() else math.pi / 2.0 - hd
    lat = np.array([f.lat_deg for f in fixes])
    lon = np.array([f.lon_deg for f in fixes])
    h = np.array([transform.datum_h_m if f.height_m is None else f.height_m for f in fixes])
    e, n, _ = geodetic_to_enu(lat, lon, h, transform.datum_lat_deg, transform.datum_lon_deg, transform.datum_h_m)
    lx, ly = transform.lever_arm_m[0], transform.lever_arm_m[1]
    c, s = np.cos(np.nan_to_num(psi)), np.sin(np.nan_to_num(psi))
    e_r, n_r = np.asarray(e) - (c * lx - s * ly), np.asarray(n) - (s * lx + c * ly)
    t_utc = np.array([f.t_s for f in fixes])
    t_run = np.array([tod_difference_s(t, t0_utc_s) for t in t_utc])
    return FixTrack(t_run, t_utc, e_r, n_r, psi, [f.quality.name for f in fixes], sources, GNSS_REAL,
                    np.array(sent_at))


def _virtual_fixes(rec: Recording, t0_utc_s: float | None) -> FixTrack | None:
    from virtual_env.gnss_pose import tod_difference_s
    rows = []
    for t, m in rec.messages(GNSS_VIRTUAL):
        vals = [_number(m.get(k)) for k in ("t_fix_utc_s", "x_m", "y_m", "yaw_rad")]
        if all(math.isfinite(v) for v in vals):
            rows.append((t, *vals, str(m.get("quality", "?")), str(m.get("heading_source", "?"))))
    if not rows:
        return None
    if t0_utc_s is None:
        t0_utc_s = rows[0][1] - rows[0][0]
    t_utc = np.array([r[1] for r in rows])
    return FixTrack(np.array([tod_difference_s(t, t0_utc_s) for t in t_utc]), t_utc,
                    np.array([r[2] for r in rows]), np.array([r[3] for r in rows]),
                    np.unwrap(np.array([r[4] for r in rows])), [r[5] for r in rows], [r[6] for r in rows],
                    GNSS_VIRTUAL, np.array([r[0] for r in rows]))


def _world_ego_track(rec: Recording) -> Track | None:
    """The world's ego pose per tick: x/y from /telemetry/world, yaw from /udp/EgoState at the same
    time (in VVE mode the world and the ECU track the same fixes with the same code)."""
    rows = [(t, _number(m.get("ego_x_m")), _number(m.get("ego_y_m")), _number(m.get("ego_speed_mps")))
            for t, m in rec.messages(WORLD)]
    rows = [r for r in rows if math.isfinite(r[1]) and math.isfinite(r[2])]
    yaw_rows = [(t, _number(m.get("yaw_rad"))) for t, m in rec.messages("/udp/EgoState")]
    yaw_rows = [r for r in yaw_rows if math.isfinite(r[1])]
    if not rows or not yaw_rows:
        return None
    a = np.array(rows, dtype=float)
    ty = np.array(yaw_rows, dtype=float)
    yaw = np.interp(a[:, 0], ty[:, 0], np.unwrap(ty[:, 1]))
    return Track(a[:, 0], a[:, 1], a[:, 2], yaw, a[:, 3], source=f"{WORLD} ego_x_m/ego_y_m, /udp/EgoState yaw_rad")


def load_vve(view: RunView) -> VveView | None:
    """The VVE part of a run, or None for a run that is not a VVE run."""
    opts = _vve_options(view)
    if opts is None:
        return None
    from virtual_env.frame_transform import transform_from_options
    rec = view.recording
    transform = transform_from_options(opts)
    t0 = _number(opts.get("utc_tod_at_start_s"))
    t0 = t0 if math.isfinite(t0) else None
    h0 = _number(opts.get("start_heading_rad"))
    real = _real_fixes(rec, transform, t0, h0 if math.isfinite(h0) else None)
    virtual = _virtual_fixes(rec, t0)
    pairs = np.zeros((0, 2), dtype=int)
    if real is not None and virtual is not None:
        at = {round(float(t), 3): k for k, t in enumerate(virtual.t_utc_s)}
        pairs = np.array([(i, at[round(float(t), 3)]) for i, t in enumerate(real.t_utc_s)
                          if round(float(t), 3) in at], dtype=int).reshape(-1, 2)
    msgs = rec.messages(WORLD)
    keys = set().union(*(d.keys() for _, d in msgs)) if msgs else set()
    ttc = {}
    for vid in sorted(int(m.group(1)) for m in (re.fullmatch(r"vru(\d+)_ttc_s", k) for k in keys) if m):
        s = _series(rec, f"VRU {vid}", ((WORLD, f"vru{vid}_ttc_s"),))
        if s is not None:
            ttc[vid] = s
    vs = (view.summary or {}).get("vve") or {}
    first = _number(vs.get("first_intervention_t_s"))
    if not math.isfinite(first):
        first = next((m.t_s for m in view.moments if m.key == "first_intervention"), math.nan)
    collision = next(((t, e) for t, e in view.events if e.get("event") == "collision"), None)
    contact = _number(vs.get("contact_t_s"))
    if not math.isfinite(contact) and collision is not None:
        contact = _number((collision[1].get("detail") or {}).get("t_s"))
        if not math.isfinite(contact):
            contact = collision[0]
    with_id = (collision[1].get("detail") or {}).get("actor_id") if collision is not None else None
    safe = _series(rec, "ECU safe state", (("/telemetry/ecu", "safe_state"),))
    return VveView(options=opts, summary=vs, transform=transform, real=real, virtual=virtual, pairs=pairs,
                   ego=_world_ego_track(rec), ttc=ttc,
                   accel=[s for s in view.acceleration if not s.label.startswith("actual")],
                   safe_state=_intervals(safe),
                   events=[(t, e) for t, e in view.events if e.get("event") in VVE_EVENTS],
                   first_intervention_t_s=first if math.isfinite(first) else None,
                   contact_t_s=contact if math.isfinite(contact) else None,
                   contact_tick_t_s=None if collision is None else float(collision[0]),
                   contact_with=with_id if isinstance(with_id, int) else None, t_end_s=rec.t_end_s)


def _sample_at(s: Series, t_s: float, tol_s: float = 0.006) -> float | None:
    """The value of the sample recorded at ``t_s`` (the nearest within ``tol_s``), None if there is none."""
    if len(s.t_s) == 0:
        return None
    k = int(np.argmin(np.abs(s.t_s - t_s)))
    if abs(s.t_s[k] - t_s) > tol_s or not math.isfinite(s.v[k]):
        return None
    return float(s.v[k])


def _counts(names: Iterable[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for n in names:
        out[n] = out.get(n, 0) + 1
    return out


def vve_figures(view: RunView, vv: VveView) -> dict:
    """The VVE numbers of report.json (``vve``) and of the page's VVE table."""
    t = vv.transform
    first, contact = vv.first_intervention_t_s, vv.contact_t_s
    ttc_by_vru = {vid: (None if first is None else _sample_at(s, first)) for vid, s in vv.ttc.items()}
    finite = {vid: v for vid, v in ttc_by_vru.items() if v is not None}
    # the VRU the ECU reacted to: the one it is about to meet, else the one with the shortest TTC
    vid = vv.contact_with if vv.contact_with in finite else min(finite, key=finite.get, default=None)
    acc = {s.label.split()[0]: s for s in vv.accel}
    at_first = lambda label: None if first is None or label not in acc else _sample_at(acc[label], first)
    cmd = acc.get("command")
    out = {
        "mode": vv.options.get("mode", vv.summary.get("mode")),
        "trace": vv.options.get("trace", vv.summary.get("trace")),
        "segment_start_s": vv.options.get("segment_start_s", vv.summary.get("segment_start_s")),
        "utc_tod_at_start_s": vv.options.get("utc_tod_at_start_s"),
        "transform": {"datum_lat_deg": t.datum_lat_deg, "datum_lon_deg": t.datum_lon_deg, "datum_h_m": t.datum_h_m,
                      "rotation_rad": t.rotation_rad, "rotation_deg": math.degrees(t.rotation_rad),
                      "offset_x_m": t.offset_x_m, "offset_y_m": t.offset_y_m, "lever_arm_m": list(t.lever_arm_m)},
        "actors_moved": vv.options.get("actors_moved", vv.summary.get("actors_moved")),
        "fixes_sent": len(vv.real) if vv.real is not None else 0,
        "fixes_placed": len(vv.virtual) if vv.virtual is not None else 0,
        "quality_sent": _counts(vv.real.quality) if vv.real is not None else {},
        "quality_placed": _counts(vv.virtual.quality) if vv.virtual is not None else {},
        "heading_sources": _counts(vv.virtual.heading_source) if vv.virtual is not None else {},
        "first_intervention_t_s": first,
        "contact_t_s": contact,
        "contact_with": vv.contact_with,
        "time_before_contact_s": None if first is None or contact is None else contact - first,
        "ttc_vru_id": vid,
        "ttc_at_first_intervention_s": None if vid is None else finite[vid],
        "ttc_at_first_intervention_by_vru_s": {str(k): v for k, v in ttc_by_vru.items()},
        "min_ttc_s": {str(k): (float(np.nanmin(s.v)) if np.isfinite(s.v).any() else None) for k, s in vv.ttc.items()},
        "accel_cmd_at_first_intervention_mps2": at_first("command"),
        "accel_nominal_at_first_intervention_mps2": at_first("nominal"),
        "min_accel_cmd_mps2": float(np.nanmin(cmd.v)) if cmd is not None and np.isfinite(cmd.v).any() else None,
        "events": [{"t_s": t_ev, "event": e.get("event"), "detail": e.get("detail", {})} for t_ev, e in vv.events],
        "finding": vv.summary.get("finding"),
    }
    if len(vv.pairs) >= 2:
        r, v = vv.real, vv.virtual
        ir, iv = vv.pairs[:, 0], vv.pairs[:, 1]
        lr, lv = _path_length_m(r.x_m[ir], r.y_m[ir]), _path_length_m(v.x_m[iv], v.y_m[iv])
        d = v.yaw_rad[iv] - r.yaw_rad[ir]
        rot = t.rotation_rad
        d = rot + (d - rot + math.pi) % (2.0 * math.pi) - math.pi   # the same turn, whatever the unwrapping
        dev = np.degrees(np.abs(d - rot))
        out.update({
            "fixes_paired": len(vv.pairs),
            "real_path_length_m": lr, "virtual_path_length_m": lv,
            "path_length_difference_pct": 100.0 * abs(lv - lr) / lr if lr > 0 else None,
            "yaw_difference_mean_deg": float(np.degrees(np.nanmean(d))),
            "yaw_difference_max_deviation_deg": float(np.nanmax(dev)) if np.isfinite(dev).any() else None,
        })
    return out


def _square_limits(x: np.ndarray, y: np.ndarray, margin_m: float, min_ratio: float = 0.45):
    """Axis limits around the points, the shorter side at least ``min_ratio`` of the longer."""
    lo = np.array([np.nanmin(x), np.nanmin(y)]) - margin_m
    hi = np.array([np.nanmax(x), np.nanmax(y)]) + margin_m
    span = hi - lo
    need = min_ratio * span.max()
    for k in (0, 1):
        if span[k] < need:
            pad = (need - span[k]) / 2.0
            lo[k], hi[k] = lo[k] - pad, hi[k] + pad
    return (lo[0], hi[0]), (lo[1], hi[1])


def _start_arrow(ax, x: float, y: float, yaw: float, color: str, label: str, length_m: float = 6.0) -> None:
    ax.annotate("", (x + length_m * math.cos(yaw), y + length_m * math.sin(yaw)), (x, y),
                arrowprops=dict(arrowstyle="-|>", color=color, lw=1.8), zorder=8)
    ax.plot(x, y, "o", ms=7, mfc="white", mec=color, mew=2.0, zorder=8.5, label=label)


def _fix_markers(ax, tr: FixTrack, z: float = 5.0) -> None:
    colors = [_quality_color(q) for q in tr.quality]
    ax.scatter(tr.x_m, tr.y_m, s=22, c=colors, edgecolors="white", linewidths=0.6, zorder=z)


def _tick_index(track: Track, t_s: float) -> int:
    """The sample recorded at the tick ``t_s`` (the latest at or before it)."""
    return int(np.clip(np.searchsorted(track.t_s, t_s + 1e-6, side="right") - 1, 0, len(track.t_s) - 1))


def plot_vve_paths(view: RunView, vv: VveView, out: Path) -> Path:
    """Fig. 5.16: left the real path in the real world (ENU about the datum), right the virtual path
    in the virtual world with the map, the actors and the footprints at the first intervention and
    at contact."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    fig = _figure(14.0, 6.8)
    ax_r, ax_v = fig.subplots(1, 2, width_ratios=[1.0, 1.0])
    t = vv.transform
    fx = vve_figures(view, vv)
    # left: the real world
    r = vv.real
    if r is None or len(r) == 0:
        _no_data(ax_r, f"no GNSS fixes ({GNSS_REAL}) in this recording")
    else:
        ax_r.plot(r.x_m, r.y_m, color=REAL_COLOR, lw=1.8, zorder=3)
        _fix_markers(ax_r, r)
        _start_arrow(ax_r, r.x_m[0], r.y_m[0], r.yaw_rad[0], REAL_COLOR, "start")
        ax_r.plot(0.0, 0.0, "+", color="#222222", ms=12, mew=1.5, zorder=9)
        ax_r.annotate(f"datum {t.datum_lat_deg:.7f}, {t.datum_lon_deg:.7f}, {t.datum_h_m:.1f} m", (0.0, 0.0),
                      xytext=(6, -14), textcoords="offset points", fontsize=7, color="#222222")
        ax_r.annotate(f"{r.t_run_s[-1]:.1f} s", (r.x_m[-1], r.y_m[-1]), xytext=(4, 6), textcoords="offset points",
                      fontsize=7, color=REAL_COLOR)
        (x0, x1), (y0, y1) = _square_limits(np.r_[r.x_m, 0.0], np.r_[r.y_m, 0.0], 6.0, min_ratio=0.6)
        ax_r.set_xlim(x0, x1)
        ax_r.set_ylim(y0, y1)
        if "real_path_length_m" in fx:
            ax_r.text(0.02, 0.02, f"{len(r)} fixes, path {fx['real_path_length_m']:.2f} m", transform=ax_r.transAxes,
                      fontsize=8, color=REAL_COLOR, bbox=dict(fc="white", ec="none", alpha=0.85))
    ax_r.set_aspect("equal", adjustable="box")
    ax_r.set_xlabel("east [m]")
    ax_r.set_ylabel("north [m]")
    ax_r.grid(True, alpha=0.25)
    ax_r.set_title("real world: the recorded path (local ENU about the datum)", fontsize=10)

    # right: the virtual world
    _draw_map(ax_v, view)
    v, ego = vv.virtual, vv.ego
    pts_x, pts_y = [], []
    if ego is not None:
        ax_v.plot(ego.x_m, ego.y_m, color=COLORS["ego"], lw=1.8, zorder=3)
        pts_x.append(ego.x_m)
        pts_y.append(ego.y_m)
    if v is not None and len(v):
        ax_v.plot(v.x_m, v.y_m, color=COLORS["ego"], lw=0.8, ls="--", alpha=0.8, zorder=3.2)
        _fix_markers(ax_v, v)
        pts_x.append(v.x_m)
        pts_y.append(v.y_m)
        _start_arrow(ax_v, v.x_m[0], v.y_m[0], v.yaw_rad[0], COLORS["ego"], "start")
    for a in view.actors.values():
        ax_v.plot(a.track.x_m, a.track.y_m, color=COLORS.get(a.kind, "#555555"), lw=1.4, zorder=2)
        pts_x.append(a.track.x_m)
        pts_y.append(a.track.y_m)
    moments = [(key, ts, label) for key, ts, label in
               (("first_intervention", vv.first_intervention_t_s, "first intervention"),
                ("collision", vv.contact_tick_t_s, "contact")) if ts is not None]
    for key, ts, label in moments:
        color = MOMENT_STYLE[key]
        if ego is not None:
            j = _tick_index(ego, ts)
            corners = _rect(ego.x_m[j], ego.y_m[j], ego.yaw_rad[j], *view.ego_size_m)
            _draw_footprint(ax_v, corners, color, True, 6)
            ax_v.annotate(f"{label} {ts:.2f} s", corners.max(axis=0), xytext=(4, -4), textcoords="offset points",
                          fontsize=7, color=color, zorder=9)
        for a in view.actors.values():
            k = _tick_index(a.track, ts)
            _draw_footprint(ax_v, _rect(a.track.x_m[k], a.track.y_m[k], a.track.yaw_rad[k], a.length_m, a.width_m),
                            color, False, 6.5)
    if pts_x:
        (x0, x1), (y0, y1) = _square_limits(np.concatenate(pts_x), np.concatenate(pts_y), 8.0, min_ratio=0.8)
        ax_v.set_xlim(x0, x1)
        ax_v.set_ylim(y0, y1)
    else:
        _no_data(ax_v, f"no virtual ego pose ({GNSS_VIRTUAL}, {WORLD}) in this recording")
    text = (f"x = R(θ)·(e, n) + t,  yaw = ψ + θ\nθ = {math.degrees(t.rotation_rad):.2f}° ({t.rotation_rad:.4f} rad)\n"
            f"t = ({t.offset_x_m:.2f}, {t.offset_y_m:.2f}) m")
    if any(t.lever_arm_m):
        text += f"\nlever arm {tuple(round(c, 3) for c in t.lever_arm_m)} m"
    if "virtual_path_length_m" in fx:
        text += (f"\npath at the fixes {fx['virtual_path_length_m']:.2f} m "
                 f"(real {fx['real_path_length_m']:.2f} m)")
    ax_v.text(0.02, 0.02, text, transform=ax_v.transAxes, fontsize=8, va="bottom", ha="left", zorder=10,
              bbox=dict(fc="white", ec="#bbbbbb", alpha=0.92))
    ax_v.set_aspect("equal", adjustable="box")
    ax_v.set_xlabel("x (east) [m]")
    ax_v.set_ylabel("y (north) [m]")
    ax_v.grid(True, alpha=0.25)
    ax_v.set_title("virtual world: the same path after the rigid transform", fontsize=10)

    handles = [Line2D([], [], color=REAL_COLOR, lw=1.8, label=f"real path ({GNSS_REAL})"),
               Line2D([], [], color=COLORS["ego"], lw=1.8, label="virtual ego, every tick"),
               Line2D([], [], color=COLORS["ego"], lw=0.8, ls="--", label=f"virtual ego at the fixes ({GNSS_VIRTUAL})")]
    qualities = sorted({*(r.quality if r is not None else ()), *(v.quality if v is not None else ())},
                       key=lambda q: (q not in QUALITY_COLORS, q))
    handles += [Line2D([], [], marker="o", ls="none", color=_quality_color(q), label=f"fix {q}") for q in qualities]
    handles.append(Line2D([], [], marker="o", ls="none", mfc="white", mec="#444444", mew=2, label="start pose"))
    for kind in sorted({a.kind for a in view.actors.values()}):
        handles.append(Line2D([], [], color=COLORS.get(kind, "#555555"), lw=1.4, label=kind))
    if (view.scenario.get("map") or {}).get("stop_signs"):
        handles.append(Line2D([], [], marker="8", color="#c92a2a", ls="none", label="stop sign"))
    if (view.scenario.get("ego") or {}).get("route_m"):
        handles.append(Line2D([], [], color=COLORS["ego"], lw=0.8, ls=":", label="ego route (the replayed path)"))
    handles += [Patch(fc=MOMENT_STYLE[key], ec=MOMENT_STYLE[key], alpha=0.6, label=f"footprints at the {label}, {ts:.2f} s")
                for key, ts, label in moments]
    fig.legend(handles=handles, loc="outside lower center", ncols=4, fontsize=7, frameon=False)
    fig.suptitle(_title(view, "VVE: real path and virtual path"), fontsize=11)
    fig.savefig(out)
    return out


def _mark_vve_times(ax, vv: VveView, labels: bool = True) -> None:
    for key, ts, label in (("first_intervention", vv.first_intervention_t_s, "first intervention"),
                           ("collision", vv.contact_t_s, "contact")):
        if ts is None:
            continue
        ax.axvline(ts, color=MOMENT_STYLE[key], lw=1.1, ls="--", zorder=1)
        if labels:
            ax.annotate(label, (ts, 1.0), xycoords=("data", "axes fraction"), xytext=(2, -2),
                        textcoords="offset points", rotation=90, va="top", ha="left", fontsize=7,
                        color=MOMENT_STYLE[key])


def plot_vve_yaw(view: RunView, vv: VveView, out: Path) -> Path:
    """Fig. 5.17: the real ENU yaw (pi/2 - heading) and the virtual yaw, unwrapped, and their difference."""
    fig = _figure(9.5, 6.0)
    ax, ax_d = fig.subplots(2, 1, sharex=True, height_ratios=[1.6, 1.0])
    r, v, ego = vv.real, vv.virtual, vv.ego
    rot_deg = math.degrees(vv.transform.rotation_rad)
    if r is None and v is None:
        _no_data(ax, "no GNSS fixes in this recording")
    deg = np.degrees
    if r is not None:
        ax.plot(r.t_run_s, deg(r.yaw_rad), "o-", color=REAL_COLOR, lw=1.6, ms=4,
                label="real: ENU yaw = 90° - heading (course/heading of /gnss/world)")
        ax.plot(r.t_run_s, deg(r.yaw_rad) + rot_deg, ":", color=REAL_COLOR, lw=1.2,
                label=f"real + θ ({rot_deg:.2f}°)")
    if ego is not None:
        yaw = ego.yaw_rad
        if v is not None:   # unwrapped onto the same turn as the yaws at the fixes
            turns = np.round((np.interp(v.t_run_s[0], ego.t_s, yaw) - v.yaw_rad[0]) / (2 * math.pi))
            yaw = yaw - 2 * math.pi * turns
        ax.plot(ego.t_s, deg(yaw), color=COLORS["ego"], lw=1.0, alpha=0.8, label="virtual ego yaw, every tick (/udp/EgoState)")
    if v is not None:
        ax.plot(v.t_run_s, deg(v.yaw_rad), "s", color=COLORS["ego"], ms=5, mfc="none", mew=1.4,
                label=f"virtual yaw at the fixes ({GNSS_VIRTUAL})")
    ax.set_ylabel("yaw [deg] (unwrapped)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="center right")
    ax.set_title(_title(view, "VVE: yaw angle history, real and virtual"), fontsize=10)
    fx = vve_figures(view, vv)
    if len(vv.pairs):
        ir, iv = vv.pairs[:, 0], vv.pairs[:, 1]
        d = v.yaw_rad[iv] - r.yaw_rad[ir]
        d = vv.transform.rotation_rad + (d - vv.transform.rotation_rad + math.pi) % (2 * math.pi) - math.pi
        ax_d.plot(v.t_run_s[iv], deg(d), "o-", color="#495057", lw=1.2, ms=4, label="virtual - real, at each fix")
        ax_d.axhline(rot_deg, color="#d9480f", lw=1.0, ls="--", label=f"transform rotation θ = {rot_deg:.3f}°")
        dev = fx.get("yaw_difference_max_deviation_deg") or 0.0
        half = max(0.25, 2.0 * dev)
        ax_d.set_ylim(rot_deg - half, rot_deg + half)
        ax_d.text(0.01, 0.05, f"mean {fx['yaw_difference_mean_deg']:.3f}°, largest deviation from θ {dev:.4f}°",
                  transform=ax_d.transAxes, fontsize=8, bbox=dict(fc="white", ec="none", alpha=0.85))
        ax_d.legend(fontsize=7, loc="upper right")
    else:
        _no_data(ax_d, "no fix both sent and placed")
    for a in (ax, ax_d):
        _mark_vve_times(a, vv, labels=a is ax)
    ax_d.set_ylabel("difference [deg]")
    ax_d.set_xlabel("time [s] (fix epochs in run time)")
    ax_d.grid(True, alpha=0.3)
    ax_d.set_xlim(0.0, max(vv.t_end_s, 1.0))
    fig.savefig(out)
    return out


def plot_vve_reaction(view: RunView, vv: VveView, out: Path) -> Path:
    """When the ECU first braked against the time to collision, with the fix qualities and the
    RTK-fix and safe-state events."""
    from matplotlib.lines import Line2D
    fig = _figure(10.0, 5.6)
    ax, ax_q = fig.subplots(2, 1, sharex=True, height_ratios=[3.4, 1.0])
    fx = vve_figures(view, vv)
    for k, (a, b) in enumerate(view.interventions):
        ax.axvspan(a, b, color=INTERVENTION_SHADE, alpha=0.6, lw=0, zorder=0,
                   label="safety filter intervening" if k == 0 else None)
    for k, (a, b) in enumerate(vv.safe_state):
        for axis in (ax, ax_q):
            axis.axvspan(a, b, fc=SAFE_STATE_SHADE, ec="#c92a2a", hatch="//", alpha=0.5, lw=0, zorder=0,
                         label="ECU safe state" if k == 0 and axis is ax else None)
    if not vv.accel:
        _no_data(ax, "no ECU acceleration command in this recording")
    for s in vv.accel:
        ax.plot(s.t_s, s.v, label=f"{s.label}  [{s.source}]", **_signal_style(s.label))
    ax.set_ylabel("acceleration [m/s^2]")
    ax.grid(True, alpha=0.3)
    ax2 = ax.twinx()
    ranked = sorted(vv.ttc.items(), key=lambda kv: np.nanmin(kv[1].v) if np.isfinite(kv[1].v).any() else math.inf)
    for vid, s in ranked[:MAX_VRUS_PLOTTED]:
        kind = view.actors[vid].kind if vid in view.actors else "VRU"
        ax2.plot(s.t_s, s.v, color=COLORS.get(kind, "#333333"), lw=1.5, ls="-.", label=f"TTC to VRU {vid} ({kind})")
    ax2.set_ylim(0.0, TTC_TOP_S)
    ax2.set_ylabel(f"time to collision [s] (axis cut at {TTC_TOP_S:g} s)")
    _mark_vve_times(ax, vv)
    _mark_vve_times(ax_q, vv, labels=False)
    first, ttc = fx["first_intervention_t_s"], fx["ttc_at_first_intervention_s"]
    if first is not None:
        text = f"first intervention t = {first:.2f} s"
        if ttc is not None:
            ax2.plot(first, ttc, "o", color=MOMENT_STYLE["first_intervention"], ms=7, zorder=9)
            text += f"\nTTC to VRU {fx['ttc_vru_id']}: {ttc:.2f} s"
        if fx["time_before_contact_s"] is not None:
            text += f"\ncontact at t = {fx['contact_t_s']:.2f} s, {fx['time_before_contact_s']:.2f} s later"
        a_cmd = fx["accel_cmd_at_first_intervention_mps2"]
        if a_cmd is not None:
            text += f"\ncommand {a_cmd:.2f} m/s^2 (nominal {fx['accel_nominal_at_first_intervention_mps2'] or math.nan:.2f})"
        anchor = (first, ttc if ttc is not None and ttc < TTC_TOP_S else 0.5 * TTC_TOP_S)
        left = first > 0.6 * max(vv.t_end_s, 1.0)
        ax2.annotate(text, anchor, xytext=(-12 if left else 12, 24), textcoords="offset points", fontsize=8,
                     ha="right" if left else "left", color=MOMENT_STYLE["first_intervention"], zorder=10,
                     bbox=dict(fc="white", ec=MOMENT_STYLE["first_intervention"], alpha=0.92),
                     arrowprops=dict(arrowstyle="-", color=MOMENT_STYLE["first_intervention"], lw=0.8))
    else:
        ax.text(0.01, 0.04, "the safety filter never intervened", transform=ax.transAxes, fontsize=8)
    # fix qualities: when the car's receiver sent each fix and when the world placed it
    rows = [(1.0, "sent", vv.real), (0.0, "placed", vv.virtual)]
    for y, _name, tr in rows:
        if tr is not None and len(tr):
            ax_q.scatter(tr.t_rec_s, np.full(len(tr), y), c=[_quality_color(q) for q in tr.quality], s=30,
                         marker="s", edgecolors="none", zorder=3)
    for t_ev, e in vv.events:
        name = e.get("event", "")
        color = "#c92a2a" if name in ("rtk_fix_lost", "safe_state_entered") else "#2b8a3e"
        for axis in (ax, ax_q):
            axis.axvline(t_ev, color=color, lw=1.0, ls=":", zorder=2)
        ax_q.annotate(name.replace("_", " "), (t_ev, 0.5), xytext=(2, 0), textcoords="offset points", fontsize=6.5,
                      color=color, rotation=90, va="center", ha="left")
    ax_q.set_yticks([0.0, 1.0], ["placed (world)", "sent (car)"])
    ax_q.set_ylim(-0.6, 1.6)
    ax_q.set_ylabel("GNSS fix", fontsize=8)
    ax_q.grid(True, axis="x", alpha=0.3)
    ax_q.set_xlabel("time [s]")
    ax_q.set_xlim(0.0, max(vv.t_end_s, 1.0))
    qualities = sorted({*(vv.real.quality if vv.real else ()), *(vv.virtual.quality if vv.virtual else ())},
                       key=lambda q: (q not in QUALITY_COLORS, q))
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    hq = [Line2D([], [], marker="s", ls="none", color=_quality_color(q), label=f"fix {q}") for q in qualities]
    if vv.events:
        hq.append(Line2D([], [], color="#c92a2a", ls=":", label="RTK fix lost / safe state entered"))
    fig.legend(h1 + h2 + hq, l1 + l2 + [h.get_label() for h in hq], loc="outside lower center", ncols=3,
               fontsize=7, frameon=False)
    ax.set_title(_title(view, "VVE: the ECU's reaction against the time to collision"), fontsize=10)
    fig.savefig(out)
    return out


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


def _vve_html(view: RunView, fx: dict, pngs: list[Path]) -> list[str]:
    e = html.escape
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
    rows += [("first intervention", _fmt(fx["first_intervention_t_s"], "s")),
             ("TTC at the first intervention", "-" if fx["ttc_at_first_intervention_s"] is None else
              f"{fx['ttc_at_first_intervention_s']:.2f} s (VRU {fx['ttc_vru_id']})"),
             ("contact", "none" if fx["contact_t_s"] is None else
              f"{fx['contact_t_s']:.2f} s" + ("" if fx["contact_with"] is None else f" with actor {fx['contact_with']}")),
             ("time from the first intervention to contact", _fmt(fx["time_before_contact_s"], "s")),
             ("RTK-fix and safe-state events", "; ".join(f"{ev['t_s']:.2f} s {ev['event']}" for ev in fx["events"])
              or "none"),
             ("finding", fx.get("finding") or "-")]
    parts = ["<h2>VVE: the recorded car in the virtual world</h2>", _table(rows)]
    for p in pngs:
        data = base64.b64encode(p.read_bytes()).decode()
        parts.append(f"<figure><a href='{e(p.name)}'><img src='data:image/png;base64,{data}' alt='{e(p.stem)}'></a>"
                     f"<figcaption><a href='{e(p.name)}'>{e(p.name)}</a>: {e(VVE_CAPTIONS.get(p.name, ''))}"
                     "</figcaption></figure>")
    return parts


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


def render_html(view: RunView, pngs: list[Path], layout_file: Path | None, layout_problems: list[str],
                vve: tuple[dict, list[Path]] | None = None) -> str:
    """The page; ``vve`` (a VVE run's figures and PNGs) adds the VVE section."""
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

    if vve is not None:
        parts += _vve_html(view, *vve)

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
        vv = load_vve(view)
        vve_fx, vve_pngs = None, []
        if vv is not None:
            vve_fx = vve_figures(view, vv)
            vve_pngs = [wrote(plot_vve_paths(view, vv, out / "vve_paths.png")),
                        wrote(plot_vve_yaw(view, vv, out / "vve_yaw.png")),
                        wrote(plot_vve_reaction(view, vv, out / "vve_reaction.png"))]
        layout = foxglove_layout([c.actor_id for c in view.plotted_vrus()])
        problems = check_layout(layout, rec)
        layout_file = out / "foxglove_layout.json"
        layout_file.write_text(json.dumps(layout, indent=2) + "\n")
        wrote(layout_file)
        for prob in problems:
            say(f"note: foxglove layout: {prob}")
        page = out / "report.html"
        page.write_text(render_html(view, pngs, layout_file, problems,
                                    None if vv is None else (vve_fx, vve_pngs)), encoding="utf-8")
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
            "files": [p.name for p in pngs + vve_pngs] + [layout_file.name, page.name, "report.json"],
        }
        if vve_fx is not None:
            result["vve"] = vve_fx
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
