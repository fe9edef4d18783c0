"""Environment wrappers of the deep agents' configs: Gaussian action noise injected in the environment.

MVPI's MuJoCo protocol (Zhang, Liu and Whiteson 2021) adds ``N(0, 0.1^2)`` to every action inside the environment,
so that even a deterministic policy meets a stochastic task. :func:`with_action_noise` gives the env to make:
the id unchanged when the noise is 0 (so the default run is untouched), otherwise the id's registered spec with
:class:`ActionNoise` appended to its ``additional_wrappers``, which ``gymnasium.make`` applies (outside the time
limit) and which travels to subprocess envs with the spec.
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec, WrapperSpec

from safevar.envs.making import import_env_module


class ActionNoise(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Adds ``N(0, std^2)`` to every component of the action, then clips it to the action space.

    The noise is drawn from the wrapped env's own generator (``env.np_random``), so it is seeded by
    ``reset(seed=...)`` with the env (trial k's env i: ``seed_k + i``), is independent across trials, and is
    saved and restored with the env's state by :class:`safevar.deep.envs.Snapshot`.
    """

    def __init__(self, env: gym.Env, std: float) -> None:
        if not isinstance(std, int | float) or not math.isfinite(std) or std < 0:
            raise ValueError(f"action noise std must be a finite number >= 0, got {std!r}")
        if not isinstance(env.action_space, gym.spaces.Box):
            name = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
            raise ValueError(
                f"action_noise needs a Box action space; {name} has {type(env.action_space).__name__}"
            )
        gym.utils.RecordConstructorArgs.__init__(self, std=std)
        gym.ActionWrapper.__init__(self, env)
        self.std = float(std)

    def action(self, action):
        space = self.action_space
        noisy = np.asarray(action, dtype=np.float64) + self.std * self.np_random.standard_normal(space.shape)
        return np.clip(noisy, space.low, space.high).astype(space.dtype)


def with_action_noise(env_id: str, std: float) -> str | EnvSpec:
    """What to pass to ``gymnasium.make``: ``env_id`` itself when ``std`` is 0, else its spec with
    :class:`ActionNoise` (``std``) as one more wrapper. An unknown id is a ``ValueError``."""
    if std == 0:
        return env_id
    name = env_id.rpartition(":")[2]  # "module:Env-v0", as gymnasium.make accepts: import, then look up
    try:
        import_env_module(env_id)
        spec = gym.spec(name)
    except gym.error.Error as exc:
        raise ValueError(f"cannot make environment {env_id!r}: {exc}") from None
    noise = WrapperSpec("ActionNoise", f"{__name__}:ActionNoise", {"std": float(std)})
    return dataclasses.replace(spec, additional_wrappers=(*spec.additional_wrappers, noise))
