"""Safe PPO: clipped PPO whose policy advantage is penalised by a direct estimate of the return variance.

The algorithm reads top to bottom: config (the PPO fields of :class:`safevar.deep.ppo.PPOConfig` plus the risk
term's), networks, advantages, one rollout, the critics and advantages of a rollout, the losses and the update
(:func:`safevar.deep.ppo.update`, PPO's epoch/minibatch loop, with this module's :func:`losses`), evaluation; the
loop over iterations is the batch driver's (:func:`safevar.deep.batch.train_batch`). ``train(Config(...)) -> Result`` trains one trial; ``train_batch([configs]) -> [Result]`` trains K trials
(configs differing only in ``psi`` and ``seed``) in one process, every network with a leading trial axis; a single
trial is a batch of one, through the same code. The shared parts live beside it: batched networks and Adam
(:mod:`.networks`), normalisers (:mod:`.normalise`), environments and their snapshots (:mod:`.envs`),
checkpoints and run folders (:mod:`.checkpoint`), evaluation (:mod:`.evaluation`), and the batch driver that
both deep agents share (:mod:`.batch`: grouping, run folders, checkpoint and resume of the whole batch, metrics
rows), to which this module hands its state, one rollout and one update. The command line is in
:mod:`safevar.runs.safe_ppo_run`.

The algorithm (paper eq. 1-3 and its appendix; Sherstan et al. 2018 for the direct variance estimate)
---------------------------------------------------------------------------------------------------
* A Gaussian policy with a state-independent log-std, a value critic ``V(s)`` and a separate variance critic
  ``sigma(s) = softplus(f(s)) >= 0``; tanh MLPs (64-64 by default) with orthogonal init, as in CleanRL's
  ``ppo_continuous_action.py`` and "The 37 implementation details of PPO".
* Value critic: GAE(``gae_lambda``) advantages ``A_V`` and lambda-returns from the (normalised) rewards
  (:func:`safevar.maths.gae`).
* Variance critic: its per-step reward is ``delta_t^2`` with ``delta_t = r_t + gamma V(S_{t+1}) - V(S_t)`` the
  one-step TD error of the value critic (same reward, same bootstrap rules), and its discount is
  ``gamma_bar = (gamma * variance_lambda)^2`` (:func:`safevar.maths.gamma_bar`). **The lambda inside
  gamma_bar is ``variance_lambda``** (default 1, so ``gamma_bar = gamma^2`` and sigma targets the variance of
  the discounted return, as in the authors' Safe PPO); it is *not* the GAE lambda. The variance advantage
  ``A_sigma`` is GAE over that variance "MDP" with the GAE lambda ``gae_lambda``
  (:func:`safevar.maths.variance_gae`), and sigma is regressed on the variance lambda-return ``A_sigma +
  sigma(S_t)``.
* Policy advantage ``A = A_V - psi * A_sigma``; clipped surrogate on ``A``. With ``psi = 0`` the advantage is
  ``A_V`` exactly; the variance critic has its own parameter buffer, Adam moments and gradient clipping and is
  initialised after the agent, so the actor and value critic follow exactly plain PPO
  (``tests/test_safe_ppo.py`` checks the parameters bit for bit).
* Time limits are truncations: at a truncated step the value and the variance are bootstrapped from the final
  observation that Gymnasium's vector env returns (``info["final_obs"]``, same-step autoreset); at a terminal
  step neither is bootstrapped.

Where normalisation happens, and the scale of psi
-------------------------------------------------
1. Observations: a running mean / std per trial (:class:`~.normalise.RunningMeanStd`, updated with every
   observation the trial's envs return, the reset ones included), then clipped to ``[-clip_obs, clip_obs]``.
   Final observations of truncated episodes are normalised with the same statistics but do not update them.
2. Rewards: first multiplied by ``reward_scale`` (default 1); then, with ``norm_reward`` (default on), divided by
   the running std of the trial's per-env discounted return (reset when an episode ends) and clipped to
   ``[-clip_reward, clip_reward]``. Both critics, ``delta_t`` and therefore ``A_V``, ``sigma`` and ``A_sigma``
   live in this reward scale, and so does psi (``A_sigma`` is in squared reward units):
   * default (``norm_reward=True``): **psi is in normalised-reward units**, rewards of roughly unit discounted-
     return std; the same psi means a similar trade-off on any environment, but it is not the paper's psi;
   * the paper's convention (``preset("paper")``: ``reward_scale=0.01``, ``norm_reward=False``): **psi is in
     units of (0.01 x raw reward)**, the authors' penalty (psi 0.15 HalfCheetah, 0.2 Hopper, 0.15 Walker2d).
3. Advantages: the combined ``A_V - psi * A_sigma`` is normalised to zero mean / unit std per minibatch
   (``norm_adv``), *after* the penalty is applied, so psi sets the trade-off, not the step size.
Episodic returns in metrics, summaries and evaluations are always raw (unscaled, undiscounted) returns.

The MVPI objective, and injected action noise
---------------------------------------------
``objective="mvpi"`` (with ``mv_lambda``) is MVPI / TRVO (Zhang, Liu and Whiteson 2021) on the same PPO core:
every step's reward is replaced by the augmented reward ``r - mv_lambda r^2 + 2 mv_lambda r y``
(:func:`safevar.maths.mvpi_reward`), ``y`` the mean reward of the trial's own rollout (``num_envs x num_steps``
rewards; each trial of a batch has its own ``y``, so trials stay independent), and PPO runs unchanged on it.
It is computed **after ``reward_scale`` and before the return normalisation** (step 2 above): ``r^2`` and ``y``
need a fixed reward scale, so ``mv_lambda`` means the same trade-off all run long (on normalised rewards it would
drift with the running std, and clipping would cut the very tail it penalises); the normaliser then divides the
augmented reward by a positive running scale, which keeps the critics' targets well-conditioned for any
``mv_lambda``. So ``mv_lambda`` is in units of 1 / (scaled reward); with ``reward_scale=0.01`` a raw-reward
lambda ``L`` is ``mv_lambda = 100 L``. The rewards are therefore normalised after the rollout, step by step in the
same order as during it (the default objective gives the same numbers, bit for bit, as normalising during it).
MVPI's risk term replaces the variance critic's: ``objective="mvpi"`` with ``psi > 0`` is refused (the variance
critic would measure the variance of the augmented return, a different quantity); the variance critic is still
trained (``variance_critic``), so its diagnostics stay comparable, and does not touch the policy.
``action_noise > 0`` adds ``N(0, action_noise^2)`` to every action inside each env, drawn from that env's own seeded
generator (:mod:`.wrappers`; MVPI's MuJoCo protocol uses 0.1); evaluations run in the same noisy env.

Trials, reproducibility and resume
----------------------------------
Each trial has its own networks, Adam moments and step counter, gradient-norm clipping, advantage normalisation,
normalisers, random generators (network init from ``torch.Generator().manual_seed(seed)``; action noise and
minibatch order from ``numpy.random.SeedSequence(seed)``) and envs (trial k's env i seeded ``seed + i``). Nothing
mixes trials, so with ``torch_threads=1`` trial k of a batch gives the same numbers, bit for bit, as the same
(psi, seed) trained alone (``tests/test_deep_batch.py``; with 2 threads it also held in every check we ran, but
that is not guaranteed, see :mod:`.networks`); the same config gives bit-identical results on CPU.

Speed: per env step only the policy mean runs, once for all ``K x num_envs`` envs; the critics and old log-probs
run once per rollout over all of it; the update is batched over the trials (one backward pass for all trials and
networks, one Adam step per network buffer). ``train_batch(..., groups=2)`` pipelines two groups of trials: while
one group's envs step in the main thread, the other group's update runs in a worker thread (torch and MuJoCo
release the GIL), so a free second core can take the learning off the environment's critical path.
Each trial writes a complete checkpoint (``checkpoint.pt`` in its folder: plain tensors and dicts, loaded with
``torch.load(weights_only=True)``): networks, optimiser moments, both normalisers, every random state, the current
observations, the episode counters and the state of each env, so ``resume=True`` continues exactly where it
stopped and finishes with the same result as an uninterrupted run. All trials of a batch are written at the same
iteration; if a kill lands between two of those writes, resume first brings the lagging trials up to the others
(trials are independent, so this gives the same numbers). **Exception:** the state of an environment is restored
only for MuJoCo and classic-control environments (:mod:`.envs`); any other environment is reset on resume, so the
episodes in progress restart and the run is no longer bit-identical.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from safevar.config import arg, check, config_from_dict
from safevar.deep import batch, budget, ppo
from safevar.deep import checkpoint as ckpt_io
from safevar.deep.checkpoint import CHECKPOINT_NAME
from safevar.deep.envs import Snapshot, make_env
from safevar.deep.envs import make_vector_env as _make_vector_env
from safevar.deep.evaluation import episode_quotas, fresh_episode_returns
from safevar.deep.networks import BatchedAdam, ParameterBuffer, gaussian_log_prob, mlp, pad_rows
from safevar.deep.normalise import RunningMeanStd, normalise_obs
from safevar.deep.wrappers import with_action_noise
from safevar.finite import NonFiniteError, first_non_finite
from safevar.maths import explained_variance, gae, gamma_bar, mvpi_reward, td_error, variance_gae

__all__ = [
    "CHECKPOINT_NAME",
    "METRICS",
    "OBJECTIVES",
    "PRESETS",
    "SCORE_WINDOW",
    "Agent",
    "Config",
    "Result",
    "RunningMeanStd",
    "Snapshot",
    "VarianceCritic",
    "compute_advantages",
    "evaluate",
    "explained_variance",
    "load_checkpoint",
    "make_env",
    "make_vector_env",
    "normalise_obs",
    "policy_from_checkpoint",
    "preset",
    "train",
    "train_batch",
]

OBJECTIVES = ("variance-critic", "mvpi")
CHECKPOINT_FORMAT = "safevar.safe_ppo"
CHECKPOINT_VERSION = 2  # version 1 (single-trial nn.Module layout, same tensor names) can still be evaluated
SCORE_WINDOW = batch.SCORE_WINDOW  # the score is the mean return of the last 100 training episodes


# ----------------------------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class Config(ppo.PPOConfig):
    """Safe PPO's config: the PPO fields (:class:`safevar.deep.ppo.PPOConfig`, their checks included) and the
    risk term's."""

    env: str = arg("HalfCheetah-v5", "Gymnasium environment id; it must have a Box action space")
    psi: float = arg(
        0.0, "variance penalty: the policy advantage is A_V - psi * A_sigma (in the critics' reward units)"
    )
    objective: str = arg(
        "variance-critic",
        "the risk term: 'variance-critic' (advantage A_V - psi * A_sigma) or 'mvpi' (MVPI/TRVO: PPO on the "
        "reward r - mv_lambda r^2 + 2 mv_lambda r y, y the rollout's mean reward; needs psi = 0)",
    )
    mv_lambda: float = arg(
        0.0, "MVPI's risk weight lambda (objective mvpi), in units of 1 / (reward after reward_scale)"
    )
    action_noise: float = arg(
        0.0, "std of Gaussian noise added to every action inside the environment (MVPI's protocol: 0.1)"
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        check(self.psi >= 0 and math.isfinite(self.psi), f"psi must be a finite number >= 0, got {self.psi}")
        check(
            self.variance_critic or self.psi == 0, "psi > 0 needs the variance critic (variance_critic=true)"
        )
        check(
            self.objective in OBJECTIVES,
            f"objective must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}",
        )
        check(
            self.mv_lambda >= 0 and math.isfinite(self.mv_lambda),
            f"mv_lambda must be a finite number >= 0, got {self.mv_lambda}",
        )
        check(
            self.objective == "mvpi" or self.mv_lambda == 0,
            "mv_lambda is the risk weight of objective mvpi; pass --objective mvpi or leave mv_lambda at 0",
        )
        check(
            self.objective != "mvpi" or self.psi == 0,
            f"objective mvpi takes psi = 0 (its risk weight is mv_lambda), got psi = {self.psi}",
        )
        check(
            self.action_noise >= 0 and math.isfinite(self.action_noise),
            f"action_noise must be a finite number >= 0, got {self.action_noise}",
        )
        budget.check_config(self)
        check(
            self.objective != "mvpi" or not budget.budgeted(self),
            "std_budget moves psi, and objective mvpi takes psi = 0: a budget needs objective variance-critic",
        )


PRESETS: dict[str, dict[str, Any]] = {
    # CleanRL's ppo_continuous_action settings plus the variance critic: psi in normalised-reward units.
    "default": {},
    # The authors' Safe PPO (docs/background.md): rewards x 0.01, no return normalisation, 256-wide networks, 5 epochs,
    # 8 envs x 2048 steps; psi in units of 0.01 x raw reward. Their minibatch size is not recorded: 32 minibatches
    # (512 samples) are kept from the default. A 200k-step HalfCheetah pilot did not learn with it (12 updates),
    # while its reward units with the default sizes did (benchmarks/RESULTS.md).
    "paper": {
        "reward_scale": 0.01,
        "norm_reward": False,
        "hidden_size": 256,
        "update_epochs": 5,
        "num_envs": 8,
        "num_steps": 2048,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "clip_coef": 0.2,
    },
}


def preset(name: str, **changes: Any) -> Config:
    """The named preset (``"default"`` or ``"paper"``) with ``changes`` on top."""
    if name not in PRESETS:
        raise ValueError(f"unknown Safe PPO preset {name!r}; choose from {', '.join(PRESETS)}")
    return Config(**{**PRESETS[name], **changes})


METRICS = (
    *ppo.METRICS_HEAD,
    "entropy",
    "approx_kl",
    "clip_fraction",
    "explained_variance_value",
    "explained_variance_sigma",
    "learning_rate",
    "steps_per_second",  # this trial's steps over the iteration's wall-clock time (the whole batch's)
)


@dataclasses.dataclass
class Result(batch.TrialResult):
    """What :func:`train` returns: metrics per iteration, every training episode, the final parameters
    (``final_score``: the mean raw return of the last 100 training episodes, NaN if no episode ended)."""

    config: Config


def make_vector_env(config: Config, num_envs: int | None = None) -> gym.vector.VectorEnv:
    """The config's vector env (``num_envs`` copies, by default ``config.num_envs``)."""
    return _make_vector_env(
        with_action_noise(config.env, config.action_noise),
        config.num_envs if num_envs is None else num_envs,
        max_episode_steps=config.max_episode_steps,
        async_envs=config.async_envs,
    )


# --------------------------------------------------------------------------------------------------- networks
class Agent(nn.Module):
    """Gaussian policy (state-independent log-std) and value critic of K trials: the networks of plain PPO."""

    def __init__(
        self, generators: Sequence[torch.Generator], obs_dim: int, act_dim: int, hidden: int
    ) -> None:
        super().__init__()
        self.critic = mlp(generators, obs_dim, 1, hidden, 1.0)
        self.actor_mean = mlp(generators, obs_dim, act_dim, hidden, 0.01)
        self.actor_logstd = nn.Parameter(torch.zeros(len(generators), 1, act_dim))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """``[K, n, obs_dim] -> [K, n]``."""
        return self.critic(obs).squeeze(-1)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``log pi(a | s)``, ``[K, n]``."""
        mean = self.actor_mean(obs)
        return gaussian_log_prob(actions, mean, self.actor_logstd.expand_as(mean))

    def entropy(self) -> torch.Tensor:
        """``[K]``."""
        return (self.actor_logstd + 0.5 * (1.0 + math.log(2 * math.pi))).sum((1, 2))


class VarianceCritic(nn.Module):
    """``sigma(s) = softplus(f(s)) >= 0``: the direct estimate of the variance of the return from ``s``."""

    def __init__(self, generators: Sequence[torch.Generator], obs_dim: int, hidden: int) -> None:
        super().__init__()
        self.body = mlp(generators, obs_dim, 1, hidden, 1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return nn.functional.softplus(self.body(obs)).squeeze(-1)


# ------------------------------------------------------------------------------------------------- advantages
def compute_advantages(
    rewards: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    values: np.ndarray,
    final_values: np.ndarray,
    sigmas: np.ndarray,
    final_sigmas: np.ndarray,
    *,
    gamma: float,
    gae_lambda: float,
    variance_lambda: float,
    psi: float | np.ndarray,
) -> dict[str, np.ndarray]:
    """Advantages and critic targets of one rollout, from the shared maths.

    Args:
        rewards, terminated, truncated: ``[T, ...]`` (normalised) rewards and end flags of each step.
        values, sigmas: ``[T + 1, ...]`` critic outputs on ``S_0 .. S_T`` (``S_T`` bootstraps the rollout's
            end).
        final_values, final_sigmas: ``[T, ...]`` critic outputs on the final observation of a truncated episode
            (read only where ``truncated``).
        psi: the penalty, a number or an array that broadcasts against ``[T, ...]`` (one psi per trial).

    Returns:
        ``advantages`` (``A_V - psi * A_sigma``, exactly ``A_V`` where psi is 0), ``value_advantages``,
        ``sigma_advantages``, ``deltas``, ``value_targets`` and ``sigma_targets`` (lambda-returns), all ``[T, ...]``.
    """
    terminated = np.asarray(terminated, bool)
    ends = terminated | np.asarray(truncated, bool)
    discounts = gamma * (1.0 - terminated)
    next_values = np.where(truncated, final_values, 0.0)
    next_sigmas = np.where(truncated, final_sigmas, 0.0)
    adv_v = gae(rewards, discounts, values, gae_lambda, ends=ends, next_values=next_values)
    deltas = td_error(rewards, discounts, np.where(ends, next_values, values[1:]), values[:-1])
    discounts_bar = gamma_bar(gamma, variance_lambda) * (1.0 - terminated)
    adv_s = variance_gae(deltas, discounts_bar, sigmas, gae_lambda, ends=ends, next_sigmas=next_sigmas)
    psi = np.asarray(psi, float)
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is the caller's to name (_learn)
        advantages = np.where(psi == 0, adv_v, adv_v - psi * adv_s)
    return {
        "advantages": advantages,
        "value_advantages": adv_v,
        "sigma_advantages": adv_s,
        "deltas": deltas,
        "value_targets": adv_v + values[:-1],
        "sigma_targets": adv_s + sigmas[:-1],
    }


# --------------------------------------------------------------------------------------------------- training
def train(
    config: Config,
    *,
    run_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool | Callable[[int], None] = False,
    max_iterations: int | None = None,
) -> Result:
    """Train one Safe PPO trial (a batch of one); with ``run_dir``, write its folder (:class:`TrialFolder`).

    Args:
        config: the run's configuration.
        run_dir: where to write results; ``None`` keeps everything in memory.
        resume: continue from ``run_dir/checkpoint.pt`` (whose config must equal ``config``).
        progress: True for a tqdm bar, or a callable that receives each iteration's number of new steps.
        max_iterations: stop after this many iterations in this call, as if killed after the last checkpoint
            (used by the resume tests); ``None`` runs to the end.
    """
    run_dirs = None if run_dir is None else [run_dir]
    return train_batch(
        [config], run_dirs=run_dirs, resume=resume, progress=progress, max_iterations=max_iterations
    )[0]


def train_batch(
    configs: Sequence[Config],
    *,
    run_dirs: Sequence[str | Path] | None = None,
    resume: bool = False,
    progress: bool | Callable[[int], None] = False,
    max_iterations: int | None = None,
    groups: int | None = None,
) -> list[Result]:
    """Train K trials at once in this process; ``configs`` may differ only in ``psi`` and ``seed``.

    Trial k writes ``run_dirs[k]`` (config.json, metrics.csv, episodes.csv, tensorboard/, checkpoint.pt), exactly
    the folder :func:`train` writes, and its numbers equal those of ``train(configs[k])`` (see the module
    docstring). ``resume`` continues every trial from its checkpoint; ``progress`` gets the steps of all trials;
    ``groups`` (default 1) splits the trials into that many groups, each with its own vector env and batched
    networks, pipelined (:func:`safevar.deep.batch.run_pipelined`): while one group's envs step, the previous
    group's update runs in a second thread. It changes the wall-clock time, never the numbers; it can only help
    when a core is free (on our shared 2-core machine it measured anywhere from 25% faster to 48% slower, and it
    costs ~15% more CPU time per step). The other arguments are as in :func:`train`. The batch's driver (run
    folders, checkpoints and resume, the environment snapshots) is :func:`safevar.deep.batch.train_batch`.
    """
    return batch.train_batch(
        _Group, configs, run_dirs=run_dirs, resume=resume, progress=progress, max_iterations=max_iterations,
        groups=1 if groups is None else groups,
    )  # fmt: skip


class _Trials(batch.Trials):
    """Everything that changes during training, for K trials: networks, optimiser, normalisers, counters."""

    FORMAT, VERSION, RESULT = CHECKPOINT_FORMAT, CHECKPOINT_VERSION, Result

    def __init__(self, configs: list[Config], obs_dim: int, act_dim: int) -> None:
        config = configs[0]
        budgeted = budget.budgeted(config)
        super().__init__(configs, (obs_dim,), config.norm_obs, METRICS + (budget.METRICS if budgeted else ()))
        generators = [torch.Generator().manual_seed(c.seed) for c in configs]
        self.agent = Agent(generators, obs_dim, act_dim, config.hidden_size)
        # Built after the agent, so that its initialisation never changes the agent's: psi = 0 is plain PPO.
        self.sigma = (
            VarianceCritic(generators, obs_dim, config.hidden_size) if config.variance_critic else None
        )
        # One parameter buffer (and one set of Adam moments and one gradient clip) per network: Adam is
        # element-wise, so the variance critic never touches the agent's update and psi = 0 is plain PPO.
        self.buffers = [ParameterBuffer(self.agent)]
        if self.sigma is not None:
            self.buffers.append(ParameterBuffer(self.sigma))
        self.optimizer = BatchedAdam(self.buffers, eps=1e-5)
        self.psi = np.array([[c.psi] for c in configs])  # [K, 1], broadcasts against [T, K, E]
        # With a std budget each trial's psi is its own multiplier, moved after each update (safevar.deep.budget).
        self.multipliers = budget.Multipliers(configs, self.psi) if budgeted else None

    def action_std(self) -> np.ndarray:
        """``exp(log_std)`` per trial, ``[K, 1, act_dim]`` float64 (one trial at a time: K-independent)."""
        logstd = self.agent.actor_logstd.detach().numpy().astype(np.float64)
        return np.stack([np.exp(row) for row in logstd])

    def save(self, k: int) -> dict[str, Any]:
        return {
            "agent": self.buffers[0].trial_state(k),
            "sigma": self.buffers[1].trial_state(k) if self.sigma is not None else {},
            "optimizer": self.optimizer.trial_state(k),
            **({"budget": self.multipliers.save(k)} if self.multipliers is not None else {}),
        }

    def load(self, k: int, ckpt: dict[str, Any]) -> None:
        self.buffers[0].load_trial_state(k, ckpt["agent"])
        if self.sigma is not None:
            self.buffers[1].load_trial_state(k, ckpt["sigma"])
        self.optimizer.load_trial_state(k, ckpt["optimizer"])
        if self.multipliers is not None:
            self.multipliers.load(k, ckpt["budget"])
            self.psi[k] = self.multipliers.psi[k]

    def parameters(self, k: int) -> dict[str, torch.Tensor]:
        parameters = {f"agent.{n}": t for n, t in self.buffers[0].trial_state(k).items()}
        if self.sigma is not None:
            parameters.update({f"sigma.{n}": t for n, t in self.buffers[1].trial_state(k).items()})
        return parameters


class _Group(batch.TrialGroup):
    """Trials that share one vector env and one set of batched networks; the rest is the shared driver's."""

    SCALARS, VERSION = "safe_ppo", CHECKPOINT_VERSION

    def make_envs(self, config: Config, num_envs: int) -> gym.vector.VectorEnv:
        return make_vector_env(config, num_envs)

    def make_trials(self, configs: list[Config]) -> _Trials:
        obs_dim = int(np.prod(self.envs.single_observation_space.shape))
        act_dim = int(np.prod(self.envs.single_action_space.shape))
        return _Trials(configs, obs_dim, act_dim)

    def rollout(self) -> dict[str, Any]:
        return _rollout(self)

    def learn(self, rollout: dict[str, Any]) -> dict[str, Any]:
        return _learn(self, rollout)

    def observe(self, k: int, row: dict[str, float], stats: dict[str, np.ndarray]) -> None:
        budget.warn_capped(self.state, k, row, f"safe-ppo psi={self.state.configs[k].psi:g} seed "
                           f"{self.state.configs[k].seed}")  # fmt: skip

    @staticmethod
    def read_checkpoint(path: Path) -> dict[str, Any]:
        return load_checkpoint(path)


def _rollout(part: _Group) -> dict[str, Any]:
    """``num_steps`` steps of every env of the group; only the policy mean runs per step."""
    state, envs = part.state, part.envs
    config = state.configs[0]
    k_trials, n_envs, steps = state.k, state.e, config.num_steps
    obs_dim, act_dim = state.obs_raw.shape[-1], state.agent.actor_logstd.shape[-1]
    low = envs.single_action_space.low.astype(np.float64)
    high = envs.single_action_space.high.astype(np.float64)
    frac = 1.0 - state.iteration / config.num_iterations if config.anneal_lr else 1.0
    out: dict[str, Any] = {
        "lrs": [frac * config.learning_rate, frac * config.sigma_learning_rate][: len(state.buffers)],
        "obs": np.zeros((k_trials, steps, n_envs, obs_dim), np.float32),  # trial-major: [K, T * E] views
        "actions": np.zeros((k_trials, steps, n_envs, act_dim), np.float32),
        "rewards": np.zeros((k_trials, steps, n_envs)),
        "terminated": np.zeros((k_trials, steps, n_envs), bool),
        "truncated": np.zeros((k_trials, steps, n_envs), bool),
        "final_obs": np.zeros((k_trials, steps, n_envs, obs_dim), np.float32),
        "finished": [[] for _ in range(k_trials)],
    }
    dones = np.zeros((k_trials, steps, n_envs), bool)
    std = state.action_std()
    obs = part.obs
    for t in range(steps):
        out["obs"][:, t] = obs
        with torch.no_grad():
            mean = state.agent.actor_mean(torch.from_numpy(obs)).numpy()
        noise = np.stack([rng.standard_normal((n_envs, act_dim)) for rng in state.action_rngs])
        action = mean + std * noise
        out["actions"][:, t] = action
        raw_next, reward, terminated, truncated, done, info = state.step(
            envs, np.clip(action, low, high).reshape(k_trials * n_envs, act_dim)
        )  # counts the steps and episodes, scales the rewards, updates the observation statistics
        out["rewards"][:, t] = reward  # normalised after the rollout (below), once MVPI's y is known
        out["terminated"][:, t] = terminated
        dones[:, t] = done
        if truncated.any():
            out["final_obs"][:, t][truncated] = state.final_obs(truncated, info)[truncated]
            out["truncated"][:, t] = truncated
        state.end_episodes(done, out["finished"])
        state.obs_raw = raw_next
        obs = normalise_obs(raw_next, state.obs_rms, config.clip_obs)
    part.obs = obs
    if config.objective == "mvpi":
        y = out["rewards"].mean(axis=(1, 2), keepdims=True)  # [K, 1, 1]: each trial's own rollout mean
        out["rewards"] = mvpi_reward(out["rewards"], y, config.mv_lambda)
    if state.return_rms is not None:
        for t in range(steps):  # step by step, in the order the rewards came (as it ran inside the loop)
            out["rewards"][:, t] = state.normalise_reward(out["rewards"][:, t], dones[:, t])
    return out


def _learn(part: _Group, rollout: dict[str, Any]) -> dict[str, Any]:
    """Critics on the whole rollout at once, the advantages, then the PPO update (runs in the worker thread)."""
    state = part.state
    config = state.configs[0]
    k_trials, n_envs, steps = state.k, state.e, config.num_steps
    rows = steps * n_envs
    flat_obs = torch.from_numpy(rollout["obs"].reshape(k_trials, rows, -1))
    flat_act = torch.from_numpy(rollout["actions"].reshape(k_trials, rows, -1))
    with torch.no_grad():
        seen = pad_rows(torch.cat([flat_obs, torch.from_numpy(part.obs)], dim=1))  # S_0 .. S_T
        values = state.agent.value(seen)[:, : rows + n_envs].numpy().astype(np.float64)
        sigmas = _sigma(state, seen)[:, : rows + n_envs]
        logp_old = state.agent.log_prob(pad_rows(flat_obs), pad_rows(flat_act))[:, :rows]
        final_v = final_s = np.zeros((k_trials, rows))
        if rollout["truncated"].any():
            final_in = pad_rows(torch.from_numpy(rollout["final_obs"].reshape(k_trials, rows, -1)))
            final_v = state.agent.value(final_in)[:, :rows].numpy().astype(np.float64)
            final_s = _sigma(state, final_in)[:, :rows]

    def time_major(x: np.ndarray, length: int = steps) -> np.ndarray:  # [K, length * E] -> [length, K, E]
        return x.reshape(k_trials, length, n_envs).transpose(1, 0, 2)

    targets = compute_advantages(
        rollout["rewards"].transpose(1, 0, 2),
        rollout["terminated"].transpose(1, 0, 2),
        rollout["truncated"].transpose(1, 0, 2),
        time_major(values, steps + 1),
        time_major(final_v),
        time_major(sigmas, steps + 1),
        time_major(final_s),
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        variance_lambda=config.variance_lambda,
        psi=state.psi,
    )

    targets_of = {
        "the policy advantage A_V - psi * A_sigma": targets["advantages"],
        "the value target": targets["value_targets"],
        "the variance target": targets["sigma_targets"],
    }
    float32_max = float(np.finfo(np.float32).max)  # the networks learn in float32
    found = first_non_finite(
        {name: x.transpose(1, 0, 2) for name, x in targets_of.items()}, limit=float32_max
    )
    if found is not None:
        name, k = found
        raise NonFiniteError(
            f"safe-ppo psi={state.configs[k].psi:g}: {name} overflowed (NaN, inf or beyond float32) at step "
            f"{state.global_step} (iteration {state.iteration + 1}) of trial {k}; no result was written "
            "(a smaller psi keeps it finite)"
        )

    def trial_major(x: np.ndarray) -> torch.Tensor:  # [T, K, E] -> [K, T * E] float32
        return torch.from_numpy(np.ascontiguousarray(x.transpose(1, 0, 2), np.float32)).flatten(1)

    old_values = values.reshape(k_trials, steps + 1, n_envs)[:, :steps]
    old_sigmas = sigmas.reshape(k_trials, steps + 1, n_envs)[:, :steps]
    data = Minibatch(
        flat_obs,
        flat_act,
        logp_old,
        torch.from_numpy(old_values.reshape(k_trials, rows).astype(np.float32)),
        trial_major(targets["advantages"]),
        trial_major(targets["value_targets"]),
        trial_major(targets["sigma_targets"]),
    )
    stats = _update(config, state, rollout["lrs"], data)
    value_targets = targets["value_targets"].transpose(1, 0, 2)
    sigma_targets = targets["sigma_targets"].transpose(1, 0, 2)
    stats["explained_variance_value"] = np.array(
        [explained_variance(old_values[k], value_targets[k]) for k in range(k_trials)]
    )
    stats["explained_variance_sigma"] = np.array(
        [
            explained_variance(old_sigmas[k], sigma_targets[k]) if state.sigma is not None else float("nan")
            for k in range(k_trials)
        ]
    )
    if state.multipliers is not None:  # the budget's step, after the update: psi for the next iteration
        stats.update(budget.step_all(state.multipliers, [[returns] for returns in rollout["finished"]]))
        state.psi[:] = state.multipliers.psi
    return stats


def _sigma(state: _Trials, obs: torch.Tensor) -> np.ndarray:
    if state.sigma is None:
        return np.zeros(obs.shape[:2])
    return state.sigma(obs).numpy().astype(np.float64)


class Minibatch(NamedTuple):
    """One minibatch of every trial, ``[K, B, ...]``: what :func:`losses` reads."""

    obs: torch.Tensor
    actions: torch.Tensor
    logp_old: torch.Tensor
    values_old: torch.Tensor  # V(s_t) of the rollout
    advantages: torch.Tensor  # A_V - psi A_sigma (or MVPI's, on its reward)
    value_targets: torch.Tensor
    sigma_targets: torch.Tensor


def losses(
    config: Config, agent: Agent, sigma: VarianceCritic | None, mb: Minibatch
) -> dict[str, torch.Tensor]:
    """Every loss of one minibatch, per trial ``[K]``; ``total`` is what the update minimises:
    ``policy + vf_coef value - ent_coef entropy + variance``, where ``policy`` is PPO's clipped surrogate on the
    penalised advantage and ``variance`` fits the variance critic to its own targets (:func:`compute_advantages`)."""
    log_ratio = agent.log_prob(mb.obs, mb.actions) - mb.logp_old
    policy = ppo.clipped_surrogate(log_ratio, mb.advantages, config)
    value = ppo.value_loss(agent.value(mb.obs), mb.values_old, mb.value_targets, config)
    total = policy + config.vf_coef * value
    if config.ent_coef:
        total = total - config.ent_coef * agent.entropy()
    variance = torch.zeros(mb.obs.shape[0])
    if sigma is not None:
        variance = 0.5 * ((sigma(mb.obs) - mb.sigma_targets) ** 2).mean(1)
        total = total + variance
    return {"total": total, "policy_loss": policy, "value_loss": value, "variance_loss": variance,
            **ppo.kl_and_clip(log_ratio, config)}  # fmt: skip


def _update(config: Config, state: _Trials, lrs: list[float], data: Minibatch) -> dict[str, np.ndarray]:
    """The PPO epochs over the batch (:func:`safevar.deep.ppo.update`) with :func:`losses`, the variance critic
    fitted beside the policy and value critic (its own buffer, clipped on its own)."""
    stats = ppo.update(
        config, state.minibatch_rngs, state.optimizer, state.buffers, lrs, data,
        lambda mb: losses(config, state.agent, state.sigma, Minibatch(*mb)),
    )  # fmt: skip
    if state.sigma is None:
        stats["variance_loss"] = np.full(data.obs.shape[0], np.nan)
    stats["entropy"] = state.agent.entropy().detach().numpy().astype(np.float64)
    return stats


# ------------------------------------------------------------------------------------------------- evaluation
def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and validate a Safe PPO checkpoint (version 1 or 2); a corrupt or foreign file is a ValueError."""
    return ckpt_io.load_checkpoint(path, CHECKPOINT_FORMAT, (1, CHECKPOINT_VERSION))


def policy_from_checkpoint(ckpt: dict[str, Any]) -> tuple[Config, Agent, RunningMeanStd | None]:
    """The config, the policy (a batch of one) and the frozen observation statistics stored in a checkpoint."""
    try:
        config = config_from_dict(Config, ckpt["config"])
        envs = make_vector_env(dataclasses.replace(config, async_envs=False), num_envs=1)
        obs_dim = int(np.prod(envs.single_observation_space.shape))
        act_dim = int(np.prod(envs.single_action_space.shape))
        envs.close()
        agent = Agent([torch.Generator().manual_seed(0)], obs_dim, act_dim, config.hidden_size)
        ParameterBuffer(agent).load_trial_state(0, ckpt["agent"])
        rms = None
        if config.norm_obs:
            rms = RunningMeanStd(1, (obs_dim,))
            rms.load_trial_state(0, ckpt["obs_rms"])
    except (KeyError, RuntimeError, TypeError, AttributeError) as exc:
        raise ValueError(
            f"checkpoint is incomplete or inconsistent: {' '.join(str(exc).split())[:200]}"
        ) from None
    return config, agent, rms


def evaluate(
    ckpt: dict[str, Any],
    episodes: int = 100,
    *,
    seed: int = 10_000,
    deterministic: bool = False,
    num_envs: int = 10,
    observe: Callable[[np.ndarray, np.ndarray], None] | None = None,
) -> np.ndarray:
    """Raw returns of ``episodes`` fresh episodes of the checkpoint's policy, with frozen obs statistics.

    The episodes are split evenly over ``num_envs`` envs and each env counts only its own quota, so short
    episodes are not over-represented. ``deterministic`` acts with the policy mean instead of sampling;
    ``observe(raw_obs, counted)`` sees every step's observations (:func:`~.evaluation.fresh_episode_returns`).
    """
    quota = episode_quotas(episodes, num_envs)
    config, agent, rms = policy_from_checkpoint(ckpt)
    std = np.exp(agent.actor_logstd.detach().numpy()[0].astype(np.float64))

    def act(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        with torch.no_grad():
            x = torch.from_numpy(normalise_obs(obs[None], rms, config.clip_obs))
            mean = agent.actor_mean(x)[0].numpy()
        return mean if deterministic else mean + std * rng.standard_normal(mean.shape)

    envs = make_vector_env(dataclasses.replace(config, async_envs=False), num_envs=len(quota))
    try:
        return fresh_episode_returns(envs, act, quota, seed, observe)
    finally:
        envs.close()
