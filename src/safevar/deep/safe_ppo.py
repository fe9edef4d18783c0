"""Safe PPO: clipped PPO whose policy advantage is penalised by a direct estimate of the return variance.

One module, top to bottom: config, running statistics, networks, environments, advantages, the training loop,
the update, checkpoints and evaluation. Importable: ``train(Config(...)) -> Result``; the command line lives
in :mod:`safevar.experiments.safe_ppo_run`.

The algorithm (paper eq. 1-3 and its appendix; Sherstan et al. 2018 for the direct variance estimate)
---------------------------------------------------------------------------------------------------
* A Gaussian policy with a state-independent log-std, a value critic ``V(s)`` and a separate variance critic
  ``sigma(s) = softplus(f(s)) >= 0``; 64-64 tanh MLPs with orthogonal init, as in CleanRL's
  ``ppo_continuous_action.py`` and "The 37 implementation details of PPO".
* Value critic: GAE(``gae_lambda``) advantages ``A_V`` and lambda-returns from the (normalised) rewards
  (:func:`safevar.maths.gae`).
* Variance critic: its per-step reward is ``delta_t^2`` with ``delta_t = r_t + gamma V(S_{t+1}) - V(S_t)`` the
  one-step TD error of the value critic (same normalised reward, same bootstrap rules), and its discount is
  ``gamma_bar = (gamma * variance_lambda)^2`` (:func:`safevar.maths.gamma_bar`). **The lambda inside
  gamma_bar is ``variance_lambda``** (default 1, so ``gamma_bar = gamma^2`` and sigma targets the variance of
  the discounted return, as in the authors' Safe PPO); it is *not* the GAE lambda. The variance advantage
  ``A_sigma`` is GAE over that variance "MDP" with the GAE lambda ``gae_lambda``
  (:func:`safevar.maths.variance_gae`), and sigma is regressed on the variance lambda-return ``A_sigma +
  sigma(S_t)``.
* Policy advantage ``A = A_V - psi * A_sigma``; clipped surrogate on ``A``. With ``psi = 0`` the advantage is
  ``A_V`` exactly; the variance critic has its own Adam parameter group and its own gradient clipping and is
  initialised after the agent, so the actor and value critic follow exactly plain PPO
  (``tests/test_safe_ppo.py`` checks the parameters bit for bit).
* Time limits are truncations: at a truncated step the value and the variance are bootstrapped from the final
  observation that Gymnasium's vector env returns (``info["final_obs"]``, same-step autoreset); at a terminal
  step neither is bootstrapped.

Where normalisation happens, and the scale of psi
-------------------------------------------------
1. Observations: a running mean / std (:class:`RunningMeanStd`, updated with every observation the envs
   return, the reset ones included), then clipped to ``[-clip_obs, clip_obs]``. Final observations of
   truncated episodes are normalised with the same statistics but do not update them.
2. Rewards: divided by the running std of the per-env discounted return (reset when an episode ends), then
   clipped to ``[-clip_reward, clip_reward]``. Both critics, ``delta_t`` and therefore ``A_V``, ``sigma`` and
   ``A_sigma`` live in this normalised reward scale: **psi is expressed in normalised-reward units**
   (``A_sigma`` is in squared normalised-reward units). With ``norm_reward=False`` it is the raw reward scale.
3. Advantages: the combined ``A_V - psi * A_sigma`` is normalised to zero mean / unit std per minibatch
   (``norm_adv``), *after* the penalty is applied, so psi sets the trade-off, not the step size.
Episodic returns in metrics, summaries and evaluations are always raw (unnormalised, undiscounted) returns.

Reproducibility and resume
--------------------------
Torch (network init), the action noise, the minibatch shuffling and the environments are all seeded from
``config.seed``; on CPU with the same thread count the same config gives bit-identical results. A checkpoint
(``checkpoint.pt``, plain tensors and dicts, loaded with ``torch.load(weights_only=True)``) holds the
networks, the optimisers, both normalisers, every RNG state, the current observations, the episode counters
and the state of each environment, so ``resume=True`` continues exactly where it stopped and finishes with
the same result as an uninterrupted run. **Exception:** the state of an environment is restored only for
MuJoCo environments (qpos, qvel, act, ctrl, warm start, time) and for environments whose unwrapped ``state``
attribute is an array (classic control); any other environment is reset on resume, so the episodes in
progress restart and the run is no longer bit-identical.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from safevar.config import arg, check, config_from_dict, config_to_dict
from safevar.io import atomic_open, write_csv, write_json
from safevar.maths import gae, gamma_bar, td_error, variance_gae

CHECKPOINT_FORMAT = "safevar.safe_ppo"
CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"
SCORE_WINDOW = 100  # the score is the mean return of the last 100 training episodes


# ----------------------------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class Config:
    env: str = arg("HalfCheetah-v5", "Gymnasium environment id; it must have a Box action space")
    total_steps: int = arg(1_000_000, "environment steps to train for, summed over the parallel envs")
    psi: float = arg(
        0.0, "variance penalty: the policy advantage is A_V - psi * A_sigma (normalised-reward units)"
    )
    seed: int = arg(
        1, "seed of torch, the action noise, the minibatch order and the envs (env i gets seed + i)"
    )
    num_envs: int = arg(8, "parallel environments in the Gymnasium vector env")
    num_steps: int = arg(256, "steps per env per rollout; the batch is num_envs * num_steps")
    async_envs: bool = arg(False, "use gymnasium.vector.AsyncVectorEnv (one process per env) instead of Sync")
    max_episode_steps: int = arg(0, "time limit per episode (a truncation); 0 keeps the environment's own")
    learning_rate: float = arg(3e-4, "Adam learning rate of the policy and the value critic")
    sigma_learning_rate: float = arg(3e-4, "Adam learning rate of the variance critic")
    anneal_lr: bool = arg(True, "anneal both learning rates linearly to 0 over the run")
    gamma: float = arg(0.99, "discount factor")
    gae_lambda: float = arg(0.95, "GAE lambda, used by both the value GAE and the variance GAE")
    variance_lambda: float = arg(1.0, "the lambda inside gamma_bar = (gamma * variance_lambda)^2")
    num_minibatches: int = arg(32, "minibatches per epoch")
    update_epochs: int = arg(10, "epochs over each batch")
    norm_adv: bool = arg(True, "normalise the (penalised) advantage per minibatch")
    clip_coef: float = arg(0.2, "surrogate clipping coefficient")
    clip_vloss: bool = arg(True, "clip the value loss around the old values (as in CleanRL)")
    ent_coef: float = arg(0.0, "entropy bonus coefficient")
    vf_coef: float = arg(0.5, "value loss coefficient")
    max_grad_norm: float = arg(0.5, "gradient norm clipping, applied to policy+value and to sigma separately")
    target_kl: float = arg(0.0, "stop the epochs early once the approximate KL exceeds it; 0 disables")
    hidden_size: int = arg(64, "width of the two hidden tanh layers of every network")
    variance_critic: bool = arg(
        True, "train the variance critic (required when psi > 0; off gives plain PPO)"
    )
    norm_obs: bool = arg(True, "normalise observations with running statistics (saved in the checkpoint)")
    norm_reward: bool = arg(True, "scale rewards by the running std of the discounted return")
    clip_obs: float = arg(10.0, "clip normalised observations to [-clip_obs, clip_obs]")
    clip_reward: float = arg(10.0, "clip normalised rewards to [-clip_reward, clip_reward]")
    torch_threads: int = arg(1, "torch.set_num_threads for this training process")
    checkpoint_every: int = arg(10, "write the checkpoint every this many iterations (and at the end)")
    tensorboard: bool = arg(True, "write TensorBoard event files in the run directory")

    def __post_init__(self) -> None:
        check(bool(self.env), "env must not be empty")
        check(self.total_steps >= 1, f"total_steps must be >= 1, got {self.total_steps}")
        check(self.psi >= 0 and math.isfinite(self.psi), f"psi must be a finite number >= 0, got {self.psi}")
        check(self.num_envs >= 1, f"num_envs must be >= 1, got {self.num_envs}")
        check(self.num_steps >= 1, f"num_steps must be >= 1, got {self.num_steps}")
        check(self.max_episode_steps >= 0, f"max_episode_steps must be >= 0, got {self.max_episode_steps}")
        check(self.learning_rate > 0, f"learning_rate must be > 0, got {self.learning_rate}")
        check(
            self.sigma_learning_rate > 0, f"sigma_learning_rate must be > 0, got {self.sigma_learning_rate}"
        )
        for name in ("gamma", "gae_lambda", "variance_lambda"):
            value = getattr(self, name)
            check(0 <= value <= 1, f"{name} must be in [0, 1], got {value}")
        check(self.num_minibatches >= 1, f"num_minibatches must be >= 1, got {self.num_minibatches}")
        check(
            self.batch_size % self.num_minibatches == 0,
            f"num_envs * num_steps ({self.batch_size}) must be divisible by num_minibatches "
            f"({self.num_minibatches})",
        )
        check(self.update_epochs >= 1, f"update_epochs must be >= 1, got {self.update_epochs}")
        check(self.clip_coef > 0, f"clip_coef must be > 0, got {self.clip_coef}")
        check(self.ent_coef >= 0, f"ent_coef must be >= 0, got {self.ent_coef}")
        check(self.vf_coef > 0, f"vf_coef must be > 0, got {self.vf_coef}")
        check(self.max_grad_norm > 0, f"max_grad_norm must be > 0, got {self.max_grad_norm}")
        check(self.target_kl >= 0, f"target_kl must be >= 0, got {self.target_kl}")
        check(self.hidden_size >= 1, f"hidden_size must be >= 1, got {self.hidden_size}")
        check(
            self.variance_critic or self.psi == 0, "psi > 0 needs the variance critic (variance_critic=true)"
        )
        check(self.clip_obs > 0 and self.clip_reward > 0, "clip_obs and clip_reward must be > 0")
        check(self.torch_threads >= 1, f"torch_threads must be >= 1, got {self.torch_threads}")
        check(self.checkpoint_every >= 1, f"checkpoint_every must be >= 1, got {self.checkpoint_every}")

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_iterations(self) -> int:
        return max(1, self.total_steps // self.batch_size)


METRICS = (
    "iteration",
    "global_step",
    "episodic_return",  # mean raw return of the episodes that ended in this iteration (NaN if none)
    "score",  # mean raw return of the last SCORE_WINDOW training episodes
    "episodes",
    "policy_loss",
    "value_loss",
    "variance_loss",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "explained_variance_value",
    "explained_variance_sigma",
    "learning_rate",
    "steps_per_second",
)


@dataclasses.dataclass
class Result:
    """What :func:`train` returns: metrics per iteration, every training episode, the final parameters."""

    config: Config
    metrics: dict[str, np.ndarray]
    episode_returns: np.ndarray
    episode_lengths: np.ndarray
    episode_steps: np.ndarray  # global step at which each episode ended
    parameters: dict[str, torch.Tensor]
    run_dir: Path | None

    @property
    def final_score(self) -> float:
        """Mean raw return of the last 100 training episodes (NaN if no episode ended)."""
        tail = self.episode_returns[-SCORE_WINDOW:]
        return float(np.mean(tail)) if tail.size else float("nan")


# ---------------------------------------------------------------------------------------------- running stats
class RunningMeanStd:
    """Running mean and variance of batches (Chan et al.'s parallel update), in float64."""

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4) -> None:
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = epsilon

    def update(self, batch: np.ndarray) -> None:
        batch_mean = batch.mean(axis=0)
        batch_var = batch.var(axis=0)
        batch_count = batch.shape[0]
        delta = batch_mean - self.mean
        total = self.count + batch_count
        self.mean = np.asarray(self.mean + delta * batch_count / total)
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        self.var = np.asarray(m2 / total)
        self.count = total

    def state_dict(self) -> dict[str, Any]:
        return {
            "mean": torch.from_numpy(np.array(self.mean, np.float64)),
            "var": torch.from_numpy(np.array(self.var, np.float64)),
            "count": float(self.count),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        mean = state["mean"].numpy().astype(np.float64)
        if mean.shape != self.mean.shape:
            raise ValueError(f"normalisation statistics have shape {mean.shape}, expected {self.mean.shape}")
        self.mean, self.var, self.count = mean, state["var"].numpy().astype(np.float64), float(state["count"])


def normalise_obs(obs: np.ndarray, rms: RunningMeanStd | None, clip: float) -> np.ndarray:
    if rms is None:
        return obs.astype(np.float32)
    return np.clip((obs - rms.mean) / np.sqrt(rms.var + 1e-8), -clip, clip).astype(np.float32)


# --------------------------------------------------------------------------------------------------- networks
def _layer(n_in: int, n_out: int, gain: float) -> nn.Linear:
    layer = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.constant_(layer.bias, 0.0)
    return layer


def mlp(n_in: int, n_out: int, hidden: int, out_gain: float) -> nn.Sequential:
    return nn.Sequential(
        _layer(n_in, hidden, math.sqrt(2)),
        nn.Tanh(),
        _layer(hidden, hidden, math.sqrt(2)),
        nn.Tanh(),
        _layer(hidden, n_out, out_gain),
    )


class Agent(nn.Module):
    """Gaussian policy (state-independent log-std) and value critic: the networks of plain PPO."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int) -> None:
        super().__init__()
        self.critic = mlp(obs_dim, 1, hidden, 1.0)
        self.actor_mean = mlp(obs_dim, act_dim, hidden, 0.01)
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean = self.actor_mean(obs)
        logstd = self.actor_logstd.expand_as(mean)
        z = (actions - mean) * torch.exp(-logstd)
        return (-0.5 * z * z - logstd - 0.5 * math.log(2 * math.pi)).sum(-1)

    def entropy(self) -> torch.Tensor:
        return (self.actor_logstd + 0.5 * (1.0 + math.log(2 * math.pi))).sum()


class VarianceCritic(nn.Module):
    """``sigma(s) = softplus(f(s)) >= 0``: the direct estimate of the variance of the return from ``s``."""

    def __init__(self, obs_dim: int, hidden: int) -> None:
        super().__init__()
        self.body = mlp(obs_dim, 1, hidden, 1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return nn.functional.softplus(self.body(obs)).squeeze(-1)


# ----------------------------------------------------------------------------------------------- environments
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


def make_vector_env(config: Config, num_envs: int | None = None) -> gym.vector.VectorEnv:
    n = config.num_envs if num_envs is None else num_envs
    fns = [_env_factory(config.env, config.max_episode_steps) for _ in range(n)]
    cls = gym.vector.AsyncVectorEnv if config.async_envs else gym.vector.SyncVectorEnv
    try:
        envs = cls(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    except gym.error.Error as exc:
        raise ValueError(f"cannot make environment {config.env!r}: {exc}") from None
    if not isinstance(envs.single_action_space, gym.spaces.Box):
        envs.close()
        raise ValueError(
            f"{config.env} has a {type(envs.single_action_space).__name__} action space; Safe PPO needs Box"
        )
    if not isinstance(envs.single_observation_space, gym.spaces.Box):
        envs.close()
        raise ValueError(f"{config.env} has a non-Box observation space; Safe PPO needs a flat Box")
    return envs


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
    psi: float,
) -> dict[str, np.ndarray]:
    """Advantages and critic targets of one rollout, from the shared maths.

    Args:
        rewards, terminated, truncated: ``[T, N]`` (normalised) rewards and end flags of each step.
        values, sigmas: ``[T + 1, N]`` critic outputs on ``S_0 .. S_T`` (``S_T`` bootstraps the rollout's
            end).
        final_values, final_sigmas: ``[T, N]`` critic outputs on the final observation of a truncated episode
            (read only where ``truncated``).

    Returns:
        ``advantages`` (``A_V - psi * A_sigma``), ``value_advantages``, ``sigma_advantages``, ``deltas``,
        ``value_targets`` and ``sigma_targets`` (lambda-returns), all ``[T, N]``.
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
    advantages = adv_v - psi * adv_s if psi else adv_v
    return {
        "advantages": advantages,
        "value_advantages": adv_v,
        "sigma_advantages": adv_s,
        "deltas": deltas,
        "value_targets": adv_v + values[:-1],
        "sigma_targets": adv_s + sigmas[:-1],
    }


def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    var = float(np.var(target))
    return float("nan") if var == 0 else 1.0 - float(np.var(target - pred)) / var


# --------------------------------------------------------------------------------------------------- training
class _NullWriter:
    def add_scalar(self, *args: Any, **kwargs: Any) -> None:
        pass

    def close(self) -> None:
        pass


def _summary_writer(log_dir: Path, purge_step: int | None) -> Any:
    """TensorBoard's SummaryWriter as a thin sink; its imports warn on current Pythons (not ours to fix)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from torch.utils.tensorboard import SummaryWriter

            return SummaryWriter(log_dir=str(log_dir), purge_step=purge_step)
    except ImportError:  # pragma: no cover - tensorboard is in the deep extra
        warnings.warn("tensorboard is not installed: no event files are written", stacklevel=2)
        return _NullWriter()


class _State:
    """Everything that changes during training, so that a checkpoint can save and restore it whole."""

    def __init__(self, config: Config, obs_dim: int, act_dim: int) -> None:
        torch.manual_seed(config.seed)
        self.agent = Agent(obs_dim, act_dim, config.hidden_size)
        # Built after the agent, so that its initialisation never changes the agent's: psi = 0 is plain PPO.
        self.sigma = VarianceCritic(obs_dim, config.hidden_size) if config.variance_critic else None
        # One Adam, one group per network: groups never mix (Adam is element-wise), so psi = 0 is plain PPO.
        groups = [{"params": list(self.agent.parameters()), "lr": config.learning_rate}]
        if self.sigma is not None:
            groups.append({"params": list(self.sigma.parameters()), "lr": config.sigma_learning_rate})
        self.optimizer = torch.optim.Adam(groups, eps=1e-5, fused=True)
        seeds = np.random.SeedSequence(config.seed).spawn(2)
        self.action_rng = np.random.default_rng(seeds[0])
        self.minibatch_rng = np.random.default_rng(seeds[1])
        self.obs_rms = RunningMeanStd((obs_dim,)) if config.norm_obs else None
        self.return_rms = RunningMeanStd(()) if config.norm_reward else None
        self.discounted_return = np.zeros(config.num_envs)
        self.episode_return = np.zeros(config.num_envs)
        self.episode_length = np.zeros(config.num_envs, np.int64)
        self.episodes: list[tuple[int, float, int]] = []  # (global step, raw return, length)
        self.metrics: list[list[float]] = []
        self.iteration = 0
        self.global_step = 0
        self.obs_raw: np.ndarray | None = None

    def checkpoint(self, config: Config, envs: gym.vector.VectorEnv, finished: bool) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": config_to_dict(config),
            "finished": finished,
            "iteration": self.iteration,
            "global_step": self.global_step,
            "agent": self.agent.state_dict(),
            "sigma": self.sigma.state_dict() if self.sigma is not None else {},
            "optimizer": self.optimizer.state_dict(),
            "obs_rms": self.obs_rms.state_dict() if self.obs_rms is not None else {},
            "return_rms": self.return_rms.state_dict() if self.return_rms is not None else {},
            "discounted_return": torch.from_numpy(self.discounted_return.copy()),
            "episode_return": torch.from_numpy(self.episode_return.copy()),
            "episode_length": torch.from_numpy(self.episode_length.copy()),
            "episodes": torch.tensor(self.episodes, dtype=torch.float64).reshape(-1, 3),
            "metrics": torch.tensor(self.metrics, dtype=torch.float64).reshape(-1, len(METRICS)),
            "action_rng": self.action_rng.bit_generator.state,
            "minibatch_rng": self.minibatch_rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "obs_raw": torch.from_numpy(np.array(self.obs_raw, np.float64)),
            "env_snapshots": list(envs.call("get_snapshot")),
        }

    def restore(self, ckpt: dict[str, Any], envs: gym.vector.VectorEnv) -> bool:
        """Load a checkpoint written by :meth:`checkpoint`; True if every env's state was restored exactly."""
        self.agent.load_state_dict(ckpt["agent"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        if self.sigma is not None:
            self.sigma.load_state_dict(ckpt["sigma"])
        if self.obs_rms is not None:
            self.obs_rms.load_state_dict(ckpt["obs_rms"])
        if self.return_rms is not None:
            self.return_rms.load_state_dict(ckpt["return_rms"])
        self.discounted_return = ckpt["discounted_return"].numpy().copy()
        self.episode_return = ckpt["episode_return"].numpy().copy()
        self.episode_length = ckpt["episode_length"].numpy().copy()
        self.episodes = [(int(s), float(r), int(n)) for s, r, n in ckpt["episodes"].tolist()]
        self.metrics = ckpt["metrics"].tolist()
        self.action_rng.bit_generator.state = ckpt["action_rng"]
        self.minibatch_rng.bit_generator.state = ckpt["minibatch_rng"]
        torch.set_rng_state(ckpt["torch_rng"])
        self.iteration = int(ckpt["iteration"])
        self.global_step = int(ckpt["global_step"])
        restored = _call_each(envs, "set_snapshot", ckpt["env_snapshots"])
        if all(restored):
            self.obs_raw = ckpt["obs_raw"].numpy().copy()
            return True
        # Documented exception: envs whose state cannot be restored start fresh episodes.
        self.obs_raw, _ = envs.reset(seed=int(ckpt["config"]["seed"]) + 1_000_003 * self.iteration)
        self.episode_return[:] = 0.0
        self.episode_length[:] = 0
        self.discounted_return[:] = 0.0
        return False


def _call_each(envs: gym.vector.VectorEnv, name: str, per_env: list[Any]) -> list[Any]:
    """``envs.call`` with a different argument for each sub-env (Sync: directly; Async: through the pipes)."""
    if isinstance(envs, gym.vector.SyncVectorEnv):
        return [env.get_wrapper_attr(name)(arg_) for env, arg_ in zip(envs.envs, per_env, strict=True)]
    for pipe, arg_ in zip(envs.parent_pipes, per_env, strict=True):
        pipe.send(("_call", (name, (arg_,), {})))
    results, successes = zip(*[pipe.recv() for pipe in envs.parent_pipes], strict=True)
    envs._raise_if_errors(successes)
    return list(results)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and validate a Safe PPO checkpoint; a corrupt or foreign file is a one-line ValueError."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        with warnings.catch_warnings():  # torch warns about foreign pickle protocols before refusing them
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # torch raises many types for a bad file, with long advice; all mean the same to a user
        raise ValueError(
            f"{path} is not a readable Safe PPO checkpoint (corrupt, truncated, or not a file of plain tensors)"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a Safe PPO checkpoint (no '{CHECKPOINT_FORMAT}' format tag)")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{path} has checkpoint version {ckpt.get('version')}, this safevar reads {CHECKPOINT_VERSION}"
        )
    return ckpt


def _save_checkpoint(path: Path, ckpt: dict[str, Any]) -> None:
    with atomic_open(path, "wb") as handle:
        torch.save(ckpt, handle)


def train(
    config: Config,
    *,
    run_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool | Callable[[int], None] = False,
    max_iterations: int | None = None,
) -> Result:
    """Train Safe PPO; with ``run_dir``, write config.json, metrics.csv, episodes.csv, events, checkpoint.pt.

    Args:
        config: the run's configuration.
        run_dir: where to write results; ``None`` keeps everything in memory.
        resume: continue from ``run_dir/checkpoint.pt`` (whose config must equal ``config``).
        progress: True for a tqdm bar, or a callable that receives each iteration's number of new steps.
        max_iterations: stop after this many iterations in this call, as if killed after the last checkpoint
            (used by the resume tests); ``None`` runs to the end.
    """
    torch.set_num_threads(config.torch_threads)
    run_path = Path(run_dir) if run_dir is not None else None
    envs = make_vector_env(config)
    try:
        return _train(config, envs, run_path, resume, progress, max_iterations)
    finally:
        envs.close()


def _train(
    config: Config,
    envs: gym.vector.VectorEnv,
    run_path: Path | None,
    resume: bool,
    progress: bool | Callable[[int], None],
    max_iterations: int | None,
) -> Result:
    obs_dim = int(np.prod(envs.single_observation_space.shape))
    act_dim = int(np.prod(envs.single_action_space.shape))
    low = envs.single_action_space.low.astype(np.float64)
    high = envs.single_action_space.high.astype(np.float64)
    n, steps = config.num_envs, config.num_steps
    state = _State(config, obs_dim, act_dim)

    ckpt_path = run_path / CHECKPOINT_NAME if run_path is not None else None
    if resume:
        if ckpt_path is None or not ckpt_path.is_file():
            raise FileNotFoundError(f"nothing to resume: no {CHECKPOINT_NAME} in {run_path}")
        ckpt = load_checkpoint(ckpt_path)
        saved = config_from_dict(Config, ckpt["config"])
        if saved != config:
            raise ValueError(
                f"{ckpt_path} was written by a different config; resume with the run's own config.json"
            )
        envs.reset(seed=config.seed)
        _restore(state, ckpt, envs)
    else:
        state.obs_raw, _ = envs.reset(seed=config.seed)
        if state.obs_rms is not None:
            state.obs_rms.update(state.obs_raw)
    if run_path is not None:
        run_path.mkdir(parents=True, exist_ok=True)
        write_json(run_path / "config.json", config_to_dict(config))
    writer = (
        _summary_writer(run_path / "tensorboard", state.global_step if resume else None)
        if run_path is not None and config.tensorboard
        else _NullWriter()
    )
    bar = None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.num_iterations * config.batch_size, initial=state.global_step, unit="step")
    report = progress if callable(progress) else None

    obs_buf = np.zeros((steps, n, obs_dim), np.float32)
    act_buf = np.zeros((steps, n, act_dim), np.float32)
    rew_buf = np.zeros((steps, n))
    term_buf = np.zeros((steps, n), bool)
    trunc_buf = np.zeros((steps, n), bool)
    final_obs_buf = np.zeros((steps, n, obs_dim), np.float32)

    obs = normalise_obs(state.obs_raw, state.obs_rms, config.clip_obs)
    done_this_call = 0
    try:
        while state.iteration < config.num_iterations:
            if max_iterations is not None and done_this_call >= max_iterations:
                break
            start = time.perf_counter()
            frac = 1.0 - state.iteration / config.num_iterations if config.anneal_lr else 1.0
            state.optimizer.param_groups[0]["lr"] = frac * config.learning_rate
            if state.sigma is not None:
                state.optimizer.param_groups[1]["lr"] = frac * config.sigma_learning_rate
            std = np.exp(state.agent.actor_logstd.detach().numpy().astype(np.float64))
            finished: list[float] = []
            trunc_buf[:] = False

            # ---- rollout: only the policy mean runs per step; values and log-probs are batched afterwards
            for t in range(steps):
                obs_buf[t] = obs
                with torch.no_grad():
                    mean = state.agent.actor_mean(torch.from_numpy(obs)).numpy()
                action = mean + std * state.action_rng.standard_normal((n, act_dim))
                act_buf[t] = action
                raw_next, reward, terminated, truncated, info = envs.step(np.clip(action, low, high))
                state.global_step += n
                state.episode_return += reward
                state.episode_length += 1
                done = terminated | truncated
                if state.return_rms is not None:
                    state.discounted_return = state.discounted_return * config.gamma + reward
                    state.return_rms.update(state.discounted_return)
                    reward = np.clip(
                        reward / np.sqrt(state.return_rms.var + 1e-8), -config.clip_reward, config.clip_reward
                    )
                    state.discounted_return[done] = 0.0
                rew_buf[t] = reward
                term_buf[t] = terminated
                if state.obs_rms is not None:
                    state.obs_rms.update(raw_next)
                if truncated.any():
                    idx = np.flatnonzero(truncated)
                    final = np.stack([info["final_obs"][i] for i in idx])
                    final_obs_buf[t, idx] = normalise_obs(final, state.obs_rms, config.clip_obs)
                    trunc_buf[t] = truncated
                for i in np.flatnonzero(done):
                    state.episodes.append(
                        (state.global_step, float(state.episode_return[i]), int(state.episode_length[i]))
                    )
                    finished.append(float(state.episode_return[i]))
                    state.episode_return[i] = 0.0
                    state.episode_length[i] = 0
                state.obs_raw = raw_next
                obs = normalise_obs(raw_next, state.obs_rms, config.clip_obs)

            # ---- critics on every observation of the rollout at once
            trunc_idx = np.flatnonzero(trunc_buf.reshape(-1))
            all_obs = np.concatenate(
                [obs_buf.reshape(-1, obs_dim), obs, final_obs_buf.reshape(-1, obs_dim)[trunc_idx]]
            )
            with torch.no_grad():
                all_t = torch.from_numpy(all_obs)
                v_all = state.agent.value(all_t).numpy().astype(np.float64)
                s_all = (
                    state.sigma(all_t).numpy().astype(np.float64)
                    if state.sigma is not None
                    else np.zeros(len(all_obs))
                )
                logp_old = state.agent.log_prob(
                    all_t[: steps * n], torch.from_numpy(act_buf.reshape(-1, act_dim))
                )
            values = v_all[: (steps + 1) * n].reshape(steps + 1, n)
            sigmas = s_all[: (steps + 1) * n].reshape(steps + 1, n)
            final_v = np.zeros(steps * n)
            final_s = np.zeros(steps * n)
            final_v[trunc_idx] = v_all[(steps + 1) * n :]
            final_s[trunc_idx] = s_all[(steps + 1) * n :]
            targets = compute_advantages(
                rew_buf,
                term_buf,
                trunc_buf,
                values,
                final_v.reshape(steps, n),
                sigmas,
                final_s.reshape(steps, n),
                gamma=config.gamma,
                gae_lambda=config.gae_lambda,
                variance_lambda=config.variance_lambda,
                psi=config.psi,
            )
            stats = _update(config, state, obs_buf, act_buf, logp_old, values[:-1], targets)
            stats["explained_variance_value"] = explained_variance(values[:-1], targets["value_targets"])
            stats["explained_variance_sigma"] = (
                explained_variance(sigmas[:-1], targets["sigma_targets"])
                if state.sigma is not None
                else float("nan")
            )

            state.iteration += 1
            done_this_call += 1
            elapsed = time.perf_counter() - start
            recent = [r for _, r, _ in state.episodes[-SCORE_WINDOW:]]
            row = {
                "iteration": state.iteration,
                "global_step": state.global_step,
                "episodic_return": float(np.mean(finished)) if finished else float("nan"),
                "score": float(np.mean(recent)) if recent else float("nan"),
                "episodes": len(state.episodes),
                "learning_rate": state.optimizer.param_groups[0]["lr"],
                "steps_per_second": config.batch_size / elapsed,
                **stats,
            }
            state.metrics.append([float(row[name]) for name in METRICS])
            for name in METRICS[2:]:
                if math.isfinite(row[name]):
                    writer.add_scalar(f"safe_ppo/{name}", row[name], state.global_step)
            if bar is not None:
                bar.update(config.batch_size)
                bar.set_postfix(score=f"{row['score']:.1f}")
            if report is not None:
                report(config.batch_size)
            last = state.iteration == config.num_iterations
            if ckpt_path is not None and (last or state.iteration % config.checkpoint_every == 0):
                _save_checkpoint(ckpt_path, state.checkpoint(config, envs, finished=last))
                _write_tables(run_path, state)
    finally:
        writer.close()
        if bar is not None:
            bar.close()

    metrics = np.array(state.metrics, np.float64).reshape(-1, len(METRICS))
    episodes = np.array(state.episodes, np.float64).reshape(-1, 3)
    parameters = {f"agent.{k}": v.detach().clone() for k, v in state.agent.state_dict().items()}
    if state.sigma is not None:
        parameters.update({f"sigma.{k}": v.detach().clone() for k, v in state.sigma.state_dict().items()})
    return Result(
        config=config,
        metrics={name: metrics[:, i] for i, name in enumerate(METRICS)},
        episode_returns=episodes[:, 1],
        episode_lengths=episodes[:, 2].astype(np.int64),
        episode_steps=episodes[:, 0].astype(np.int64),
        parameters=parameters,
        run_dir=run_path,
    )


def _restore(state: _State, ckpt: dict[str, Any], envs: gym.vector.VectorEnv) -> bool:
    snapshots = ckpt["env_snapshots"]
    if len(snapshots) != envs.num_envs:
        raise ValueError(f"checkpoint has {len(snapshots)} env states, the config makes {envs.num_envs} envs")
    try:
        return state.restore(ckpt, envs)
    except (KeyError, RuntimeError, TypeError) as exc:
        raise ValueError(
            f"checkpoint does not match this config: {' '.join(str(exc).split())[:200]}"
        ) from None


def _write_tables(run_path: Path, state: _State) -> None:
    write_csv(run_path / "metrics.csv", METRICS, state.metrics)
    write_csv(run_path / "episodes.csv", ("global_step", "return", "length"), state.episodes)


def _clip_grad_norm(grads: list[torch.Tensor], max_norm: float) -> None:
    """In-place global-norm clipping of one parameter group (``nn.utils.clip_grad_norm_``, leaner)."""
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, torch.clamp(max_norm / (total + 1e-6), max=1.0))


def _update(
    config: Config,
    state: _State,
    obs_buf: np.ndarray,
    act_buf: np.ndarray,
    logp_old: torch.Tensor,
    values_old: np.ndarray,
    targets: dict[str, np.ndarray],
) -> dict[str, float]:
    """PPO epochs over the batch; the variance critic is fitted on the same minibatches.

    The two losses share one backward pass, but their parameters are disjoint and each group's gradient is
    clipped on its own, so the policy and value critic get exactly the gradient of plain PPO.
    """
    b_obs = torch.from_numpy(obs_buf.reshape(-1, obs_buf.shape[-1]))
    b_act = torch.from_numpy(act_buf.reshape(-1, act_buf.shape[-1]))
    b_adv = torch.from_numpy(targets["advantages"].reshape(-1).astype(np.float32))
    b_ret = torch.from_numpy(targets["value_targets"].reshape(-1).astype(np.float32))
    b_val = torch.from_numpy(values_old.reshape(-1).astype(np.float32))
    b_sret = torch.from_numpy(targets["sigma_targets"].reshape(-1).astype(np.float32))
    agent, sigma = state.agent, state.sigma
    agent_params = list(agent.parameters())
    sigma_params = list(sigma.parameters()) if sigma is not None else []
    clip_count = torch.zeros(())
    minibatches = 0
    pg_loss = v_loss = s_loss = approx_kl = torch.zeros(())
    eps = config.clip_coef
    for _ in range(config.update_epochs):
        order = torch.from_numpy(state.minibatch_rng.permutation(config.batch_size))
        for start in range(0, config.batch_size, config.minibatch_size):
            mb = order[start : start + config.minibatch_size]
            obs_mb = b_obs[mb]
            log_ratio = agent.log_prob(obs_mb, b_act[mb]) - logp_old[mb]
            ratio = log_ratio.exp()
            with torch.no_grad():
                approx_kl = ((ratio - 1) - log_ratio).mean()
                clip_count += ((ratio - 1.0).abs() > eps).float().mean()
            minibatches += 1
            adv = b_adv[mb]
            if config.norm_adv:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            pg_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - eps, 1 + eps)).mean()
            new_value = agent.value(obs_mb)
            if config.clip_vloss:
                clipped = b_val[mb] + (new_value - b_val[mb]).clamp(-eps, eps)
                v_loss = 0.5 * torch.max((new_value - b_ret[mb]) ** 2, (clipped - b_ret[mb]) ** 2).mean()
            else:
                v_loss = 0.5 * ((new_value - b_ret[mb]) ** 2).mean()
            loss = pg_loss + config.vf_coef * v_loss
            if config.ent_coef:
                loss = loss - config.ent_coef * agent.entropy()
            if sigma is not None:
                s_loss = 0.5 * ((sigma(obs_mb) - b_sret[mb]) ** 2).mean()
                loss = loss + s_loss
            state.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            _clip_grad_norm([p.grad for p in agent_params], config.max_grad_norm)
            if sigma is not None:
                _clip_grad_norm([p.grad for p in sigma_params], config.max_grad_norm)
            state.optimizer.step()
        if config.target_kl and float(approx_kl) > config.target_kl:
            break
    return {
        "policy_loss": float(pg_loss.detach()),
        "value_loss": float(v_loss.detach()),
        "variance_loss": float(s_loss.detach()) if sigma is not None else float("nan"),
        "entropy": float(agent.entropy().detach()),
        "approx_kl": float(approx_kl),
        "clip_fraction": float(clip_count) / max(minibatches, 1),
    }


# ------------------------------------------------------------------------------------------------- evaluation
def policy_from_checkpoint(ckpt: dict[str, Any]) -> tuple[Config, Agent, RunningMeanStd | None]:
    """The config, the policy and the frozen observation statistics stored in a checkpoint."""
    try:
        config = config_from_dict(Config, ckpt["config"])
        envs = make_vector_env(dataclasses.replace(config, async_envs=False), num_envs=1)
        obs_dim = int(np.prod(envs.single_observation_space.shape))
        act_dim = int(np.prod(envs.single_action_space.shape))
        envs.close()
        agent = Agent(obs_dim, act_dim, config.hidden_size)
        agent.load_state_dict(ckpt["agent"])
        rms = None
        if config.norm_obs:
            rms = RunningMeanStd((obs_dim,))
            rms.load_state_dict(ckpt["obs_rms"])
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
) -> np.ndarray:
    """Raw returns of ``episodes`` fresh episodes of the checkpoint's policy, with frozen obs statistics.

    The episodes are split evenly over ``num_envs`` envs and each env counts only its own quota, so short
    episodes are not over-represented. ``deterministic`` acts with the policy mean instead of sampling.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    config, agent, rms = policy_from_checkpoint(ckpt)
    n = min(num_envs, episodes)
    quota = np.full(n, episodes // n) + (np.arange(n) < episodes % n)
    envs = make_vector_env(dataclasses.replace(config, async_envs=False), num_envs=n)
    rng = np.random.default_rng(seed)
    low, high = envs.single_action_space.low, envs.single_action_space.high
    std = np.exp(agent.actor_logstd.detach().numpy().astype(np.float64))
    returns: list[float] = []
    counts = np.zeros(n, np.int64)
    running = np.zeros(n)
    try:
        obs, _ = envs.reset(seed=seed)
        while (counts < quota).any():
            with torch.no_grad():
                mean = agent.actor_mean(torch.from_numpy(normalise_obs(obs, rms, config.clip_obs))).numpy()
            action = mean if deterministic else mean + std * rng.standard_normal(mean.shape)
            obs, reward, terminated, truncated, _ = envs.step(np.clip(action, low, high))
            running += reward
            for i in np.flatnonzero(terminated | truncated):
                if counts[i] < quota[i]:
                    returns.append(float(running[i]))
                    counts[i] += 1
                running[i] = 0.0
    finally:
        envs.close()
    return np.asarray(returns)
