"""Unicycle grid task (fig. 4.3): rewards, moves, walls, and the CLF-CBF low level."""
from __future__ import annotations

import pytest

from ecu.learning.unicycle_grid import BACK, FORWARD, LEFT, RIGHT, UnicycleGridEnv, _reachable

# default layout: goal (7, 7); (1, 0) is an obstacle; (0, 1) and (6, 7) are free


def _env(start, **kw) -> UnicycleGridEnv:
    env = UnicycleGridEnv(start=start, **kw)
    env.reset(seed=0)
    return env


def test_a_move_costs_one():
    env = _env((0, 0))
    obs, r, term, trunc, info = env.step(FORWARD)
    assert (r, term, trunc) == (-1.0, False, False)
    assert info["cell"] == (0, 1) and not info["collision"] and not info["success"]
    assert obs[0] == 0.0 and obs[1] == pytest.approx(1 / 7)


def test_the_goal_gives_twenty_five():
    env = _env((6, 7))
    _, r, term, _, info = env.step(RIGHT)
    assert (r, term) == (25.0, True) and info["success"] and info["cell"] == (7, 7)


@pytest.mark.parametrize("action", [RIGHT, BACK, LEFT])  # an obstacle, the south wall, the west wall
def test_a_collision_costs_three_hundred(action):
    env = _env((0, 0))
    _, r, term, _, info = env.step(action)
    assert (r, term) == (-300.0, True) and info["collision"] and not info["success"]


def test_observation_names_the_blocked_neighbours():
    env = _env((0, 0))
    obs = env._observation()
    assert list(obs[4:8]) == [0.0, 1.0, 1.0, 1.0]  # north free; south, west wall; east obstacle
    assert obs[8:].reshape(8, 8)[0, 3] == 1.0      # top row "...#...G"
    assert env.observation_space.contains(obs)


def test_max_moves_truncates():
    env = _env((0, 0), max_moves=2)
    env.step(FORWARD)
    _, _, term, trunc, _ = env.step(BACK)
    assert trunc and not term


def test_random_layouts_are_solvable():
    env = UnicycleGridEnv(random_layout=True)
    for seed in range(20):
        env.reset(seed=seed)
        assert env.grid.sum() == env.config.random_obstacles
        assert _reachable(env.grid, env.cell)[env.goal[1], env.goal[0]]


def test_clf_cbf_moves_between_cell_centres():
    env = _env((0, 0), low_level="clf_cbf")
    _, r, term, _, info = env.step(FORWARD)
    assert (r, term, info["cell"]) == (-1.0, False, (0, 1))
    assert env.pose[:2] == pytest.approx(env.centre((0, 1)), abs=0.2)
    assert info["time_s"] > 1.0


def test_clf_cbf_barriers_block_a_move_into_an_obstacle_and_without_them_it_collides():
    env = _env((0, 0), low_level="clf_cbf")
    _, r, term, _, info = env.step(RIGHT)
    assert info["blocked"] and not info["collision"] and (r, term) == (-1.0, False)
    assert info["cell"] == (0, 0) and info["min_h"] >= -1e-3
    env = _env((0, 0), low_level="clf_cbf", barriers=False)
    _, r, term, _, info = env.step(RIGHT)
    assert info["collision"] and (r, term) == (-300.0, True)


def test_bad_settings():
    with pytest.raises(ValueError, match="goal"):
        UnicycleGridEnv(layout=("...", "..."))
    with pytest.raises(ValueError, match="start"):
        UnicycleGridEnv(start=(1, 0))  # an obstacle
    with pytest.raises(ValueError):
        UnicycleGridEnv(low_level="teleport")
    with pytest.raises(ValueError):
        UnicycleGridEnv(render_mode="human")


def test_ansi_render():
    env = UnicycleGridEnv(render_mode="ansi", start=(0, 0))
    env.reset(seed=0)
    text = env.render()
    assert text.splitlines()[-1].startswith("A") and text.splitlines()[0].endswith("G")
