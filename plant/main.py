"""The plant process (the lab's dSPACE Scalexio): the vehicle FMU on the vehicle CAN at 100 Hz.

Each frame: take the latest steering and longitudinal commands from CAN, step the FMU by one
communication step (several after a missed real-time deadline, so physics keeps wall time), and
send the vehicle's state frames. Until the first valid command arrives the vehicle coasts with
the wheel straight; a command whose CmdValid bit is clear, or that is non-finite, is not applied.
When the commands stop coming (after the first) the plant brakes at 4 m/s^2 with the steering
held (its watchdog's safe state) until they come again.
"""
from __future__ import annotations

import logging
import math
import sys
from pathlib import Path

from plant.fmu_vehicle import VehicleFmu
from plant.rtk_receiver import RtkNoiseModel, RtkReceiver
from plant.vehicle_params import TYRE_WHEEL_MODELS, VehicleParams
from runtime.angles import wrap_angle
from runtime.process_loop import RigProcess, process_main
from runtime.watchdog import InputWatchdog
from runtime.run_config import RunConfig
from transport.gnss_link import open_gnss_sender
from transport.links import CanLinkEnd, build_impairments
from virtual_env.frame_transform import transform_from_options

log = logging.getLogger("plant")

MAX_CATCH_UP_STEPS = 20  # after a freeze longer than 0.2 s the plant does not try to catch up
COMMAND_MESSAGES = ("SteeringCommand", "LongitudinalCommand")
COMMAND_STALE_PERIODS = 10   # no command for 0.1 s (after the first): safe brake, steering held
WATCHDOG_RECOVER_FRAMES = 10
SAFE_DECEL_MPS2 = 4.0


class PlantProcess(RigProcess):
    name = "plant"

    def __init__(self, cfg: RunConfig) -> None:
        super().__init__(cfg)
        sc = self.scenario
        self.can = CanLinkEnd.open(cfg.can, "PLANT", self.sent, self.record, build_impairments(cfg.options.get("impairment", {}), self.name, cfg.seed),
                                   repeat=self.rate_scale)
        self.readers = [self.can]
        start = sc.ego.start
        params = VehicleParams(tyre_wheel_model=TYRE_WHEEL_MODELS[sc.plant.tyre_wheel_model])
        self.fmu = VehicleFmu(Path(cfg.fmu_path), dt_s=cfg.dt_s, x0_m=start.x_m, y0_m=start.y_m,
                              yaw0_rad=start.yaw_rad, vx0_mps=sc.ego.start_speed_mps, params=params)
        self.out = self.fmu.outputs
        self.cmd = {"steer": 0.0, "drive": 0.0, "brake": 0.0}
        self.commands_applied = 0
        self.commands_rejected = 0
        self.watchdog = InputWatchdog(recover_frames=WATCHDOG_RECOVER_FRAMES)
        self.safe_brake_Nm = SAFE_DECEL_MPS2 * VehicleParams().mass_kg * VehicleParams().wheel_radius_m
        self.rtk = self.gnss = None
        vve = cfg.options.get("vve")
        if vve and vve["mode"] == "closed_loop":  # the plant plays the real car, seen through its receiver
            self.rtk = RtkReceiver(transform_from_options(vve), vve["utc_tod_at_start_s"],
                                   RtkNoiseModel(**vve["noise"]), cfg.seed)
            self.gnss = open_gnss_sender(cfg, self.sent, self.record)

    def _take_commands(self) -> None:
        st = self.can.latest.pop("SteeringCommand", None)
        lo = self.can.latest.pop("LongitudinalCommand", None)
        if st is not None:
            v = st["SteerAngleCmd"]
            if st["CmdValid"] and math.isfinite(v):
                self.cmd["steer"] = v
                self.commands_applied += 1
            else:
                self.commands_rejected += 1
        if lo is not None:
            d, b = lo["DriveTorqueCmd"], lo["BrakeTorqueCmd"]
            if lo["CmdValid"] and math.isfinite(d) and math.isfinite(b):
                self.cmd["drive"], self.cmd["brake"] = d, b
                self.commands_applied += 1
            else:
                self.commands_rejected += 1

    def step(self, frame: int, t_s: float, frames_elapsed: int) -> dict:
        t_ns = int(round(t_s * 1e9))
        if frame > 0:
            self._take_commands()
            stale = {m: self.can.freshness.stale(m, COMMAND_STALE_PERIODS) for m in COMMAND_MESSAGES}
            change = self.watchdog.update(stale)
            if change is not None:
                log.warning("t=%.2f s: commands %s: %s", t_s, "stale, safe brake" if change == "entered"
                            else "fresh again, following them", [m for m, v in stale.items() if v])
                self.record("/events", t_ns, {"source": self.name, "event": f"safe_state_{change}",
                                              "detail": stale})
            if self.watchdog.safe:
                self.cmd["drive"], self.cmd["brake"] = 0.0, self.safe_brake_Nm
            for _ in range(min(frames_elapsed, MAX_CATCH_UP_STEPS)):
                self.out = self.fmu.step(self.cmd["steer"], self.cmd["drive"], self.cmd["brake"])
        o = self.out
        send = self.can.send
        send("VehicleDynamics", {"LongitudinalSpeed": o["vx_mps"], "YawRate": o["yaw_rate_radps"],
                                 "LongAccel": o["ax_mps2"]}, t_ns)
        send("VehicleMotion", {"LatAccel": o["ay_mps2"], "LateralSpeed": o["vy_mps"],
                               "SteerAngle": o["steer_angle_rad"]}, t_ns)
        send("WheelSpeeds", {"WheelSpeedFront": o["omega_front_radps"],
                             "WheelSpeedRear": o["omega_rear_radps"]}, t_ns)
        send("VehiclePosition", {"PosX": o["x_m"], "PosY": o["y_m"]}, t_ns)
        send("VehicleHeading", {"Yaw": wrap_angle(o["yaw_rad"])}, t_ns)
        if self.rtk is not None:
            c, s = math.cos(o["yaw_rad"]), math.sin(o["yaw_rad"])
            self.rtk.observe(t_s, o["x_m"], o["y_m"], 0.0, c * o["vx_mps"] - s * o["vy_mps"],
                             s * o["vx_mps"] + c * o["vy_mps"])
            for fix in self.rtk.due(t_s):
                self.gnss.send(fix, t_ns)
            self.gnss.pump(t_ns)
        self.record("/telemetry/plant", t_ns, {**{k: float(v) for k, v in o.items()},
                                               "steer_cmd_rad": self.cmd["steer"],
                                               "drive_torque_cmd_Nm": self.cmd["drive"],
                                               "brake_torque_cmd_Nm": self.cmd["brake"]})
        return {"speed_mps": o["speed_mps"]}

    def report(self) -> dict:
        links = {"can": self.can.stats()}
        if self.gnss is not None:
            links["gnss"] = self.gnss.stats()
        return {"links": links, "commands_applied": self.commands_applied,
                "commands_rejected": self.commands_rejected, "watchdog": self.watchdog.summary()}

    def close(self) -> None:
        self.fmu.close()
        self.can.shutdown()
        if self.gnss is not None:
            self.gnss.shutdown()


def main(argv: list[str] | None = None) -> int:
    return process_main(PlantProcess, argv)


if __name__ == "__main__":
    sys.exit(main())
