"""The rig's training tasks: their short names, ``gymnasium.make`` of one, and the spaces DQN needs."""
from __future__ import annotations

from typing import Any

# Short names for the rig's tasks; any other gymnasium id is used as it is.
TASKS: dict[str, str] = {
    "grid": "vve-rig/UnicycleGrid-v0",
    "grid_report": "vve-rig/UnicycleGridReport-v0",
    "lane2": "vve-rig/LaneChange2-v0",
    "lane3": "vve-rig/LaneChange3-v0",
    "crosswalk": "vve-rig/CrosswalkBrake-v0",
    "cartpole": "CartPole-v1",
}


# How each task is made with its CBF-QP layer beneath the policy on and off (``rig eval [--no-cbf]``).
# The grid's default low level is "exact" (ideal cell moves, no layer at all): its layer exists only
# when the moves are driven by the CLF-CBF-QP, and its switch is ``barriers``; the others' is ``safety``.
LAYER_KWARGS: dict[str, dict[bool, dict[str, Any]]] = {
    "vve-rig/UnicycleGrid-v0": {True: {"low_level": "clf_cbf", "barriers": True},
                                False: {"low_level": "clf_cbf", "barriers": False}},
    "vve-rig/UnicycleGridReport-v0": {True: {"low_level": "clf_cbf", "barriers": True},
                                      False: {"low_level": "clf_cbf", "barriers": False}},
}
DEFAULT_LAYER_KWARGS: dict[bool, dict[str, Any]] = {True: {}, False: {"safety": False}}


def layer_kwargs(task: str, layer_on: bool) -> dict[str, Any]:
    """The keyword arguments that make ``task`` with its CBF-QP layer on or off."""
    return dict(LAYER_KWARGS.get(resolve_task(task), DEFAULT_LAYER_KWARGS)[layer_on])


def resolve_task(task: str) -> str:
    """The gymnasium id of ``task`` (an alias of :data:`TASKS` or an id)."""
    return TASKS.get(task, task)


def make_env(task: str, **kwargs: Any):
    """``gymnasium.make`` of the task, after the rig's environments are registered.

    ``ValueError`` names the task when the id is unknown or the environment refuses a keyword.
    """
    import gymnasium as gym   # the vve-rig/ ids are registered by ecu.learning, imported with this module
    env_id = resolve_task(task)
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as exc:
        raise ValueError(f"task {task!r} ({env_id}): {exc}; aliases: "
                         + ", ".join(f"{k} = {v}" for k, v in TASKS.items())) from exc
    except TypeError as exc:
        raise ValueError(f"task {task!r} ({env_id}) does not take {sorted(kwargs)}: {exc}") from exc


def check_spaces(env) -> tuple[tuple[int, ...], int]:
    """(observation shape, number of actions); ``ValueError`` unless Box observations and Discrete actions."""
    from gymnasium import spaces
    if not isinstance(env.observation_space, spaces.Box):
        raise ValueError(f"{env.spec.id if env.spec else env}: DQN needs Box observations, "
                         f"got {env.observation_space}")
    if not isinstance(env.action_space, spaces.Discrete) or env.action_space.start != 0:
        raise ValueError(f"{env.spec.id if env.spec else env}: DQN needs Discrete actions from 0, "
                         f"got {env.action_space}")
    return tuple(int(s) for s in env.observation_space.shape), int(env.action_space.n)
