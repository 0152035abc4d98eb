"""A run as ASAM OSI: its ground truth and its sensor's view and output (``osi3.GroundTruth``,
``SensorView``, ``SensorData``) in an OSI MCAP trace (issue 17).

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

The ego's ``vehicle_attributes.bbcenter_to_rear`` is the plant's rear axle (``lr_m`` behind the
footprint's centre, the rig's ego reference point): OSI's vehicle coordinates have their origin
there.

And the sensor, at the rate the ECU got its object list, on two more channels:

* ``sensor_view``: one ``SensorView`` per object list: that tick's ground truth
  (``global_ground_truth``), ``host_vehicle_id`` 0 and the sensor's ``mounting_position`` in
  vehicle coordinates (the scenario's mount plus ``lr_m`` forward; ``z`` the mount height, 0 for
  the object sensor, which has none): what an external OSI sensor model takes in;
* ``sensor_data``: one ``SensorData`` per object list: the sensor's output as the ECU got it,
  ``/udp/ObjectList`` (the object sensor) or ``/ecu/perception`` (the LiDAR's tracks), one
  ``DetectedMovingObject`` per object: ``tracking_id`` the object id, ``ground_truth_id`` the
  actor id for the object sensor's real detections (none for its false positives and the LiDAR's
  tracks), existence probability 1, one candidate of its kind with probability 1; ``base`` in the
  sensor coordinate system (origin the mount, x along its boresight): the position, yaw, and the
  velocity over the ground turned into that frame. ``host_vehicle_location`` is the ego's pose of
  that tick (``/telemetry/plant``) from which, with the mounting position, the detections were
  turned: the same two give them back in the map frame.

Frames: the rig's map frame (ENU, metres, yaw counter-clockwise from +x) is OSI's global frame;
``z`` is 0 and heights are not modelled (``HEIGHT_M`` per kind, for tools that need one). Lanes
are not exported.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from runtime.errors import RigError

HEIGHT_M = {"pedestrian": 1.75, "bicyclist": 1.7, "vehicle": 1.5, "ego": 1.5}
OCCLUDER_ID_BASE = 1_000_000
CHANNEL = "ground_truth"
SENSOR_VIEW, SENSOR_DATA = "sensor_view", "sensor_data"
PHANTOM_ID_BASE = 1_000_000   # virtual_env.sensor's false positives: no ground truth behind them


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


def _sensor_objects(recs, kind: str) -> list[tuple[int, list[dict]]]:
    """(time, objects in the map frame) of every object list the ECU got, in time order: the world's
    ``/udp/ObjectList`` (its parts joined, one list per time: --rate-scale repeats it) or, with the
    LiDAR, the ECU's ``/ecu/perception``."""
    out: dict[int, list[dict]] = {}
    if kind == "lidar":
        for topic, t, d in recs:
            if topic == "/ecu/perception" and t not in out:
                out[t] = json.loads(d)["objects"]
        return sorted(out.items())
    parts: dict[tuple[int, int], dict[int, list]] = {}
    for topic, t, d in recs:
        if topic != "/udp/ObjectList":
            continue
        m = json.loads(d)
        got = parts.setdefault((t, m["list_id"]), {})
        got[m["part"]] = m["objects"]
        if len(got) == m["parts"] and t not in out:
            out[t] = [o for i in range(m["parts"]) for o in got[i]]
    return sorted(out.items())


def _mounting_position(spec, kind: str, lr_m: float):
    """The sensor's mount in OSI vehicle coordinates (origin the rear axle, on the ground)."""
    from osi3.osi_common_pb2 import MountingPosition
    m = MountingPosition()
    if kind == "lidar":
        li = spec.lidar
        m.position.x, m.position.y, m.position.z = li.mount_x_m + lr_m, li.mount_y_m, li.mount_z_m
        m.orientation.yaw = li.mount_yaw_rad
    else:
        m.position.x = spec.mount_x_m + lr_m
    return m


def _sensor_data(version, t_ns: int, ego: dict, size, mount, lr_m: float, objects: list[dict], kind: str):
    """One SensorData (module docstring): ``objects`` in the map frame, turned into the sensor's."""
    from osi3.osi_object_pb2 import MovingObject
    from osi3.osi_sensordata_pb2 import SensorData
    sd = SensorData()
    sd.version.CopyFrom(version)
    sd.timestamp.seconds, sd.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)
    hv = sd.host_vehicle_location
    hv.position.x, hv.position.y = ego["x_m"], ego["y_m"]
    hv.orientation.yaw = ego["yaw_rad"]
    hv.dimension.length, hv.dimension.width, hv.dimension.height = size[0], size[1], HEIGHT_M["ego"]
    sd.mounting_position.CopyFrom(mount)
    sx, sy, syaw = sensor_pose_in_map(ego["x_m"], ego["y_m"], ego["yaw_rad"], mount, lr_m)
    c, s = math.cos(syaw), math.sin(syaw)
    for o in objects:
        d = sd.moving_object.add()
        oid = int(o["object_id"])
        d.header.tracking_id.value = oid
        if kind != "lidar" and oid < PHANTOM_ID_BASE:
            d.header.ground_truth_id.add().value = oid
        d.header.existence_probability = 1.0
        dx, dy = o["x_m"] - sx, o["y_m"] - sy
        b = d.base
        b.position.x, b.position.y = c * dx + s * dy, -s * dx + c * dy
        b.orientation.yaw = math.atan2(math.sin(o["yaw_rad"] - syaw), math.cos(o["yaw_rad"] - syaw))
        b.velocity.x, b.velocity.y = c * o["vx_mps"] + s * o["vy_mps"], -s * o["vx_mps"] + c * o["vy_mps"]
        b.dimension.length, b.dimension.width = o["length_m"], o["width_m"]
        b.dimension.height = HEIGHT_M.get(o["kind"], 1.5)
        cand = d.candidate.add()
        cand.probability = 1.0
        if o["kind"] == "pedestrian":
            cand.type = MovingObject.TYPE_PEDESTRIAN
        elif o["kind"] in ("bicyclist", "vehicle"):
            cand.type = MovingObject.TYPE_VEHICLE
            cand.vehicle_classification.type = (MovingObject.VehicleClassification.TYPE_BICYCLE
                                                if o["kind"] == "bicyclist"
                                                else MovingObject.VehicleClassification.TYPE_MEDIUM_CAR)
        else:
            cand.type = MovingObject.TYPE_UNKNOWN
    return sd


def sensor_pose_in_map(x_m: float, y_m: float, yaw_rad: float, mount, lr_m: float) -> tuple[float, float, float]:
    """The sensor's origin and boresight in the map for an ego pose (its footprint centre) and an
    OSI mounting position (vehicle coordinates: origin ``lr_m`` behind the centre)."""
    mx, my = mount.position.x - lr_m, mount.position.y
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return x_m + c * mx - s * my, y_m + s * mx + c * my, yaw_rad + mount.orientation.yaw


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
    from osi3.osi_sensordata_pb2 import SensorData
    from osi3.osi_sensorview_pb2 import SensorView
    from osi_utilities.tracefile.writers.multi import MultiTraceWriter, prepare_required_file_metadata

    from plant.vehicle_params import VehicleParams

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
    lr_m = VehicleParams().lr_m
    sensor_kind = scenario.sensor.kind
    mount = _mounting_position(scenario.sensor, sensor_kind, lr_m)
    lists = dict(_sensor_objects(recs, sensor_kind))
    written = skipped = views = 0
    try:
        for name, cls, what in ((CHANNEL, GroundTruth, "the world's ground truth, the rig's map frame"),
                                (SENSOR_VIEW, SensorView, "the ground truth and the sensor's mount, at the sensor's rate"),
                                (SENSOR_DATA, SensorData, f"the {sensor_kind} sensor's objects as the ECU got them")):
            w.add_channel(name, cls, {
                "net.asam.osi.trace.channel.osi_version": meta["max_osi_version"],
                "net.asam.osi.trace.channel.protobuf_version": meta["max_protobuf_version"],
                "net.asam.osi.trace.channel.description": what})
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
            gt.moving_object[0].vehicle_attributes.bbcenter_to_rear.x = -lr_m   # vehicle coordinates' origin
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
            objects = lists.get(t_ns)
            if objects is None:
                continue
            sv = SensorView()
            sv.version.CopyFrom(version)
            sv.timestamp.CopyFrom(gt.timestamp)
            sv.host_vehicle_id.value = 0
            sv.mounting_position.CopyFrom(mount)
            sv.global_ground_truth.CopyFrom(gt)
            sd = _sensor_data(version, t_ns, ego, (scenario.ego.length_m, scenario.ego.width_m), mount, lr_m,
                              objects, sensor_kind)
            if not (w.write_message(sv, SENSOR_VIEW) and w.write_message(sd, SENSOR_DATA)):
                raise RigError(f"{out}: the OSI trace writer refused the sensor's view at t = {t_ns / 1e9:.2f} s")
            views += 1
    finally:
        w.close()
    return {"ground_truth_messages": written, "sensor_messages": views, "sensor_kind": sensor_kind,
            "ticks_without_plant_state": skipped, "recording_complete": complete,
            "path": str(out), "osi_version": meta["max_osi_version"]}
