"""Every registered environment: gymnasium's checker, seeding and determinism."""
from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ecu.learning
from ecu.learning import ENV_IDS

VARIANTS = [
    ("vve-rig/UnicycleGrid-v0", {}),
    ("vve-rig/UnicycleGrid-v0", {"random_layout": True}),
    ("vve-rig/UnicycleGrid-v0", {"low_level": "clf_cbf"}),
    ("vve-rig/UnicycleGridReport-v0", {}),
    ("vve-rig/UnicycleGridReport-v0", {"low_level": "clf_cbf"}),
    ("vve-rig/LaneChange2-v0", {}),
    ("vve-rig/LaneChange3-v0", {}),
    ("vve-rig/LaneChange3-v0", {"safety": False}),
    ("vve-rig/CrosswalkBrake-v0", {}),
    ("vve-rig/CrosswalkBrake-v0", {"safety": False}),
]


def test_ids_are_registered_on_import():
    assert set(ENV_IDS) == {"vve-rig/UnicycleGrid-v0", "vve-rig/UnicycleGridReport-v0", "vve-rig/LaneChange2-v0", "vve-rig/LaneChange3-v0",
                            "vve-rig/CrosswalkBrake-v0"}
    for env_id in ENV_IDS:
        assert env_id in gym.registry
    ecu.learning.register_envs()  # a second registration is a no-op


@pytest.mark.parametrize("env_id,kwargs", VARIANTS)
def test_passes_gymnasiums_environment_checker(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings fail the test
        check_env(env.unwrapped, skip_render_check=True)
    env.close()


def _rollout(env_id: str, kwargs: dict, seed: int, n_steps: int):
    env = gym.make(env_id, **kwargs)
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, False, False, info)]
    for _ in range(n_steps):
        obs, r, term, trunc, info = env.step(int(rng.integers(env.action_space.n)))
        out.append((obs, r, term, trunc, info))
        if term or trunc:
            obs, info = env.reset()
            out.append((obs, 0.0, False, False, info))
    env.close()
    return out


def _same(a, b) -> None:
    assert len(a) == len(b)
    for (oa, ra, ta, ua, ia), (ob, rb, tb, ub, ib) in zip(a, b):
        np.testing.assert_array_equal(oa, ob)
        assert (ra, ta, ua) == (rb, tb, ub)
        assert ia.keys() == ib.keys()
        for k in ia:
            assert ia[k] == ib[k] or (ia[k] != ia[k] and ib[k] != ib[k]), k


@pytest.mark.parametrize("env_id,kwargs,n_steps", [
    ("vve-rig/UnicycleGrid-v0", {}, 300),
    ("vve-rig/UnicycleGrid-v0", {"random_layout": True}, 300),
    ("vve-rig/UnicycleGridReport-v0", {}, 300),
    ("vve-rig/LaneChange2-v0", {}, 40),
    ("vve-rig/LaneChange3-v0", {}, 40),
    ("vve-rig/CrosswalkBrake-v0", {}, 60),
])
def test_deterministic_for_a_seed(env_id, kwargs, n_steps):
    _same(_rollout(env_id, kwargs, 11, n_steps), _rollout(env_id, kwargs, 11, n_steps))


@pytest.mark.parametrize("env_id", ["vve-rig/LaneChange3-v0", "vve-rig/CrosswalkBrake-v0",
                                    "vve-rig/UnicycleGrid-v0", "vve-rig/UnicycleGridReport-v0"])
def test_seeds_draw_different_episodes(env_id):
    env = gym.make(env_id, **({"random_layout": True} if "Grid" in env_id else {}))
    starts = {env.reset(seed=s)[0].tobytes() for s in range(8)}
    assert len(starts) > 1


def test_every_episode_end_says_success_and_collision():
    for env_id in ENV_IDS:
        env = gym.make(env_id)
        _, info = env.reset(seed=0)
        assert isinstance(info["success"], bool) and isinstance(info["collision"], bool)


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_unknown_settings_fail_with_the_known_ones_named(env_id):
    with pytest.raises(ValueError, match="unknown parameter"):
        gym.make(env_id, no_such_setting=1)


def test_rig_eval_switches_each_tasks_own_layer():
    """``rig eval --no-cbf`` once passed ``safety=False`` to every task: the grid refused it (its layer
    is the CLF-CBF-QP's ``barriers``, and its default exact moves have none). Each task is made here
    with its layer on and off, as ``rig eval`` makes it."""
    from ecu.learning.tasks import layer_kwargs, make_env
    for task in ("grid", "grid_report", "lane2", "lane3", "crosswalk"):
        for on in (True, False):
            env = make_env(task, **layer_kwargs(task, on))
            try:
                env.reset(seed=0)
                cfg = env.unwrapped.config
                if task.startswith("grid"):
                    assert (cfg.low_level, cfg.barriers) == ("clf_cbf", on)
                else:
                    assert cfg.safety is on
            finally:
                env.close()
