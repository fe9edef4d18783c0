"""The Four Rooms domain with a frozen hallway (the paper's section 5; Sutton, Precup and Singh 1999)."""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from safevar.envs.model import TabularModel

# The paper's map: the frozen diamond ``f`` surrounds the top hallway (state 25), the goal ``G`` is the east
# hallway (state 62). Free cells are numbered row-major from 0.
FOUR_ROOMS_FROZEN = "\n".join(
    [
        "wwwwwwwwwwwww",
        "w     w     w",
        "w   ffwff   w",
        "w  fffffff  w",
        "w   ffwff   w",
        "w     w     w",
        "ww wwww     w",
        "w     wwwGwww",
        "w     w     w",
        "w     w     w",
        "w           w",
        "w     w     w",
        "wwwwwwwwwwwww",
    ]
)

# Two more maps with a frozen shortcut and a safe detour, for the frontier's presets (README, "The exact risk
# frontier"). ``bridge``: two rooms joined by a frozen five-cell bridge through a thick wall, and by an open
# corridor along the bottom (the detour is six steps longer); every free cell is a start. ``ledge``: a corridor
# whose direct row is frozen (eight cells) with a safe row above it (two steps longer); one start cell, ``S``.
BRIDGE = "\n".join(
    [
        "wwwwwwwwwwwww",
        "w    www    w",
        "w   fffff  Gw",
        "w    www    w",
        "w    www    w",
        "w           w",
        "wwwwwwwwwwwww",
    ]
)
LEDGE = "\n".join(
    [
        "wwwwwwwwwwww",
        "w          w",
        "w          w",
        "wSffffffffGw",
        "wwwwwwwwwwww",
    ]
)
# Maps by name: ``layout=`` (and ``--layout``) accepts these names as well as an ASCII map.
MAPS = {"four-rooms": FOUR_ROOMS_FROZEN, "bridge": BRIDGE, "ledge": LEDGE}

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)])
ACTION_NAMES = ("up", "down", "left", "right")
SLIP_MODES = ("action", "neighbour")
OBS_MODES = ("index", "onehot", "pixels")
PIXEL_CHANNELS = ("wall", "agent", "goal")  # the channels of obs_mode="pixels", in order

_WALL, _FROZEN, _GOAL, _START, _FREE = set("w#"), set("fF"), set("G"), set("S"), set(" .")

_COLOURS = {
    "wall": (40, 40, 48),
    "free": (236, 236, 236),
    "frozen": (150, 200, 245),
    "goal": (90, 190, 100),
    "agent": (220, 60, 50),
}


def parse_layout(layout: str) -> dict:
    """Parse an ASCII map; every defect raises ``ValueError`` naming the row and column (both from 0).

    ``w``/``#`` wall, ``f``/``F`` frozen, ``G`` goal (exactly one), ``S`` start cells (optional; default every free
    non-goal cell), space or ``.`` free. A name of :data:`MAPS` (``"bridge"``) stands for its map.
    """
    if not isinstance(layout, str):
        raise ValueError(f"layout must be a string, got {type(layout).__name__}")
    layout = resolve_layout(layout)
    rows = layout.strip("\n").split("\n")
    rows = [r.rstrip("\r") for r in rows]
    if not rows or not rows[0]:
        raise ValueError("layout is empty")
    width = len(rows[0])
    for i, row in enumerate(rows):
        if len(row) != width:
            raise ValueError(f"layout row {i} has {len(row)} columns, row 0 has {width} (ragged rows)")
        for j, ch in enumerate(row):
            if ch not in _WALL | _FROZEN | _GOAL | _START | _FREE:
                raise ValueError(f"layout row {i}, column {j}: unknown character {ch!r}")
    height = len(rows)
    grid = np.array([list(r) for r in rows])
    walls = np.isin(grid, list(_WALL))
    for i in range(height):
        for j in range(width):
            on_border = i in (0, height - 1) or j in (0, width - 1)
            if on_border and not walls[i, j]:
                raise ValueError(f"layout row {i}, column {j}: open border (the map must be walled in)")
    goals = np.argwhere(np.isin(grid, list(_GOAL)))
    if len(goals) == 0:
        raise ValueError("layout has no goal 'G'")
    if len(goals) > 1:
        (i, j) = goals[1]
        raise ValueError(f"layout row {i}, column {j}: a second goal 'G' (exactly one is allowed)")
    cells = np.argwhere(~walls)  # row-major
    index = -np.ones((height, width), dtype=np.int64)
    index[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
    goal = int(index[goals[0][0], goals[0][1]])
    marked_start = np.isin(grid, list(_START))[cells[:, 0], cells[:, 1]]
    start_cells = marked_start if marked_start.any() else np.ones(len(cells), dtype=bool)
    start_cells[goal] = False
    if not start_cells.any():
        raise ValueError("layout has no start cell besides the goal")
    frozen = np.isin(grid, list(_FROZEN))[cells[:, 0], cells[:, 1]]
    # The goal must be reachable from every start cell (a start that cannot reach it would never end).
    seen = np.zeros(len(cells), dtype=bool)
    seen[goal] = True
    queue = deque([goal])
    while queue:
        s = queue.popleft()
        i, j = cells[s]
        for di, dj in MOVES:
            k = index[i + di, j + dj]
            if k >= 0 and not seen[k]:
                seen[k] = True
                queue.append(k)
    stuck = np.flatnonzero(start_cells & ~seen)
    if len(stuck):
        i, j = cells[stuck[0]]
        raise ValueError(f"layout row {i}, column {j}: start cell cannot reach the goal")
    return {
        "walls": walls,
        "cells": cells,
        "index": index,
        "goal": goal,
        "start_cells": start_cells,
        "frozen": frozen,
        "grid": grid,
    }


def hallway_states(layout: str = FOUR_ROOMS_FROZEN, radius: int = 0) -> np.ndarray:
    """The states (sorted ints) of a map's hallways: free cells with walls on both sides across one axis (left and
    right, or above and below), as the doorways between the rooms; with ``radius`` r > 0 also every free cell
    within r steps (4-neighbour moves through free cells) of one. The paper's map has four: 25 (top, in the frozen
    diamond), 51 (west), 62 (east, the goal) and 88 (south)."""
    parsed = parse_layout(layout)
    walls, cells, index = parsed["walls"], parsed["cells"], parsed["index"]
    doors = [
        s
        for s, (i, j) in enumerate(cells)
        if (walls[i, j - 1] and walls[i, j + 1]) or (walls[i - 1, j] and walls[i + 1, j])
    ]
    near = set(doors)
    frontier = list(doors)
    for _ in range(radius):
        frontier = [
            int(index[cells[s][0] + di, cells[s][1] + dj])
            for s in frontier
            for di, dj in MOVES
            if index[cells[s][0] + di, cells[s][1] + dj] >= 0
        ]
        frontier = [s for s in frontier if s not in near]
        near.update(frontier)
    return np.array(sorted(near), dtype=np.int64)


def resolve_layout(layout: str) -> str:
    """The ASCII map of ``layout``: a name of :data:`MAPS`, or a map (several rows) returned as it is."""
    if layout in MAPS:
        return MAPS[layout]
    if layout.strip() and "\n" not in layout.strip("\n"):  # one row cannot be a walled-in map: a name
        raise ValueError(f"unknown map {layout!r}; known maps: {', '.join(MAPS)} (or give an ASCII map)")
    return layout


def build_model(
    layout: str = FOUR_ROOMS_FROZEN,
    slip: float = 0.2,
    slip_mode: str = "action",
    frozen_std: float = 8.0,
    goal_reward: float = 50.0,
) -> TabularModel:
    """The exact model of a Four Rooms map as dense arrays (see :class:`FourRoomsEnv` for the dynamics)."""
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must be in [0, 1], got {slip}")
    if slip_mode not in SLIP_MODES:
        raise ValueError(f"slip_mode must be one of {', '.join(SLIP_MODES)}, got {slip_mode!r}")
    if frozen_std < 0:
        raise ValueError(f"frozen_std must be non-negative, got {frozen_std}")
    parsed = parse_layout(layout)
    cells, index, goal = parsed["cells"], parsed["index"], parsed["goal"]
    S, A = len(cells), 4

    def moved(s: int, a: int) -> int:
        i, j = cells[s] + MOVES[a]
        k = index[i, j]
        return int(k) if k >= 0 else s  # a move into a wall leaves the agent where it is

    P = np.zeros((S, A, S))
    for s in range(S):
        if s == goal:
            P[s, :, s] = 1.0  # absorbing; never used
            continue
        for a in range(A):
            if slip_mode == "action":
                P[s, a, moved(s, a)] += 1.0 - slip
                for b in range(A):
                    if b != a:
                        P[s, a, moved(s, b)] += slip / (A - 1)
            else:
                P[s, a, moved(s, a)] += 1.0 - slip
                neighbours = [moved(s, b) for b in range(A) if moved(s, b) != s]
                targets = neighbours or [s]
                for t in targets:
                    P[s, a, t] += slip / len(targets)
    reward_mean = np.zeros((S, A, S))
    reward_var = np.zeros((S, A, S))
    reward_var[parsed["frozen"]] = frozen_std**2  # every transition that starts in a frozen cell
    reward_mean[:, :, goal] = (
        goal_reward  # the goal reward replaces the noise on the transition that enters it
    )
    reward_var[:, :, goal] = 0.0
    reward_var[goal] = 0.0
    terminal = np.zeros(S, dtype=bool)
    terminal[goal] = True
    start = parsed["start_cells"] / parsed["start_cells"].sum()
    return TabularModel(
        P=P,
        reward_mean=reward_mean,
        reward_var=reward_var,
        terminal=terminal,
        start=start,
        grid_shape=parsed["walls"].shape,
        cells=cells,
        frozen=parsed["frozen"],
        walls=parsed["walls"],
        name="FourRooms",
    )


def observation_space_of(model: TabularModel, obs_mode: str = "index") -> spaces.Space:
    """The observation space of ``obs_mode`` on ``model`` (see :class:`FourRoomsEnv`)."""
    if obs_mode == "index":
        return spaces.Discrete(model.n_states)
    if obs_mode == "onehot":
        return spaces.Box(0.0, 1.0, (model.n_states,), np.float32)
    if obs_mode == "pixels":
        return spaces.Box(0.0, 1.0, (len(PIXEL_CHANNELS), *model.grid_shape), np.float32)
    raise ValueError(f"obs_mode must be one of {', '.join(OBS_MODES)}, got {obs_mode!r}")


def observations_of_states(
    model: TabularModel, obs_mode: str, states: np.ndarray | None = None
) -> np.ndarray:
    """The observations of ``states`` (default: every state), ``[N, *shape]`` (``[N]`` ints for ``"index"``): row
    ``i`` is what the env shows in state ``states[i]``. A network applied to all of them gives a policy ``[S, A]``
    that :mod:`safevar.exact` evaluates exactly."""
    observation_space_of(model, obs_mode)  # validates obs_mode
    states = np.arange(model.n_states) if states is None else np.asarray(states, dtype=np.int64)
    if obs_mode == "index":
        return states.copy()
    if obs_mode == "onehot":
        return np.eye(model.n_states, dtype=np.float32)[states]
    background = np.zeros((len(PIXEL_CHANNELS), *model.grid_shape), np.float32)
    background[0][model.walls] = 1.0
    for g in np.flatnonzero(model.terminal):
        background[2][tuple(model.cells[g])] = 1.0
    images = np.repeat(background[None], len(states), axis=0)
    images[np.arange(len(states)), 1, model.cells[states, 0], model.cells[states, 1]] = 1.0
    return images


def state_of_observation(model: TabularModel, obs: np.ndarray | int, obs_mode: str) -> int:
    """The tabular state that an observation of ``obs_mode`` shows (the inverse of :func:`observations_of_states`);
    anything that is not exactly the observation of a state of ``model`` raises ``ValueError``."""
    observation_space_of(model, obs_mode)
    if obs_mode == "index":
        s = int(obs)  # type: ignore[arg-type]
        if not 0 <= s < model.n_states:
            raise ValueError(f"state index {s} outside 0..{model.n_states - 1}")
        return s
    obs = np.asarray(obs)
    s = -1
    if obs_mode == "onehot" and obs.shape == (model.n_states,):
        s = int(np.argmax(obs))
    elif obs_mode == "pixels" and obs.shape == (len(PIXEL_CHANNELS), *model.grid_shape):
        hits = np.argwhere(obs[1] == 1.0)
        if len(hits) == 1:
            match = np.flatnonzero((model.cells == hits[0]).all(axis=1))
            s = int(match[0]) if len(match) else -1
    if s < 0 or not np.array_equal(obs, observations_of_states(model, obs_mode, np.array([s]))[0]):
        raise ValueError(f"not the {obs_mode} observation of a state of this map")
    return s


class FourRoomsEnv(gym.Env):
    """
    ## Description
    The Four Rooms grid world of Sutton, Precup and Singh (1999) with an unsafe frozen region, as in *Safe Policy
    Learning with Constrained Return Variance*: a diamond of 15 frozen cells around the top hallway pays Gaussian
    noise, so the top route to the goal has the same mean but a much higher variance than the bottom route.

    ## Action Space
    ``Discrete(4)``: 0 up, 1 down, 2 left, 3 right. A move into a wall leaves the agent where it is.

    With probability ``slip`` the move goes astray. ``slip_mode="action"`` (the paper's text, the default): a
    uniformly random *different* action is taken. ``slip_mode="neighbour"`` (the authors' code): the agent moves to a
    uniformly random free neighbour of its cell, which can be the intended one.

    ## Observation Space
    ``obs_mode="index"`` (the default): ``Discrete(S)``, the index of the agent's free cell, row-major over the map's
    free cells (the default map has 104; the top hallway is state 25, the goal state 62).
    ``obs_mode="onehot"``: ``Box(0, 1, (S,), float32)``, the one-hot vector of that index.
    ``obs_mode="pixels"``: ``Box(0, 1, (3, rows, cols), float32)``, channels first: walls, the agent's cell, the
    goal (:data:`PIXEL_CHANNELS`; the frozen cells are not drawn, as the index does not show them either).
    Every observation is exactly one state of the tabular model and back: :func:`observations_of_states` and
    :func:`state_of_observation` (also ``env.unwrapped.observation(s)`` and ``env.unwrapped.state_of(obs)``),
    so a deep agent's policy on these observations can be evaluated exactly with :mod:`safevar.exact`.

    ## Starting State
    Uniform over the cells marked ``S``, or, when none is marked, over every free cell but the goal (frozen cells
    included).

    ## Rewards
    ``N(0, frozen_std^2)`` on every transition that starts in a frozen cell, 0 elsewhere; ``goal_reward`` on the
    transition that enters the goal (it replaces the noise). In expectation both hallways pay 0.

    ## Episode End
    Termination: entering the goal. Truncation: after ``max_episode_steps`` (500 when made through
    ``gymnasium.make``), a time limit, not a terminal state.

    ## Information
    ``info`` holds ``"prob"`` (the probability of the transition taken) and ``"frozen"`` (whether it started in a
    frozen cell).

    ## Arguments
    ```python
    gymnasium.make("safevar/FourRooms-v0", layout=FOUR_ROOMS_FROZEN, slip=0.2, slip_mode="action",
                   frozen_std=8.0, goal_reward=50.0, obs_mode="index", render_mode=None,
                   max_episode_steps=500)
    ```
    ``layout`` is a name of ``MAPS`` (``"four-rooms"``, ``"bridge"``, ``"ledge"``) or an ASCII map: ``w`` or ``#``
    wall, ``f`` or ``F`` frozen, ``G`` goal (exactly one), ``S`` start cells (optional), space or ``.`` free; the
    border must be walls. A malformed map raises ``ValueError`` naming the row and column.

    The exact model is ``env.unwrapped.model``, a :class:`safevar.envs.TabularModel` with ``P[S, A, S']``,
    ``reward_mean``, ``reward_var``, ``terminal``, ``start`` and the map geometry.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}

    def __init__(
        self,
        layout: str = FOUR_ROOMS_FROZEN,
        slip: float = 0.2,
        slip_mode: str = "action",
        frozen_std: float = 8.0,
        goal_reward: float = 50.0,
        render_mode: str | None = None,
        obs_mode: str = "index",
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.model = build_model(layout, slip, slip_mode, frozen_std, goal_reward)
        self.layout, self.slip, self.slip_mode = layout, slip, slip_mode
        self.render_mode = render_mode
        self.obs_mode = obs_mode
        self.observation_space = observation_space_of(self.model, obs_mode)
        self._observations = None if obs_mode == "index" else observations_of_states(self.model, obs_mode)
        self.action_space = spaces.Discrete(4)
        sparse = self.model.sparse()
        self._next, self._cum = sparse.next_state, sparse.cum_prob
        self._mean, self._std = sparse.reward_mean, sparse.reward_std
        self._start_cum = sparse.start_cum
        self.s = 0
        self.last_action: int | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.s = int(np.searchsorted(self._start_cum, self.np_random.random(), side="right"))
        self.last_action = None
        return self.observation(self.s), {"prob": float(self.model.start[self.s])}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be in 0..3, got {action!r}")
        s, a = self.s, int(action)
        k = min(
            int(np.searchsorted(self._cum[s, a], self.np_random.random(), side="right")),
            self._cum.shape[2] - 1,
        )
        nxt = int(self._next[s, a, k])
        reward = float(self._mean[s, a, k])
        if self._std[s, a, k] > 0:
            reward += float(self._std[s, a, k] * self.np_random.standard_normal())
        self.s, self.last_action = nxt, a
        terminated = bool(self.model.terminal[nxt])
        info = {"prob": float(self.model.P[s, a, nxt]), "frozen": bool(self.model.frozen[s])}
        return self.observation(nxt), reward, terminated, False, info

    def observation(self, s: int):
        """What the env shows in state ``s`` (the index itself in ``"index"`` mode, else a fresh array)."""
        return int(s) if self._observations is None else self._observations[s].copy()

    def state_of(self, obs) -> int:
        """The state an observation shows (:func:`state_of_observation`)."""
        return state_of_observation(self.model, obs, self.obs_mode)

    def get_env_state(self) -> dict:
        """The agent's cell and last action (with the random generator, which :class:`safevar.deep.envs.Snapshot`
        saves itself, all there is to an episode in progress)."""
        return {"s": int(self.s), "last_action": self.last_action}

    def set_env_state(self, state: dict) -> None:
        if not 0 <= int(state["s"]) < self.model.n_states:
            raise ValueError(f"state {state['s']} outside 0..{self.model.n_states - 1}")
        self.s, self.last_action = int(state["s"]), state["last_action"]

    # -- rendering (numpy only, no pygame) -------------------------------------------------------------------
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='ansi' or 'rgb_array'")
            return None
        if self.render_mode == "ansi":
            return self._render_text()
        return self._render_rgb()

    def _render_text(self) -> str:
        m = self.model
        rows, cols = m.grid_shape
        chars = np.full((rows, cols), " ")
        chars[m.walls] = "w"
        for s, (i, j) in enumerate(m.cells):
            if m.frozen[s]:
                chars[i, j] = "f"
            if m.terminal[s]:
                chars[i, j] = "G"
        i, j = m.cells[self.s]
        chars[i, j] = "A"
        text = "\n".join("".join(r) for r in chars)
        if self.last_action is not None:
            text += f"\n  ({ACTION_NAMES[self.last_action]})"
        return text + "\n"

    def _render_rgb(self, cell: int = 16) -> np.ndarray:
        m = self.model
        rows, cols = m.grid_shape
        image = np.zeros((rows, cols, 3), dtype=np.uint8)
        image[:] = _COLOURS["free"]
        image[m.walls] = _COLOURS["wall"]
        for s, (i, j) in enumerate(m.cells):
            if m.frozen[s]:
                image[i, j] = _COLOURS["frozen"]
            if m.terminal[s]:
                image[i, j] = _COLOURS["goal"]
        image = np.repeat(np.repeat(image, cell, axis=0), cell, axis=1)
        i, j = m.cells[self.s]
        yy, xx = np.mgrid[0:cell, 0:cell]
        disc = (yy - cell / 2 + 0.5) ** 2 + (xx - cell / 2 + 0.5) ** 2 <= (cell * 0.35) ** 2
        block = image[i * cell : (i + 1) * cell, j * cell : (j + 1) * cell]
        block[disc] = _COLOURS["agent"]
        return image
