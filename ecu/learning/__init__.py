"""Decision-making training environments (gymnasium) on the rig's own vehicle model and controllers.

Importing this package registers the environments (seed ch. 4 and 5, issue 6):

=============================  ==========================================  ==========================
id                             task                                        module
=============================  ==========================================  ==========================
``vve-rig/UnicycleGrid-v0``    DQN grid world for the unicycle (fig. 4.3)  ``ecu.learning.unicycle_grid``
``vve-rig/UnicycleGridReport-v0``  the report's: a moving obstacle, the    ``ecu.learning.unicycle_grid``
                               distance state (figs. 4.11-4.13)
``vve-rig/LaneChange2-v0``     overtaking on a two-lane road (DDQN)        ``ecu.learning.lane_change``
``vve-rig/LaneChange3-v0``     overtaking on a three-lane road (DDQN)      ``ecu.learning.lane_change``
``vve-rig/CrosswalkBrake-v0``  emergency brake at a crosswalk (DDQN)       ``ecu.learning.crosswalk``
=============================  ==========================================  ==========================

    import gymnasium as gym
    import ecu.learning  # registers the ids
    env = gym.make("vve-rig/LaneChange3-v0", safety=False)   # keyword arguments: the task's config

Every episode end carries ``info["success"]`` and ``info["collision"]`` for evaluators. The
vehicle tasks step the plant's model (``vehicle_batch``) under the ECU's own lateral,
longitudinal and safety controllers (``low_level``) at 100 Hz, with decisions at 5 Hz.
"""
from __future__ import annotations

import gymnasium as gym

from ecu.learning.unicycle_grid import REPORT_LAYOUT

ENV_IDS: dict[str, tuple[str, dict]] = {
    "vve-rig/UnicycleGrid-v0": ("ecu.learning.unicycle_grid:UnicycleGridEnv", {}),
    "vve-rig/UnicycleGridReport-v0": ("ecu.learning.unicycle_grid:UnicycleGridEnv",
                                      {"layout": REPORT_LAYOUT, "start_column": 0, "moving_obstacles": 1,
                                       "observation": "distances", "max_moves": 60}),
    "vve-rig/LaneChange2-v0": ("ecu.learning.lane_change:LaneChangeEnv", {"n_lanes": 2}),
    "vve-rig/LaneChange3-v0": ("ecu.learning.lane_change:LaneChangeEnv", {"n_lanes": 3}),
    "vve-rig/CrosswalkBrake-v0": ("ecu.learning.crosswalk:CrosswalkBrakeEnv", {}),
}


def register_envs() -> None:
    """Register every id of :data:`ENV_IDS` with gymnasium (once; later calls do nothing).

    The episode step limits live in the environments themselves (they truncate), so no
    ``TimeLimit`` wrapper is added."""
    for env_id, (entry_point, kwargs) in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, kwargs=kwargs, disable_env_checker=False)


register_envs()

__all__ = ["ENV_IDS", "register_envs"]
