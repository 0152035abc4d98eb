"""Unicycle grid task (fig. 4.3): rewards, moves, walls, and the CLF-CBF low level; the report's
variant (sec. 4.3.1): its moving obstacle and its distance state."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ecu.learning  # noqa: F401  (registers the ids)
from ecu.learning.unicycle_grid import (BACK, FORWARD, LEFT, MOVES, REPORT_LAYOUT, RIGHT, UnicycleGridEnv,
                                        _reachable)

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


# ---- the report's variant: a moving obstacle and the distance state

def _report(**kw) -> UnicycleGridEnv:
    return gym.make("vve-rig/UnicycleGridReport-v0", **kw).unwrapped


def test_the_report_variant_starts_on_the_left_with_the_goal_on_the_right_and_the_obstacle_away():
    env = _report()
    assert env.config.layout == REPORT_LAYOUT and env.goal == (9, 2)
    rows = set()
    for seed in range(40):
        _, info = env.reset(seed=seed)
        (oc, orow), = info["obstacles"]
        assert info["cell"][0] == 0
        rows.add(info["cell"][1])
        assert abs(oc - info["cell"][0]) + abs(orow - info["cell"][1]) >= 3
        assert abs(oc - 9) + abs(orow - 2) >= 2
    assert rows == set(range(5))   # every row of the left edge is drawn


def test_the_moving_obstacle_random_walks_and_keeps_off_the_agent_the_goal_and_the_walls():
    env = _report()
    env.reset(seed=5)
    rng = np.random.default_rng(5)
    steps = set()
    for _ in range(3000):
        before = env.obstacles[0]
        _, _, term, trunc, info = env.step(int(rng.integers(4)))
        if term or trunc:
            env.reset(seed=int(rng.integers(1 << 30)))
            continue
        after = info["obstacles"][0]
        step = (after[0] - before[0], after[1] - before[1])
        assert step in ((0, 0), *MOVES)                    # one cell at most, no diagonal
        assert not env.walled(after) and after != env.goal and after != info["cell"]
        steps.add(step)
    assert steps == {(0, 0), *MOVES}                       # it stays, and moves every way


def test_moving_into_the_obstacles_cell_is_a_collision():
    env = _report()
    env.reset(seed=0)
    env.cell, env.obstacles = (4, 2), [(5, 2)]
    _, r, term, _, info = env.step(RIGHT)
    assert (r, term) == (-300.0, True) and info["collision"] and info["obstacles"] == ((5, 2),)


def test_the_distance_state_is_the_goal_and_the_obstacle_seen_from_the_agent():
    env = _report()
    obs, info = env.reset(seed=2)
    (c, r), ((oc, orow),) = info["cell"], info["obstacles"]
    w, h = 10, 5
    want = [(9 - c) / (w - 1), (2 - r) / (h - 1), (oc - c) / (w - 1), (orow - r) / (h - 1),
            (abs(9 - c) + abs(2 - r)) / (w + h - 2), (abs(oc - c) + abs(orow - r)) / (w + h - 2),
            0.0, float(r == 0), 1.0, 0.0]   # north free unless the top row (never at r < 4), south wall at row 0
    want[6] = float(r == h - 1)
    np.testing.assert_allclose(obs, np.array(want, dtype=np.float32))
    assert env.observation_space.contains(obs) and obs.shape == (10,)


def test_an_optimal_walk_reaches_the_goal_unless_the_obstacle_is_in_the_way():
    """A planner that steps round the obstacle's cell (breadth-first on the grid it sees each move)
    reaches the goal in every episode: the task is solvable with the obstacle moving."""
    env = _report()
    for seed in range(30):
        env.reset(seed=seed)
        while True:
            blocked = env.grid.copy()
            for oc, orow in env.obstacles:
                blocked[orow, oc] = True
            action = _first_move(blocked, env.cell, env.goal)
            _, r, term, trunc, info = env.step(action)
            if term or trunc:
                break
        assert info["success"] and not info["collision"], seed


def _first_move(blocked, start, goal) -> int:
    from collections import deque
    h, w = blocked.shape
    first = {start: None}
    todo = deque([start])
    while todo:
        cell = todo.popleft()
        if cell == goal:
            break
        for a, (dc, dr) in enumerate(MOVES):
            nxt = (cell[0] + dc, cell[1] + dr)
            if 0 <= nxt[0] < w and 0 <= nxt[1] < h and not blocked[nxt[1], nxt[0]] and nxt not in first:
                first[nxt] = a if first[cell] is None else first[cell]
                todo.append(nxt)
    return first.get(goal) if first.get(goal) is not None else FORWARD


def test_the_clf_cbf_low_level_stops_short_of_the_moving_obstacles_cell():
    env = _report(low_level="clf_cbf")
    env.reset(seed=0)
    env.cell, env.obstacles = (4, 2), [(5, 2)]
    env.pose = np.array([*env.centre((4, 2)), 0.0])
    _, r, term, _, info = env.step(RIGHT)
    assert info["blocked"] and not info["collision"] and (r, term) == (-1.0, False)
    assert info["cell"] == (4, 2) and info["min_h"] >= -1e-3


def test_bad_report_settings():
    with pytest.raises(ValueError, match="observation"):
        UnicycleGridEnv(observation="pixels")
    with pytest.raises(ValueError, match="start_column"):
        UnicycleGridEnv(layout=REPORT_LAYOUT, start_column=10)
    with pytest.raises(ValueError, match="start or start_column"):
        UnicycleGridEnv(start=(0, 0), start_column=0)
    with pytest.raises(ValueError, match="moving_obstacles"):
        UnicycleGridEnv(layout=("..", ".G"), moving_obstacles=1).reset(seed=0)   # nowhere 3 moves from the start
