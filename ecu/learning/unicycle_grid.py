r"""DQN grid task for the unicycle (seed ch. 4, fig. 4.3): reach the goal cell, avoid the obstacles.

Id ``vve-rig/UnicycleGrid-v0``; every :class:`UnicycleGridConfig` field can be given to
``gymnasium.make`` (unknown keys raise ``ValueError``).

Grid. ``layout`` rows of ``.`` (free), ``#`` (obstacle) and ``G`` (the goal), top row first
(north up); cells of ``cell_size_m`` (5 m), cell (col, row) centred on ((col + 1/2) s,
(row + 1/2) s) with row 0 at the bottom; the grid's border is a wall. The default is the 8 x 8
map :data:`DEFAULT_LAYOUT` (every free cell reachable). With ``random_layout`` each episode
draws its own obstacles instead (``random_obstacles`` cells, goal and start uniformly, redrawn
until the goal is reachable). The start is a uniformly drawn free cell other than the goal
(``start`` = (col, row) fixes it). Everything random comes from ``reset(seed=...)``.

Actions ``Discrete(4)``, in the map frame (the seed's forward, back, left, right on a north-up
grid): 0 forward (north, row + 1), 1 back (south, row - 1), 2 left (west, col - 1),
3 right (east, col + 1).

Rewards: -1 per move; +25 instead when the move reaches the goal (terminated); -300 instead when
it would take the unicycle into an obstacle or the wall (collision, terminated).
``max_moves`` (100) truncates.

Observation (``observation`` = "map", the default) ``Box(0, 1, (8 + H W,), float32)``: [agent
col / (W - 1), agent row / (H - 1), goal col / (W - 1), goal row / (H - 1), blocked north, south,
west, east (obstacle or wall: 1), the obstacle map (H W cells, row-major from the top row,
1 = obstacle)].

Low level (``low_level``), the choice documented:
  * ``"exact"`` (default): a move puts the unicycle on the next cell's centre, heading in the
    move's direction (the exact outcome of an ideal cell move; no dynamics, so training runs at
    the speed of the Python step).
  * ``"clf_cbf"``: the move is driven by the seed's unicycle CLF-CBF-QP
    (``ecu.controllers.clf_cbf_unicycle``) at 100 Hz on the exact unicycle flow: the unicycle
    first turns on the spot towards the move (v = 0 at the controller's yaw-rate limit), then
    follows the straight path from its cell's centre through the next one at ``speed_mps``
    until its centre of gravity has covered one cell. Obstacle cells and wall cells near the
    move (the target cell, the one beyond it and the cells beside the start and the target) are
    elliptical barriers (circles of radius s/2 around the cell centres; a robot-sized ego
    ellipse, ``ego_semi_major_m`` x ``ego_semi_minor_m`` = 1.0 m x 0.6 m, margin 0.3 m, CBF rate
    ``cbf_rate_1ps`` = 3 1/s: at the controller's default 1 1/s the cells beside the path slow
    the unicycle to about 3.5 m/s). With ``barriers`` on the QP
    stops the unicycle short of an obstacle or wall cell (no progress for 0.5 s): the move is
    *blocked*, the unicycle drives back to its cell and the move costs -1 (no collision:
    the CBF layer keeps the agent safe). With ``barriers`` off the unicycle drives on, and it
    collides (-300) when its centre enters an obstacle cell or leaves the grid. The agent's
    cell is the one its centre is in after the move.

The report's variant (sec. 4.3.1, figs. 4.3, 4.11-4.13), id ``vve-rig/UnicycleGridReport-v0``
(alias ``grid_report``): :data:`REPORT_LAYOUT`, an open 10 x 5 grid with the goal on the right,
the start drawn on the left edge (``start_column`` = 0), one moving obstacle
(``moving_obstacles`` = 1) and the distance state (``observation`` = "distances"). The report
leaves the obstacle's motion, the grid's size and the exact state open; the choices:
  * A moving obstacle starts on a free cell at least 3 moves from the start and 2 from the goal,
    and after each of the agent's moves takes one random-walk step: it stays or moves to a
    neighbouring cell, uniformly among those that are in the grid, free, not the goal, not
    another moving obstacle's and not the agent's (a VRU keeps out of the car's cell: as in the
    report, a collision is the agent entering the obstacle's cell). The agent's move is judged
    against the obstacle's cell before the obstacle steps.
  * ``observation`` = "distances", ``Box(-1, 1, (10,))``: the goal's offset from the agent
    (d col / (W - 1), d row / (H - 1)), the nearest moving obstacle's offset likewise, their
    Manhattan distances / (W + H - 2), and blocked north, south, west, east (the wall or a static
    obstacle). The report's "distance" is read as the offset vector: a scalar distance alone
    does not say which way to go.
With ``low_level`` = "clf_cbf" a moving obstacle's cell is a barrier like an obstacle cell for
the move that starts while it is there.

Info (every step): ``success`` (goal reached), ``collision``, ``blocked`` (this move, clf_cbf
with barriers), ``moves``, ``cell`` (col, row), ``time_s`` (simulated time in clf_cbf, 0 in
exact), ``min_h`` (least barrier value of the move, clf_cbf), ``obstacles`` (the moving
obstacles' cells after the move, a tuple of (col, row)).

With ``keep_trajectory`` the episode's poses are kept in ``env.trajectory``, rows of (time_s,
x_m, y_m, theta_rad): one per 100 Hz tick with the CLF-CBF low level (the path it really drove,
fig. 4.13), one per move with exact moves.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ecu.controllers import check_finite_fields, params_from_dict

FORWARD, BACK, LEFT, RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("forward", "back", "left", "right")
MOVES = ((0, 1), (0, -1), (-1, 0), (1, 0))  # (d col, d row) per action

DEFAULT_LAYOUT: tuple[str, ...] = (
    "...#...G",
    ".#.#.#..",
    ".#...#..",
    ".###.##.",
    "...#....",
    "##.###.#",
    ".....#..",
    ".##.....",
)

# The report's grid (figs. 4.3, 4.12): open, start on the left edge, goal on the right
REPORT_LAYOUT: tuple[str, ...] = (
    "..........",
    "..........",
    ".........G",
    "..........",
    "..........",
)
OBSERVATIONS = ("map", "distances")


@dataclass(frozen=True)
class UnicycleGridConfig:
    """Settings of :class:`UnicycleGridEnv` (see the module docstring)."""

    layout: tuple[str, ...] = DEFAULT_LAYOUT
    random_layout: bool = False
    random_size: int = 8
    random_obstacles: int = 14
    start: tuple[int, int] | None = field(default=None, hash=False)
    cell_size_m: float = 5.0
    max_moves: int = 100
    goal_reward: float = 25.0
    collision_reward: float = -300.0
    move_reward: float = -1.0
    low_level: str = "exact"
    barriers: bool = True
    speed_mps: float = 5.0
    ego_semi_major_m: float = 1.0
    ego_semi_minor_m: float = 0.6
    margin_m: float = 0.3
    cbf_rate_1ps: float = 3.0
    dt_s: float = 0.01
    moving_obstacles: int = 0
    observation: str = "map"
    start_column: int | None = None
    keep_trajectory: bool = False

    def __post_init__(self) -> None:
        check_finite_fields(self, positive=("random_size", "cell_size_m", "max_moves", "speed_mps", "cbf_rate_1ps",
                                            "ego_semi_major_m", "ego_semi_minor_m", "dt_s"),
                            non_negative=("random_obstacles", "margin_m", "moving_obstacles"))
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"UnicycleGridConfig.observation must be one of {OBSERVATIONS}, got {self.observation!r}")
        if self.start is not None and self.start_column is not None:
            raise ValueError("UnicycleGridConfig: give start or start_column, not both")
        if self.low_level not in ("exact", "clf_cbf"):
            raise ValueError(f"UnicycleGridConfig.low_level must be 'exact' or 'clf_cbf', got {self.low_level!r}")
        object.__setattr__(self, "layout", tuple(self.layout))
        if not self.random_layout:
            _parse_layout(self.layout)
        elif self.random_obstacles > self.random_size ** 2 - 2:
            raise ValueError("UnicycleGridConfig.random_obstacles leaves no room for a start and a goal")


def _parse_layout(layout: tuple[str, ...]) -> tuple[np.ndarray, tuple[int, int]]:
    """(obstacle map (H, W) bool, indexed [row, col] with row 0 at the bottom; goal (col, row))."""
    if not layout or any(len(r) != len(layout[0]) for r in layout) or len(layout[0]) < 2 or len(layout) < 2:
        raise ValueError("UnicycleGridConfig.layout must be >= 2 rows of equal length >= 2")
    bad = {ch for r in layout for ch in r} - set(".#G")
    if bad:
        raise ValueError(f"UnicycleGridConfig.layout: unknown cell characters {sorted(bad)} (use '.', '#', 'G')")
    goals = [(c, len(layout) - 1 - r) for r, row in enumerate(layout) for c, ch in enumerate(row) if ch == "G"]
    if len(goals) != 1:
        raise ValueError("UnicycleGridConfig.layout must have exactly one goal 'G'")
    grid = np.array([[ch == "#" for ch in row] for row in reversed(layout)], dtype=bool)
    return grid, goals[0]


def _reachable(grid: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Cells reachable from ``start`` (col, row) by moves between free cells."""
    h, w = grid.shape
    seen = np.zeros_like(grid)
    seen[start[1], start[0]] = True
    todo = deque([start])
    while todo:
        c, r = todo.popleft()
        for dc, dr in MOVES:
            nc, nr = c + dc, r + dr
            if 0 <= nc < w and 0 <= nr < h and not grid[nr, nc] and not seen[nr, nc]:
                seen[nr, nc] = True
                todo.append((nc, nr))
    return seen


def _moves_apart(a: tuple[int, int], b: tuple[int, int]) -> int:
    return abs(a[0] - b[0]) + abs(a[1] - b[1])


class UnicycleGridEnv(gym.Env):
    """The unicycle grid task (module docstring)."""

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None, **config: Any) -> None:
        self.config = c = params_from_dict(UnicycleGridConfig, config)
        if render_mode not in (None, "ansi"):
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        self.render_mode = render_mode
        if c.random_layout:
            h = w = c.random_size
            self.grid, self.goal = np.zeros((h, w), dtype=bool), (w - 1, h - 1)
        else:
            self.grid, self.goal = _parse_layout(c.layout)
            h, w = self.grid.shape
            if c.start is not None:
                self._check_start(tuple(c.start))
        self.h, self.w = h, w
        if c.start_column is not None and not 0 <= c.start_column < w:
            raise ValueError(f"UnicycleGridConfig.start_column {c.start_column} is outside the grid's {w} columns")
        self.action_space = spaces.Discrete(4)
        if c.observation == "map":
            self.observation_space = spaces.Box(0.0, 1.0, (8 + h * w,), np.float32)
        else:
            self.observation_space = spaces.Box(-1.0, 1.0, (10,), np.float32)
        self.cell = (0, 0)
        self.obstacles: list[tuple[int, int]] = []   # the moving obstacles' cells
        self.trajectory: list[tuple[float, float, float, float]] = []
        self.pose = np.zeros(3)
        self.moves = 0
        self.time_s = 0.0
        self._controller = None
        if c.low_level == "clf_cbf":
            from ecu.controllers.clf_cbf_unicycle import ClfCbfUnicycleController
            self._controller = ClfCbfUnicycleController({
                "speed_ref_mps": c.speed_mps, "barriers_enabled": c.barriers, "ego_semi_major_m": c.ego_semi_major_m,
                "ego_semi_minor_m": c.ego_semi_minor_m, "margin_m": c.margin_m, "max_obstacles": 8,
                "max_range_m": 3.0 * c.cell_size_m, "speed_max_mps": c.speed_mps * 2.0,
                "cbf_rate_1ps": c.cbf_rate_1ps})

    def _check_start(self, start: tuple[int, int]) -> None:
        col, row = start
        if not (0 <= col < self.grid.shape[1] and 0 <= row < self.grid.shape[0]) or self.grid[row, col] \
                or start == self.goal or not _reachable(self.grid, start)[self.goal[1], self.goal[0]]:
            raise ValueError(f"UnicycleGridConfig.start {start} must be a free cell, not the goal, "
                             "from which the goal can be reached")

    # --- geometry -----------------------------------------------------------------------------
    def centre(self, cell: tuple[int, int]) -> np.ndarray:
        s = self.config.cell_size_m
        return np.array([(cell[0] + 0.5) * s, (cell[1] + 0.5) * s])

    def blocked(self, cell: tuple[int, int]) -> bool:
        """A static obstacle, a moving one or outside the grid (the wall)."""
        return self.walled(cell) or tuple(cell) in self.obstacles

    def walled(self, cell: tuple[int, int]) -> bool:
        """A static obstacle or outside the grid (the wall)."""
        c, r = cell
        return not (0 <= c < self.w and 0 <= r < self.h) or bool(self.grid[r, c])

    def cell_of(self, xy: np.ndarray) -> tuple[int, int]:
        s = self.config.cell_size_m
        return int(math.floor(xy[0] / s)), int(math.floor(xy[1] / s))

    # --- episode ------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        c, rng = self.config, self.np_random
        if c.random_layout:
            n = self.h * self.w
            while True:
                cells = rng.permutation(n)
                grid = np.zeros(n, dtype=bool)
                grid[cells[:c.random_obstacles]] = True
                grid = grid.reshape(self.h, self.w)
                g, s = int(cells[c.random_obstacles]), int(cells[c.random_obstacles + 1])
                goal, start = (g % self.w, g // self.w), (s % self.w, s // self.w)
                if _reachable(grid, start)[goal[1], goal[0]]:
                    break
            self.grid, self.goal = grid, goal
        elif c.start is not None:
            start = tuple(int(v) for v in c.start)
        else:
            reach = _reachable(self.grid, self.goal)
            free = [(col, row) for row in range(self.h) for col in range(self.w)
                    if reach[row, col] and (col, row) != self.goal
                    and (c.start_column is None or col == c.start_column)]
            if not free:
                raise ValueError(f"UnicycleGridConfig.start_column {c.start_column} has no free cell "
                                 "from which the goal can be reached")
            start = free[int(rng.integers(len(free)))]
        self.obstacles = []
        for _ in range(c.moving_obstacles):
            room = [(col, row) for row in range(self.h) for col in range(self.w)
                    if not self.blocked((col, row)) and _moves_apart((col, row), start) >= 3
                    and _moves_apart((col, row), self.goal) >= 2]
            if not room:
                raise ValueError(f"UnicycleGridConfig.moving_obstacles = {c.moving_obstacles}: no free cell is left "
                                 "3 moves from the start and 2 from the goal for one of them")
            self.obstacles.append(room[int(rng.integers(len(room)))])
        self.cell = start
        self.pose = np.array([*self.centre(start), 0.0])
        self.moves = 0
        self.time_s = 0.0
        self.trajectory = []
        self._keep_pose()
        return self._observation(), self._info(False, False, False, math.inf)

    def _observation(self) -> np.ndarray:
        c, r = self.cell
        gc, gr = self.goal
        if self.config.observation == "distances":
            return self._distances()
        head = [c / (self.w - 1), r / (self.h - 1), gc / (self.w - 1), gr / (self.h - 1)]
        head += [float(self.blocked((c + dc, r + dr))) for dc, dr in MOVES]
        obs = np.concatenate((np.array(head, dtype=np.float32), self.grid[::-1].astype(np.float32).ravel()))
        return np.clip(obs, 0.0, 1.0)

    def _distances(self) -> np.ndarray:
        """The report's distance state (module docstring)."""
        c, r = self.cell
        sx, sy, sm = 1.0 / (self.w - 1), 1.0 / (self.h - 1), 1.0 / (self.w + self.h - 2)
        goal = (self.goal[0] - c, self.goal[1] - r)
        if self.obstacles:
            near = min(self.obstacles, key=lambda o: (_moves_apart(o, self.cell), o))
            obst = (near[0] - c, near[1] - r)
            far = _moves_apart(near, self.cell) * sm
        else:
            obst, far = (0, 0), 1.0   # none: as far as the grid allows, at no offset
        obs = [goal[0] * sx, goal[1] * sy, obst[0] * sx, obst[1] * sy, _moves_apart(self.goal, self.cell) * sm, far]
        obs += [float(self.walled((c + dc, r + dr))) for dc, dr in MOVES]
        return np.clip(np.array(obs, dtype=np.float32), -1.0, 1.0)

    def _keep_pose(self) -> None:
        if self.config.keep_trajectory:
            self.trajectory.append((self.time_s, float(self.pose[0]), float(self.pose[1]), float(self.pose[2])))

    def _step_obstacles(self) -> None:
        """Each moving obstacle's random-walk step (module docstring), in order."""
        for i, (oc, orow) in enumerate(self.obstacles):
            options = [(oc, orow)]
            for dc, dr in MOVES:
                cell = (oc + dc, orow + dr)
                if not self.walled(cell) and cell != self.goal and cell != self.cell and cell not in self.obstacles:
                    options.append(cell)
            self.obstacles[i] = options[int(self.np_random.integers(len(options)))]

    def _info(self, success: bool, collision: bool, blocked: bool, min_h: float) -> dict[str, Any]:
        return {"success": bool(success), "collision": bool(collision), "blocked": bool(blocked),
                "moves": self.moves, "cell": tuple(self.cell), "time_s": float(self.time_s), "min_h": float(min_h),
                "obstacles": tuple(self.obstacles)}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"invalid action {action!r}; actions: {dict(enumerate(ACTION_NAMES))}")
        c = self.config
        dc, dr = MOVES[int(action)]
        target = (self.cell[0] + dc, self.cell[1] + dr)
        blocked_move, min_h = False, math.inf
        if c.low_level == "exact":
            collision = self.blocked(target)
            if not collision:
                self.cell = target
                self.pose = np.array([*self.centre(target), math.atan2(dr, dc)])
                self._keep_pose()
        else:
            collision, blocked_move, min_h = self._drive(target, (dc, dr))
        self.moves += 1
        success = not collision and self.cell == self.goal
        if not collision and not success:
            self._step_obstacles()
        reward = c.collision_reward if collision else c.goal_reward if success else c.move_reward
        terminated = collision or success
        truncated = not terminated and self.moves >= c.max_moves
        return self._observation(), float(reward), terminated, truncated, \
            self._info(success, collision, blocked_move, min_h)

    # --- the CLF-CBF low level ------------------------------------------------------------------
    def _barrier_obstacles(self, start: tuple[int, int], move: tuple[int, int]) -> list:
        """Barriers of a move: the blocked ones of the target cell, the cell beyond it and the
        cells beside the start and the target (the cells the straight move can come near)."""
        from ecu.controllers.ellipse_barrier import EllipseObstacle

        half = 0.5 * self.config.cell_size_m
        dc, dr = move
        side = (-dr, dc)
        tc, tr = start[0] + dc, start[1] + dr
        cells = [(tc, tr), (tc + dc, tr + dr)]
        for cc, rr in (start, (tc, tr)):
            cells += [(cc + side[0], rr + side[1]), (cc - side[0], rr - side[1])]
        return [EllipseObstacle(self.time_s, float(x), float(y), 0.0, 0.0, 0.0, 0.0, half, half)
                for x, y in (self.centre(cell) for cell in cells if self.blocked(cell))]

    def _turn(self, heading: float) -> None:
        from ecu.controllers.unicycle_model import UnicycleCommand, unicycle_step

        c = self.config
        w_max = self._controller.params.yaw_rate_max_radps
        while True:
            err = (heading - self.pose[2] + math.pi) % (2.0 * math.pi) - math.pi
            if abs(err) <= 1e-12:
                break
            dt = min(c.dt_s, abs(err) / w_max)
            self.pose = unicycle_step(self.pose, UnicycleCommand(0.0, math.copysign(w_max, err)), dt)
            self.time_s += dt
            self._keep_pose()
        self.pose[2] = heading

    def _follow(self, start_xy: np.ndarray, direction: np.ndarray, obstacles: list) -> tuple[str, float]:
        """Drive from ``start_xy`` one cell along ``direction``: ("arrived" | "blocked" |
        "collision", least barrier value)."""
        from ecu.controllers.unicycle_model import StraightPath, unicycle_step
        from ecu.interfaces import EgoState

        c, ctl = self.config, self._controller
        path = StraightPath((float(start_xy[0]), float(start_xy[1])), math.atan2(direction[1], direction[0]))
        ctl.reset()
        min_h, still = math.inf, 0
        max_ticks = int(round((4.0 * c.cell_size_m / c.speed_mps + 2.0) / c.dt_s))
        for _ in range(max_ticks):
            ego = EgoState(self.time_s, float(self.pose[0]), float(self.pose[1]), float(self.pose[2]), 0.0)
            cmd, dbg = ctl.update(ego, path, obstacles, c.dt_s)
            min_h = min(min_h, dbg["min_h"])
            self.pose = unicycle_step(self.pose, cmd, c.dt_s)
            self.time_s += c.dt_s
            self._keep_pose()
            if self.blocked(self.cell_of(self.pose[:2])):
                return "collision", min_h
            if (self.pose[:2] - start_xy) @ direction >= c.cell_size_m:
                return "arrived", min_h
            still = still + 1 if abs(cmd.speed_mps) < 0.05 else 0
            if still * c.dt_s >= 0.5:
                return "blocked", min_h
        return "blocked", min_h

    def _drive(self, target: tuple[int, int], move: tuple[int, int]) -> tuple[bool, bool, float]:
        """One move with the CLF-CBF low level: (collision, blocked, least barrier value)."""
        start = self.cell
        direction = np.array(move, dtype=float)
        obstacles = self._barrier_obstacles(start, move)
        self._turn(math.atan2(move[1], move[0]))
        outcome, min_h = self._follow(self.centre(start), direction, obstacles)
        if outcome == "collision":
            return True, False, min_h
        if outcome == "blocked":
            self._turn(math.atan2(-move[1], -move[0]))
            back, h2 = self._follow(self.centre(target), -direction, obstacles)
            min_h = min(min_h, h2)
            self.cell = self.cell_of(self.pose[:2])
            return back == "collision", True, min_h
        self.cell = self.cell_of(self.pose[:2])
        return False, False, min_h

    def render(self):
        if self.render_mode != "ansi":
            return None
        rows = []
        for r in reversed(range(self.h)):
            rows.append("".join("A" if (c, r) == self.cell else "G" if (c, r) == self.goal
                                else "O" if (c, r) in self.obstacles
                                else "#" if self.grid[r, c] else "." for c in range(self.w)))
        return "\n".join(rows) + "\n"
