"""The ECU process (the lab's dSPACE MicroAutobox): 100 Hz control on the vehicle CAN and the Ethernet.

Each frame: build the ego state from the plant's CAN frames, send it to the world (UDP), take the
world's latest object list (sensor kind "lidar": the ECU's own, made by its perception from the
world's LiDAR scans, ``ecu.lidar_objects``), and run the controller slots: every 20th frame (5 Hz) the decision
slot picks the lane offset and target speed (or a stop: a target of 0, or the decision's desired
braking profile, ``Decision.speed_reference``, evaluated every frame); then lateral (route
following) and longitudinal (speed) give the nominal command, the safety slot filters it against the objects,
and the result goes to the plant as steering and drive/brake torque frames. The slots are filled
by name from the scenario (``[ecu]``) through the controller registry, so new controllers plug in
without touching this loop. A non-finite command is replaced by a safe one (brake, wheel held) and
logged before anything is sent. When the vehicle state or the object list goes stale the ECU
brakes to a stop with the steering held (the watchdog's safe state) until they are fresh again.
"""
from __future__ import annotations

import logging
import math
import sys
import time

from ecu.actuation import accel_to_torques
from ecu.controllers import make_controller
from ecu.crosswalk_guard import CrosswalkGuard
from ecu.interfaces import Decision, EgoState, MotionCommand, Route, TrackedObject, offset_route
from ecu.prediction import ObjectPredictor
from virtual_env.gnss_pose import GnssPoseTracker
from runtime.process_loop import RigProcess, process_main
from runtime.watchdog import InputWatchdog
from runtime.run_config import RunConfig
from transport import udp_codec
from transport.gnss_link import fix_key, open_gnss_receiver
from transport.gnss_fix import FixQuality
from transport.links import CanLinkEnd, UdpLinkEnd, build_impairments
from transport.udp_link import UdpEndpoint

log = logging.getLogger("ecu")

STATE_MESSAGES = ("VehicleDynamics", "VehicleMotion", "VehiclePosition", "VehicleHeading")
OBJECT_LIST_MAX_AGE_S = 0.5   # older lists are not trusted (the world is stale)
SAFE_BRAKE_MPS2 = -6.0
DECISION_PERIOD_FRAMES = 20   # the high level runs at 5 Hz, the low level at 100 Hz
STATE_STALE_PERIODS = 5       # vehicle state older than 5 cycles (50 ms): safe stop
OBJECTS_STALE_PERIODS = 3     # object list older than 3 cycles (150 ms): safe stop
WATCHDOG_RECOVER_FRAMES = 10  # inputs fresh for 0.1 s before the safe state is left
MAX_FIX_USES_KEPT = 200_000   # VVE live: per-fix use times for the latency figure (5.5 h at 10 Hz)


class EcuProcess(RigProcess):
    name = "ecu"

    def __init__(self, cfg: RunConfig) -> None:
        super().__init__(cfg)
        sc = self.scenario
        imps = build_impairments(cfg.options.get("impairment", {}), self.name, cfg.seed)
        self.can = CanLinkEnd.open(cfg.can, "ECU", self.sent, self.record, imps, repeat=self.rate_scale)
        # the object list: the world's (sensor kind "ideal"), or the ECU's own from the LiDAR's scans
        self.lidar = None
        if sc.sensor.kind == "lidar":
            from ecu.lidar_objects import LidarObjectSource   # scipy and filterpy: 0.6 s of start-up otherwise
            self.lidar = LidarObjectSource(sc.sensor.lidar)
        self.objects_message = udp_codec.PointCloud.NAME if self.lidar else udp_codec.ObjectList.NAME
        self.udp = UdpLinkEnd(UdpEndpoint(cfg.udp_address("ecu"), cfg.udp_address("world"),
                                          allow_non_loopback=cfg.allow_network),
                              sends=[udp_codec.EgoState.NAME], receives=[self.objects_message],
                              sent=self.sent, record=self.record, impairments=imps, repeat=self.rate_scale)
        self.udp.on_message = self._on_datagram
        self.readers = [self.can, self.udp]
        self.vve = _VveEgoSource(cfg, self) if "vve" in cfg.options else None
        self.route = Route(sc.ego.route_m, sc.ego.speed_mps)
        p = sc.ecu.params
        self.decision = make_controller("decision", sc.ecu.decision, p.get("decision"))
        self.lateral = make_controller("lateral", sc.ecu.lateral, p.get("lateral"))
        self.longitudinal = make_controller("longitudinal", sc.ecu.longitudinal, p.get("longitudinal"))
        safety_name = sc.ecu.safety if cfg.safety else "none"
        # --no-safety: the pass-through filter, which takes none of the scenario's safety parameters
        self.safety = make_controller("safety", safety_name, p.get("safety") if cfg.safety else None)
        # the safety layer's crosswalk rule: an occupied crosswalk ahead is an obstacle to the filter
        self.crosswalk_guard = CrosswalkGuard.from_map(sc.map.crosswalks, sc.ego.length_m) \
            if cfg.safety and safety_name != "none" and sc.map.crosswalks else None
        log.info("controllers: decision=%s lateral=%s longitudinal=%s safety=%s", sc.ecu.decision, sc.ecu.lateral,
                 sc.ecu.longitudinal, safety_name)
        self.current = Decision(self.route.speed_mps)
        self._routes: dict[float, Route] = {0.0: self.route}
        self.dbg_decision: dict = {}
        # telemetry keys, per slot prefix: debug key -> prefixed key, each made once (a string
        # made anew every frame is hashed anew at every insert; the debug keys are a fixed few)
        self._tele_keys: dict[str, dict[str, str]] = {p: {} for p in ("decision_", "lat_", "lon_", "safety_")}
        self.last_steer_rad = 0.0
        self.objects: list[TrackedObject] = []
        self.objects_t_s = -math.inf
        self.predictor = ObjectPredictor(sc.ecu.prediction, sc.ecu.prediction_horizon_s)
        self._parts: dict[int, dict[int, udp_codec.ObjectList]] = {}
        self.watchdog = InputWatchdog(recover_frames=WATCHDOG_RECOVER_FRAMES)
        self.steer_held_rad = 0.0
        self.findings = {"safety_interventions": 0, "fallbacks": 0, "nonfinite_commands": 0,
                         "first_intervention_t_s": None, "min_accel_mps2": 0.0,
                         # the safe state (braking, steering held) is an intervention too
                         "first_safe_state_t_s": None, "first_safe_state_reasons": None}

    def _on_datagram(self, header: udp_codec.Header, msg) -> None:
        if isinstance(msg, udp_codec.PointCloud) and self.lidar is not None:
            objects = self.lidar.on_part(header, msg)
            if objects is not None:
                self.objects, self.objects_t_s = objects, header.sender_time_ns / 1e9
                self.predictor.new_list(objects)
                st = self.lidar.last_stats
                self.record("/ecu/perception", header.sender_time_ns, {
                    "scan_id": msg.scan_id, "perception_time_us": round(1e3 * st.get("total_ms", 0.0)),
                    "points": st.get("points_in"), "clusters": st.get("clusters"),
                    "objects": [{"object_id": o.object_id, "kind": o.kind, "x_m": o.x_m, "y_m": o.y_m,
                                 "yaw_rad": o.yaw_rad, "vx_mps": o.vx_mps, "vy_mps": o.vy_mps,
                                 "length_m": o.length_m, "width_m": o.width_m} for o in objects]})
            return
        if not isinstance(msg, udp_codec.ObjectList):
            return
        parts, _ = udp_codec.gather_part(self._parts, msg.list_id, msg.part, msg.parts, msg)
        if parts is None:
            return
        t_s = header.sender_time_ns / 1e9
        self.objects = [TrackedObject.from_record(o, t_s) for part in parts for o in part.objects]
        self.objects_t_s = t_s
        self.predictor.new_list(self.objects)

    def _ego(self, t_s: float) -> EgoState | None:
        if self.vve is not None:
            return self.vve.ego(t_s)
        latest = self.can.latest
        try:  # the four STATE_MESSAGES, each looked up once (every frame)
            dyn, mot = latest["VehicleDynamics"], latest["VehicleMotion"]
            pos, head = latest["VehiclePosition"], latest["VehicleHeading"]
        except KeyError:   # not every state message has arrived yet
            return None
        vx, vy = dyn["LongitudinalSpeed"], mot["LateralSpeed"]
        return EgoState(t_s=t_s, x_m=pos["PosX"], y_m=pos["PosY"], yaw_rad=head["Yaw"],
                        speed_mps=math.copysign(math.hypot(vx, vy), vx), yaw_rate_radps=dyn["YawRate"],
                        ax_mps2=dyn["LongAccel"], steer_angle_rad=mot["SteerAngle"])

    def step(self, frame: int, t_s: float, frames_elapsed: int) -> dict:
        ego = self._ego(t_s)
        if ego is None:
            return {"state": "waiting for vehicle state"}
        t_ns = int(round(t_s * 1e9))
        lat_accel = self.can.latest["VehicleMotion"]["LatAccel"] if self.vve is None \
            else ego.speed_mps * ego.yaw_rate_radps
        self.udp.send(udp_codec.EgoState(ego.x_m, ego.y_m, ego.yaw_rad, ego.speed_mps, ego.yaw_rate_radps,
                                         ego.ax_mps2, lat_accel, ego.steer_angle_rad), t_ns)
        if self.lidar is not None:
            self.lidar.ego_sent(t_ns, ego)   # the pose the world will scan from
        objects = []
        if t_s - self.objects_t_s <= OBJECT_LIST_MAX_AGE_S:
            objects = self.predictor.at(self.objects, t_s)
        if frame % DECISION_PERIOD_FRAMES == 0:
            self.current, self.dbg_decision = self.decision.update(ego, objects, self.route)
        d = self.current
        route = self._routes.get(d.lane_offset_m)
        if route is None:
            route = self._routes[d.lane_offset_m] = offset_route(self.route, d.lane_offset_m)
        steer_nom, dbg_lat = self.lateral.update(ego, route)
        target_mps, target_accel = d.speed_reference(ego)   # a stop: 0, or the decision's braking profile
        accel_nom, dbg_lon = self.longitudinal.update(ego, target_mps, self.dt_s, target_accel_mps2=target_accel)
        nominal = MotionCommand(accel_nom, steer_nom)
        if self.crosswalk_guard is not None:
            objects = self.crosswalk_guard.augment(ego, objects)
        cmd, dbg_safe = self.safety.update(ego, nominal, objects, route=route)
        if not (math.isfinite(cmd.accel_mps2) and math.isfinite(cmd.steer_rad)):
            log.error("non-finite command %s at t=%.2f s; sending a safe brake instead", cmd, t_s)
            self.findings["nonfinite_commands"] += 1
            cmd = MotionCommand(SAFE_BRAKE_MPS2, ego.steer_angle_rad if math.isfinite(ego.steer_angle_rad) else 0.0)
        if self.vve is None:
            state_stale = {"vehicle_state": any(self.can.freshness.stale(m, STATE_STALE_PERIODS)
                                                for m in STATE_MESSAGES)}
        else:  # VVE: the vehicle state is the GNSS stream, and the RTK fix must hold
            state_stale = self.vve.stale(t_s, t_ns)
        stale = {**state_stale,
                 "object_list": self.udp.freshness.stale(self.objects_message, OBJECTS_STALE_PERIODS)}
        change = self.watchdog.update(stale)
        if change == "entered":
            self.steer_held_rad = self.last_steer_rad
            if self.findings["first_safe_state_t_s"] is None:
                self.findings["first_safe_state_t_s"] = t_s
                self.findings["first_safe_state_reasons"] = sorted(k for k, v in stale.items() if v)
            log.warning("t=%.2f s: inputs stale %s: safe stop (braking, steering held)", t_s,
                        [k for k, v in stale.items() if v])
        if change is not None:
            self.record("/events", t_ns, {"source": self.name, "event": f"safe_state_{change}",
                                          "detail": {k: bool(v) for k, v in stale.items()}})
        if self.watchdog.safe:
            cmd = MotionCommand(SAFE_BRAKE_MPS2, self.steer_held_rad)
        self.last_steer_rad = cmd.steer_rad
        intervened = bool(dbg_safe.get("intervened", 0))
        if intervened:
            self.findings["safety_interventions"] += 1
            if self.findings["first_intervention_t_s"] is None:
                self.findings["first_intervention_t_s"] = t_s
        if dbg_safe.get("fallback", 0):
            self.findings["fallbacks"] += 1
        self.findings["min_accel_mps2"] = min(self.findings["min_accel_mps2"], cmd.accel_mps2)
        drive, brake = accel_to_torques(cmd.accel_mps2, ego.speed_mps)
        self.can.send("SteeringCommand", {"SteerAngleCmd": cmd.steer_rad, "CmdValid": 1,
                                          "SafetyFilterActive": int(intervened)}, t_ns)
        self.can.send("LongitudinalCommand", {"DriveTorqueCmd": drive, "BrakeTorqueCmd": brake, "CmdValid": 1,
                                              "EmergencyBrake": int(bool(dbg_safe.get("fallback", 0))
                                                                    or self.watchdog.safe)}, t_ns)
        tele = {"accel_nominal_mps2": accel_nom, "steer_nominal_rad": steer_nom, "accel_cmd_mps2": cmd.accel_mps2,
                "steer_cmd_rad": cmd.steer_rad, "drive_torque_cmd_Nm": drive, "brake_torque_cmd_Nm": brake,
                "objects": len(objects), "speed_mps": ego.speed_mps, "safe_state": self.watchdog.safe}
        if d.stop and d.stop_profile is not None:   # the desired braking profile, every frame it is followed
            tele.update({"stop_profile_speed_mps": target_mps, "stop_profile_accel_mps2": target_accel,
                         "stop_profile_distance_m": d.stop_profile.distance_m(ego.x_m, ego.y_m)})
        tele_keys = self._tele_keys
        for prefix, dbg in (("decision_", self.dbg_decision), ("lat_", dbg_lat), ("lon_", dbg_lon),
                            ("safety_", dbg_safe)):
            keys = tele_keys[prefix]
            for k, v in dbg.items():
                key = keys.get(k)
                if key is None:
                    key = keys[k] = prefix + k
                tele[key] = v
        self.record("/telemetry/ecu", t_ns, tele)
        return {"intervened": intervened}

    def report(self) -> dict:
        links = {"can": self.can.stats(), "udp": self.udp.stats()}
        if self.crosswalk_guard is not None:  # frames in which an occupied crosswalk was an obstacle
            self.findings["crosswalk_guard_frames"] = self.crosswalk_guard.active_frames
        out = {"findings": self.findings, "watchdog": self.watchdog.summary()}
        if self.lidar is not None:
            out["perception"] = self.lidar.summary()
        if self.vve is not None:
            links["gnss"] = self.vve.link.stats()
            out["vve"] = self.vve.summary()
        return {"links": links, **out}

    def close(self) -> None:
        self.can.shutdown()
        self.udp.endpoint.shutdown()
        if self.vve is not None:
            self.vve.link.endpoint.shutdown()


class _VveEgoSource:
    """VVE mode: the ego state from the car's NMEA stream (``virtual_env.gnss_pose``) instead of
    the plant's CAN frames, with the RTK fix quality honoured: a fix below the run's minimum
    quality is flagged at once (event ``rtk_fix_lost``) and, once it has lasted
    ``fix_lost_timeout_s``, puts the ECU into its safe state until the fix is back."""

    GNSS_STALE_PERIODS = 3  # no epoch for three GNSS periods: the vehicle state is stale

    def __init__(self, cfg: RunConfig, proc: "EcuProcess") -> None:
        vve = cfg.options["vve"]
        self.proc = proc
        self.link = open_gnss_receiver(cfg, "ecu")
        self.tracker = GnssPoseTracker.from_options(vve)
        proc.readers.append(self.link)
        self.min_quality = FixQuality[vve["min_quality"]]
        self.timeout_s = float(vve["fix_lost_timeout_s"])
        self.wheelbase_m = 4.0
        self.lost_since_s: float | None = None
        self.fix_lost_episodes = 0
        self.quality_seen: dict[str, int] = {}
        # live: when each fix was first used (CLOCK_MONOTONIC), for the arrival-to-use latency
        self.use_ns: dict[str, int] | None = {} if vve["mode"] == "live" else None

    def ego(self, t_s: float) -> EgoState | None:
        for got in self.link.new_fixes:
            self.tracker.add_fix(got.fix, got.arrival_t_s)
            if self.use_ns is not None and len(self.use_ns) < MAX_FIX_USES_KEPT:
                self.use_ns.setdefault(fix_key(got.fix), time.monotonic_ns())
            q = got.fix.quality.name
            self.quality_seen[q] = self.quality_seen.get(q, 0) + 1
        self.link.new_fixes.clear()
        p = self.tracker.pose_at(t_s)
        if p is None:
            return None
        v = p.speed_mps
        steer = math.atan(self.wheelbase_m * p.yaw_rate_radps / v) if v > 0.5 else 0.0
        return EgoState(t_s=t_s, x_m=p.x_m, y_m=p.y_m, yaw_rad=p.yaw_rad, speed_mps=v,
                        yaw_rate_radps=p.yaw_rate_radps, ax_mps2=p.accel_mps2, steer_angle_rad=steer)

    def stale(self, t_s: float, t_ns: int) -> dict[str, bool]:
        fix = self.tracker.fix_pose
        lost = fix is not None and fix.quality < self.min_quality
        if lost and self.lost_since_s is None:
            self.lost_since_s = t_s
            self.fix_lost_episodes += 1
            log.warning("t=%.2f s: RTK fix lost (%s < %s)", t_s, fix.quality.name, self.min_quality.name)
            self.proc.record("/events", t_ns, {"source": "ecu", "event": "rtk_fix_lost",
                                               "detail": {"quality": fix.quality.name}})
        elif not lost and self.lost_since_s is not None:
            log.info("t=%.2f s: RTK fix back (%s)", t_s, fix.quality.name)
            self.proc.record("/events", t_ns, {"source": "ecu", "event": "rtk_fix_regained",
                                               "detail": {"quality": fix.quality.name,
                                                          "lost_for_s": round(t_s - self.lost_since_s, 3)}})
            self.lost_since_s = None
        return {"gnss": self.link.stale(self.GNSS_STALE_PERIODS),
                "rtk_fix": self.lost_since_s is not None and t_s - self.lost_since_s >= self.timeout_s}

    def summary(self) -> dict:
        return {"fix_quality_seen": self.quality_seen, "rtk_fix_lost_episodes": self.fix_lost_episodes,
                "heading_sources": self.tracker.heading_sources,
                **({"fix_use_monotonic_ns": self.use_ns} if self.use_ns is not None else {})}


def main(argv: list[str] | None = None) -> int:
    return process_main(EcuProcess, argv)


if __name__ == "__main__":
    sys.exit(main())
