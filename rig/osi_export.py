"""A run as ASAM OSI: its ground truth as ``osi3.GroundTruth`` in an OSI MCAP trace (issue 17).

``rig osi RUN [--out FILE.mcap]`` reads ``RUN/run.mcap`` (a finished or cut-short recording) and
writes, with the ASAM OSI utilities' trace writer (``asam-osi-utilities``, OSI 3.8 bindings from
``osi-python``), one ``GroundTruth`` per world tick on the channel ``ground_truth``:

* ``timestamp``: the simulated time of the tick; ``host_vehicle_id`` 0;
* ``moving_object`` 0, the ego (``TYPE_VEHICLE``, ``TYPE_MEDIUM_CAR``): the plant's pose at that
  tick (``/telemetry/plant``: x, y, yaw; the velocity turned from the body frame into the map
  frame), its footprint from the scenario;
* one ``moving_object`` per active actor of ``/world/actors``, id = the actor id: pedestrians
  ``TYPE_PEDESTRIAN``, bicyclists ``TYPE_VEHICLE`` / ``TYPE_BICYCLE``, vehicles ``TYPE_VEHICLE`` /
  ``TYPE_MEDIUM_CAR``; position, yaw, length and width as recorded, the velocity the speed along
  the yaw;
* one ``stationary_object`` per occluder of the scenario's map (``TYPE_BUILDING`` for names with
  "building", else ``TYPE_OTHER``), ids from 1,000,000, with its polygon as ``base_polygon``.

Frames: the rig's map frame (ENU, metres, yaw counter-clockwise from +x) is OSI's global frame;
``z`` is 0 and heights are not modelled (``HEIGHT_M`` per kind, for tools that need one). Lanes
are not exported. The sensor's view (``SensorView`` / ``SensorData``) is not exported yet.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from runtime.errors import RigError

HEIGHT_M = {"pedestrian": 1.75, "bicyclist": 1.7, "vehicle": 1.5, "ego": 1.5}
OCCLUDER_ID_BASE = 1_000_000
CHANNEL = "ground_truth"


def _interface_version():
    import osi3
    from osi3.osi_version_pb2 import InterfaceVersion
    major, minor, patch = (int(v) for v in osi3.__version__.split(".")[:3])
    return InterfaceVersion(version_major=major, version_minor=minor, version_patch=patch)


def _set_moving(mo, object_id: int, kind: str, x: float, y: float, yaw: float, vx: float, vy: float,
                length: float, width: float) -> None:
    from osi3.osi_object_pb2 import MovingObject
    mo.id.value = object_id
    b = mo.base
    b.position.x, b.position.y, b.position.z = x, y, 0.0
    b.orientation.yaw = yaw
    b.velocity.x, b.velocity.y = vx, vy
    b.dimension.length, b.dimension.width, b.dimension.height = length, width, HEIGHT_M.get(kind, 1.5)
    if kind == "pedestrian":
        mo.type = MovingObject.TYPE_PEDESTRIAN
    else:
        mo.type = MovingObject.TYPE_VEHICLE
        mo.vehicle_classification.type = (MovingObject.VehicleClassification.TYPE_BICYCLE if kind == "bicyclist"
                                          else MovingObject.VehicleClassification.TYPE_MEDIUM_CAR)


def _stationary_objects(occluders) -> list:
    """The map's occluders as OSI stationary objects (module docstring)."""
    from osi3.osi_object_pb2 import StationaryObject
    out = []
    for i, o in enumerate(occluders):
        so = StationaryObject()
        so.id.value = OCCLUDER_ID_BASE + i
        so.classification.type = (StationaryObject.Classification.TYPE_BUILDING if "building" in o.name.lower()
                                  else StationaryObject.Classification.TYPE_OTHER)
        xs, ys = [q[0] for q in o.polygon_m], [q[1] for q in o.polygon_m]
        cx, cy = sum(xs) / len(xs), sum(ys) / len(ys)
        so.base.position.x, so.base.position.y = cx, cy
        so.base.dimension.length, so.base.dimension.width = max(xs) - min(xs), max(ys) - min(ys)
        for qx, qy in o.polygon_m:   # relative to the position, in the global orientation (yaw 0)
            v = so.base.base_polygon.add()
            v.x, v.y = qx - cx, qy - cy
        out.append(so)
    return out


def export_osi(run_dir: Path, out: Path) -> dict:
    """Write ``out`` (an OSI MCAP trace) from ``run_dir``; returns what was written."""
    from osi3.osi_groundtruth_pb2 import GroundTruth
    from osi_utilities.tracefile.writers.multi import MultiTraceWriter, prepare_required_file_metadata

    from recorder.recovery import recover_messages
    from runtime.scenario import Scenario

    run_dir = Path(run_dir)
    if not (run_dir / "run.mcap").is_file():
        raise RigError(f"{run_dir}: no run.mcap in this folder")
    if out.suffix.lower() != ".mcap":
        raise RigError(f"--out {out}: an OSI MCAP trace needs the .mcap extension")
    try:
        scenario = Scenario.from_dict(json.loads((run_dir / "config.json").read_text())["scenario"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RigError(f"{run_dir}: config.json does not hold the run's scenario ({type(exc).__name__}: {exc})") \
            from exc
    recs, complete = recover_messages(run_dir / "run.mcap")
    plant = {t: d for topic, t, d in recs if topic == "/telemetry/plant"}
    actors = [(t, d) for topic, t, d in recs if topic == "/world/actors"]
    if not actors:
        raise RigError(f"{run_dir}: the recording holds no /world/actors records")
    version = _interface_version()
    meta = prepare_required_file_metadata()
    meta.update(min_osi_version=".".join(map(str, (version.version_major, version.version_minor,
                                                    version.version_patch))),
                max_osi_version=".".join(map(str, (version.version_major, version.version_minor,
                                                    version.version_patch))),
                description=f"vve-rig run of scenario {scenario.name}: ground truth per 10 ms world tick")
    out.parent.mkdir(parents=True, exist_ok=True)
    w = MultiTraceWriter()
    if not w.open(out, meta):
        raise RigError(f"{out}: the OSI trace writer could not open it")
    stationary = _stationary_objects(scenario.map.occluders)   # the same in every tick's ground truth
    written = skipped = 0
    try:
        w.add_channel(CHANNEL, GroundTruth, {
            "net.asam.osi.trace.channel.osi_version": meta["max_osi_version"],
            "net.asam.osi.trace.channel.protobuf_version": meta["max_protobuf_version"],
            "net.asam.osi.trace.channel.description": "the world's ground truth, the rig's map frame"})
        for t_ns, data in actors:
            p = plant.get(t_ns)
            if p is None:   # no plant state recorded for this tick (the very first ones): no host vehicle
                skipped += 1
                continue
            ego = json.loads(p)
            gt = GroundTruth()
            gt.version.CopyFrom(version)
            gt.timestamp.seconds, gt.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)
            gt.host_vehicle_id.value = 0
            c, s = math.cos(ego["yaw_rad"]), math.sin(ego["yaw_rad"])
            _set_moving(gt.moving_object.add(), 0, "ego", ego["x_m"], ego["y_m"], ego["yaw_rad"],
                        c * ego["vx_mps"] - s * ego["vy_mps"], s * ego["vx_mps"] + c * ego["vy_mps"],
                        scenario.ego.length_m, scenario.ego.width_m)
            for a in json.loads(data).get("actors", []):
                if not a.get("active", True):
                    continue
                _set_moving(gt.moving_object.add(), int(a["actor_id"]), a["kind"], a["x_m"], a["y_m"], a["yaw_rad"],
                            a["speed_mps"] * math.cos(a["yaw_rad"]), a["speed_mps"] * math.sin(a["yaw_rad"]),
                            a["length_m"], a["width_m"])
            gt.stationary_object.extend(stationary)
            if not w.write_message(gt, CHANNEL):
                raise RigError(f"{out}: the OSI trace writer refused a GroundTruth at t = {t_ns / 1e9:.2f} s")
            written += 1
    finally:
        w.close()
    return {"ground_truth_messages": written, "ticks_without_plant_state": skipped, "recording_complete": complete,
            "path": str(out), "osi_version": meta["max_osi_version"]}
