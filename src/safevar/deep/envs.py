"""Gymnasium vector environments for deep agents, and snapshots of their state for exact resume.

A batch of K trials with E envs each steps one vector env of ``K * E`` envs: envs ``k * E .. k * E + E - 1``
belong to trial k and are seeded ``seed_k + i`` (:func:`trial_seeds`), as a single trial seeds its own envs.

A snapshot (:class:`Snapshot`) holds the state of one env: MuJoCo environments (qpos, qvel, act, ctrl, warm start,
time), environments whose unwrapped ``state`` attribute is an array (classic control), environments that give their
own state through ``get_env_state()`` / ``set_env_state(state)`` (safevar's MinAtar games and Four Rooms) and ALE
games made by :func:`make_env` (the emulator's state with its random stream, the sticky-action wrapper, the
max-pooling buffers of ``AtariPreprocessing`` and the ``FrameStackObservation`` queue) are restored exactly, with
their random generator and time-limit counter; any other environment cannot be restored and restarts.

:func:`make_env` turns an ``ALE/<Game>-v5`` id into the usual Atari pipeline (:data:`ATARI`): the emulator at
``frameskip=1``, v5's sticky actions (0.25 on every emulator frame; done by Gymnasium's ``StickyAction``, since
the emulator's cloned state leaves out the action its own sticky rule repeats; the one difference: right after a
reset nothing is repeated, where the emulator may repeat a no-op), ``AtariPreprocessing`` doing the frame skip once
(4 frames, max-pooled over the last two), up to 30 random no-ops at reset, grey 84 x 84 frames, no terminal on life
loss, then ``FrameStackObservation(4)``: observations ``uint8 [4, 84, 84]`` (a torso scales them by 1/255). v5's
own truncation, 108,000 frames (27,000 agent steps), stays; ``max_episode_steps`` counts agent steps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from safevar.envs.making import make

# The Atari pipeline of make_env for ALE ids: Mnih et al. 2015's frame skip, no-op starts, grey 84 x 84 frames and
# frame stack, with Machado et al. 2018's sticky actions and no end of episode at a lost life (CleanRL's and SB3's
# Atari wrappers end episodes there for training; here an episode is the game).
ATARI = {
    "preprocessing": {
        "noop_max": 30,
        "frame_skip": 4,
        "screen_size": 84,
        "terminal_on_life_loss": False,
        "grayscale_obs": True,
        "scale_obs": False,
    },
    "frame_stack": 4,
    "sticky_actions": 0.25,  # per emulator frame: v5's repeat_action_probability
}


class Snapshot(gym.Wrapper):
    """Reads and writes the state of the wrapped env, so that a resumed run continues the same episodes."""

    def _wrapper(self, cls: type) -> Any:
        env = self.env
        while isinstance(env, gym.Wrapper):
            if isinstance(env, cls):
                return env
            env = env.env
        return None

    def _time_limit(self) -> gym.wrappers.TimeLimit | None:
        return self._wrapper(gym.wrappers.TimeLimit)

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
        elif callable(getattr(base, "get_env_state", None)):  # and set_env_state: safevar's own envs
            out["kind"] = "env_state"
            out["state"] = base.get_env_state()
        elif hasattr(base, "ale") and hasattr(base.ale, "cloneState"):
            out["kind"] = "ale"
            out.update(self._ale_state(base))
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
        elif snap["kind"] == "env_state":
            base.set_env_state(snap["state"])
        elif snap["kind"] == "ale":
            self._set_ale_state(base, snap)
        else:
            base.state = snap["state"].numpy().copy()
        return True

    def _ale_state(self, base: Any) -> dict[str, Any]:
        """The emulator (with its random stream) and the preprocessing and frame-stack buffers."""
        out: dict[str, Any] = {"ale": _bytes_tensor(base.ale.cloneState(include_rng=True).serialize())}
        sticky = self._wrapper(gym.wrappers.StickyAction)
        if sticky is not None:
            last = sticky.last_action
            out["sticky"] = [None if last is None else int(last), bool(sticky.is_sticky_actions)]
            out["sticky"] += [int(sticky.num_repeats), int(sticky.repeats_taken)]
        prep = self._wrapper(gym.wrappers.AtariPreprocessing)
        if prep is not None:
            out["obs_buffer"] = [torch.from_numpy(b.copy()) for b in prep.obs_buffer]
            out["lives"], out["game_over"] = int(prep.lives), bool(prep.game_over)
        stack = self._wrapper(gym.wrappers.FrameStackObservation)
        if stack is not None:
            out["obs_queue"] = [torch.from_numpy(np.array(o)) for o in stack.obs_queue]
            out["padding_value"] = torch.from_numpy(np.array(stack.padding_value))
        return out

    def _set_ale_state(self, base: Any, snap: dict[str, Any]) -> None:
        from ale_py import ALEState

        base.ale.restoreState(ALEState(snap["ale"].numpy().tobytes()))
        sticky = self._wrapper(gym.wrappers.StickyAction)
        if sticky is not None:
            last, is_sticky, repeats, taken = snap["sticky"]
            sticky.last_action, sticky.is_sticky_actions = last, is_sticky
            sticky.num_repeats, sticky.repeats_taken = repeats, taken
        prep = self._wrapper(gym.wrappers.AtariPreprocessing)
        if prep is not None:
            for buffer, saved in zip(prep.obs_buffer, snap["obs_buffer"], strict=True):
                buffer[...] = saved.numpy()
            prep.lives, prep.game_over = snap["lives"], snap["game_over"]
        stack = self._wrapper(gym.wrappers.FrameStackObservation)
        if stack is not None:
            stack.obs_queue.clear()
            stack.obs_queue.extend(o.numpy().copy() for o in snap["obs_queue"])
            stack.padding_value = snap["padding_value"].numpy().copy()


def _bytes_tensor(data: bytes) -> torch.Tensor:
    return torch.frombuffer(bytearray(data), dtype=torch.uint8).clone()


def is_ale_id(env_id: str | gym.envs.registration.EnvSpec) -> bool:
    """Whether ``env_id`` (an id, or a spec such as :func:`safevar.deep.wrappers.with_action_noise` gives) is an
    ALE game."""
    name = env_id if isinstance(env_id, str) else env_id.id
    return name.startswith("ALE/")


def make_env(
    env_id: str | gym.envs.registration.EnvSpec,
    max_episode_steps: int = 0,
    env_kwargs: dict[str, Any] | None = None,
) -> gym.Env:
    """``gym.make(env_id, **env_kwargs)`` wrapped in :class:`Snapshot`; an ALE id gets the Atari pipeline
    (:data:`ATARI`)."""
    kwargs: dict[str, Any] = {"disable_env_checker": True, **(env_kwargs or {})}
    if is_ale_id(env_id):
        return Snapshot(_make_atari(env_id, max_episode_steps, kwargs))
    if max_episode_steps:
        kwargs["max_episode_steps"] = max_episode_steps
    return Snapshot(make(env_id, **kwargs))


def _make_atari(env_id: str, max_episode_steps: int, kwargs: dict[str, Any]) -> gym.Env:
    try:
        import ale_py
    except ImportError:  # pragma: no cover - ale-py is in the deep extra
        raise ValueError(f"{env_id} needs ale-py: pip install 'safevar[deep]'") from None
    gym.register_envs(ale_py)
    # The frame skip happens once, in AtariPreprocessing, which reads the grey screen itself: the base env's own
    # observation is unused, and grey is the cheaper one to render (8% of the step time measured here). The sticky
    # actions are Gymnasium's StickyAction on every emulator frame instead of the emulator's own, because the
    # emulator's cloned state leaves out the previous action that its sticky rule repeats (a restored game then
    # diverged in 2 of 16 measured cases); the wrapper's state and random stream go into the snapshot.
    sticky = float(kwargs.pop("repeat_action_probability", ATARI["sticky_actions"]))
    env = gym.make(env_id, frameskip=1, obs_type="grayscale", repeat_action_probability=0.0, **kwargs)
    env = gym.wrappers.StickyAction(env, sticky)
    env = gym.wrappers.AtariPreprocessing(env, **ATARI["preprocessing"])
    env = gym.wrappers.FrameStackObservation(env, ATARI["frame_stack"])
    if max_episode_steps:  # in agent steps, outside the frame skip
        env = gym.wrappers.TimeLimit(env, max_episode_steps)
    return env


def _env_factory(
    env_id: str, max_episode_steps: int, env_kwargs: dict[str, Any] | None = None
) -> Callable[[], gym.Env]:
    return lambda: make_env(env_id, max_episode_steps, env_kwargs)


def make_vector_env(
    env_id: str,
    num_envs: int,
    *,
    max_episode_steps: int = 0,
    async_envs: bool = False,
    agent: str = "Safe PPO",
    discrete_actions: bool = False,
    env_kwargs: dict[str, Any] | None = None,
) -> gym.vector.VectorEnv:
    """``num_envs`` copies of ``env_id`` made with ``env_kwargs`` (same-step autoreset); a non-Box observation space
    is an error, and so is a non-Box action space unless ``discrete_actions`` (then a ``Discrete`` one is accepted
    too)."""
    fns = [_env_factory(env_id, max_episode_steps, env_kwargs) for _ in range(num_envs)]
    cls = gym.vector.AsyncVectorEnv if async_envs else gym.vector.SyncVectorEnv
    try:
        envs = cls(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    except gym.error.Error as exc:
        raise ValueError(f"cannot make environment {env_id!r}: {exc}") from None
    allowed = (gym.spaces.Box, gym.spaces.Discrete) if discrete_actions else (gym.spaces.Box,)
    if not isinstance(envs.single_action_space, allowed):
        envs.close()
        needs = "Box or Discrete" if discrete_actions else "Box"
        raise ValueError(
            f"{env_id} has a {type(envs.single_action_space).__name__} action space; {agent} needs {needs}"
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
