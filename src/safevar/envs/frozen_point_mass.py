"""A point mass in the Four Rooms geometry with a frozen hallway: the paper's domain in continuous space and time."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from safevar.envs.four_rooms import FOUR_ROOMS_FROZEN, parse_layout

# A point never stands exactly on the far edge of a cell: a move stopped by a wall on its right (or below) ends this
# far inside the free cell, so that ``floor`` of the position is always a free cell.
_EDGE = 1e-6

_COLOURS = {
    "wall": (40, 40, 48),
    "free": (236, 236, 236),
    "frozen": (150, 200, 245),
    "goal": (90, 190, 100),
    "agent": (220, 60, 50),
    "trajectory": (240, 150, 40),
}


class FrozenPointMassEnv(gym.Env):
    """
    ## Description
    The continuous-control analogue of ``safevar/FourRooms-v0``: a point mass moves through the walls of a Four
    Rooms map (any map of the same ASCII format; every wall cell is solid), the frozen cells pay Gaussian noise per
    unit of time spent on them and the goal cell pays ``goal_reward`` and ends the episode. As in the tabular domain,
    the route through the frozen hallway has the same mean but a much higher variance than the safe one.

    Coordinates are in cells: cell (row ``i``, column ``j``) is the square ``j <= x < j + 1``, ``i <= y < i + 1``
    (``y`` grows downwards, as the rows of the map). One step lasts ``dt`` units of the tabular time, in which the
    tabular agent moves one cell; so at full speed the point mass crosses one cell in ``1 / dt`` steps.

    ## Action Space
    ``Box(-1, 1, (2,), float32)``: the commanded velocity ``(vx, vy)`` in cells per unit time (full speed 1 per
    axis). Velocity, not acceleration, because the tabular agent chooses a displacement per step: a velocity command
    is its direct continuous analogue, the slip keeps its meaning (noise on the intended move), and the task stays
    one of choosing a route, without the momentum planning through one-cell hallways that acceleration control
    would add. The slip analogue is Gaussian noise on the command: the realised velocity is
    ``clip(a + slip_std * N(0, I), -1, 1)`` (a hard speed limit). Actions outside the box are clipped to it.

    ## Observation Space
    ``Box(-1, 1, (4,), float32)``: ``(2 x / W - 1, 2 y / H - 1, vx, vy)``, the position scaled to ``[-1, 1]`` over
    the map's width ``W`` and height ``H`` (in cells), and the velocity realised in the last step in cells per unit
    time (0 on a blocked axis; 0 after reset).

    ## Motion and walls
    Each step moves by ``v * dt`` (``dt <= 1``, so at most one cell boundary per axis is crossed), first along x,
    then along y; a move that would end inside a wall cell stops at that wall's face. The point never enters a wall
    cell and never cuts a corner between two walls.

    ## Starting State
    A uniformly random point of a uniformly random start cell: the cells marked ``S``, or, when none is marked,
    every free cell but the goal (frozen cells included), as in ``FourRoomsEnv``.

    ## Rewards
    The tabular rewards in continuous time: ``N(0, frozen_std^2 * dt)`` on every step that starts in a frozen cell
    (variance ``frozen_std^2`` per unit time, so crossing the frozen region at full speed accumulates the tabular
    variance, ``frozen_std^2`` per cell), 0 on every other step, and ``goal_reward`` (+50) on the step that enters
    the goal cell (it replaces the noise).

    ## Episode End
    Termination: entering the goal cell. Truncation: after ``max_episode_steps`` (100 when made through
    ``gymnasium.make``), a time limit, not a terminal state. The default ``dt = 1`` makes one step one tabular step
    (full speed: one cell per step, frozen noise exactly ``N(0, frozen_std^2)`` per step); the farthest start is
    about 25 steps from the goal at full speed, so 100 steps leave room for detours while keeping episodes short:
    in our pilots, default PPO reached the goal in every training episode after 25-60k steps in 4 of 5 trials (the
    fifth at 83% after 60k steps), while with ``dt = 0.5`` and a 200-step limit it plateaued near 80% at 150k.

    ## Information
    ``info["frozen"]``: whether the step started in a frozen cell.

    ## Arguments
    ```python
    gymnasium.make("safevar/FrozenPointMass-v0", layout="four-rooms", dt=1.0, slip_std=0.2, frozen_std=8.0,
                   goal_reward=50.0, render_mode=None, max_episode_steps=100)
    ```
    ``layout`` is a map name (``"four-rooms"``, ``"bridge"``, ``"ledge"``) or an ASCII map, parsed exactly as by
    ``FourRoomsEnv`` (a malformed map raises ``ValueError`` naming the row and column). ``render_mode="rgb_array"``
    draws the map, the frozen region, the goal, the agent and its trajectory since the last reset.

    ``env.unwrapped.trajectory`` (kept when rendering) lists the positions since the last reset;
    ``env.unwrapped.state`` is ``(x, y, vx, vy)`` in cells (and cells per unit time): the whole state, so that a
    checkpoint restores it.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        layout: str = FOUR_ROOMS_FROZEN,
        dt: float = 1.0,
        slip_std: float = 0.2,
        frozen_std: float = 8.0,
        goal_reward: float = 50.0,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        for name, value in (("dt", dt), ("slip_std", slip_std), ("frozen_std", frozen_std)):
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if not 0 < dt <= 1:
            raise ValueError(f"dt must be in (0, 1] (at most one cell per step), got {dt}")
        if slip_std < 0:
            raise ValueError(f"slip_std must be non-negative, got {slip_std}")
        if frozen_std < 0:
            raise ValueError(f"frozen_std must be non-negative, got {frozen_std}")
        if not isinstance(goal_reward, int | float) or not math.isfinite(goal_reward):
            raise ValueError(f"goal_reward must be a finite number, got {goal_reward!r}")
        parsed = parse_layout(layout)
        self.walls: np.ndarray = parsed["walls"]  # [rows, cols] bool
        rows, cols = self.walls.shape
        cells = parsed["cells"]
        self.frozen_cells = np.zeros((rows, cols), dtype=bool)
        self.frozen_cells[cells[parsed["frozen"], 0], cells[parsed["frozen"], 1]] = True
        self.goal_cell = (int(cells[parsed["goal"], 0]), int(cells[parsed["goal"], 1]))
        self.start_cells = cells[parsed["start_cells"]]  # [n, 2] (row, col)
        self.grid_shape = (rows, cols)
        self.dt, self.slip_std, self.frozen_std = float(dt), float(slip_std), float(frozen_std)
        self.goal_reward = float(goal_reward)
        self.render_mode = render_mode
        self.observation_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._step_noise_std = self.frozen_std * math.sqrt(self.dt)
        self.state = np.zeros(4)  # x, y, vx, vy
        self.trajectory: list[tuple[float, float]] = []

    # -- dynamics ---------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        i, j = self.start_cells[self.np_random.integers(len(self.start_cells))]
        dx, dy = self.np_random.random(2)
        self.state = np.array([j + dx, i + dy, 0.0, 0.0])
        self.trajectory = [(float(self.state[0]), float(self.state[1]))]
        return self._obs(), {"frozen": self._in_frozen()}

    def step(self, action):
        try:
            ax, ay = (float(v) for v in np.ravel(action))
        except (TypeError, ValueError):
            raise ValueError(f"action must be 2 numbers, got {action!r}") from None
        if not (math.isfinite(ax) and math.isfinite(ay)):
            raise ValueError(f"action must be finite, got {action!r}")
        frozen = self._in_frozen()
        nx, ny = self.np_random.standard_normal(2)
        vx = min(1.0, max(-1.0, min(1.0, max(-1.0, ax)) + self.slip_std * nx))
        vy = min(1.0, max(-1.0, min(1.0, max(-1.0, ay)) + self.slip_std * ny))
        x0, y0 = float(self.state[0]), float(self.state[1])
        walls = self.walls
        row = int(y0)
        x = self._move(x0, vx * self.dt, lambda c: walls[row, c])
        col = int(x)
        y = self._move(y0, vy * self.dt, lambda r: walls[r, col])
        self.state = np.array([x, y, (x - x0) / self.dt, (y - y0) / self.dt])
        if self.render_mode is not None:
            self.trajectory.append((x, y))
        terminated = (int(y), col) == self.goal_cell
        if terminated:
            reward = self.goal_reward
        elif frozen:
            reward = self._step_noise_std * float(self.np_random.standard_normal())
        else:
            reward = 0.0
        return self._obs(), reward, terminated, False, {"frozen": frozen}

    @staticmethod
    def _move(p: float, d: float, blocked) -> float:
        """``p + d`` along one axis, stopped at the face of a wall cell (``blocked(cell index)``)."""
        new = p + d
        if blocked(int(new)):
            cell = int(p)
            return cell + 1 - _EDGE if d > 0 else float(cell)
        return new

    def _in_frozen(self) -> bool:
        return bool(self.frozen_cells[int(self.state[1]), int(self.state[0])])

    def _obs(self) -> np.ndarray:
        rows, cols = self.grid_shape
        x, y, vx, vy = self.state
        return np.array([2 * x / cols - 1, 2 * y / rows - 1, vx, vy], dtype=np.float32)

    def positions(self, obs: np.ndarray) -> np.ndarray:
        """``(x, y)`` in cells of observations ``[..., 4]`` (the inverse of the observation's scaling)."""
        obs = np.asarray(obs, dtype=np.float64)
        rows, cols = self.grid_shape
        return np.stack([(obs[..., 0] + 1) * cols / 2, (obs[..., 1] + 1) * rows / 2], axis=-1)

    # -- rendering (numpy only) -----------------------------------------------------------------------------
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return self._render_rgb()

    def _render_rgb(self, cell: int = 16) -> np.ndarray:
        image = map_image(self.walls, self.frozen_cells, self.goal_cell, cell)
        points = np.asarray(self.trajectory, dtype=np.float64) * cell
        for (x0, y0), (x1, y1) in zip(points[:-1], points[1:], strict=True):
            n = int(max(abs(x1 - x0), abs(y1 - y0))) + 2
            xs = np.linspace(x0, x1, n).astype(int).clip(0, image.shape[1] - 1)
            ys = np.linspace(y0, y1, n).astype(int).clip(0, image.shape[0] - 1)
            image[ys, xs] = _COLOURS["trajectory"]
        x, y = self.state[0] * cell, self.state[1] * cell
        yy, xx = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
        image[(yy + 0.5 - y) ** 2 + (xx + 0.5 - x) ** 2 <= (cell * 0.3) ** 2] = _COLOURS["agent"]
        return image


def map_image(walls: np.ndarray, frozen: np.ndarray, goal: tuple[int, int], cell: int = 16) -> np.ndarray:
    """The map as an RGB image, ``cell`` pixels per cell: walls dark, frozen cells blue, the goal green."""
    image = np.zeros((*walls.shape, 3), dtype=np.uint8)
    image[:] = _COLOURS["free"]
    image[walls] = _COLOURS["wall"]
    image[frozen] = _COLOURS["frozen"]
    image[goal] = _COLOURS["goal"]
    return np.repeat(np.repeat(image, cell, axis=0), cell, axis=1)


def visit_counts(positions: np.ndarray, grid_shape: tuple[int, int], bins_per_cell: int = 4) -> np.ndarray:
    """Counts of ``positions [n, 2]`` (``(x, y)`` in cells) on a grid of ``bins_per_cell`` bins per cell side,
    ``[rows * bins_per_cell, cols * bins_per_cell]`` (row-major, as the map)."""
    rows, cols = grid_shape
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    ix = np.clip((positions[:, 0] * bins_per_cell).astype(np.int64), 0, cols * bins_per_cell - 1)
    iy = np.clip((positions[:, 1] * bins_per_cell).astype(np.int64), 0, rows * bins_per_cell - 1)
    counts = np.zeros((rows * bins_per_cell, cols * bins_per_cell), dtype=np.int64)
    np.add.at(counts, (iy, ix), 1)
    return counts
