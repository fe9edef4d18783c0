"""Evaluation of a saved deep policy: raw returns of fresh episodes, each env counting only its own quota."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np


def episode_quotas(episodes: int, num_envs: int) -> np.ndarray:
    """``episodes`` split as evenly as possible over ``min(num_envs, episodes)`` envs."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    n = min(num_envs, episodes)
    return np.full(n, episodes // n) + (np.arange(n) < episodes % n)


def fresh_episode_returns(
    envs: gym.vector.VectorEnv,
    act: Callable[[np.ndarray, np.random.Generator], np.ndarray],
    quota: np.ndarray,
    seed: int,
    observe: Callable[[np.ndarray, np.ndarray], None] | None = None,
) -> np.ndarray:
    """Raw (undiscounted) returns of ``quota[i]`` episodes in env i, acting with ``act(raw_obs, rng)``.

    Each env counts only its own quota, so short episodes are not over-represented; actions are clipped to the
    action space. Envs are reset with ``seed`` and the noise generator is ``default_rng(seed)``. ``observe``, if
    given, gets every step's raw observations (those the step starts from) and a mask of the envs whose episode
    counts.
    """
    rng = np.random.default_rng(seed)
    low, high = envs.single_action_space.low, envs.single_action_space.high
    returns: list[float] = []
    counts = np.zeros(len(quota), np.int64)
    running = np.zeros(len(quota))
    obs, _ = envs.reset(seed=seed)
    while (counts < quota).any():
        if observe is not None:
            observe(obs, counts < quota)
        obs, reward, terminated, truncated, _ = envs.step(np.clip(act(obs, rng), low, high))
        running += reward
        for i in np.flatnonzero(terminated | truncated):
            if counts[i] < quota[i]:
                returns.append(float(running[i]))
                counts[i] += 1
            running[i] = 0.0
    return np.asarray(returns)
