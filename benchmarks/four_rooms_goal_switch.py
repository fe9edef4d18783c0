"""Four Rooms whose goal moves once during training: the Option-Critic's transfer test (Bacon et al. 2017, Fig. 4),
for issue 25's "a task where options help".

The paper's map (``safevar.envs.four_rooms.FOUR_ROOMS_FROZEN``: the frozen diamond, the goal in the east hallway)
until each env has taken ``switch_after`` steps; from its next episode on, the goal is another cell, everything else
unchanged: ``FourRoomsGoalSwitch-v0`` moves it into the lower-left room (row 9, column 2), two rooms away from the
route that was learnt; ``FourRoomsGoalSwitchNear-v0`` into the lower-right room (row 10, column 10), next to the
old goal's hallway, as the Option-Critic paper moved it to a random cell of that room. The observation (``onehot``: the agent's cell only)
does not show the goal, so an agent has to find the new one by acting: options that learnt to reach the hallways
should make that search shorter than one flat policy does. The free cells, and so the observations, are the same
on both maps. A user's environment through safevar's ``module:Env-v0`` ids, so run with ``benchmarks`` on the path:

    PYTHONPATH=src:benchmarks safevar train deep-safe-oc --env four_rooms_goal_switch:FourRoomsGoalSwitch-v0 ...

``switch_after`` (default 12,500: the switch at 100k summed steps with ``--num-envs 8``) is counted per env, in its
own steps; the step count and which goal is live are part of the env's state (``get_env_state``), so a resumed run
switches where the uninterrupted one would. Commands and results: ``results/deep_safe_oc/four_rooms_goal_switch/``;
the comparison of the runs: ``goal_switch_table.py``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from safevar.envs.four_rooms import FOUR_ROOMS_FROZEN, FourRoomsEnv

MOVED_GOALS = {"near": (10, 10), "far": (9, 2)}  # row, column: the lower-right room, the lower-left room


def moved_goal_layout(cell: tuple[int, int]) -> str:
    """The paper's map with its goal moved to ``cell`` (a plain free cell)."""
    out = [row.replace("G", " ") for row in FOUR_ROOMS_FROZEN.split("\n")]
    i, j = cell
    if not (0 <= i < len(out) and 0 <= j < len(out[i])) or out[i][j] != " ":
        raise ValueError(f"the moved goal must be on a plain free cell of the map, not row {i}, column {j}")
    out[i] = out[i][:j] + "G" + out[i][j + 1 :]
    return "\n".join(out)


class FourRoomsGoalSwitch(gym.Env):
    """Two :class:`safevar.envs.four_rooms.FourRoomsEnv` (the paper's map, and the map with the goal at
    ``moved_goal``, a key of :data:`MOVED_GOALS` or a (row, column)) behind one env:
    the first until the first reset after ``switch_after`` steps of this env, then the second
    (``switch_after=0``: the moved goal from the start). Both draw from this env's random generator, the one that
    safevar's snapshots save. Not itself a ``FourRoomsEnv``, so safevar's exact evaluation of Four Rooms runs (one
    map, one goal) leaves these runs alone."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        switch_after: int = 12_500,
        moved_goal: str | tuple[int, int] = "far",
        obs_mode: str = "onehot",
        **kwargs,
    ) -> None:
        if "layout" in kwargs:
            raise ValueError("FourRoomsGoalSwitch has its own two maps; it takes no layout")
        if obs_mode == "pixels":
            raise ValueError(
                "FourRoomsGoalSwitch: pixel observations would show the goal; use onehot or index"
            )
        if int(switch_after) < 0:
            raise ValueError(f"switch_after must be >= 0, got {switch_after}")
        cell = MOVED_GOALS[moved_goal] if isinstance(moved_goal, str) else tuple(moved_goal)
        self.moved_layout = moved_goal_layout(cell)
        self.maps = (
            FourRoomsEnv(layout=FOUR_ROOMS_FROZEN, obs_mode=obs_mode, **kwargs),
            FourRoomsEnv(layout=self.moved_layout, obs_mode=obs_mode, **kwargs),
        )
        if not np.array_equal(self.maps[0].model.cells, self.maps[1].model.cells):
            raise ValueError("the two maps must have the same free cells (the same observations)")
        self.observation_space, self.action_space = self.maps[0].observation_space, self.maps[0].action_space
        self.switch_after, self.steps_taken, self.switched = int(switch_after), 0, False

    @property
    def live(self) -> FourRoomsEnv:
        """The map in use, drawing from this env's generator."""
        env = self.maps[int(self.switched)]
        env.np_random = self.np_random
        return env

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if not self.switched and self.steps_taken >= self.switch_after:
            self.switched = True
        obs, info = self.live.reset(options=options)
        return obs, {**info, "goal_switched": self.switched}

    def step(self, action):
        self.steps_taken += 1
        obs, reward, terminated, truncated, info = self.live.step(action)
        return obs, reward, terminated, truncated, {**info, "goal_switched": self.switched}

    def get_env_state(self) -> dict:
        return {**self.live.get_env_state(), "steps_taken": self.steps_taken, "switched": self.switched}

    def set_env_state(self, state: dict) -> None:
        self.switched, self.steps_taken = bool(state["switched"]), int(state["steps_taken"])
        self.live.set_env_state(state)


gym.register("FourRoomsGoalSwitch-v0", entry_point=FourRoomsGoalSwitch, max_episode_steps=500)
gym.register(
    "FourRoomsGoalSwitchNear-v0",
    entry_point=FourRoomsGoalSwitch,
    max_episode_steps=500,
    kwargs={"moved_goal": "near"},
)
