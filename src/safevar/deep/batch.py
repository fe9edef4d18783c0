"""The batch driver every batched deep agent shares: running K trials as pipelined groups, saving and resuming them.

:func:`train_batch` is an agent's ``train_batch``: it checks that the configs of a batch differ only in ``psi`` and
``seed`` (:func:`check_batch`) and that every trial has its own run folder, loads the checkpoints to resume (each
config must equal its checkpoint's; :func:`load_for_resume`), brings lagging trials up to the others
(:func:`catch_up`), builds the groups and runs them (:func:`run_pipelined`) and returns each trial's
:class:`TrialResult`. What every agent keeps per trial beside its networks (random streams, normalisers, episode
counters, episodes, metrics) and its checkpoint layout are :class:`Trials`; one group's vector env, run folders,
metrics rows, TensorBoard scalars and checkpoint writes, and the restore of the envs' snapshots (:func:`restore`),
are :class:`TrialGroup`. An agent subclasses these two with only what differs: how to build its state, one rollout,
one update, what else a checkpoint holds.

An agent splits its K trials into groups (each group: one vector env, one set of batched networks) that implement
:class:`Group`; :func:`run_pipelined` steps one group's envs in the main thread while the previous group learns in a
worker thread (torch and MuJoCo release the GIL), and writes checkpoints only when every group has reached the same
iteration, so that a batch is always saved as a whole. Groups never share state, so the schedule changes the
wall-clock time and never the numbers. :func:`catch_up` repairs the one inconsistency a kill can leave: a batch
whose trial checkpoints were written at two iterations (killed between two trials' writes).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from safevar.config import check, config_from_dict, config_to_dict, psi_text
from safevar.deep.checkpoint import CHECKPOINT_NAME, TrialFolder
from safevar.deep.envs import get_snapshots, set_snapshots, trial_seeds
from safevar.deep.normalise import RunningMeanStd, normalise_obs
from safevar.finite import NonFiniteError, first_non_finite


class Group(Protocol):
    iteration: int  # iterations this group has finished
    done_this_call: int  # of which in this call

    @property
    def steps_per_iteration(self) -> int: ...

    def rollout(self) -> Any:
        """Step the group's envs for one rollout (main thread)."""

    def learn(self, rollout: Any) -> Any:
        """Advantages and update of one rollout (worker thread: touch nothing but this group)."""

    def finish(self, rollout: Any, learned: Any) -> list[Callable[[], None]] | None:
        """Count the iteration, record its metrics; if a checkpoint is due, take it now and return its writers."""


def check_batch(configs: Sequence[Any], varying: Sequence[str] = ("psi", "seed")) -> None:
    """Configs of one batch may differ only in the ``varying`` fields (one-line ValueError otherwise)."""
    check(len(configs) >= 1, "a batch needs at least one config")
    blank = {name: getattr(configs[0], name) for name in varying}
    shared = [dataclasses.replace(c, **blank) for c in configs]
    for same in shared:
        if same != shared[0]:
            fields = [
                f.name
                for f in dataclasses.fields(same)
                if getattr(same, f.name) != getattr(shared[0], f.name)
            ]
            raise ValueError(
                f"configs of one batch may differ only in {' and '.join(varying)}, not in {', '.join(fields)}"
            )


def check_run_dirs(run_dirs: Sequence[str | Path] | None, trials: int) -> list[Path] | None:
    if run_dirs is None:
        return None
    paths = [Path(d) for d in run_dirs]
    check(len(paths) == trials, f"{trials} configs need {trials} run_dirs, got {len(paths)}")
    check(len(set(paths)) == len(paths), "every trial of a batch needs its own run_dir")
    return paths


def split(trials: int, groups: int) -> list[slice]:
    """Contiguous, nearly equal slices of ``range(trials)``, at most ``groups`` of them."""
    bounds = np.linspace(0, trials, min(groups, trials) + 1).round().astype(int)
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def run_pipelined(
    groups: Sequence[Group],
    *,
    end: int,
    max_iterations: int | None,
    progress: bool | Callable[[int], None],
    total_steps: int,
    initial_steps: int,
) -> None:
    """Advance every group to iteration ``end`` (or by ``max_iterations`` in this call), pipelined.

    Round robin: the group furthest behind (and not the one learning) rolls out in the main thread while the worker
    learns from the previous rollout; then the main thread waits for the worker and records that iteration.
    ``progress`` is True for a tqdm bar over ``total_steps`` or a callable that gets each iteration's steps.
    """
    bar = None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=total_steps, initial=initial_steps, unit="step", disable=None)  # on a terminal only
    report = progress if callable(progress) else None
    pending: dict[int, tuple[int, list[Callable[[], None]]]] = {}

    def wanted(group: Group) -> bool:
        return group.iteration < end and (max_iterations is None or group.done_this_call < max_iterations)

    learning: tuple[int, Any, Any] | None = None  # (group index, future, rollout)
    with ThreadPoolExecutor(max_workers=1) as worker:
        try:
            while True:
                ready = [
                    g
                    for g, group in enumerate(groups)
                    if wanted(group) and (learning is None or g != learning[0])
                ]
                if not ready and learning is None:
                    break
                g = min(ready, key=lambda i: groups[i].iteration) if ready else None
                rollout = groups[g].rollout() if g is not None else None
                if learning is not None:
                    done, future, done_rollout = learning
                    learning = None
                    writers = groups[done].finish(done_rollout, future.result())
                    if writers is not None:
                        pending[done] = (groups[done].iteration, writers)
                    if len(pending) == len(groups) and len({it for it, _ in pending.values()}) == 1:
                        for _, group_writers in pending.values():  # the whole batch at one iteration
                            for write in group_writers:
                                write()
                        pending.clear()
                    if bar is not None:
                        bar.update(groups[done].steps_per_iteration)
                    if report is not None:
                        report(groups[done].steps_per_iteration)
                if g is not None:
                    learning = (g, worker.submit(groups[g].learn, rollout), rollout)
        finally:
            if learning is not None:
                learning[1].cancel()
            if bar is not None:
                bar.close()


def catch_up(
    ckpts: list[dict[str, Any]],
    advance: Callable[[list[int], int], None],
    reload: Callable[[int], dict[str, Any]],
) -> list[dict[str, Any]]:
    """Bring trials whose checkpoint lags the others' iteration up to it.

    ``advance(trials, iteration)`` trains those trials from their checkpoints up to ``iteration`` and writes their
    checkpoints; ``reload(k)`` reads trial k's checkpoint again. Trials are independent, so this gives the numbers
    an uninterrupted batch would have given.
    """
    while len({int(c["iteration"]) for c in ckpts}) > 1:
        iterations = [int(c["iteration"]) for c in ckpts]
        low = min(iterations)
        lagging = [k for k, i in enumerate(iterations) if i == low]
        advance(lagging, min(i for i in iterations if i > low))
        for k in lagging:
            ckpts[k] = reload(k)
    return ckpts


# ----------------------------------------------------------------------------------------------- the driver
SCORE_WINDOW = 100  # the score is the mean return of the last 100 training episodes


@dataclasses.dataclass
class TrialResult:
    """What an agent's ``train`` returns: metrics per iteration, every training episode, the final parameters."""

    config: Any
    metrics: dict[str, np.ndarray]
    episode_returns: np.ndarray
    episode_lengths: np.ndarray
    episode_steps: np.ndarray  # global step at which each episode ended
    parameters: dict[str, Any]
    run_dir: Path | None

    @property
    def final_score(self) -> float:
        """Mean raw return of the last 100 training episodes (NaN if no episode ended)."""
        tail = self.episode_returns[-SCORE_WINDOW:]
        return float(np.mean(tail)) if tail.size else float("nan")


class Trials:
    """What every agent keeps for its K trials beside its networks: per-trial random streams (one for acting, one
    for the minibatch order, both spawned from ``numpy.random.SeedSequence(seed)``), observation and return
    normalisers, per-env episode counters, the episodes and metrics so far, the iteration and step counters; and
    the bookkeeping of every env step of a rollout (:meth:`step`, :meth:`normalise_reward`, :meth:`final_obs`,
    :meth:`end_episodes`).

    An agent subclasses it with its networks and says what else a checkpoint holds: :meth:`save` / :meth:`load`
    (networks, optimiser, anything of its own), :meth:`parameters` (the :class:`TrialResult`'s), the per-env arrays
    of :data:`PER_ENV` and the class attributes that name its checkpoint format.
    """

    FORMAT: str  # the checkpoint's format tag
    VERSION: int  # the checkpoint version written (and the only one resumed)
    RESULT: type[TrialResult] = TrialResult
    RNG_KEYS = ("action_rng", "minibatch_rng")  # the checkpoint's names of the two random streams
    PER_ENV = ("discounted_return", "episode_return", "episode_length")  # [K, E] arrays saved per trial

    def __init__(
        self, configs: list[Any], obs_shape: tuple[int, ...], norm_obs: bool, metric_names: Sequence[str]
    ) -> None:
        config = configs[0]
        self.configs, self.k, self.e = configs, len(configs), config.num_envs
        self.metric_names = tuple(metric_names)
        self.action_rngs, self.minibatch_rngs = [], []
        for c in configs:
            action_seed, minibatch_seed = np.random.SeedSequence(c.seed).spawn(2)
            self.action_rngs.append(np.random.default_rng(action_seed))
            self.minibatch_rngs.append(np.random.default_rng(minibatch_seed))
        self.obs_rms = RunningMeanStd(self.k, obs_shape) if norm_obs else None
        self.return_rms = RunningMeanStd(self.k, ()) if config.norm_reward else None
        self.discounted_return = np.zeros((self.k, self.e))
        self.episode_return = np.zeros((self.k, self.e))
        self.episode_length = np.zeros((self.k, self.e), np.int64)
        self.episodes: list[list[tuple[int, float, int]]] = [
            [] for _ in configs
        ]  # (step, raw return, length)
        self.metrics: list[list[list[float]]] = [[] for _ in configs]
        self.iteration = 0
        self.global_step = 0
        self.obs_raw = np.zeros((self.k, self.e, *obs_shape))

    # ------------------------------------------------------------------------- the rollout's bookkeeping
    def step(self, envs: Any, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        """Step ``envs`` (all ``K * E`` of them) with ``actions``; count the steps and each episode's raw return and
        length; update the observation statistics with the new observations.

        Returns ``raw_next [K, E, *obs]``, ``reward [K, E]`` (times ``reward_scale``), ``terminated``,
        ``truncated`` and ``done`` (``[K, E]``) and the envs' ``info``.
        """
        config = self.configs[0]
        raw_next, reward, terminated, truncated, info = envs.step(actions)
        raw_next = raw_next.reshape(self.obs_raw.shape)
        reward = reward.reshape(self.k, self.e)
        terminated = terminated.reshape(self.k, self.e)
        truncated = truncated.reshape(self.k, self.e)
        self.global_step += self.e
        self.episode_return += reward
        self.episode_length += 1
        done = terminated | truncated
        if config.reward_scale != 1.0:
            reward = reward * config.reward_scale
        if self.obs_rms is not None:
            self.obs_rms.update(raw_next)
        return raw_next, reward, terminated, truncated, done, info

    def normalise_reward(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        """One step's rewards ``[K, E]`` divided by the running std of each trial's discounted return (reset where
        an episode ended), clipped to ``[-clip_reward, clip_reward]``."""
        config = self.configs[0]
        self.discounted_return = self.discounted_return * config.gamma + reward
        self.return_rms.update(self.discounted_return)
        scale = np.sqrt(self.return_rms.var[:, None] + 1e-8)
        self.discounted_return[done] = 0.0
        return np.clip(reward / scale, -config.clip_reward, config.clip_reward)

    def final_obs(self, truncated: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """``[K, E, *obs]``: the normalised final observations of the episodes truncated at this step (read only
        where ``truncated``), from the vector env's ``info["final_obs"]``."""
        final = np.zeros(self.obs_raw.shape)
        for j in np.flatnonzero(truncated):
            final[j // self.e, j % self.e] = info["final_obs"][j]
        return normalise_obs(final, self.obs_rms, self.configs[0].clip_obs)

    def end_episodes(self, done: np.ndarray, finished: list[list[float]]) -> None:
        """Record the episodes that ended at this step (``done [K, E]``; their raw returns also go to
        ``finished[k]``) and restart their counters."""
        for k, i in zip(*np.nonzero(done), strict=True):
            ret, length = float(self.episode_return[k, i]), int(self.episode_length[k, i])
            self.episodes[k].append((self.global_step, ret, length))
            finished[k].append(ret)
        self.episode_return[done] = 0.0
        self.episode_length[done] = 0

    # ------------------------------------------------------------------------------ what an agent supplies
    def save(self, k: int) -> dict[str, Any]:
        """Trial k's networks and optimiser state (and anything else of the agent's), for its checkpoint."""
        raise NotImplementedError

    def save_records(self, k: int) -> dict[str, Any]:
        """Trial k's records that follow the metrics in its checkpoint (none by default)."""
        return {}

    def load(self, k: int, ckpt: dict[str, Any]) -> None:
        """Load what :meth:`save` and :meth:`save_records` wrote into trial k."""
        raise NotImplementedError

    def parameters(self, k: int) -> dict[str, Any]:
        """Trial k's final parameters, as the :class:`TrialResult` holds them."""
        raise NotImplementedError

    def checkpoint(self, k: int, snapshots: list[dict[str, Any]], finished: bool) -> dict[str, Any]:
        """Trial k's complete state (its envs' ``snapshots`` included), in the single-trial layout."""
        return {
            "format": self.FORMAT,
            "version": self.VERSION,
            "config": config_to_dict(self.configs[k]),
            "finished": finished,
            "iteration": self.iteration,
            "global_step": self.global_step,
            **self.save(k),
            "obs_rms": self.obs_rms.trial_state(k) if self.obs_rms is not None else {},
            "return_rms": self.return_rms.trial_state(k) if self.return_rms is not None else {},
            **{name: torch.from_numpy(getattr(self, name)[k].copy()) for name in self.PER_ENV},
            "episodes": torch.tensor(self.episodes[k], dtype=torch.float64).reshape(-1, 3),
            "metrics": torch.tensor(self.metrics[k], dtype=torch.float64).reshape(-1, len(self.metric_names)),
            **self.save_records(k),
            self.RNG_KEYS[0]: self.action_rngs[k].bit_generator.state,
            self.RNG_KEYS[1]: self.minibatch_rngs[k].bit_generator.state,
            "obs_raw": torch.from_numpy(np.array(self.obs_raw[k], np.float64)),
            "env_snapshots": snapshots,
        }

    def restore(self, k: int, ckpt: dict[str, Any]) -> None:
        """Load trial k from a checkpoint written by :meth:`checkpoint` (its envs are restored separately)."""
        self.load(k, ckpt)
        if self.obs_rms is not None:
            self.obs_rms.load_trial_state(k, ckpt["obs_rms"])
        if self.return_rms is not None:
            self.return_rms.load_trial_state(k, ckpt["return_rms"])
        for name in self.PER_ENV:
            getattr(self, name)[k] = ckpt[name].numpy()
        self.episodes[k] = episode_rows(ckpt)
        self.metrics[k] = ckpt["metrics"].tolist()
        self.action_rngs[k].bit_generator.state = ckpt[self.RNG_KEYS[0]]
        self.minibatch_rngs[k].bit_generator.state = ckpt[self.RNG_KEYS[1]]
        self.iteration = int(ckpt["iteration"])
        self.global_step = int(ckpt["global_step"])
        self.obs_raw[k] = ckpt["obs_raw"].numpy()

    def restart_episodes(self, obs: np.ndarray) -> None:
        """Start fresh episodes from ``obs`` (the envs' state could not be restored): the counters restart."""
        self.obs_raw = obs.reshape(self.obs_raw.shape)
        self.episode_return[:] = 0.0
        self.episode_length[:] = 0
        self.discounted_return[:] = 0.0

    def result(self, k: int, run_dir: Path | None) -> TrialResult:
        names = self.metric_names
        metrics = np.array(self.metrics[k], np.float64).reshape(-1, len(names))
        episodes = np.array(self.episodes[k], np.float64).reshape(-1, 3)
        return self.RESULT(
            config=self.configs[k],
            metrics={name: metrics[:, i] for i, name in enumerate(names)},
            episode_returns=episodes[:, 1],
            episode_lengths=episodes[:, 2].astype(np.int64),
            episode_steps=episodes[:, 0].astype(np.int64),
            parameters=self.parameters(k),
            run_dir=run_dir,
        )


def episode_rows(ckpt: dict[str, Any]) -> list[tuple[int, float, int]]:
    """A checkpoint's episodes as ``(global_step, return, length)`` rows."""
    return [(int(s), float(r), int(n)) for s, r, n in ckpt["episodes"].tolist()]


class TrialGroup:
    """Trials that share one vector env and one set of batched networks: a :class:`Group` for :func:`train_batch`.

    An agent subclasses it with what differs: :meth:`make_envs`, :meth:`make_trials` (its :class:`Trials`),
    :meth:`rollout`, :meth:`learn` (returning per-trial ``[K]`` statistics, the metrics of the iteration beside the
    ones every agent records), :meth:`read_checkpoint`, optionally :meth:`observe`; and ``SCALARS`` (the TensorBoard
    tag prefix) and ``VERSION`` (the checkpoint version it resumes). A rollout is a dict with at least ``"lrs"``
    (the learning rates of the iteration; the first is recorded) and ``"finished"`` (per trial, the raw returns of
    the episodes that ended in it).
    """

    SCALARS: str
    VERSION: int

    def __init__(
        self, configs: list[Any], paths: list[Path] | None, ckpts: list[dict[str, Any]] | None, end: int
    ) -> None:
        config = configs[0]
        self.paths, self.end = paths, end
        self.folders: list[TrialFolder] = []
        self.envs = self.make_envs(config, len(configs) * config.num_envs)
        try:
            self._start(configs, paths, ckpts)
        except BaseException:
            self.close()
            raise

    def _start(
        self, configs: list[Any], paths: list[Path] | None, ckpts: list[dict[str, Any]] | None
    ) -> None:
        config = configs[0]
        self.state = state = self.make_trials(configs)
        seeds = trial_seeds([c.seed for c in configs], config.num_envs)
        if ckpts is not None:
            self.envs.reset(seed=seeds)
            restore(state, ckpts, self.envs)
        else:
            state.obs_raw = self.envs.reset(seed=seeds)[0].reshape(state.obs_raw.shape)
            if state.obs_rms is not None:
                state.obs_rms.update(state.obs_raw)
        if paths is not None:
            purge = state.global_step if ckpts is not None else None
            self.folders = [
                TrialFolder(p, config_to_dict(c), c.tensorboard, purge)
                for c, p in zip(configs, paths, strict=True)
            ]
        self.obs = normalise_obs(state.obs_raw, state.obs_rms, config.clip_obs)
        self.done_this_call = 0
        self.last_time = time.perf_counter()

    # ------------------------------------------------------------------------------- what an agent supplies
    def make_envs(self, config: Any, num_envs: int) -> Any:
        """The group's vector env of ``num_envs`` envs."""
        raise NotImplementedError

    def make_trials(self, configs: list[Any]) -> Trials:
        """The state of the group's trials (networks and all), for the observation and action spaces of its envs."""
        raise NotImplementedError

    def rollout(self) -> Any:
        raise NotImplementedError

    def learn(self, rollout: Any) -> dict[str, np.ndarray]:
        raise NotImplementedError

    @staticmethod
    def read_checkpoint(path: Path) -> dict[str, Any]:
        """Load and validate one trial's checkpoint (the agent's ``load_checkpoint``)."""
        raise NotImplementedError

    def observe(self, k: int, row: dict[str, float], stats: dict[str, np.ndarray]) -> None:
        """Called with trial k's metrics row of each iteration, once recorded (nothing by default)."""

    # --------------------------------------------------------------------------------------- the driver's
    @property
    def iteration(self) -> int:
        return self.state.iteration

    @property
    def steps_per_iteration(self) -> int:
        return self.state.configs[0].batch_size * self.state.k

    def finish(self, rollout: Any, stats: dict[str, np.ndarray]) -> list[Callable[[], None]] | None:
        """Metrics of the iteration that just ended; the trials' checkpoints (taken now) if one is due."""
        state = self.state
        config = state.configs[0]
        names = state.metric_names
        for k in range(state.k):  # before anything of this iteration is recorded or saved
            found = first_non_finite({name: t[None] for name, t in state.parameters(k).items()})
            if found is not None:
                raise NonFiniteError(
                    f"{self.SCALARS} psi={psi_text(state.configs[k].psi)}: the network parameter {found[0]} became "
                    f"non-finite (NaN or inf) at step {state.global_step} (iteration {state.iteration + 1}) of trial "
                    f"{k}; no result was written (a smaller psi or learning rate keeps it finite)"
                )
        state.iteration += 1
        self.done_this_call += 1
        now = time.perf_counter()
        elapsed, self.last_time = now - self.last_time, now
        for k in range(state.k):
            recent = [r for _, r, _ in state.episodes[k][-SCORE_WINDOW:]]
            finished = rollout["finished"][k]
            row = {
                "iteration": state.iteration,
                "global_step": state.global_step,
                "episodic_return": float(np.mean(finished)) if finished else float("nan"),
                "score": float(np.mean(recent)) if recent else float("nan"),
                "episodes": len(state.episodes[k]),
                "learning_rate": rollout["lrs"][0],
                "steps_per_second": config.batch_size / elapsed,
                **{name: float(values[k]) for name, values in stats.items()},
            }
            state.metrics[k].append([float(row[name]) for name in names])
            self.observe(k, row, stats)
            if self.folders:
                for name in names[2:]:
                    if math.isfinite(row[name]):
                        self.folders[k].writer.add_scalar(
                            f"{self.SCALARS}/{name}", row[name], state.global_step
                        )
        last = state.iteration == config.num_iterations
        if not self.folders or not (
            last or state.iteration == self.end or state.iteration % config.checkpoint_every == 0
        ):
            return None
        snapshots = get_snapshots(self.envs)  # now, before this group's next rollout moves its envs
        ckpts = [
            state.checkpoint(k, snapshots[k * state.e : (k + 1) * state.e], finished=last)
            for k in range(state.k)
        ]
        return [
            functools.partial(folder.write, ckpt, names, ckpt["metrics"].tolist(), episode_rows(ckpt))
            for folder, ckpt in zip(self.folders, ckpts, strict=True)
        ]

    def close(self) -> None:
        self.envs.close()
        for folder in self.folders:
            folder.close()


def restore(state: Trials, ckpts: list[dict[str, Any]], envs: Any) -> None:
    """Load every trial of ``state`` and the states of its ``envs`` from the trials' checkpoints.

    The state of an env that :mod:`safevar.deep.envs` cannot snapshot is not restored: those envs start fresh
    episodes (seeded from the trial's seed and the iteration) and the run is no longer bit-identical.
    """
    try:
        for k, ckpt in enumerate(ckpts):
            state.restore(k, ckpt)
        restored = set_snapshots(envs, [snap for ckpt in ckpts for snap in ckpt["env_snapshots"]])
    except (KeyError, RuntimeError, TypeError, IndexError, ValueError) as exc:
        raise ValueError(
            f"checkpoint does not match this config: {' '.join(str(exc).split())[:200]}"
        ) from None
    if not all(restored):  # documented exception: envs whose state cannot be restored start fresh episodes
        seeds = trial_seeds([c.seed + 1_000_003 * state.iteration for c in state.configs], state.e)
        obs, _ = envs.reset(seed=seeds)
        state.restart_episodes(obs)


def train_batch(
    group: type[TrialGroup],
    configs: Sequence[Any],
    *,
    run_dirs: Sequence[str | Path] | None = None,
    resume: bool = False,
    progress: bool | Callable[[int], None] = False,
    max_iterations: int | None = None,
    groups: int = 1,
) -> list[TrialResult]:
    """Train K trials of one agent (its :class:`TrialGroup` subclass ``group``) in this process.

    ``configs`` may differ only in ``psi`` and ``seed`` (:func:`check_batch`); trial k writes ``run_dirs[k]``
    (:class:`safevar.deep.checkpoint.TrialFolder`). ``resume`` continues every trial from its checkpoint, whose
    config must equal the trial's, first bringing lagging trials up to the others (:func:`catch_up`). ``groups``
    splits the trials into that many groups, pipelined (:func:`run_pipelined`); ``max_iterations`` stops after that
    many iterations in this call, as if killed after the last checkpoint.
    """
    configs = list(configs)
    check_batch(configs)
    paths = check_run_dirs(run_dirs, len(configs))
    check(groups >= 1, f"groups must be >= 1, got {groups}")
    torch.set_num_threads(configs[0].torch_threads)
    ckpts = None
    if resume:
        if paths is None:
            raise FileNotFoundError("nothing to resume: no run_dir given")
        ckpts = [load_for_resume(group, config, path) for config, path in zip(configs, paths, strict=True)]

        def advance(lagging: list[int], iteration: int) -> None:
            pick = [configs[k] for k in lagging], [paths[k] for k in lagging], [ckpts[k] for k in lagging]
            _run(group, *pick, False, None, until=iteration)

        ckpts = catch_up(ckpts, advance, lambda k: group.read_checkpoint(paths[k] / CHECKPOINT_NAME))
    return _run(group, configs, paths, ckpts, progress, max_iterations, groups=groups)


def load_for_resume(group: type[TrialGroup], config: Any, path: Path) -> dict[str, Any]:
    """The checkpoint in run folder ``path``, checked to be resumable with ``config``."""
    ckpt_path = path / CHECKPOINT_NAME
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"nothing to resume: no {CHECKPOINT_NAME} in {path}")
    ckpt = group.read_checkpoint(ckpt_path)
    if ckpt["version"] != group.VERSION:
        raise ValueError(f"{ckpt_path} was written by an older safevar: it can be evaluated, not resumed")
    try:
        saved = config_from_dict(type(config), ckpt["config"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{ckpt_path} has no valid config ({exc})") from None
    if saved != config:
        raise ValueError(
            f"{ckpt_path} was written by a different config; resume with the run's own config.json"
        )
    return ckpt


def _run(
    group: type[TrialGroup],
    configs: list[Any],
    paths: list[Path] | None,
    ckpts: list[dict[str, Any]] | None,
    progress: bool | Callable[[int], None],
    max_iterations: int | None,
    until: int | None = None,
    groups: int = 1,
) -> list[TrialResult]:
    config = configs[0]
    end = config.num_iterations if until is None else until
    parts: list[TrialGroup] = []
    try:
        for part in split(len(configs), groups):
            parts.append(group(configs[part], paths and paths[part], ckpts and ckpts[part], end))
        k_all = len(configs)
        run_pipelined(
            parts,
            end=end,
            max_iterations=max_iterations,
            progress=progress,
            total_steps=config.num_iterations * config.batch_size * k_all,
            initial_steps=parts[0].state.global_step * k_all,
        )
    finally:
        for part_group in parts:
            part_group.close()
    return [g.state.result(k, g.paths[k] if g.paths else None) for g in parts for k in range(g.state.k)]
