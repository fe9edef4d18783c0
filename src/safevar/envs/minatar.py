"""MinAtar (Young & Tian 2019) as Gymnasium environments, through MinAtar's own game code (``minatar.Environment``).

MinAtar ships a Gymnasium registration of its own, which does not work with Gymnasium 1.x; these classes wrap its
raw API instead and are registered by safevar as ``safevar/MinAtar-<Game>-v1`` (:data:`GAMES`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

# Gymnasium id suffix -> MinAtar's module name.
GAMES = {
    "Breakout": "breakout",
    "Asterix": "asterix",
    "Freeway": "freeway",
    "Seaquest": "seaquest",
    "SpaceInvaders": "space_invaders",
}
MAX_EPISODE_STEPS = 10_000  # a truncation the games do not have; see the class docstring
ACTION_LETTERS = ("n", "l", "u", "r", "d", "f")  # MinAtar's six actions: no-op, left, up, right, down, fire

# Channel colours of rgb_array rendering (an RGB triple per channel, the later channel drawn on top).
_PALETTE = np.array(
    [(230, 80, 60), (80, 160, 230), (240, 200, 60), (120, 200, 120), (200, 120, 220)]
    + [(180, 180, 180), (250, 150, 80), (90, 220, 220), (160, 110, 60), (255, 255, 255)],
    dtype=np.uint8,
)


class MinAtarEnv(gym.Env):
    """
    ## Description
    One of MinAtar's five games (Breakout, Asterix, Freeway, Seaquest, Space Invaders): miniature Atari games on a
    10 x 10 grid whose objects live in separate binary channels. The dynamics are MinAtar's own code.

    ## Action Space
    ``Discrete(n)`` over the game's *minimal action set* (MinAtar's ``minimal_action_set()``), in MinAtar's order of
    its six actions (no-op, left, up, right, down, fire): Breakout 3 (n, l, r), Asterix 5 (n, l, u, r, d),
    Freeway 3 (n, u, d), Seaquest 6 (all), Space Invaders 4 (n, l, r, f). ``env.unwrapped.action_names`` lists
    them. MinAtar's published agents use all six actions; the minimal set drops the duplicates.

    ## Observation Space
    ``Box(0, 1, (C, 10, 10), float32)``, channels first (MinAtar gives ``[10, 10, C]`` booleans): Breakout 4,
    Asterix 4, Freeway 7, Seaquest 10, Space Invaders 6 channels.

    ## Dynamics
    MinAtar's defaults: sticky actions with probability 0.1 (the previous action is repeated instead of the chosen
    one) and difficulty ramping (Asterix, Seaquest and Space Invaders speed up as the episode goes on). The
    previous action of the sticky rule is the no-op at the start of every episode (MinAtar carries it over from
    the previous episode), so that an episode depends only on the random stream.

    ## Rewards
    The game's: +1 per brick, treasure, crossing, enemy (Seaquest also pays for rescued divers when surfacing).

    ## Episode End
    Termination: the game's own (ball lost, collision, out of oxygen, aliens land; Freeway ends after 2,500
    frames). Truncation: after ``max_episode_steps`` = 10,000 steps (:data:`MAX_EPISODE_STEPS`, a safeguard:
    MinAtar's reference has none; a policy at the reference agents' level ends its episodes long before).

    ## Seeding
    ``reset(seed=s)`` seeds MinAtar's random stream (sticky actions and the games' own randomness share it) from
    Gymnasium's ``np_random``, so the same seed gives the same episodes. The first reset without a seed seeds it
    from fresh entropy, as Gymnasium does.

    ## State
    :meth:`get_env_state` / :meth:`set_env_state` read and write the whole game (its variables, the sticky last
    action and MinAtar's random stream) as plain tensors, numbers and lists, so that a checkpoint can hold it and a
    resumed run continues the same episode (:class:`safevar.deep.envs.Snapshot`).

    ## Arguments
    ```python
    gymnasium.make("safevar/MinAtar-Breakout-v1", sticky_action_prob=0.1, difficulty_ramping=True,
                   render_mode=None, max_episode_steps=10_000)
    ```
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        game: str = "breakout",
        sticky_action_prob: float = 0.1,
        difficulty_ramping: bool = True,
        render_mode: str | None = None,
    ) -> None:
        from minatar import Environment

        if game not in GAMES.values():
            raise ValueError(f"unknown MinAtar game {game!r}; known: {', '.join(GAMES.values())}")
        if not 0.0 <= sticky_action_prob <= 1.0:
            raise ValueError(f"sticky_action_prob must be in [0, 1], got {sticky_action_prob}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.game = Environment(
            game, sticky_action_prob=sticky_action_prob, difficulty_ramping=difficulty_ramping
        )
        self.render_mode = render_mode
        self.action_set = list(self.game.minimal_action_set())
        self.action_names = tuple(ACTION_LETTERS[a] for a in self.action_set)
        rows, cols, channels = self.game.state_shape()
        self.action_space = spaces.Discrete(len(self.action_set))
        self.observation_space = spaces.Box(0.0, 1.0, (channels, rows, cols), np.float32)
        self._seeded = False

    def _obs(self) -> np.ndarray:
        return np.ascontiguousarray(self.game.state().transpose(2, 0, 1), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or not self._seeded:
            # one stream for the sticky actions and the game, drawn from Gymnasium's seeded generator
            self.game.seed(int(self.np_random.integers(2**32 - 1)))
            self._seeded = True
        self.game.last_action = 0
        self.game.reset()
        return self._obs(), {}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be in 0..{self.action_space.n - 1}, got {action!r}")
        reward, terminal = self.game.act(self.action_set[int(action)])
        return self._obs(), float(reward), bool(terminal), False, {}

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        state = self.game.state()
        image = np.zeros((*state.shape[:2], 3), np.uint8)
        for c in range(state.shape[2]):
            image[state[:, :, c]] = _PALETTE[c % len(_PALETTE)]
        return np.repeat(np.repeat(image, 16, axis=0), 16, axis=1)

    # -- state for checkpoints -------------------------------------------------------------------------------
    def get_env_state(self) -> dict[str, Any]:
        """The game's variables, the sticky last action and the random stream, as checkpoint-safe values."""
        name, key, pos, has_gauss, cached = self.game.random.get_state()
        game_vars = {k: v for k, v in vars(self.game.env).items() if k != "random"}
        return {
            "game": self.game.env_name,
            "vars": _encode(game_vars),
            "last_action": int(self.game.last_action),
            "random": [name, _encode(key.astype(np.int64)), int(pos), int(has_gauss), float(cached)],
            "seeded": self._seeded,
        }

    def set_env_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`get_env_state` gave (of the same game)."""
        if state["game"] != self.game.env_name:
            raise ValueError(f"state of MinAtar {state['game']!r}, this env is {self.game.env_name!r}")
        name, key, pos, has_gauss, cached = state["random"]
        random = np.random.RandomState()
        random.set_state((name, _decode(key).astype(np.uint32), pos, has_gauss, cached))
        self.game.random = self.game.env.random = random
        for k, v in _decode(state["vars"]).items():
            setattr(self.game.env, k, v)
        self.game.last_action = state["last_action"]
        self._seeded = state["seeded"]


def _encode(value: Any) -> Any:
    """Plain Python/numpy values -> tensors, numbers, strings, lists and tagged dicts (``torch.load`` safe)."""
    import torch

    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, np.ndarray):
        return {"ndarray": torch.from_numpy(value.copy())}
    if isinstance(value, np.generic):
        return {"npscalar": torch.from_numpy(np.array(value))}
    if isinstance(value, list):
        return [_encode(v) for v in value]
    if isinstance(value, tuple):
        return {"tuple": [_encode(v) for v in value]}
    if isinstance(value, dict):
        return {"dict": {str(k): _encode(v) for k, v in value.items()}}
    raise TypeError(f"cannot store a {type(value).__name__} in an env state")


def _decode(value: Any) -> Any:
    if isinstance(value, list):
        return [_decode(v) for v in value]
    if not isinstance(value, dict):
        return value
    ((tag, inner),) = value.items()
    if tag == "ndarray":
        return inner.numpy().copy()
    if tag == "npscalar":
        return inner.numpy()[()]
    if tag == "tuple":
        return tuple(_decode(v) for v in inner)
    return {k: _decode(v) for k, v in inner.items()}
