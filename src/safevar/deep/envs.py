"""Gymnasium vector environments for deep agents, and snapshots of their state for exact resume.

A batch of K trials with E envs each steps one vector env of ``K * E`` envs: envs ``k * E .. k * E + E - 1``
belong to trial k and are seeded ``seed_k + i`` (:func:`trial_seeds`), as a single trial seeds its own envs.

A snapshot (:class:`Snapshot`) holds the state of one env: MuJoCo environments (qpos, qvel, act, ctrl, warm start,
time) and environments whose unwrapped ``state`` attribute is an array (classic control) are restored exactly,
with their random generator and time-limit counter; any other environment cannot be restored and restarts.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch


class Snapshot(gym.Wrapper):
    """Reads and writes the state of the wrapped env, so that a resumed run continues the same episodes."""

    def _time_limit(self) -> gym.wrappers.TimeLimit | None:
        env = self.env
        while isinstance(env, gym.Wrapper):
            if isinstance(env, gym.wrappers.TimeLimit):
                return env
            env = env.env
        return None

    def get_snapshot(self) -> dict[str, Any]:
        base = self.env.unwrapped
        out: dict[str, Any] = {"np_random": base.np_random.bit_generator.state, "kind": "none"}
        limit = self._time_limit()
        if limit is not None:
            out["elapsed_steps"] = int(limit._elapsed_steps or 0)
        data = getattr(base, "data", None)
        if data is not None and hasattr(data, "qpos"):
            out["kind"] = "mujoco"
            for name in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart"):
                out[name] = torch.from_numpy(np.array(getattr(data, name), np.float64))
            out["time"] = float(data.time)
        elif isinstance(getattr(base, "state", None), np.ndarray | tuple | list):
            out["kind"] = "state"
            out["state"] = torch.from_numpy(np.array(base.state, np.float64))
        return out

    def set_snapshot(self, snap: dict[str, Any]) -> bool:
        """Restore a snapshot; False if this env's state cannot be restored (it then starts afresh)."""
        base = self.env.unwrapped
        if snap["kind"] == "none":
            return False
        base.np_random.bit_generator.state = snap["np_random"]
        limit = self._time_limit()
        if limit is not None and "elapsed_steps" in snap:
            limit._elapsed_steps = snap["elapsed_steps"]
        if snap["kind"] == "mujoco":
            for name in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart"):
                getattr(base.data, name)[:] = snap[name].numpy()
            base.data.time = snap["time"]
        else:
            base.state = snap["state"].numpy().copy()
        return True


def make_env(env_id: str, max_episode_steps: int = 0) -> gym.Env:
    kwargs: dict[str, Any] = {"disable_env_checker": True}
    if max_episode_steps:
        kwargs["max_episode_steps"] = max_episode_steps
    return Snapshot(gym.make(env_id, **kwargs))


def _env_factory(env_id: str, max_episode_steps: int) -> Callable[[], gym.Env]:
    return lambda: make_env(env_id, max_episode_steps)


def make_vector_env(
    env_id: str,
    num_envs: int,
    *,
    max_episode_steps: int = 0,
    async_envs: bool = False,
    agent: str = "Safe PPO",
) -> gym.vector.VectorEnv:
    """``num_envs`` copies of ``env_id`` (same-step autoreset); a non-Box action or observation space is an error."""
    fns = [_env_factory(env_id, max_episode_steps) for _ in range(num_envs)]
    cls = gym.vector.AsyncVectorEnv if async_envs else gym.vector.SyncVectorEnv
    try:
        envs = cls(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    except gym.error.Error as exc:
        raise ValueError(f"cannot make environment {env_id!r}: {exc}") from None
    if not isinstance(envs.single_action_space, gym.spaces.Box):
        envs.close()
        raise ValueError(
            f"{env_id} has a {type(envs.single_action_space).__name__} action space; {agent} needs Box"
        )
    if not isinstance(envs.single_observation_space, gym.spaces.Box):
        envs.close()
        raise ValueError(f"{env_id} has a non-Box observation space; {agent} needs a flat Box")
    return envs


def trial_seeds(seeds: Sequence[int], envs_per_trial: int) -> list[int]:
    """Env seeds of a batch: trial k's env i gets ``seeds[k] + i``."""
    return [int(seed) + i for seed in seeds for i in range(envs_per_trial)]


def call_each(envs: gym.vector.VectorEnv, name: str, per_env: Sequence[Any]) -> list[Any]:
    """``envs.call`` with a different argument for each sub-env (Sync: directly; Async: through the pipes)."""
    if isinstance(envs, gym.vector.SyncVectorEnv):
        return [env.get_wrapper_attr(name)(arg_) for env, arg_ in zip(envs.envs, per_env, strict=True)]
    for pipe, arg_ in zip(envs.parent_pipes, per_env, strict=True):
        pipe.send(("_call", (name, (arg_,), {})))
    results, successes = zip(*[pipe.recv() for pipe in envs.parent_pipes], strict=True)
    envs._raise_if_errors(successes)
    return list(results)


def get_snapshots(envs: gym.vector.VectorEnv) -> list[dict[str, Any]]:
    return list(envs.call("get_snapshot"))


def set_snapshots(envs: gym.vector.VectorEnv, snapshots: Sequence[dict[str, Any]]) -> list[bool]:
    """Restore every sub-env; each entry says whether that env's state was restored exactly."""
    if len(snapshots) != envs.num_envs:
        raise ValueError(f"checkpoint has {len(snapshots)} env states, the config makes {envs.num_envs} envs")
    return call_each(envs, "set_snapshot", snapshots)
