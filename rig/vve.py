"""VVE mode set-up: a recorded GNSS trace plays the real vehicle (``rig up --vve --trace FILE``),
or a live receiver does (``--gnss SOURCE``: :func:`prepare_live`, the wait in ``rig/vve_live.py``),
or the plant does, seen through an RTK receiver model (``--closed-loop``).

The supervisor calls :func:`prepare_vve` before it starts the processes. It reads the trace (any
format ``transport.gnss_trace.read_trace`` takes; damaged lines are counted and skipped), picks the
segment to replay, fills in speed and course where the trace has none (as a receiver always
reports them), and fixes the frame transformation once for the whole run, so that the replayer,
the ECU and the world all use the same one:

* the datum (the ENU origin) is the segment's first fix unless given;
* the planar rigid transform maps the real start pose (first fix, and the heading the car then
  drives off on) exactly onto the scenario's ego spawn pose, unless rotation and offset are given.

The scenario is then made to happen on whatever path the recorded car took: the ego's route
becomes the replayed path in the virtual frame, and every actor whose path crosses the original
route is moved rigidly so that its conflict point lies on the replayed path at the same distance
travelled from the start, crossing it at the same angle. Triggers stay relative to the ego's
actual motion (time or distance to that point).

Segment (``trace_start_s`` None): from the first fix at which the car moves at 80 % of the
scenario's start speed (at least 1 m/s), for the scenario's duration. Times: GPST traces are
turned into UTC with the leap seconds (18 s since 2017); the NMEA then carries UTC time of day.
"""
from __future__ import annotations

import math
from datetime import datetime, timezone
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from plant.rtk_receiver import RtkNoiseModel
from runtime.errors import VveError
from runtime.scenario import ActorSpec, Scenario, Trigger
from transport.gnss_fix import SECONDS_PER_DAY, FixQuality, GnssFix
from transport.gnss_link import fix_record
from transport.udp_link import is_loopback
from runtime.angles import wrap_angle
from virtual_env.actors import Polyline, crossing_point
from virtual_env.frame_transform import FrameTransform, bearing_rad, geodetic_to_enu, transform_from_options, yaw_to_heading
from virtual_env.gnss_pose import GnssPoseTracker
from virtual_env.trace_segment import describe_read_stats, load_trace

START_SPEED_FRACTION = 0.8
MIN_START_SPEED_MPS = 1.0
HEADING_TRACK_M = 2.0          # start heading: bearing to the first fix this far away
QUALITY_NAMES = {q.name.lower(): q for q in FixQuality}
# Set-up checks of a trace (issue 12): what no vehicle does, and how far a datum may be from it
MAX_DATUM_DISTANCE_M = 10_000.0  # the ENU tangent plane is flat only near its datum


DEFAULT_DATUM = (40.0, -83.0, 220.0)  # a test lot; closed loop only needs some place on Earth
CLOSED_LOOP_UTC_START_S = 12 * 3600.0


@dataclass(frozen=True)
class VveOptions:
    trace: Path | None
    trace_start_s: float | None = None       # seconds after the trace's first fix; None: auto
    datum: tuple[float, float, float] | None = None   # lat, lon, h; None: the segment's first fix
    rotation_rad: float | None = None        # with offset: an explicit map transform
    offset_m: tuple[float, float] | None = None
    # None: the scenario's [vve] value, else the default in brackets
    lever_arm_m: tuple[float, float, float] | None = None   # (0, 0, 0)
    min_quality: str | None = None           # below this the RTK fix counts as lost (rtk_fixed)
    fix_lost_timeout_s: float | None = None  # lost for this long: the ECU goes to its safe state (1 s)
    # recorded pedestrians: (file, where its first fix lands in the virtual world, or None = the
    # run's own transform, which needs the recording to lie near the datum)
    vru_traces: tuple[tuple[Path, tuple[float, float] | None], ...] = ()
    closed_loop: bool = False                # the plant plays the car, observed by an RTK receiver model
    gnss_rate_hz: float = 10.0
    gnss_latency_s: float = 0.05
    gnss_noise_m: float = 0.015              # white position noise per horizontal axis
    mirror: tuple[str, int] | None = None    # also send the GNSS stream here (gpsd, a logger); loopback
    live: str | None = None                  # --gnss SOURCE: a live receiver plays the car
    allow_network: bool = False              # --gnss-allow-network: a live source off loopback
    live_wait_s: float = 30.0                # how long the set-up waits for the first good fix and heading

    def __post_init__(self) -> None:
        if sum((self.closed_loop, self.trace is not None, self.live is not None)) != 1:
            raise VveError("VVE needs one of --trace FILE (replay), --gnss SOURCE (a live receiver) or "
                           "--closed-loop")
        if self.live is not None and self.trace_start_s is not None:
            raise VveError("--trace-start is for a replay (--trace); a live source starts now")
        if self.min_quality is not None and (self.min_quality not in QUALITY_NAMES or self.min_quality == "none"):
            raise VveError(f"--gnss-min-quality must be one of {sorted(set(QUALITY_NAMES) - {'none'})}, "
                           f"got {self.min_quality!r}")
        if (self.rotation_rad is None) != (self.offset_m is None):
            raise VveError("an explicit VVE transform needs both rotation and offset")
        if self.mirror is not None and not is_loopback(self.mirror[0]):
            raise VveError(f"--gnss-mirror {self.mirror[0]}:{self.mirror[1]}: only a loopback address "
                           "(127.0.0.0/8, ::1) is allowed; rig traffic does not leave this machine")
        if self.fix_lost_timeout_s is not None and not (math.isfinite(self.fix_lost_timeout_s)
                                                         and self.fix_lost_timeout_s > 0):
            raise VveError(f"the fix-lost timeout must be > 0 s, got {self.fix_lost_timeout_s}")


def check_quality(seg: list[GnssFix], min_quality: str, say=print) -> float:
    """The share of the segment's fixes below ``--gnss-min-quality``: an error if it is all of
    them (the ECU would brake the whole run), a warning if it is some."""
    need = QUALITY_NAMES[min_quality.lower()]
    below = sum(1 for f in seg if f.quality < need)
    if below == len(seg):
        best = max(f.quality for f in seg)
        raise VveError(f"every fix of the selected trace segment is below --gnss-min-quality {need.name.lower()} "
                       f"(the best is {best.name.lower()}): the ECU would hold its safe state the whole run; "
                       f"give --gnss-min-quality {best.name.lower()} to accept such fixes")
    if below:
        say(f"VVE: warning: {below} of {len(seg)} fixes ({100.0 * below / len(seg):.0f} %) are below "
            f"--gnss-min-quality {need.name.lower()}; the ECU brakes while the fix is lost")
    return below / len(seg)


def check_datum(seg: list[GnssFix], opts: VveOptions) -> None:
    """A datum given for the run must lie near the trace (the ENU plane is tangent at the datum)."""
    if opts.datum is None:
        return
    e, n, _ = geodetic_to_enu(seg[0].lat_deg, seg[0].lon_deg, 0.0, opts.datum[0], opts.datum[1], 0.0)
    d = math.hypot(float(e), float(n))
    if d > MAX_DATUM_DISTANCE_M:
        raise VveError(f"the VVE datum ({opts.datum[0]:.6f}, {opts.datum[1]:.6f}; --vve-datum or the scenario's "
                       f"[vve] datum) is {d / 1e3:.0f} km from the trace's first fix; it must lie within "
                       f"{MAX_DATUM_DISTANCE_M / 1e3:.0f} km")


def select_segment(fixes: list[GnssFix], trace_start_s: float | None, duration_s: float,
                   start_speed_mps: float) -> list[GnssFix]:
    t0 = fixes[0].t_s
    if trace_start_s is None:
        need = max(MIN_START_SPEED_MPS, START_SPEED_FRACTION * start_speed_mps)
        start = next((i for i, f in enumerate(fixes) if (f.speed_mps or 0.0) >= need), None)
        if start is None:
            top = max(f.speed_mps or 0.0 for f in fixes)
            raise VveError(f"the trace never moves at {need:.1f} m/s (its top speed is {top:.1f} m/s); "
                           f"give --trace-start SECONDS")
    else:
        start = next((i for i, f in enumerate(fixes) if f.t_s - t0 >= trace_start_s - 1e-6), None)
        if start is None:
            raise VveError(f"--trace-start {trace_start_s} s is past the trace's end "
                           f"({fixes[-1].t_s - t0:.1f} s)")
    seg = [f for f in fixes[start:] if f.t_s - fixes[start].t_s <= duration_s + 1e-6]
    if len(seg) < 2:
        raise VveError("the selected trace segment holds fewer than 2 fixes")
    return seg


def start_heading_rad(seg: list[GnssFix]) -> float:
    """The heading the car drives off on: its course if it is moving, else the bearing to the
    first fix ``HEADING_TRACK_M`` away."""
    f0 = seg[0]
    if f0.heading_deg is not None:
        return math.radians(f0.heading_deg)
    if (f0.speed_mps or 0.0) >= MIN_START_SPEED_MPS and f0.course_deg is not None:
        return math.radians(f0.course_deg)
    for f in seg[1:]:
        bearing, dist = bearing_rad(f0, f)
        if dist >= HEADING_TRACK_M:
            return bearing
    raise VveError("the car does not move in the selected segment: no start heading")


def make_transform(seg: list[GnssFix], heading0_rad: float, sc: Scenario, opts: VveOptions) -> FrameTransform:
    f0 = seg[0]
    datum = opts.datum or (f0.lat_deg, f0.lon_deg, f0.height_m or 0.0)
    if opts.rotation_rad is not None:
        return FrameTransform(*datum, opts.rotation_rad, opts.offset_m[0], opts.offset_m[1], opts.lever_arm_m)
    e, n, _ = geodetic_to_enu(f0.lat_deg, f0.lon_deg, f0.height_m or 0.0, *datum)
    st = sc.ego.start
    return FrameTransform.from_start_pose(datum[0], datum[1], datum[2], (float(e), float(n)), heading0_rad,
                                          st.x_m, st.y_m, st.yaw_rad, opts.lever_arm_m)


def virtual_path(seg: list[GnssFix], transform: FrameTransform, heading0_rad: float) -> np.ndarray:
    """(N, 4) [t_utc_tod, x, y, yaw] of every fix in the virtual frame, with the headings the
    receivers choose (``virtual_env.gnss_pose``): the reference a VVE run is checked against."""
    tracker = GnssPoseTracker(transform, seg[0].t_s, heading0_rad)
    rows = []
    for f in seg:
        p = tracker.add_fix(f)
        if p is not None:
            rows.append((p.t_fix_s, p.x_m, p.y_m, p.yaw_rad))
    return np.array(rows)


def _onto_replayed_path(route: Polyline, replayed: Polyline, s_spawn: float, cp, what: str):
    """The rigid move that puts ``cp`` (a conflict point on the scenario's route) on the replayed
    path at the same distance travelled, at the same crossing angle: (move(p), its record)."""
    s_conf = route.project(*cp) - s_spawn
    if not 0.0 <= s_conf <= replayed.length_m:
        raise VveError(f"{what}'s conflict point is {s_conf:.0f} m along the route but the "
                       f"replayed path is {replayed.length_m:.0f} m long: choose another --trace-start")
    _, _, yaw_route = route.at(route.project(*cp))
    nx, ny, yaw_path = replayed.at(s_conf)
    rot = yaw_path - yaw_route
    c, s = math.cos(rot), math.sin(rot)

    def move(p):
        dx, dy = p[0] - cp[0], p[1] - cp[1]
        return (nx + c * dx - s * dy, ny + s * dx + c * dy)
    return move, {"conflict_point_m": [round(nx, 3), round(ny, 3)], "distance_travelled_m": round(s_conf, 3),
                  "rotation_rad": round(rot, 6)}


def place_actors(sc: Scenario, path_xy: np.ndarray) -> tuple[tuple[ActorSpec, ...], list[dict]]:
    """Move each actor whose path crosses the scenario's route so that its conflict point lies on
    the replayed path at the same distance travelled from the start, at the same crossing angle."""
    route = Polyline(sc.ego.route_m)
    replayed = Polyline(tuple(map(tuple, path_xy)))
    s_spawn = route.project(sc.ego.start.x_m, sc.ego.start.y_m)
    actors, moved = [], []
    for a in sc.actors:
        cp = crossing_point(Polyline(a.path_m), route)
        if cp is None:
            actors.append(a)
            continue
        move, rec = _onto_replayed_path(route, replayed, s_spawn, cp, f"actor {a.actor_id}")
        trig = a.trigger
        if trig.point_m is not None:
            trig = replace(trig, point_m=move(trig.point_m))
        actors.append(replace(a, path_m=tuple(move(p) for p in a.path_m), trigger=trig))
        moved.append({"actor_id": a.actor_id, **rec})
    return tuple(actors), moved


def place_crosswalks(sc: Scenario, path_xy: np.ndarray) -> tuple[tuple, list[dict]]:
    """Each crosswalk that crosses the scenario's route, moved onto the replayed path as the
    actors are (so the crosswalk findings are about a crossing the car really reaches)."""
    route = Polyline(sc.ego.route_m)
    replayed = Polyline(tuple(map(tuple, path_xy)))
    s_spawn = route.project(sc.ego.start.x_m, sc.ego.start.y_m)
    out, moved = [], []
    for i, cw in enumerate(sc.map.crosswalks):
        cp = crossing_point(Polyline((cw.start_m, cw.end_m)), route)
        if cp is None:
            out.append(cw)
            continue
        move, rec = _onto_replayed_path(route, replayed, s_spawn, cp, f"crosswalk {i}")
        out.append(replace(cw, start_m=move(cw.start_m), end_m=move(cw.end_m)))
        moved.append({"crosswalk": i, **rec})
    return tuple(out), moved


def _today_utc() -> list[int]:
    now = datetime.now(timezone.utc)
    return [now.year, now.month, now.day]


def _transform_dict(transform: FrameTransform) -> dict:
    return {"datum_lat_deg": transform.datum_lat_deg, "datum_lon_deg": transform.datum_lon_deg,
            "datum_h_m": transform.datum_h_m, "rotation_rad": transform.rotation_rad,
            "offset_x_m": transform.offset_x_m, "offset_y_m": transform.offset_y_m,
            "lever_arm_m": list(transform.lever_arm_m)}


def prepare_closed_loop(sc: Scenario, opts: VveOptions, say=print) -> tuple[Scenario, dict]:
    """Closed loop: the plant drives the scenario as usual, but the ECU and the world know the car
    only through its emulated RTK receiver's NMEA. The real (ENU) frame is the map frame turned and
    moved by the given transform (default: none) about the datum (default: ``DEFAULT_DATUM``)."""
    datum = opts.datum or DEFAULT_DATUM
    rot = opts.rotation_rad or 0.0
    off = opts.offset_m or (0.0, 0.0)
    transform = FrameTransform(*datum, rot, off[0], off[1], (0.0, 0.0, 0.0))
    noise = RtkNoiseModel(rate_hz=opts.gnss_rate_hz, latency_s=opts.gnss_latency_s, sigma_h_m=opts.gnss_noise_m)
    say(f"VVE closed loop: the plant's motion as RTK NMEA at {noise.rate_hz:g} Hz, {noise.latency_s * 1e3:.0f} ms "
        f"latency, {noise.sigma_h_m * 100:.1f} cm + {noise.bias_sigma_m * 100:.1f} cm bias per axis; "
        f"datum {datum[0]:.6f}, {datum[1]:.6f}")
    _, _, yaw_enu = transform.map_to_enu(sc.ego.start.x_m, sc.ego.start.y_m, sc.ego.start.yaw_rad)
    return sc, {"mode": "closed_loop", "utc_tod_at_start_s": CLOSED_LOOP_UTC_START_S,
                "utc_date_at_start": _today_utc(),
                "rate_hz": noise.rate_hz, "start_heading_rad": yaw_to_heading(yaw_enu),
                "transform": _transform_dict(transform), "noise": asdict(noise),
                "min_quality": opts.min_quality.upper(), "fix_lost_timeout_s": opts.fix_lost_timeout_s,
                "actors_moved": [], "trace": None, "segment_start_s": 0.0}


VRU_TRACE_MAX_DISTANCE_M = 1000.0
VRU_START_SPEED_MPS = 0.5
PEDESTRIAN_SIZE_M = (0.6, 0.6)


def add_vru_traces(sc: Scenario, opts: VveOptions, transform: FrameTransform, say=print) -> tuple[Scenario, list]:
    """Each ``--vru-trace`` becomes a recorded pedestrian (``virtual_env.actors.RecordedActor``),
    from the moment its recording first moves at 0.5 m/s, started with the run. Its positions go
    through the run's frame transform; with a landing point ``(x, y)`` its track (ENU about its
    own first fix, turned by the transform's rotation) is moved rigidly to start there instead."""
    actors, added = list(sc.actors), []
    next_id = max([a.actor_id for a in actors], default=0) + 1
    for path, at in opts.vru_traces:
        fixes, stats = load_trace(path)
        start = next((i for i, f in enumerate(fixes) if (f.speed_mps or 0.0) >= VRU_START_SPEED_MPS), None)
        if start is None:
            raise VveError(f"VRU trace {path}: the recording never moves at {VRU_START_SPEED_MPS} m/s")
        seg = [f for f in fixes[max(start - 1, 0):] if f.t_s - fixes[start].t_s <= sc.end.duration_s + 1.0]
        lat = np.array([f.lat_deg for f in seg])
        lon = np.array([f.lon_deg for f in seg])
        h = np.array([f.height_m or 0.0 for f in seg])
        if at is None:
            e0, n0, _ = geodetic_to_enu(lat[0], lon[0], h[0], transform.datum_lat_deg, transform.datum_lon_deg,
                                        transform.datum_h_m)
            if math.hypot(e0, n0) > VRU_TRACE_MAX_DISTANCE_M:
                raise VveError(f"VRU trace {path} starts {math.hypot(e0, n0) / 1000:.1f} km from the run's datum: "
                               f"not the same lot; place it with --vru-trace {path}@X,Y")
            x, y, _ = transform.to_virtual(lat, lon, h, np.zeros_like(lat))
        else:
            e, n, _ = geodetic_to_enu(lat, lon, h, lat[0], lon[0], h[0])
            c, s = math.cos(transform.rotation_rad), math.sin(transform.rotation_rad)
            x, y = at[0] + c * e - s * n, at[1] + s * e + c * n
        t = np.array([f.t_s for f in seg])
        t = (t - t[0] + SECONDS_PER_DAY / 2) % SECONDS_PER_DAY - SECONDS_PER_DAY / 2
        keep = np.concatenate(([True], np.diff(t) > 0))
        pts = tuple((float(a), float(b)) for a, b in zip(np.asarray(x)[keep], np.asarray(y)[keep]))
        spec = ActorSpec(next_id, "pedestrian", pts, float(np.median([f.speed_mps or 0.0 for f in seg])),
                         PEDESTRIAN_SIZE_M[0], PEDESTRIAN_SIZE_M[1], Trigger("time", 0.0),
                         path_times_s=tuple(float(v) for v in t[keep]))
        actors.append(spec)
        added.append({"actor_id": next_id, "trace": str(Path(path).resolve()), "fixes": len(pts),
                      "landing_point_m": None if at is None else list(at), "first_point_m": list(pts[0])})
        say(f"VVE: recorded pedestrian {next_id} from {path} ({len(pts)} fixes, {t[keep][-1]:.0f} s) "
            f"starting at ({pts[0][0]:.1f}, {pts[0][1]:.1f})")
        next_id += 1
    return replace(sc, actors=tuple(actors)), added


def with_scenario_defaults(opts: VveOptions, sc: Scenario) -> VveOptions:
    """Fill what the command line left open from the scenario's ``[vve]`` table, then the defaults."""
    spec = sc.vve
    rotation, offset = opts.rotation_rad, opts.offset_m
    if rotation is None and spec.rotation_deg is not None:
        rotation, offset = math.radians(spec.rotation_deg), spec.offset_m
    return replace(opts, datum=opts.datum or spec.datum, rotation_rad=rotation, offset_m=offset,
                   lever_arm_m=opts.lever_arm_m or spec.lever_arm_m or (0.0, 0.0, 0.0),
                   min_quality=opts.min_quality or spec.min_quality or "rtk_fixed",
                   fix_lost_timeout_s=opts.fix_lost_timeout_s or spec.fix_lost_timeout_s or 1.0)


def prepare_vve(sc: Scenario, opts: VveOptions, say=print) -> tuple[Scenario, dict]:
    """The scenario as the VVE run plays it, and ``options["vve"]`` for the run's config."""
    opts = with_scenario_defaults(opts, sc)
    sc, vve = _prepare_ego(sc, opts, say)
    if opts.mirror is not None:
        vve["mirror"] = list(opts.mirror)
        say(f"VVE: the GNSS stream is mirrored to udp://{opts.mirror[0]}:{opts.mirror[1]}")
    if opts.vru_traces:
        sc, vve["vru_traces"] = add_vru_traces(sc, opts, transform_from_options(vve), say)
    return sc, vve


def prepare_live(sc: Scenario, opts: VveOptions, say=print) -> tuple[Scenario, dict]:
    """Live: the frames are aligned on the receiver's first good fix and heading (``rig/vve_live.py``),
    or given (``--vve-rotation-deg``/``--vve-offset`` or the scenario's ``[vve]``); the scenario stays
    where it is, and the real car drives it."""
    from transport.gnss_sources import SourceError, open_source, parse_source
    from rig.vve_live import wait_for_alignment
    try:
        source = open_source(parse_source(opts.live, opts.allow_network))
    except SourceError as exc:
        raise VveError(str(exc)) from exc
    explicit = opts.rotation_rad is not None
    need = QUALITY_NAMES[opts.min_quality.lower()]
    say(f"VVE live: waiting up to {opts.live_wait_s:g} s for a fix of {need.name.lower()} or better from {opts.live}"
        + ("" if explicit else " and a heading (HDT, or the car moving 2 m)"))
    source.start()
    try:
        al = wait_for_alignment(source, need, not explicit, opts.live_wait_s, say)
    finally:
        source.close()
    transform = make_transform([al.fix], al.heading_rad or 0.0, sc, opts)
    st = sc.ego.start
    if al.heading_rad is None:   # explicit transform: the start heading is the spawn yaw, in ENU
        _, _, yaw_enu = transform.map_to_enu(st.x_m, st.y_m, st.yaw_rad)
        heading0 = yaw_to_heading(yaw_enu)
    else:
        heading0 = al.heading_rad
    vve = {"mode": "live", "trace": None, "segment_start_s": None, "live": {"source": opts.live,
           "allow_network": opts.allow_network},
           # the receiver's clock is learnt from the arrivals (virtual_env.gnss_pose)
           "utc_tod_at_start_s": None,
           "utc_date_at_start": list(al.fix.utc_date) if al.fix.utc_date else _today_utc(),
           "rate_hz": al.rate_hz, "start_heading_rad": heading0, "transform": _transform_dict(transform),
           "min_quality": opts.min_quality.upper(), "fix_lost_timeout_s": opts.fix_lost_timeout_s,
           "actors_moved": [], "map_moved": None}
    # the alignment's residual, through the very code the ECU and the world run
    pose = GnssPoseTracker.from_options({**vve, "utc_tod_at_start_s": al.fix.t_s}).add_fix(al.fix)
    res_m = math.hypot(pose.x_m - st.x_m, pose.y_m - st.y_m) if not explicit else None
    res_deg = abs(math.degrees(wrap_angle(pose.yaw_rad - st.yaw_rad))) if not explicit else None
    vve["alignment"] = {"fix": {**fix_record(al.fix), "utc_date": al.fix.utc_date}, "heading_source": al.heading_source,
                        "heading_deg": None if al.heading_rad is None else math.degrees(al.heading_rad),
                        "epochs_seen": al.epochs_seen, "waited_s": round(al.waited_s, 3),
                        "virtual_pose_at_fix_m": [pose.x_m, pose.y_m, pose.yaw_rad],
                        "residual_m": res_m, "residual_heading_deg": res_deg}
    say(f"VVE live: aligned on the {al.fix.quality.name.lower()} fix at {al.fix.lat_deg:.7f}, {al.fix.lon_deg:.7f} "
        f"after {al.waited_s:.1f} s ({al.epochs_seen} epochs at {al.rate_hz:.0f} Hz), heading from the "
        f"{al.heading_source}" + ("" if explicit else f"; residual {res_m * 1e3:.3f} mm, {res_deg:.4f} deg"))
    return sc, vve


def _prepare_ego(sc: Scenario, opts: VveOptions, say=print) -> tuple[Scenario, dict]:
    if opts.closed_loop:
        return prepare_closed_loop(sc, opts, say)
    if opts.live is not None:
        return prepare_live(sc, opts, say)
    fixes, stats = load_trace(opts.trace)
    glitches = stats.glitch_examples
    if stats.glitches:
        g = glitches[0]
        say(f"VVE: warning: dropped {stats.glitches} glitch fix(es) from the trace, the first at UTC "
            f"{g['t_s'] % SECONDS_PER_DAY:.2f} s of the day ({g['why']})")
    seg = select_segment(fixes, opts.trace_start_s, sc.end.duration_s, sc.ego.start_speed_mps)
    check_datum(seg, opts)
    below_share = check_quality(seg, opts.min_quality, say)
    trace_s = seg[-1].t_s - seg[0].t_s
    if trace_s < sc.end.duration_s - 1.0:
        say(f"VVE: warning: the trace holds {trace_s:.1f} s from the start, the scenario runs {sc.end.duration_s:.1f} s: "
            "the run ends when the trace runs out")
    heading0 = start_heading_rad(seg)
    transform = make_transform(seg, heading0, sc, opts)
    path = virtual_path(seg, transform, heading0)
    # The ego's route is the replayed path (densified 1 Hz fixes are fine for the metrics)
    route = tuple((float(x), float(y)) for x, y in path[:, 1:3])
    sc_vve = replace(sc, ego=replace(sc.ego, route_m=route, start_speed_mps=float(seg[0].speed_mps or 0.0)))
    actors, moved = place_actors(sc, path[:, 1:3])  # against the scenario's own route
    crosswalks, cw_moved = place_crosswalks(sc, path[:, 1:3])
    sc_vve = replace(sc_vve, actors=actors, map=replace(sc.map, crosswalks=crosswalks))
    t_first = fixes[0].t_s
    rate_hz = 1.0 / float(np.median(np.diff([f.t_s for f in seg])))
    say(f"VVE: trace {opts.trace} (the reader saw {describe_read_stats(stats)}); "
        f"replaying {seg[-1].t_s - seg[0].t_s:.0f} s from {seg[0].t_s - t_first:.0f} s in, "
        f"{len(seg)} fixes at {rate_hz:.0f} Hz, {Polyline(route).length_m:.0f} m")
    vve = {
        "mode": "replay",
        "trace": str(Path(opts.trace).resolve()),
        "segment_start_s": seg[0].t_s - t_first,
        "utc_tod_at_start_s": seg[0].t_s,
        # the trace's own date where it has one (RMC, .pos, UBX), else the day of the run
        "utc_date_at_start": list(seg[0].utc_date) if seg[0].utc_date else _today_utc(),
        "rate_hz": rate_hz,
        "start_heading_rad": heading0,
        "transform": _transform_dict(transform),
        "min_quality": opts.min_quality.upper(),
        "fix_lost_timeout_s": opts.fix_lost_timeout_s,
        "actors_moved": moved,
        # the rest of the map (lanes, intersections, stop signs) stays where the scenario put it
        "map_moved": {"crosswalks": cw_moved, "not_moved": ["lanes", "intersections", "stop_signs"]},
        "trace_read": asdict(stats),
        "trace_duration_s": trace_s,
        "glitches": {"count": stats.glitches, "first": glitches},
        "below_min_quality_share": round(below_share, 4),
    }
    return sc_vve, vve
