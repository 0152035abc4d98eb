"""The resolved configuration of one run, written by the supervisor and read by every process."""
from __future__ import annotations

import json
from dataclasses import dataclass, asdict, field
from pathlib import Path

TIME_MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class CanConfig:
    interface: str            # python-can interface name ("socketcan", "socketcand", ...)
    channel: str              # "vcan0", "can0", ...
    host: str | None = None   # socketcand server (the rig's own loopback bus or an external one)
    port: int | None = None
    description: str = ""     # said plainly in every process's log


@dataclass(frozen=True)
class RunConfig:
    run_id: str
    run_dir: str
    zenoh_endpoint: str
    time_mode: str
    dt_s: float
    seed: int
    safety: bool
    can: CanConfig
    udp: dict                 # process name -> [host, port] it binds
    scenario: dict            # runtime.scenario.Scenario.to_dict()
    fmu_path: str = ""
    realtime_t0_ns: int = 0   # set in the start command, not here
    wall_t0_ns: int = 0       # the run's start on the wall clock (time.time_ns(), once): the recording's time base
    options: dict = field(default_factory=dict)
    allow_network: bool = False  # a deployment puts processes off loopback (--allow-network)
    zenoh_auth_file: str = ""    # off loopback: the run's control-plane credentials (user:password, 0600)
    lockstep_barrier: str = ""   # lockstep ticks: "udp:HOST:PORT" (the supervisor's barrier socket), "" on Zenoh
    lockstep_processes: tuple[str, ...] = ()   # lockstep: the processes whose record batches the recorder merges by tick

    def __post_init__(self) -> None:
        if self.time_mode not in TIME_MODES:
            raise ValueError(f"time_mode must be one of {TIME_MODES}, got {self.time_mode!r}")

    def udp_address(self, process: str) -> tuple[str, int]:
        host, port = self.udp[process]
        return host, int(port)

    def write(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self), indent=2))

    @classmethod
    def read(cls, path: Path) -> "RunConfig":
        d = json.loads(Path(path).read_text())
        d["can"] = CanConfig(**d["can"])
        d["lockstep_processes"] = tuple(d.get("lockstep_processes", ()))
        return cls(**d)
