"""The world process (the lab's CARLA PC): ego pose in over UDP, object lists (or LiDAR scans) out, verdict metrics.

Each frame: take the ECU's latest ego state datagram, step the :class:`~virtual_env.world.World`,
and at the sensor's rate send the detections as an object list, or (sensor kind "lidar") the
virtual LiDAR's scan as PointCloud datagrams. Actor states, per-VRU metrics
and events are recorded; the final report carries collision, minimum distance and the metrics.
"""
from __future__ import annotations

import base64
import logging
import sys

from runtime.process_loop import RigProcess, process_main
from runtime.run_config import RunConfig
from transport import udp_codec
from transport.gnss_link import open_gnss_receiver
from transport.links import UdpLinkEnd, build_impairments
from transport.udp_link import UdpEndpoint
from virtual_env.gnss_pose import GnssPoseTracker
from virtual_env.world import EgoPose, World

log = logging.getLogger("world")
EGO_STALE_PERIODS = 10  # no ego state for 0.1 s: the world flags the ego as stale


def scan_record(scan_id: int, pose_time_ns: int, sensor_pose, points) -> dict:
    """A scan as the world records it on ``/world/lidar``: its points as the wire's point records
    (``udp_codec.PointCloud.POINT``), base64, with the sensor's pose in the map (x, y, z, yaw)."""
    return {"scan_id": int(scan_id), "pose_time_ns": int(pose_time_ns), "count": len(points),
            "sensor_pose": [float(v) for v in sensor_pose],
            "points_b64": base64.b64encode(points.tobytes()).decode("ascii")}


class WorldProcess(RigProcess):
    name = "world"

    def __init__(self, cfg: RunConfig) -> None:
        super().__init__(cfg)
        self.world = World(self.scenario, cfg.dt_s, cfg.seed)
        self.udp = UdpLinkEnd(UdpEndpoint(cfg.udp_address("world"), cfg.udp_address("ecu"),
                                          allow_non_loopback=cfg.allow_network),
                              sends=[udp_codec.ObjectList.NAME, udp_codec.PointCloud.NAME],
                              receives=[udp_codec.EgoState.NAME],
                              sent=self.sent, record=self.record,
                              impairments=build_impairments(cfg.options.get("impairment", {}), self.name, cfg.seed))
        self.readers = [self.udp]
        self.gnss = None
        if "vve" in cfg.options:  # the ego is the real car: its pose comes from its GNSS fixes
            self.gnss = open_gnss_receiver(cfg, "world")
            self.tracker = GnssPoseTracker.from_options(cfg.options["vve"])
            self.readers.append(self.gnss)
        # VVE replay: when the recorded trace has run out (half a period past its last fix, when
        # no next epoch is coming) the run ends there and says so, instead of going on with an
        # ego carried forward from its last fix
        vve = cfg.options.get("vve") or {}
        self.trace_end_s = (vve["trace_duration_s"] + 0.5 / vve["rate_hz"]
                            if vve.get("mode") == "replay" and "trace_duration_s" in vve else None)
        self.trace_ended_t_s: float | None = None
        self.list_id = 0
        self.scan_id = 0
        self.ego_pose_ns = 0   # the time of the ego pose the world holds (the EgoState's sender time)
        self.lidar_record_every = self.scenario.sensor.lidar.record_every_scans
        self.ego_stale = False
        self.ego_stale_episodes = 0
        self._ego_seq = -1

    def _ego_from_gnss(self, t_s: float) -> None:
        """VVE: every new fix is placed in the virtual world (recorded on ``/world/gnss_fix``: the
        virtual ego path at the fixes); the ego pose of this frame is the latest one carried forward."""
        for got in self.gnss.new_fixes:
            p = self.tracker.add_fix(got.fix, got.arrival_t_s)
            if p is not None:
                self.record("/world/gnss_fix", int(round(t_s * 1e9)),
                            {"t_fix_utc_s": p.t_fix_s, "x_m": p.x_m, "y_m": p.y_m, "yaw_rad": p.yaw_rad,
                             "speed_mps": p.speed_mps, "quality": p.quality.name,
                             "heading_source": p.heading_source, "lat_deg": got.fix.lat_deg,
                             "lon_deg": got.fix.lon_deg, "height_m": got.fix.height_m})
        self.gnss.new_fixes.clear()
        p = self.tracker.pose_at(t_s)
        if p is not None:
            self.world.set_ego(EgoPose(p.x_m, p.y_m, p.yaw_rad, p.speed_mps))
            self.ego_pose_ns = int(round(t_s * 1e9))   # the ECU's GNSS pose of the same instant

    def step(self, frame: int, t_s: float, frames_elapsed: int) -> dict:
        if self.gnss is not None:
            self._ego_from_gnss(t_s)
        else:
            got = self.udp.latest.get(udp_codec.EgoState.NAME)
            if got is not None and got[0].sequence != self._ego_seq:
                header, ego = got
                self._ego_seq = header.sequence
                self.ego_pose_ns = header.sender_time_ns
                self.world.set_ego(EgoPose(ego.x_m, ego.y_m, ego.yaw_rad, ego.speed_mps))
        res = self.world.step(frame, t_s, frames_elapsed)
        t_ns = int(round(t_s * 1e9))
        if self.trace_end_s is not None and t_s > self.trace_end_s and self.trace_ended_t_s is None:
            self.trace_ended_t_s = t_s
            log.warning("t=%.2f s: the GNSS trace ran out; the run ends", t_s)
            self.record("/events", t_ns, {"source": self.name, "event": "gnss_trace_ended", "detail": {"t_s": t_s}})
        if self.trace_ended_t_s is not None:
            res.done = True
        stale = self.udp.freshness.stale(udp_codec.EgoState.NAME, EGO_STALE_PERIODS) if self.gnss is None \
            else self.gnss.stale(3)
        if stale != self.ego_stale:
            self.ego_stale = stale
            self.ego_stale_episodes += int(stale)
            log.warning("t=%.2f s: ego state %s", t_s, "stale" if stale else "fresh again")
            self.record("/events", t_ns, {"source": self.name, "event": "ego_stale" if stale else "ego_fresh",
                                          "detail": {}})
        if res.detections is not None:
            # the sensor's detections are the wire's ObjectRecords; sent as they are
            # --rate-scale N: N whole lists per sensor cycle, each its own list id
            for _ in range(self.rate_scale):
                for part in udp_codec.ObjectList.split(self.list_id, res.detections):
                    self.udp.send(part, t_ns)
                self.list_id += 1
        if res.scan is not None:
            self._send_scan(res.scan, t_ns)
        for event, detail in res.events:
            log.info("t=%.2f s %s %s", t_s, event, detail)
            self.record("/events", t_ns, {"source": self.name, "event": event, "detail": detail})
        self.record("/world/actors", t_ns, {"actors": self.world.actor_states()})
        tele = {"ego_x_m": self.world.ego.x_m, "ego_y_m": self.world.ego.y_m, "ego_speed_mps": self.world.ego.speed_mps,
                "ego_progress_m": self.world.progress_m, "ego_lateral_error_m": self.world.lateral_error_m}
        for vid, m in self.world.metrics.vrus.items():
            rec = m.tick_record()
            for k in ("distance_m", "ttc_s", "ttz_ego_s", "ttz_vru_s"):
                tele[f"vru{vid}_{k}"] = rec[k]
        self.record("/telemetry/world", t_ns, tele)
        return {"done": res.done, "t_s": t_s, "ego_stale": self.ego_stale, "ego_speed_mps": self.world.ego.speed_mps,
                "min_distance_m": self.world.min_distance_m(), "collision": self.world.collision_with is not None}

    def _send_scan(self, scan, t_ns: int) -> None:
        """The scan as PointCloud datagrams (--rate-scale N: N whole scans, each its own scan id);
        every ``record_every_scans``-th scan also on ``/world/lidar`` (the recorder draws it)."""
        points = udp_codec.PointCloud.points_of(scan.points_m, scan.ring)
        if self.scan_id % (self.lidar_record_every * self.rate_scale) == 0:
            self.record("/world/lidar", t_ns, scan_record(self.scan_id, self.ego_pose_ns, scan.sensor_pose, points))
        for _ in range(self.rate_scale):
            for part in udp_codec.PointCloud.split(self.scan_id, self.ego_pose_ns, points):
                self.udp.send(part, t_ns)
            self.scan_id += 1

    def report(self) -> dict:
        links = {"udp": self.udp.stats()}
        if self.gnss is not None:
            links["gnss"] = self.gnss.stats()
        return {"links": links, "ego_stale_episodes": self.ego_stale_episodes, **self.world.summary(),
                "gnss_trace_ended_t_s": self.trace_ended_t_s}

    def close(self) -> None:
        self.udp.endpoint.shutdown()
        if self.gnss is not None:
            self.gnss.endpoint.shutdown()


def main(argv: list[str] | None = None) -> int:
    return process_main(WorldProcess, argv)


if __name__ == "__main__":
    sys.exit(main())
