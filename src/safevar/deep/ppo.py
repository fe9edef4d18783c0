"""The PPO core that Safe PPO and the deep Safe Option-Critic share: the PPO config fields with their checks
(:class:`PPOConfig`, which each agent's config extends), and the update, epochs of minibatches over a batch of
trials, each trial on its own minibatch order, with an agent's losses plugged in (:func:`update`).

An agent gives :func:`update` its batch (a tuple of ``[K, B, ...]`` tensors, K trials of B rows) and its
``losses(minibatch) -> {name: [K]}``: ``"total"`` is what the step minimises, ``"approx_kl"`` decides the early stop
under ``target_kl``, ``"clip_fraction"`` is averaged over the minibatches; every other entry is reported as its
value at the trial's last minibatch. The losses of all trials and networks share one backward pass, but no
parameter is shared: trial k's gradient is that of its own loss, and each network's gradient is clipped per trial
on its own (:func:`safevar.deep.networks.clip_grad_norm_per_trial`), so every trial learns exactly as it would
alone (CleanRL's ``ppo_continuous_action.py`` loop, batched over trials as PureJaxRL batches whole runs).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Collection, Iterator, Sequence
from typing import Any

import numpy as np
import torch

from safevar.config import arg, check
from safevar.deep.networks import clip_grad_norm_per_trial

# The first columns of every PPO-trained agent's metrics.csv, in order; each agent appends its own.
METRICS_HEAD = (
    "iteration",
    "global_step",
    "episodic_return",  # mean raw return of the episodes that ended in this iteration (NaN if none)
    "score",  # mean raw return of the last SCORE_WINDOW training episodes
    "episodes",
    "policy_loss",
    "value_loss",
    "variance_loss",
)


# ----------------------------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """The fields every PPO-trained agent has, in Safe PPO's order; an agent's config extends it (fields it
    redefines keep their place, its own come after). "The policy" is Safe PPO's policy or the deep Safe OC's
    intra-option policies and policy over options; "the value critic" is V or Q."""

    env: str = arg("HalfCheetah-v5", "Gymnasium environment id")
    total_steps: int = arg(1_000_000, "environment steps to train for, summed over the parallel envs")
    psi: float = arg(0.0, "variance penalty psi >= 0 (in the critics' reward units)")
    seed: int = arg(
        1,
        "seed of the network init, the agent's random draws, the minibatch order and the envs (env i: seed + i)",
    )
    num_envs: int = arg(8, "parallel environments in the Gymnasium vector env")
    num_steps: int = arg(256, "steps per env per rollout; the batch is num_envs * num_steps")
    async_envs: bool = arg(False, "use gymnasium.vector.AsyncVectorEnv (one process per env) instead of Sync")
    max_episode_steps: int = arg(0, "time limit per episode (a truncation); 0 keeps the environment's own")
    learning_rate: float = arg(3e-4, "Adam learning rate of the policy and the value critic")
    sigma_learning_rate: float = arg(3e-4, "Adam learning rate of the variance critic")
    anneal_lr: bool = arg(True, "anneal every learning rate linearly to 0 over the run")
    gamma: float = arg(0.99, "discount factor")
    gae_lambda: float = arg(0.95, "GAE lambda, used by both the value GAE and the variance GAE")
    variance_lambda: float = arg(1.0, "the lambda inside gamma_bar = (gamma * variance_lambda)^2")
    num_minibatches: int = arg(32, "minibatches per epoch")
    update_epochs: int = arg(10, "epochs over each batch")
    norm_adv: bool = arg(True, "normalise the (penalised) advantage per minibatch")
    clip_coef: float = arg(0.2, "surrogate clipping coefficient")
    clip_vloss: bool = arg(True, "clip the value loss around the old values (as in CleanRL)")
    ent_coef: float = arg(0.0, "entropy bonus coefficient of the (running option's) policy")
    vf_coef: float = arg(0.5, "value loss coefficient")
    max_grad_norm: float = arg(
        0.5, "gradient norm clipping, per trial and parameter buffer (policy+value, sigma)"
    )
    target_kl: float = arg(0.0, "stop the epochs early once the approximate KL exceeds it; 0 disables")
    hidden_size: int = arg(64, "width of the hidden layers of every network (the mlp torso: two tanh layers)")
    variance_critic: bool = arg(
        True, "train the variance critic (required when psi > 0; off gives plain PPO)"
    )
    norm_obs: bool = arg(True, "normalise observations with running statistics (saved in the checkpoint)")
    reward_scale: float = arg(
        1.0, "multiply every reward by this before any normalisation (the paper's convention: 0.01)"
    )
    norm_reward: bool = arg(True, "scale rewards by the running std of the discounted return")
    clip_obs: float = arg(10.0, "clip normalised observations to [-clip_obs, clip_obs]")
    clip_reward: float = arg(10.0, "clip normalised rewards to [-clip_reward, clip_reward]")
    torch_threads: int = arg(1, "torch.set_num_threads for this training process")
    checkpoint_every: int = arg(10, "write the checkpoint every this many iterations (and at the end)")
    tensorboard: bool = arg(True, "write TensorBoard event files in the run directory")
    # The variance budget (safevar.deep.budget): psi becomes each trial's own multiplier.
    std_budget: float | None = arg(
        None,
        "std budget B on the raw undiscounted episode return (the units safevar evaluate reports, whatever "
        "reward_scale and the normalisation do): psi starts at --psi and each trial moves its own psi by projected "
        "dual ascent, once per iteration, until the running std of its episode returns meets B "
        "(safevar.deep.budget); unset or 0: a fixed psi",
    )
    lr_psi: float = arg(
        0.005, "std_budget only: the multiplier's step per iteration, psi += lr_psi min(std_hat / B - 1, 1)"
    )
    psi_max: float = arg(
        1.0, "std_budget only: the multiplier is kept in [0, psi_max] (a trial at the cap is flagged)"
    )
    spread_rate: float = arg(
        0.05,
        "std_budget only: step of the running moments of the episode returns (a window of ~1/rate episodes)",
    )

    def __post_init__(self) -> None:
        """The checks of the shared fields (psi's are the agent's: one number, or one per option; the budget's are
        :func:`safevar.deep.budget.check_config`, called by the agent)."""
        check(bool(self.env), "env must not be empty")
        check(0 <= self.seed < 2**63, f"seed must be from 0 to 2**63 - 1, got {self.seed}")
        check(self.total_steps >= 1, f"total_steps must be >= 1, got {self.total_steps}")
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
        for name in ("ent_coef", "target_kl"):
            check(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")
        check(self.vf_coef > 0, f"vf_coef must be > 0, got {self.vf_coef}")
        check(self.max_grad_norm > 0, f"max_grad_norm must be > 0, got {self.max_grad_norm}")
        check(self.hidden_size >= 1, f"hidden_size must be >= 1, got {self.hidden_size}")
        check(
            self.reward_scale > 0 and math.isfinite(self.reward_scale),
            f"reward_scale must be a finite number > 0, got {self.reward_scale}",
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


# ----------------------------------------------------------------------------------------------------- update

Losses = Callable[[tuple[torch.Tensor, ...]], dict[str, torch.Tensor]]


def update(
    config: Any,
    rngs: Sequence[np.random.Generator],
    optimizer: Any,
    buffers: Sequence[Any],
    lrs: list[float],
    data: Sequence[torch.Tensor],
    losses: Losses,
    untracked: Collection[str] = (),
) -> dict[str, np.ndarray]:
    """``config.update_epochs`` epochs over ``data`` in minibatches of ``config.minibatch_size`` rows; returns each
    tracked loss at every trial's last minibatch and the mean clip fraction, ``[K]`` float64 each.

    ``rngs[k]`` draws trial k's minibatch order; ``buffers`` are the batched parameter buffers (their gradients are
    clipped to ``config.max_grad_norm`` per trial); ``optimizer.step(grads, lrs, active)`` steps the active trials.
    With ``config.target_kl``, a trial whose approximate KL exceeds it stops updating (its parameters and Adam state
    freeze) until the next iteration. ``untracked`` names losses that are not reported.
    """
    k_trials, size = data[0].shape[:2]
    # each tensor's rows of all trials, [K * size, ...]: one gather per epoch (below) instead of one per minibatch
    rows_of = [x.reshape(k_trials * size, *x.shape[2:]) for x in data]
    first_row = torch.arange(k_trials)[:, None] * size
    active = np.ones(k_trials, bool)
    last: dict[str, torch.Tensor] = {}
    clip_sum, minibatches = torch.zeros(k_trials), torch.zeros(k_trials)
    skip = {"total", "clip_fraction", *untracked}
    for _ in range(config.update_epochs):
        # a stopped trial draws no order, so its generator stays where it would be had it run alone
        order = torch.from_numpy(np.stack([
            rng.permutation(size) if on else np.arange(size) for rng, on in zip(rngs, active, strict=True)
        ]))  # fmt: skip
        for mb in shuffled_minibatches(rows_of, order + first_row, config.minibatch_size):
            out = losses(mb)
            for buffer in buffers:
                buffer.zero_grad()
            out["total"].sum().backward()
            grads = [buffer.grad() for buffer in buffers]
            for grad in grads:
                clip_grad_norm_per_trial(grad, config.max_grad_norm)
            optimizer.step(grads, lrs, active)
            with torch.no_grad():
                tracked = {name: value.detach() for name, value in out.items() if name not in skip}
                if active.all():  # torch.where with an all-true mask would return these same numbers
                    last = tracked
                    clip_sum += out["clip_fraction"].detach()
                    minibatches += 1.0
                    continue
                now = torch.from_numpy(active)
                last = {name: torch.where(now, value, last[name]) for name, value in tracked.items()}
                clip_sum += torch.where(now, out["clip_fraction"].detach(), 0.0)
                minibatches += now.float()
        if config.target_kl:
            active &= ~(last["approx_kl"].numpy() > config.target_kl)
            if not active.any():
                break
    stats = {name: value.numpy().astype(np.float64) for name, value in last.items()}
    stats["clip_fraction"] = (clip_sum / minibatches.clamp(min=1)).numpy().astype(np.float64)
    return stats


def shuffled_minibatches(
    rows_of: Sequence[torch.Tensor], rows: torch.Tensor, minibatch_size: int
) -> Iterator[tuple[torch.Tensor, ...]]:
    """The minibatches of one epoch, ``[K, minibatch_size, ...]`` each (the last one shorter if need be): minibatch
    j holds ``x[k, order[k, j * minibatch_size + i]]`` of every tensor x, trial k and row i, given ``rows_of`` (each
    x as ``[K * size, ...]``) and ``rows = order + k * size`` (``[K, size]``).

    One ``index_select`` per tensor gathers the epoch minibatch-major (``[minibatch, trial, row]``), so each
    minibatch is a contiguous view with the values, shape and strides of the minibatch gathered on its own
    (``x[trials, order[:, start : end]]``): the same kernels see the same numbers, for fewer, larger copies.
    """
    k_trials, size = rows.shape
    full, rest = divmod(size, minibatch_size)
    for count, length, start in ((full, minibatch_size, 0), (1 if rest else 0, rest, full * minibatch_size)):
        if not count:
            continue
        block = rows[:, start : start + count * length].reshape(k_trials, count, length).transpose(0, 1)
        picked = [
            x.index_select(0, block.reshape(-1)).view(count, k_trials, length, *x.shape[1:]) for x in rows_of
        ]
        for j in range(count):
            yield tuple(x[j] for x in picked)


def normalised_advantages(advantages: torch.Tensor, config: Any) -> torch.Tensor:
    """``[K, B]`` advantages normalised over each trial's minibatch when ``config.norm_adv``, else as they are."""
    if not config.norm_adv:
        return advantages
    return (advantages - advantages.mean(1, keepdim=True)) / (advantages.std(1, keepdim=True) + 1e-8)


def clipped_terms(log_ratio: torch.Tensor, advantages: torch.Tensor, config: Any) -> torch.Tensor:
    """PPO's clipped surrogate per element (minimised), ``max(-A r, -A clip(r, 1 - eps, 1 + eps))`` with ``r =
    exp(log_ratio)``; ``advantages`` broadcast against ``log_ratio``."""
    eps = config.clip_coef
    ratio = log_ratio.exp()
    return torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - eps, 1 + eps))


def clipped_surrogate(log_ratio: torch.Tensor, advantages: torch.Tensor, config: Any) -> torch.Tensor:
    """PPO's clipped surrogate loss per trial ``[K]`` (minimised), the advantages normalised per minibatch when
    ``config.norm_adv``: ``mean(max(-A r, -A clip(r, 1 - eps, 1 + eps)))`` with ``r = exp(log_ratio)``."""
    return clipped_terms(log_ratio, normalised_advantages(advantages, config), config).mean(1)


def value_errors(new: torch.Tensor, old: torch.Tensor, targets: torch.Tensor, config: Any) -> torch.Tensor:
    """The squared error per element, clipped around the rollout's values when ``config.clip_vloss`` (CleanRL's:
    the larger of the plain and the clipped error)."""
    if config.clip_vloss:
        eps = config.clip_coef
        clipped = old + (new - old).clamp(-eps, eps)
        return torch.max((new - targets) ** 2, (clipped - targets) ** 2)
    return (new - targets) ** 2


def value_loss(new: torch.Tensor, old: torch.Tensor, targets: torch.Tensor, config: Any) -> torch.Tensor:
    """Half the squared error per trial ``[K]``, clipped around the rollout's values when ``config.clip_vloss``
    (CleanRL's)."""
    return 0.5 * value_errors(new, old, targets, config).mean(1)


def kl_and_clip(log_ratio: torch.Tensor, config: Any) -> dict[str, torch.Tensor]:
    """The approximate KL ``mean((r - 1) - log r)`` and the fraction of clipped ratios, per trial ``[K]``."""
    ratio = log_ratio.exp()
    return {
        "approx_kl": ((ratio - 1) - log_ratio).mean(1),
        "clip_fraction": ((ratio - 1.0).abs() > config.clip_coef).float().mean(1),
    }
