"""The rig's processes (STYLE 2, like openpilot's process_config): name, module, role.

The supervisor starts them in this order, each as ``python -m <module> --config <run>/config.json``
would run it (its module's ``main()``: on one host forked from the supervisor, which has imported
the modules, ``runtime.fork_start``; exec'd where a deployment launches it), and stops them in the
reverse order.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    module: str
    stands_in_for: str
    lockstep: bool  # steps on the supervisor's ticks


PROCESSES: tuple[ProcessSpec, ...] = (
    ProcessSpec("recorder", "recorder.main", "the lab's data logger", lockstep=False),
    ProcessSpec("plant", "plant.main", "dSPACE Scalexio running the vehicle model", lockstep=True),
    ProcessSpec("ecu", "ecu.main", "dSPACE MicroAutobox (the ECU)", lockstep=True),
    ProcessSpec("world", "virtual_env.main", "the CARLA PC (virtual world, VRUs, sensors)", lockstep=True),
)
# VVE replay: a recorded GNSS trace plays the real car, so the receiver stands where the plant was.
GNSS_REPLAYER = ProcessSpec("gnss", "gnss_replayer.main", "the real car's RTK receiver (a recorded trace)",
                            lockstep=True)
VVE_REPLAY_PROCESSES: tuple[ProcessSpec, ...] = (PROCESSES[0], GNSS_REPLAYER, *PROCESSES[2:])
# VVE live: a real receiver plays the car; the bridge forwards its fixes to the ECU and the world.
GNSS_BRIDGE = ProcessSpec("gnss", "gnss_bridge.main", "the real car's RTK receiver (live: UDP, gpsd or serial)",
                          lockstep=True)
VVE_LIVE_PROCESSES: tuple[ProcessSpec, ...] = (PROCESSES[0], GNSS_BRIDGE, *PROCESSES[2:])
# The rig's own loopback CAN bus, started first where the kernel has no SocketCAN.
CAN_BUS_MODULE = "transport.socketcand_server"

LOCKSTEP_PROCESSES = tuple(p.name for p in PROCESSES if p.lockstep)


def processes_for(vve_mode: str | None) -> tuple[ProcessSpec, ...]:
    """The process table of a run: HIL (and VVE closed loop, where the plant plays the car and
    emits its GNSS fixes itself), VVE replay or VVE live."""
    return {"replay": VVE_REPLAY_PROCESSES, "live": VVE_LIVE_PROCESSES}.get(vve_mode, PROCESSES)
