"""Deep Safe Option-Critic: the paper's Safe OC (eqs. 4-7) with neural networks and a PPO-style intra-option update.

The module reads top to bottom: config, networks, the option maths (advantages, termination and option-policy
targets), the training loop (rollout, critics, update), evaluation. ``train(Config(...)) -> Result`` trains one
trial; ``train_batch([configs]) -> [Result]`` trains K trials (configs differing only in ``psi`` and ``seed``) in one
process with a leading trial axis on every network, exactly as :mod:`safevar.deep.safe_ppo` does, and with the same
shared parts (:mod:`.networks`, :mod:`.normalise`, :mod:`.envs`, :mod:`.checkpoint`, :mod:`.batch`). The command
line is :mod:`safevar.runs.deep_safe_oc_run` (``safevar train deep-safe-oc``).

The agent
---------
``W = options`` options. One torso (``torso``, :func:`safevar.deep.torsos.make_torso`: ``"mlp"``, two tanh layers;
``"minatar"``, MinAtar's reference 3 x 3 convolution and 128 units; ``"nature"``, the Nature DQN CNN, input / 255;
``"auto"``, the default, picks by :func:`torso_kind`: ``nature`` for ``ALE/`` ids, ``minatar`` for any other image
observation ``[C, H, W]`` (the MinAtar games, Four Rooms pixels), ``mlp`` otherwise) carries the option heads:

* intra-option policies ``pi_w(a | s)``: for a Box action space a Gaussian per option (state-dependent mean, a
  state-independent log-std per option, as Safe PPO's policy); for a Discrete one a softmax per option;
* terminations ``beta(s, w) = sigmoid(.)``, the head reading the torso's features *detached*, so that
  ``termination_learning_rate`` is the terminations' only step size and they never move the policies' features;
* the policy over options ``mu(w | s) = softmax(.)`` (eq. 7's ``mu_kappa``).

The critics are option-value heads ``Q(s, w)`` and ``sigma(s, w) = softplus(.) >= 0``. With ``shared_torso`` (off by
default) they sit on the same torso as everything else (A2OC's one network); by default each has its own torso of
the same kind, as Safe PPO's critics: the variance critic then never moves the others, so ``psi = 0`` learns as the
risk-neutral agent whatever sigma does. Parameters form three buffers with their own Adam moments, gradient clip and
learning rate: the policies and ``Q`` (``learning_rate``, clipped together as PPO clips actor and critic), the
terminations (``termination_learning_rate``; plain gradient steps instead of Adam's with
``termination_optimizer="sgd"``), sigma (``sigma_learning_rate``).

Acting. When an episode starts (reset, or after the end of the last one) the env's option is drawn from
``mu(. | s_0)``; at every later state ``s_t`` the running option ``w_{t-1}`` terminates with probability
``beta(s_t, w_{t-1})`` and, if it does, ``w_t ~ mu(. | s_t)`` (it may draw the same option again); then
``a_t ~ pi_{w_t}(. | s_t)``. Truncation is not termination: a time limit ends the episode (the next one draws a new
option) but its last step bootstraps from the final observation.

Critics (the option chain, eq. 4). With ``U(s', w) = (1 - beta(s', w)) Q(s', w) + beta(s', w) V(s')`` and
``V(s) = sum_w mu(w | s) Q(s, w)``, the TD error of a step is ``delta_t = r_t + gamma U(s_{t+1}, w_t) - Q(s_t, w_t)``
(0 bootstrap after a terminal state; the final observation's ``U`` after a truncation): intra-option Q-learning's
target, as the tabular agent's default ``variance_td="critic"``. ``A_Q`` is GAE(``gae_lambda``) over these errors and
``Q`` regresses on ``A_Q + Q(s_t, w_t)``. The variance critic's reward is ``delta_t^2``, its discount
``gamma_bar = (gamma * variance_lambda)^2`` and its bootstrap ``U_sigma(s', w) = (1 - beta) sigma(s', w) + beta
sigma_V(s')`` with ``sigma_V(s) = sum_w mu(w | s) sigma(s, w)``; ``A_sigma`` is GAE over its TD errors and sigma
regresses on ``A_sigma + sigma(s_t, w_t)``.

What ``sigma`` and ``sigma_V`` leave out. Because ``delta_t`` bootstraps from the expectation ``U`` over the next
option rather than the option actually drawn, the fixed point of ``sigma(s, w)`` (for exact ``Q``, ``gamma_bar =
gamma^2``) is the variance of the return from ``(s, w)`` *without* the spread that the agent's own option switches
add: at each later step it drops ``gamma^2 Var_{w'}[Q(s', w') | s', w]`` (``w' = w`` with probability ``1 - beta``,
``w' ~ mu`` otherwise). It keeps the reward noise, the transitions and the intra-option action choice. And
``sigma_V(s) = sum_w mu(w | s) sigma(s, w)`` is the mean over options of these variances: it leaves out the spread of
the option choice at ``s`` itself, ``sum_w mu(w | s) (Q(s, w) - V(s))^2``, so it is not ``Var[G | s]`` (the law of
total variance adds that term). With one option (or ``beta = 0``) nothing is left out. ``tests/test_deep_safe_oc.py``
holds the critics to this fixed point, computed by a linear solve on the tabular option model.

Updates (in one backward pass per minibatch, every trial on its own rows):

* intra-option (eq. 5): PPO's clipped surrogate on ``log pi_{w_t}(a_t | s_t)`` with the penalised advantage
  ``A_Q - psi_{w_t} A_sigma``, normalised per minibatch after the penalty (``norm_adv``), plus the entropy of the
  running option's policy (``ent_coef``);
* terminations (eq. 6): at every state ``s_t`` that the option ``w = w_{t-1}`` entered (not at episode starts),
  the loss ``beta(s_t, w) (A_Q(s_t, w) - psi_w A_sigma(s_t, w) + deliberation_cost)``, with ``A_Q = Q(s, w) - V(s)``
  and ``A_sigma = sigma(s, w) - sigma_V(s)`` from the rollout's critics: its gradient is eq. 6's ``-grad beta (A_Q -
  psi A_sigma)``; the deliberation cost (Harb et al. 2018) is a margin in this gradient, and with
  ``deliberation_reward`` also a reward cost: each fired termination of the running option (whatever mu then
  draws, the same option included: the cost is that of consulting mu, and eq. 6's margin is the gradient of its
  expectation ``cost * beta``; episode starts are not charged) subtracts ``deliberation_cost`` from the reward of
  the step that entered the state, in normalised-reward units, as PPOC subtracts it at each termination
  (:func:`switch_costs`; the raw returns, the score and the return normaliser never see it); with
  ``termination_target`` tau each option's margin is also xi_w, set after each update to
  ``termination_target_gain (logit mean beta_w - logit tau)`` (:func:`termination_margins`, the mean over the states
  w entered in the rollout), so that every option ends at a mean rate near tau while where it ends stays learned:
  against the HalfCheetah asymmetry, where the option with the higher Q learns never to end and the other to end at
  once;
* policy over options (eq. 7): the loss ``-c(s_t) sum_w' mu(w' | s_t) (X(s_t, w') - sum_v mu_old(v | s_t) X(s_t,
  v))`` with ``X = Q - psi_w' sigma`` (the all-options form; the baseline does not change the gradient),
  ``c = beta(s_t, w_{t-1})`` where the running option may terminate and ``c = 1`` at an episode start (where mu is
  always consulted); with ``norm_adv`` (and ``norm_option_adv``, on by default) the advantages ``X - baseline``
  are divided by their per-minibatch std, so that mu is pushed as hard by a value gap of 0.001 as by one of 10;
  ``norm_option_adv=false`` leaves them in normalised-reward units;
  plus ``option_ent_coef`` times an entropy: of ``mu`` (``option_entropy="mu"``, PPOC's), or of DAC's high policy
  ``(1 - c) onehot(w_{t-1}) + c mu`` (``"combined"``, Zhang and Whiteson 2019; its gradient also reaches the
  terminations), with ``c`` as above (default 0.1, PPOC's weight; measured at 0.01 on Four Rooms
  one-hot, ``benchmarks/deep_safe_oc_four_rooms.py``: mu's entropy fell from 1.39 to 0.29 in 20k steps, and in one
  of four psi = 0.5 trials one option took every step and the agent stopped reaching the goal; at 0.1 that trial
  learned, 20.8 steps an episode, as did a psi = 0 trial beside it);
* critics: ``Q`` as PPO's value loss (clipped with ``clip_vloss``), sigma a plain squared error;
* with ``option_multi_update`` m > 0 (MOC's multi-updates): the intra-option surrogate and both critics' errors of
  every option at every sample, option w weighted ``(1 - m) [w = w_t] + m p(w | s_t, w_{t-1})`` and importance
  weighted by ``pi_w(a_t | s_t) / pi_{w_t}(a_t | s_t)`` truncated at 1 (:func:`multi_update_weights`,
  :func:`weighted_surrogate`, :func:`weighted_value_loss`), every option fitted to the running option's advantage
  and targets, so that a rarely run option still learns; the entropy, KL and clip statistics stay the running
  option's.

Initialisation: the mu and termination heads are orthogonal with gain 0.01 (biases 0 and ``logit(initial_beta)``),
so mu starts uniform to 4 digits (its entropy is ln W at the first iteration); ``option_head_scale`` sets that
gain (DAC's 1e-3). ``learn_termination_bias=false`` keeps the termination bias at ``logit(initial_beta)``: with
``termination_input="observation"`` on a one-hot map every (state, option) logit then moves on its own state's
eq. 6 gradient only, the tabular Option-Critic's terminations (a learned bias sums every state's gradient and lifts
beta everywhere at once).

``psi`` is one number or one value per option (``psi_w``, the paper's future work): ``psi_w`` weighs sigma
wherever option ``w``'s own value enters (its intra-option advantage, its termination, its ``X`` in eq. 7).

One option that never terminates is PPO: with ``W = 1``, ``mu = 1``, ``U(s', w) = Q(s', w)``, ``A_Q`` is GAE on
``V = Q``, the termination and option-policy losses are 0 with zero gradient, and the update is PPO's clipped
update (checked against an independently written PPO objective in the tests).

Normalisation, reproducibility, resume: as Safe PPO (see :mod:`safevar.deep.safe_ppo`): running observation and
return statistics per trial (psi is in normalised-reward units by default; observations are normalised by default
only under the ``mlp`` torso, :func:`normalises_obs`: images go to the convolutions as they are, as in MinAtar's and
the Nature DQN's reference agents, and ``norm_obs=true`` with the ``nature`` torso is refused, since that torso
divides its input by 255), per-trial random generators (network init from ``torch.Generator().manual_seed(seed)``;
actions, terminations and option draws from one ``numpy.random.SeedSequence(seed)`` stream, minibatch order from
another), per-trial envs seeded ``seed + i``; trial k of a batch gives the numbers of the same trial alone, bit for
bit, with ``torch_threads=1`` (for that the rollout pads each trial's ``num_envs`` rows of a step to a multiple of
64, :func:`safevar.deep.networks.pad_rows`). Checkpoints hold every network, Adam moment, normaliser, random state,
each env's running option and episode counters and the env snapshots, so ``resume=True`` finishes with the
uninterrupted numbers (for environments whose state :mod:`.envs` can snapshot; others restart their episodes on
resume).

Diagnostics per iteration (``metrics.csv``, TensorBoard): each option's share of the steps (``usage_option_<w>``),
the mean option duration (steps per option activation; an activation is an episode start or a fired termination),
each option's mean termination probability at the states it entered (``beta_option_<w>``), the rate at which
terminations fired, the entropy of mu, and how different the options' action distributions are at the same states
(``option_action_divergence``, :func:`action_divergence`: the mean over the rollout's states and option pairs of
the symmetric KL between the options' Gaussians, or the total variation between their softmaxes for a Discrete
space; NaN with one option). A warning is logged (logger ``safevar``, once per trial and kind) when one option
takes 95% or more of an iteration's steps or the mean termination probability is below 0.01 or above 0.99.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from safevar.config import arg, check, config_from_dict
from safevar.deep import batch, budget, ppo, torsos
from safevar.deep import checkpoint as ckpt_io
from safevar.deep import envs as deep_envs
from safevar.deep.checkpoint import CHECKPOINT_NAME
from safevar.deep.envs import is_ale_id
from safevar.deep.evaluation import episode_quotas
from safevar.deep.networks import (
    BatchedAdam,
    BatchedLinear,
    ParameterBuffer,
    gaussian_log_prob,
    orthogonal_init,
    pad_rows,
)
from safevar.deep.normalise import RunningMeanStd, normalise_obs
from safevar.maths import explained_variance, gae, gamma_bar, td_error, variance_td_target

__all__ = [
    "CHECKPOINT_NAME",
    "SCORE_WINDOW",
    "Config",
    "Networks",
    "Result",
    "action_divergence",
    "evaluate",
    "load_checkpoint",
    "make_torso",
    "make_vector_env",
    "metric_names",
    "multi_update_weights",
    "normalises_obs",
    "option_advantages",
    "option_targets",
    "policy_from_checkpoint",
    "switch_costs",
    "tabular_options",
    "torso_kind",
    "train",
    "train_batch",
    "weighted_surrogate",
    "weighted_value_loss",
]

CHECKPOINT_FORMAT = "safevar.deep_safe_oc"
CHECKPOINT_VERSION = 1
SCORE_WINDOW = batch.SCORE_WINDOW  # the score is the mean return of the last 100 training episodes
TORSOS = torsos.TORSO_KINDS  # ("mlp", "minatar", "nature"); "auto" picks one by torso_kind
USAGE_WARNING = 0.95  # one option with this share or more of an iteration's steps is logged
BETA_SATURATION = 0.01  # mean termination probability below this or above 1 minus it is logged
OPTION_ENTROPIES = ("mu", "combined")  # what option_ent_coef's bonus is the entropy of
TERMINATION_OPTIMIZERS = ("adam", "sgd")  # how the termination head steps
DEFAULT_HEAD_GAIN = 0.01  # the mu and termination heads' orthogonal gain when option_head_scale is 0

log = logging.getLogger("safevar")


# ----------------------------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class Config(ppo.PPOConfig):
    """The deep Safe OC's config: the PPO fields (:class:`safevar.deep.ppo.PPOConfig`, their checks included), psi
    per option, and the options' own fields."""

    env: str = arg(
        "HalfCheetah-v5",
        "Gymnasium environment id: a Box observation space (a vector, or an image [C, H, W]), a Box or Discrete "
        "action space; ALE/<Game>-v5 gets the Atari pipeline",
    )
    psi: float | tuple[float, ...] = arg(
        0.0, "variance penalty psi >= 0: one number, or one value per option (psi_w weighs option w's sigma)"
    )
    std_budget: float | tuple[float, ...] | None = arg(
        None,
        "std budget on the raw undiscounted return (safevar.deep.budget): one number B for the episode return "
        "(every psi_w moves by its own projected step from the same estimate), or one per option, B_w on the "
        "return from each initiation of option w to the end of its episode (psi_w moves on its own); psi starts "
        "at --psi; unset or 0: a fixed psi",
    )
    norm_obs: bool | None = arg(
        None,
        "normalise observations with running statistics (saved in the checkpoint); unset: on under the mlp "
        "torso, off under the image torsos (true is refused with nature, which divides its input by 255)",
    )
    torso: str = arg(
        "auto",
        "network torso under the heads: mlp (two tanh layers), minatar (3x3 conv, 128), nature (Nature DQN CNN, "
        "input / 255), or auto: nature for ALE ids, minatar for other image observations, mlp otherwise",
    )
    options: int = arg(4, "number of options")
    termination_learning_rate: float = arg(1e-4, "learning rate of the terminations; 0 freezes them")
    termination_optimizer: str = arg(
        "adam",
        "adam, or sgd: plain gradient steps on the termination head (lr x gradient), so that beta drifts in "
        "proportion to eq. 6's advantage; Adam's step is scale-free, so a small but steady Q gap between the "
        "options drives their betas to 0 and 1 at Adam's rate",
    )
    option_ent_coef: float = arg(
        0.1, "entropy bonus of the policy over options mu (PPOC's 0.1; at 0.01 mu collapsed onto one option)"
    )
    deliberation_cost: float = arg(
        0.0,
        "deliberation cost eta >= 0 (Harb et al. 2018): a margin in the termination gradient (eq. 6); with "
        "deliberation_reward also charged as a reward cost on each fired termination",
    )
    deliberation_reward: bool = arg(
        False,
        "also charge deliberation_cost as a reward cost (normalised-reward units) on each fired termination of the "
        "running option, whatever mu then draws (Harb et al. 2018's reward penalty; PPOC subtracts it from the "
        "reward at each termination); false: the margin only",
    )
    norm_option_adv: bool = arg(
        True,
        "with norm_adv, divide eq. 7's option advantages X - baseline by their per-minibatch std (a scale-free "
        "push on mu however small the options' value gaps); false: raw, in normalised-reward units",
    )
    initial_beta: float = arg(0.5, "termination probability at initialisation, in (0, 1)")
    termination_input: str = arg(
        "features",
        "what the termination head reads: features (the torso's, detached) or observation (the flattened "
        "observation itself, a linear head: on a one-hot map one logit per state and option, the tabular "
        "Option-Critic's terminations, which do not generalise to neighbouring cells)",
    )
    learn_termination_bias: bool = arg(
        True,
        "learn the termination head's bias; false fixes it at logit(initial_beta), so that with termination_input "
        "observation on a one-hot map each state's logit moves on that state's own eq. 6 advantages only, as the "
        "tabular Option-Critic's (a learned bias takes every state's gradient and lifts beta everywhere at once)",
    )
    termination_floor: float = arg(
        0.0,
        "a floor f in [0, 1) under every termination, beta = f + (1 - f) sigmoid(.): no option runs for more than "
        "~1/f steps on average, so mu is consulted at least that often (against the termination asymmetry of the "
        "HalfCheetah diagnosis, where the option with the higher Q learns never to end); 0: none",
    )
    termination_target: float = arg(
        0.0,
        "a target termination probability tau in [0, 1) for every option: option w's margin xi_w in eq. 6 is set "
        "after each update to termination_target_gain x (logit of w's mean beta at the states it entered - logit "
        "tau), so that no option learns never to end while another learns to end at once (the HalfCheetah "
        "asymmetry); where each option ends stays learned. 0: off",
    )
    termination_target_gain: float = arg(
        1.0, "termination_target's margin per unit of logit error, in normalised-reward units (> 0)"
    )
    option_head_scale: float = arg(
        0.0,
        "orthogonal gain of the mu and termination heads' weights (biases: 0 and logit(initial_beta)); DAC's "
        "1e-3 starts mu uniform and beta at initial_beta everywhere; 0 keeps the default gain 0.01",
    )
    option_entropy: str = arg(
        "mu",
        "what option_ent_coef's entropy bonus is taken of: mu (PPOC's) or combined, DAC's high policy "
        "(1 - beta(s, w_prev)) onehot(w_prev) + beta(s, w_prev) mu (mu alone at episode starts)",
    )
    option_multi_update: float = arg(
        0.0,
        "m in [0, 1]: train every option's policy and critics on every sample (MOC's multi-updates, Klissarov and "
        "Precup 2021), option w weighted (1 - m) [w = w_t] + m p(w | s_t, w_{t-1}) with the importance ratio "
        "pi_w(a | s) / pi_{w_t}(a | s) truncated at 1, so that an option the agent rarely runs still learns; "
        "0: the running option only",
    )
    shared_torso: bool = arg(False, "one torso under every head; false: Q and sigma have torsos of their own")
    learn_options: bool = arg(
        True, "train the option heads; false holds the initial options fixed and trains only the critics"
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        check(
            self.torso == "auto" or self.torso in TORSOS,
            f"torso must be one of auto, {', '.join(TORSOS)}, got {self.torso!r}",
        )
        check(
            not (
                self.norm_obs and (self.torso == "nature" or (self.torso == "auto" and is_ale_id(self.env)))
            ),
            "norm_obs=true with the nature torso: it divides its uint8 input by 255, so leave norm_obs unset",
        )
        check(self.options >= 1, f"options must be >= 1, got {self.options}")
        psi = self.psi if isinstance(self.psi, tuple) else (self.psi,)
        check(
            len(psi) in (1, self.options),
            f"psi must be one number or one value per option ({self.options}), got {len(psi)} values",
        )
        check(
            all(math.isfinite(p) and p >= 0 for p in psi), f"psi must be finite numbers >= 0, got {self.psi}"
        )
        check(
            self.termination_learning_rate >= 0,
            f"termination_learning_rate must be >= 0, got {self.termination_learning_rate}",
        )
        for name in ("option_ent_coef", "deliberation_cost"):
            check(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")
        check(0 < self.initial_beta < 1, f"initial_beta must be in (0, 1), got {self.initial_beta}")
        check(
            self.termination_input in ("features", "observation"),
            f"termination_input must be features or observation, got {self.termination_input!r}",
        )
        check(
            math.isfinite(self.termination_floor) and 0 <= self.termination_floor < 1,
            f"termination_floor must be in [0, 1), got {self.termination_floor}",
        )
        check(
            math.isfinite(self.termination_target) and 0 <= self.termination_target < 1,
            f"termination_target must be in [0, 1), got {self.termination_target}",
        )
        check(
            math.isfinite(self.termination_target_gain) and self.termination_target_gain > 0,
            f"termination_target_gain must be a finite number > 0, got {self.termination_target_gain}",
        )
        check(
            not self.termination_target or (self.termination_learning_rate > 0 and self.learn_options),
            "termination_target needs learned terminations (termination_learning_rate > 0, learn_options=true)",
        )
        check(
            not self.deliberation_reward or self.deliberation_cost > 0,
            "deliberation_reward=true charges deliberation_cost, which is 0: set deliberation_cost > 0",
        )
        check(
            self.termination_optimizer in TERMINATION_OPTIMIZERS,
            f"termination_optimizer must be one of {', '.join(TERMINATION_OPTIMIZERS)}, "
            f"got {self.termination_optimizer!r}",
        )
        check(
            math.isfinite(self.option_multi_update) and 0 <= self.option_multi_update <= 1,
            f"option_multi_update must be in [0, 1], got {self.option_multi_update}",
        )
        check(
            math.isfinite(self.option_head_scale) and self.option_head_scale >= 0,
            f"option_head_scale must be a finite number >= 0, got {self.option_head_scale}",
        )
        check(
            self.option_entropy in OPTION_ENTROPIES,
            f"option_entropy must be one of {', '.join(OPTION_ENTROPIES)}, got {self.option_entropy!r}",
        )
        check(
            self.variance_critic or not any(psi), "psi > 0 needs the variance critic (variance_critic=true)"
        )
        budget.check_config(self, columns=self.options)

    @property
    def option_head_gain(self) -> float:
        """The mu and termination heads' orthogonal gain: ``option_head_scale``, or :data:`DEFAULT_HEAD_GAIN`."""
        return self.option_head_scale or DEFAULT_HEAD_GAIN

    @property
    def psi_per_option(self) -> np.ndarray:
        """``psi_w`` for every option, ``[W]``."""
        psi = np.asarray(self.psi if isinstance(self.psi, tuple) else (self.psi,), float)
        return np.broadcast_to(psi, (self.options,)).copy()


def metric_names(options: int) -> tuple[str, ...]:
    """The columns of ``metrics.csv`` for ``options`` options."""
    return (
        *ppo.METRICS_HEAD,
        "termination_loss",
        "option_policy_loss",
        "entropy",  # of the running option's intra-option policy
        "option_policy_entropy",  # of mu, averaged over the rollout's states
        "approx_kl",
        "clip_fraction",
        "explained_variance_value",
        "explained_variance_sigma",
        "termination_rate",  # fraction of the states entered by a running option where it terminated
        "mean_option_duration",  # steps per option activation (episode start or fired termination)
        "learning_rate",
        "steps_per_second",
        *(f"usage_option_{w}" for w in range(options)),
        *(f"beta_option_{w}" for w in range(options)),
        "option_action_divergence",  # the options' action distributions apart at the same states (NaN for 1)
    )


@dataclasses.dataclass
class Result(batch.TrialResult):
    """What :func:`train` returns: metrics per iteration, every training episode, the final parameters
    (``final_score``: the mean raw return of the last 100 training episodes, NaN if no episode ended)."""

    config: Config


def make_vector_env(config: Config, num_envs: int | None = None) -> gym.vector.VectorEnv:
    """``num_envs`` copies of the config's env: :func:`safevar.deep.envs.make_vector_env` (same-step autoreset,
    :func:`safevar.deep.envs.make_env`'s snapshots and ALE pipeline) with Box or Discrete actions allowed; the
    observation space must be a Box."""
    n = config.num_envs if num_envs is None else num_envs
    return deep_envs.make_vector_env(
        config.env, n, max_episode_steps=config.max_episode_steps, async_envs=config.async_envs,
        agent="deep Safe OC", discrete_actions=True,
    )  # fmt: skip


def torso_kind(config: Config, obs_shape: tuple[int, ...]) -> str:
    """The torso a config builds for observations of ``obs_shape``: ``config.torso`` unless it is ``"auto"``;
    ``"auto"`` gives ``"nature"`` for an ``ALE/`` id, ``"minatar"`` for any other image ``[C, H, W]`` (MinAtar's
    ``[C, 10, 10]``, Four Rooms pixels' ``[3, 13, 13]``) and ``"mlp"`` for everything else."""
    if config.torso != "auto":
        return config.torso
    if is_ale_id(config.env):
        return "nature"
    return "minatar" if len(obs_shape) == 3 else "mlp"


def normalises_obs(config: Config, obs_shape: tuple[int, ...]) -> bool:
    """Whether observations go through running mean/std statistics: ``config.norm_obs`` if set, otherwise only
    under the ``mlp`` torso (the image torsos read the raw pixels, as their reference agents do)."""
    if config.norm_obs is not None:
        return config.norm_obs
    return torso_kind(config, obs_shape) == "mlp"


class Torso(nn.Module):
    """A torso of :func:`safevar.deep.torsos.make_torso` for K trials, ``[K, n, *obs] -> [K, n, F]`` (its
    ``features``). Its layers sit in ``body``; the ``mlp`` torso's flatten is done here, outside ``body``, so that
    its parameters keep the names of the checkpoints written before the shared torsos (``body.0``, ``body.2``)."""

    def __init__(self, kind: str, generators: Sequence[torch.Generator], obs_shape: tuple[int, ...],
                 hidden: int) -> None:  # fmt: skip
        super().__init__()
        shared = torsos.make_torso(kind, generators, obs_shape, hidden)
        layers = list(shared)
        self.flatten = isinstance(layers[0], torsos.Flatten)
        self.body = nn.Sequential(*layers[1:] if self.flatten else layers)
        self.features = shared.features

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.body(obs.flatten(2) if self.flatten else obs)


def make_torso(
    kind: str, generators: Sequence[torch.Generator], obs_shape: tuple[int, ...], hidden: int = 64
) -> nn.Module:
    """A torso of K trials mapping ``[K, rows, *obs_shape]`` floats to ``[K, rows, features]`` (its ``features``):
    :func:`safevar.deep.torsos.make_torso`'s ``kind`` (:data:`TORSOS`), as a :class:`Torso`."""
    if kind not in TORSOS:
        raise ValueError(f"unknown torso {kind!r}; choose from {', '.join(TORSOS)}")
    return Torso(kind, generators, tuple(obs_shape), hidden)


def _head(generators: Sequence[torch.Generator], n_in: int, n_out: int, gain: float) -> BatchedLinear:
    layer = BatchedLinear(len(generators), n_in, n_out)
    orthogonal_init(layer, gain, generators)
    return layer


class Heads(NamedTuple):
    """The option heads at a batch of states, all ``[K, n, W, ...]``."""

    intra: torch.Tensor  # Box: the Gaussian means [K, n, W, A]; Discrete: the logits [K, n, W, A]
    beta: torch.Tensor  # termination probabilities [K, n, W]
    mu_logits: torch.Tensor  # logits of the policy over options [K, n, W]


class Agent(nn.Module):
    """The torso with the intra-option, option-policy and Q heads (one parameter buffer: PPO's actor + critic)."""

    def __init__(self, config: Config, generators: Sequence[torch.Generator], obs_shape: tuple[int, ...],
                 n_actions: int, continuous: bool) -> None:  # fmt: skip
        super().__init__()
        W, hidden = config.options, config.hidden_size
        self.options, self.n_actions, self.continuous = W, n_actions, continuous
        kind = torso_kind(config, obs_shape)
        self.torso = make_torso(kind, generators, obs_shape, hidden)
        features = self.torso.features
        self.intra = _head(generators, features, W * n_actions, 0.01)
        if continuous:
            self.actor_logstd = nn.Parameter(torch.zeros(len(generators), W, n_actions))
        self.mu = _head(generators, features, W, config.option_head_gain)
        self.critic_torso = None if config.shared_torso else make_torso(kind, generators, obs_shape, hidden)
        self.q_head = _head(generators, features, W, 1.0)

    def option_heads(self, features: torch.Tensor, termination: Termination, obs: torch.Tensor) -> Heads:
        k, n = features.shape[:2]
        intra = self.intra(features).view(k, n, self.options, self.n_actions)
        return Heads(intra, termination(features.detach(), obs), self.mu(features))

    def q(self, obs: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """``Q(s, .)`` ``[K, n, W]``; ``features`` are the torso's (used when the torso is shared)."""
        return self.q_head(features if self.critic_torso is None else self.critic_torso(obs))

    def log_prob(self, heads: Heads, options: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``log pi_w(a | s)`` of the given options and actions, ``[K, n]``."""
        index = options[..., None, None].expand(*options.shape, 1, self.n_actions)
        out = heads.intra.gather(2, index).squeeze(2)  # [K, n, A]
        if not self.continuous:
            return out.log_softmax(-1).gather(-1, actions.long()[..., None]).squeeze(-1)
        logstd = self.actor_logstd[:, None].expand_as(heads.intra).gather(2, index).squeeze(2)
        return gaussian_log_prob(actions, out, logstd)

    def log_prob_all(self, heads: Heads, actions: torch.Tensor) -> torch.Tensor:
        """``log pi_w(a | s)`` of the given actions under every option, ``[K, n, W]``."""
        if not self.continuous:
            index = actions.long()[..., None, None].expand(*actions.shape[:2], self.options, 1)
            return heads.intra.log_softmax(-1).gather(-1, index).squeeze(-1)
        return gaussian_log_prob(actions[:, :, None], heads.intra, self.actor_logstd[:, None])  # [K, 1, W, A]

    def entropy(self, heads: Heads, options: torch.Tensor) -> torch.Tensor:
        """Entropy of the given options' policies, averaged over the rows, ``[K]``."""
        if self.continuous:
            per_option = (self.actor_logstd + 0.5 * (1.0 + math.log(2 * math.pi))).sum(-1)  # [K, W]
            return per_option.gather(1, options).mean(1)
        index = options[..., None, None].expand(*options.shape, 1, self.n_actions)
        logits = heads.intra.gather(2, index).squeeze(2)
        logp = logits.log_softmax(-1)
        return -(logp.exp() * logp).sum(-1).mean(1)


class Termination(nn.Module):
    """``beta(s, w) = sigmoid(head(features))`` (with ``termination_floor`` f: ``f + (1 - f) sigmoid(.)``),
    initialised near ``initial_beta`` (then ``f + (1 - f) initial_beta``) everywhere; with ``learn_bias`` false
    the head's bias stays at ``logit(initial_beta)``."""

    def __init__(
        self,
        generators: Sequence[torch.Generator],
        features: int,
        options: int,
        initial_beta: float,
        gain: float = DEFAULT_HEAD_GAIN,
        floor: float = 0.0,
        on_observation: bool = False,
        learn_bias: bool = True,
    ) -> None:
        super().__init__()
        self.head = _head(generators, features, options, gain)
        self.floor, self.on_observation = floor, on_observation
        with torch.no_grad():
            self.head.bias.fill_(math.log(initial_beta / (1.0 - initial_beta)))
        if not learn_bias:  # a buffer, not a parameter: no optimiser sees it and no checkpoint holds it
            bias = self.head.bias.detach().clone()
            del self.head.bias
            self.head.register_buffer("bias", bias)

    def forward(self, features: torch.Tensor, obs: torch.Tensor | None = None) -> torch.Tensor:
        """``beta [K, n, W]`` from the torso's ``features`` or, with ``on_observation``, from ``obs [K, n, ...]``."""
        if self.on_observation and obs is None:
            raise ValueError("this termination head reads the observation: pass obs")
        x = obs.flatten(2).to(features.dtype) if self.on_observation else features
        beta = torch.sigmoid(self.head(x))
        return self.floor + (1.0 - self.floor) * beta if self.floor else beta


class VarianceCritic(nn.Module):
    """``sigma(s, w) = softplus(f(s))_w >= 0``, on its own torso (or the agent's features when shared)."""

    def __init__(self, config: Config, generators: Sequence[torch.Generator], obs_shape: tuple[int, ...],
                 features: int) -> None:  # fmt: skip
        super().__init__()
        shared = config.shared_torso
        kind = torso_kind(config, obs_shape)
        self.torso = None if shared else make_torso(kind, generators, obs_shape, config.hidden_size)
        self.head = _head(generators, features if shared else self.torso.features, config.options, 1.0)

    def forward(self, obs: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        return nn.functional.softplus(self.head(features if self.torso is None else self.torso(obs)))


class Networks:
    """The agent, its terminations and the variance critic of K trials, with one parameter buffer each."""

    def __init__(self, config: Config, trials: int | Sequence[int], obs_shape: tuple[int, ...],
                 action_space: gym.Space) -> None:  # fmt: skip
        seeds = [trials] if isinstance(trials, int) else list(trials)
        generators = [torch.Generator().manual_seed(s) for s in seeds]
        continuous = isinstance(action_space, gym.spaces.Box)
        n_actions = int(np.prod(action_space.shape)) if continuous else int(action_space.n)
        self.agent = Agent(config, generators, obs_shape, n_actions, continuous)
        features = self.agent.torso.features
        on_observation = config.termination_input == "observation"
        self.termination = Termination(
            generators, int(np.prod(obs_shape)) if on_observation else features, config.options,
            config.initial_beta, config.option_head_gain, config.termination_floor, on_observation,
            config.learn_termination_bias,
        )  # fmt: skip
        # Built last, so that it never changes the others' initialisation.
        self.sigma = (
            VarianceCritic(config, generators, obs_shape, features) if config.variance_critic else None
        )
        self.buffers = [ParameterBuffer(self.agent), ParameterBuffer(self.termination)]
        if self.sigma is not None:
            self.buffers.append(ParameterBuffer(self.sigma))
        self.names = ["agent", "termination", "sigma"][: len(self.buffers)]

    def evaluate(self, obs: torch.Tensor) -> tuple[Heads, torch.Tensor, torch.Tensor]:
        """Heads, ``Q [K, n, W]`` and ``sigma [K, n, W]`` (zeros without a variance critic) at ``obs``."""
        features = self.agent.torso(obs)
        heads = self.agent.option_heads(features, self.termination, obs)
        q = self.agent.q(obs, features)
        sigma = self.sigma(obs, features) if self.sigma is not None else torch.zeros_like(q)
        return heads, q, sigma

    def trial_state(self, k: int) -> dict[str, dict[str, torch.Tensor]]:
        return {name: buffer.trial_state(k) for name, buffer in zip(self.names, self.buffers, strict=True)}

    def load_trial_state(self, k: int, state: dict[str, dict[str, torch.Tensor]]) -> None:
        for name, buffer in zip(self.names, self.buffers, strict=True):
            buffer.load_trial_state(k, state[name])


# ---------------------------------------------------------------------------------------------- the option maths
def option_values(q: np.ndarray, sigma: np.ndarray, beta: np.ndarray, mu: np.ndarray, option: np.ndarray):
    """Arrival values of an option at a state: ``(U, U_sigma, V, sigma_V)``.

    ``q, sigma, beta, mu``: ``[..., W]`` at the states; ``option``: ``[...]`` the option that entered them.
    ``V(s) = sum_w mu(w|s) Q(s, w)``, ``sigma_V(s) = sum_w mu(w|s) sigma(s, w)``,
    ``U(s, w) = (1 - beta(s, w)) Q(s, w) + beta(s, w) V(s)`` and ``U_sigma`` the same mixture of sigma and sigma_V.
    """
    v, sigma_v = (mu * q).sum(-1), (mu * sigma).sum(-1)
    pick = lambda x: np.take_along_axis(x, option[..., None], -1)[..., 0]  # noqa: E731
    b, q_w, sigma_w = pick(beta), pick(q), pick(sigma)
    # written Q + beta (V - Q): with one option (V = Q) it is Q to the last bit
    return q_w + b * (v - q_w), sigma_w + b * (sigma_v - sigma_w), v, sigma_v


def _accumulate(x: np.ndarray, carry: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """``A_t = x_t + carry_t (1 - end_t) A_{t+1}``: GAE's backward sum of per-step errors ``x`` (:func:`gae` with
    zero values and these errors as rewards)."""
    return gae(x, carry, np.zeros((x.shape[0] + 1, *x.shape[1:])), 1.0, ends=ends)


def option_advantages(
    rewards: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    q_t: np.ndarray,
    u_tp1: np.ndarray,
    sigma_t: np.ndarray,
    u_sigma_tp1: np.ndarray,
    *,
    gamma: float,
    gae_lambda: float,
    variance_lambda: float,
    psi: float | np.ndarray,
) -> dict[str, np.ndarray]:
    """Advantages and critic targets of one rollout over the option chain; every array ``[T, ...]``.

    ``q_t = Q(s_t, w_t)``, ``sigma_t = sigma(s_t, w_t)``; ``u_tp1 = U(s_{t+1}, w_t)`` and ``u_sigma_tp1 =
    U_sigma(s_{t+1}, w_t)`` (:func:`option_values`; on a truncated step at the final observation; read nowhere on
    a terminal one). ``psi`` broadcasts against ``[T, ...]`` (``psi_{w_t}`` per step).

    ``delta_t = r_t + gamma (1 - terminated_t) U(s_{t+1}, w_t) - Q(s_t, w_t)`` (:func:`td_error`);
    ``A_Q = sum_k (gamma lambda)^k delta_{t+k}`` within the episode; the variance errors
    ``delta_t^2 + gamma_bar (1 - terminated_t) U_sigma(s_{t+1}, w_t) - sigma(s_t, w_t)``
    (:func:`variance_td_target`) and ``A_sigma`` their sum with ``gamma_bar lambda``. Returns ``advantages``
    (``A_Q - psi A_sigma``; exactly ``A_Q`` where psi is 0), ``q_advantages``, ``sigma_advantages``, ``deltas``,
    ``q_targets`` and ``sigma_targets`` (the lambda-returns).
    """
    terminated = np.asarray(terminated, bool)
    ends = terminated | np.asarray(truncated, bool)
    discounts = gamma * (1.0 - terminated)
    deltas = td_error(rewards, discounts, np.where(terminated, 0.0, u_tp1), q_t)
    adv_q = _accumulate(deltas, discounts * gae_lambda, ends)
    discounts_bar = gamma_bar(gamma, variance_lambda) * (1.0 - terminated)
    sigma_errors = variance_td_target(deltas, discounts_bar, np.where(terminated, 0.0, u_sigma_tp1)) - sigma_t
    adv_s = _accumulate(sigma_errors, discounts_bar * gae_lambda, ends)
    psi = np.asarray(psi, float)
    return {
        "advantages": np.where(psi == 0, adv_q, adv_q - psi * adv_s),
        "q_advantages": adv_q,
        "sigma_advantages": adv_s,
        "deltas": deltas,
        "q_targets": adv_q + q_t,
        "sigma_targets": adv_s + sigma_t,
    }


def option_targets(
    q: np.ndarray,
    sigma: np.ndarray,
    beta: np.ndarray,
    mu: np.ndarray,
    previous: np.ndarray,
    carried: np.ndarray,
    psi: np.ndarray,
    margin: float | np.ndarray,
) -> dict[str, np.ndarray]:
    """What the termination (eq. 6) and option-policy (eq. 7) gradients weigh, at states ``s``.

    ``q, sigma, beta, mu``: ``[..., W]``; ``previous``: ``[...]`` the option that entered ``s`` (read where
    ``carried``, i.e. ``s`` is not an episode start); ``psi``: ``psi_w``, and ``margin``: eq. 6's margin ``xi_w``
    (``deliberation_cost``, plus ``termination_target``'s :func:`termination_margins`), each broadcasting against
    ``[..., W]``.

    Returns ``termination`` ``[...]``: ``A_Q(s, w) - psi_w A_sigma(s, w) + xi_w`` for ``w =
    previous`` (0 where not carried), with ``A_Q = Q(s, w) - V(s)`` and ``A_sigma = sigma(s, w) - sigma_V(s)``;
    ``option`` ``[..., W]``: ``X(s, w') - sum_v mu(v|s) X(s, v)`` with ``X = Q - psi sigma``; ``option_weight``
    ``[...]``: ``beta(s, previous)`` where carried, 1 at an episode start.
    """
    _, _, v, sigma_v = option_values(q, sigma, beta, mu, previous)
    pick = lambda x: np.take_along_axis(x, previous[..., None], -1)[..., 0]  # noqa: E731
    psi = np.broadcast_to(psi, q.shape)
    psi_prev = pick(psi)
    margin_prev = pick(np.broadcast_to(margin, q.shape))
    termination = (pick(q) - v) - np.where(psi_prev == 0, 0.0, psi_prev * (pick(sigma) - sigma_v))
    x = q - psi * sigma
    return {
        "termination": np.where(carried, termination + margin_prev, 0.0),
        "option": x - (mu * x).sum(-1, keepdims=True),
        "option_weight": np.where(carried, pick(beta), 1.0),
    }


def switch_costs(
    fired: np.ndarray, beta_next: np.ndarray, terminated: np.ndarray, truncated: np.ndarray, cost: float
) -> np.ndarray:
    """The deliberation cost charged to each step's reward, ``[T, ...]`` (``deliberation_reward``).

    A switch is a fired termination of the running option (the option may then be drawn again: the cost is that
    of consulting mu, Harb et al. 2018, and its expectation ``cost * beta`` is what eq. 6's margin is the gradient
    of); episode starts are not charged. A termination that fires at ``s_{t+1}`` is charged to ``r_t``, the step
    that entered it, so that ``Q(s_t, w_t)`` is Harb et al.'s value with ``U(s', w) = (1 - beta) Q(s', w) +
    beta (V(s') - cost)``. ``fired[t]``: the termination fired at ``s_t``; ``beta_next[t] = beta(s_{t+1}, w_t)``
    (at a truncation, at the final observation). Where the draw at ``s_{t+1}`` is not in the rollout (its last
    step, a truncated step) the expected cost ``cost * beta_next`` is charged; a terminal step is charged 0.
    """
    charged = np.empty_like(beta_next)
    charged[:-1] = fired[1:]
    charged[-1] = beta_next[-1]
    charged = np.where(truncated, beta_next, charged)
    return cost * np.where(terminated, 0.0, charged)


def termination_margins(margins: np.ndarray, beta: np.ndarray, target: float, gain: float) -> np.ndarray:
    """``termination_target``'s margins, ``xi_w = gain (logit beta_w - logit target)``, ``[..., W]``.

    ``beta``: each option's mean termination probability at the states it entered in the rollout (NaN where it
    entered none: its margin stays as ``margins``; ``beta`` is clipped to [1e-6, 1 - 1e-6]). A margin xi_w adds to
    eq. 6's advantage of option w, so a positive one lowers its beta everywhere and a negative one raises it: an
    option that ends more often than ``target`` gets a positive margin, one that ends less often a negative one.
    Proportional in the logit, not a running sum: a multiplier that sums ``beta_w - target`` (tried first) overshot
    on HalfCheetah, grew to ~5 while the betas fell from 0.5, then took ~100 iterations to come back while one option
    stopped ending (beta 0.007 against a target of 0.05)."""
    b = np.clip(beta, 1e-6, 1.0 - 1e-6)
    error = np.log(b) - np.log1p(-b) - (math.log(target) - math.log1p(-target))
    return np.where(np.isfinite(beta), gain * error, margins)


# --------------------------------------------------------------------------------------------------- training
def multi_update_weights(
    beta: np.ndarray,
    mu: np.ndarray,
    previous: np.ndarray,
    carried: np.ndarray,
    options: np.ndarray,
    logp: np.ndarray,
    m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """MOC's multi-update weights of every option at each sample, ``(weight, log_rho)``, ``[..., W]`` each.

    ``beta, mu, logp``: ``[..., W]`` at the samples' states (``logp[..., w] = log pi_w(a_t | s_t)`` of the action
    taken), ``previous, carried, options``: ``[...]``. ``p(w) = (1 - beta(s_t, w_{t-1})) [w = w_{t-1}] + beta(s_t,
    w_{t-1}) mu(w | s_t)`` where a running option entered ``s_t``, ``mu(w | s_t)`` at an episode start: the chance
    that option w runs at ``s_t``. ``weight = (1 - m) onehot(w_t) + m p`` and ``log_rho = min(0, log pi_w(a_t | s_t)
    - log pi_{w_t}(a_t | s_t))`` (0 at ``w_t``). Without the truncation, ``sum_w p(w) rho_w f(w, a_t)`` has the
    expectation ``sum_w p(w) E_{a ~ pi_w} f(w, a)`` whatever option ran, which is what the running option's own
    sample ``f(w_t, a_t)`` estimates, so any m aims at the same objective; the truncation at 1 (Retrace's) bounds
    the loss where another option makes the action likelier than the running one (MOC leaves it unbounded).
    """
    width = mu.shape[-1]
    b = np.take_along_axis(beta, previous[..., None], -1)
    p = np.where(carried[..., None], (1.0 - b) * np.eye(width)[previous] + b * mu, mu)
    weight = (1.0 - m) * np.eye(width)[options] + m * p
    log_rho = np.minimum(logp - np.take_along_axis(logp, options[..., None], -1), 0.0)
    return weight, log_rho


def train(config: Config, *, run_dir: str | Path | None = None, **options: Any) -> Result:
    """Train one trial (a batch of one); with ``run_dir``, write its folder. ``options`` as :func:`train_batch`'s
    (the same as Safe PPO's ``train``)."""
    return train_batch([config], run_dirs=None if run_dir is None else [run_dir], **options)[0]


def train_batch(configs: Sequence[Config], **options: Any) -> list[Result]:
    """Train K trials at once in this process; ``configs`` may differ only in ``psi`` and ``seed``.

    Trial k writes ``run_dirs[k]`` (config.json, metrics.csv, episodes.csv, tensorboard/, checkpoint.pt) and its
    numbers equal those of ``train(configs[k])``. ``options``: ``run_dirs`` (None keeps everything in memory),
    ``resume`` (continue every trial from its checkpoint; lagging trials are first brought up to the others,
    :func:`safevar.deep.batch.catch_up`), ``progress`` (True for a bar, or a callable that gets each iteration's new
    steps), ``max_iterations`` (stop after that many iterations in this call, as if killed after the last
    checkpoint). The batch's driver (run folders, checkpoints and resume, the environment snapshots) is
    :func:`safevar.deep.batch.train_batch`.
    """
    return batch.train_batch(_Group, configs, **options)


class _Trials(batch.Trials):
    """Everything that changes during training, for K trials: networks, optimiser, normalisers, option state."""

    FORMAT, VERSION, RESULT = CHECKPOINT_FORMAT, CHECKPOINT_VERSION, Result
    RNG_KEYS = ("act_rng", "minibatch_rng")
    PER_ENV = (*batch.Trials.PER_ENV, "option", "new_episode")

    def __init__(self, configs: list[Config], obs_shape: tuple[int, ...], action_space: gym.Space) -> None:
        config = configs[0]
        budgets = budget.budgets(config)
        names = metric_names(config.options) + (budget.metric_names(len(budgets)) if budgets else ())
        # only with a target, so that other runs' metrics.csv and checkpoints stay as they were
        if config.termination_target:
            names += tuple(f"termination_margin_option_{w}" for w in range(config.options))
        super().__init__(configs, obs_shape, normalises_obs(config, obs_shape), names)
        self.w = config.options
        self.nets = Networks(config, [c.seed for c in configs], obs_shape, action_space)
        sgd = (self.nets.names.index("termination"),) if config.termination_optimizer == "sgd" else ()
        self.optimizer = BatchedAdam(self.nets.buffers, eps=1e-5, sgd=sgd)
        self.psi = np.stack([c.psi_per_option for c in configs])  # [K, W]
        # With a std budget each trial's psi_w are its own multipliers, moved after each update (safevar.deep.budget);
        # with one budget per option, the returns after each option's initiations are tracked per env.
        self.multipliers = budget.Multipliers(configs, self.psi) if budgets else None
        per_option = len(budgets) > 1
        self.initiations = budget.Initiations(self.k, self.e, self.w) if per_option else None
        self.option = np.zeros((self.k, self.e), np.int64)  # the option that entered the current state
        self.new_episode = np.ones((self.k, self.e), bool)  # the current state starts an episode
        # with termination_target, each option's eq. 6 margin xi_w [K, W] (termination_margins)
        self.margins = np.zeros((self.k, self.w)) if config.termination_target else None
        self.warned: list[set[str]] = [set() for _ in configs]

    def save(self, k: int) -> dict[str, Any]:
        return {"networks": self.nets.trial_state(k), "optimizer": self.optimizer.trial_state(k)}

    def save_records(self, k: int) -> dict[str, Any]:
        records: dict[str, Any] = {"warned": sorted(self.warned[k])}
        if self.multipliers is not None:
            records["budget"] = self.multipliers.save(k)
        if self.initiations is not None:
            records["initiations"] = self.initiations.save(k)
        if self.margins is not None:
            records["termination_margins"] = self.margins[k].tolist()
        return records

    def load(self, k: int, ckpt: dict[str, Any]) -> None:
        metrics = ckpt["metrics"]
        if metrics.shape[1] < len(self.metric_names):  # written before option_action_divergence: NaN there
            pad = torch.full((metrics.shape[0], len(self.metric_names) - metrics.shape[1]), math.nan)
            ckpt["metrics"] = torch.cat([metrics, pad.to(metrics.dtype)], 1)
        self.nets.load_trial_state(k, ckpt["networks"])
        self.optimizer.load_trial_state(k, ckpt["optimizer"])
        self.warned[k] = set(ckpt["warned"])
        if self.multipliers is not None:
            self.multipliers.load(k, ckpt["budget"])
            self.psi[k] = self.multipliers.psi[k]
        if self.initiations is not None:
            self.initiations.load(k, ckpt["initiations"])
        if self.margins is not None:
            if "termination_margins" not in ckpt:
                raise ValueError(
                    "the checkpoint has no termination margins: it was written without termination_target"
                )
            self.margins[k] = np.asarray(ckpt["termination_margins"], float)

    def parameters(self, k: int) -> dict[str, torch.Tensor]:
        return {f"{net}.{n}": t for net, state in self.nets.trial_state(k).items() for n, t in state.items()}

    def restart_episodes(self, obs: np.ndarray) -> None:
        super().restart_episodes(obs)
        self.new_episode[:] = True  # fresh episodes draw fresh options
        if self.initiations is not None:  # the episodes in progress are gone, and their initiations with them
            self.initiations = budget.Initiations(self.k, self.e, self.w)


class _Group(batch.TrialGroup):
    """The batch's vector env and state; the rest is the shared driver's (:class:`safevar.deep.batch.TrialGroup`)."""

    SCALARS, VERSION = "deep_safe_oc", CHECKPOINT_VERSION

    def make_envs(self, config: Config, num_envs: int) -> gym.vector.VectorEnv:
        return make_vector_env(config, num_envs)

    def make_trials(self, configs: list[Config]) -> _Trials:
        obs_shape = tuple(self.envs.single_observation_space.shape)
        return _Trials(configs, obs_shape, self.envs.single_action_space)

    def rollout(self) -> dict[str, Any]:
        return _rollout(self)

    def learn(self, rollout: dict[str, Any]) -> dict[str, Any]:
        return _learn(self, rollout)

    def observe(self, k: int, row: dict[str, float], stats: dict[str, np.ndarray]) -> None:
        _warn(self.state, k, row, float(stats["mean_beta"][k]))
        config = self.state.configs[k]
        budget.warn_capped(self.state, k, row, f"deep Safe OC (psi {config.psi}, seed {config.seed})")

    @staticmethod
    def read_checkpoint(path: Path) -> dict[str, Any]:
        return load_checkpoint(path)


def _sample(probs: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Inverse-CDF draws from the rows of ``probs [..., n]`` with uniforms ``u [...]``."""
    cum = np.cumsum(probs, -1)
    return np.minimum((cum <= u[..., None] * cum[..., -1:]).sum(-1), probs.shape[-1] - 1)


def _softmax(logits: np.ndarray) -> np.ndarray:
    z = np.exp(logits - logits.max(-1, keepdims=True))
    return z / z.sum(-1, keepdims=True)


def _choose_options(beta: np.ndarray, mu: np.ndarray, previous: np.ndarray, new_episode: np.ndarray,
                    u_term: np.ndarray, u_option: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The option at each state: ``mu``'s draw at an episode start or where the entering option terminated
    (``u_term < beta(s, previous)``), the entering option otherwise. Returns ``(option, terminated)``."""
    b = np.take_along_axis(beta, previous[..., None], -1)[..., 0]
    fired = ~new_episode & (u_term < b)
    return np.where(new_episode | fired, _sample(mu, u_option), previous), fired


def _rollout(part: _Group) -> dict[str, Any]:
    """``num_steps`` steps of every env: choose the option (terminate / mu), act with it, step the envs."""
    state, envs = part.state, part.envs
    config = state.configs[0]
    k_trials, n_envs, steps = state.k, state.e, config.num_steps
    agent = state.nets.agent
    obs_shape = state.obs_raw.shape[2:]
    space = envs.single_action_space
    frac = 1.0 - state.iteration / config.num_iterations if config.anneal_lr else 1.0
    lrs = [config.learning_rate, config.termination_learning_rate, config.sigma_learning_rate]
    act_shape = (agent.n_actions,) if agent.continuous else ()
    out: dict[str, Any] = {
        "lrs": [frac * lr for lr in lrs][: len(state.nets.buffers)],
        "obs": np.zeros((k_trials, steps, n_envs, *obs_shape), np.float32),  # trial-major: [K, T * E] views
        "actions": np.zeros((k_trials, steps, n_envs, *act_shape), np.float32),
        "options": np.zeros((k_trials, steps, n_envs), np.int64),
        "previous": np.zeros((k_trials, steps, n_envs), np.int64),
        "carried": np.zeros((k_trials, steps, n_envs), bool),
        "fired": np.zeros((k_trials, steps, n_envs), bool),
        "rewards": np.zeros((k_trials, steps, n_envs)),
        "terminated": np.zeros((k_trials, steps, n_envs), bool),
        "truncated": np.zeros((k_trials, steps, n_envs), bool),
        "final_obs": np.zeros((k_trials, steps, n_envs, *obs_shape), np.float32),
        "finished": [[] for _ in range(k_trials)],
    }
    tracker = state.initiations  # one std budget per option: the returns after each initiation
    if tracker is not None:
        out["after_initiation"] = tracker.fresh()
    if agent.continuous:
        std = np.exp(agent.actor_logstd.detach().numpy().astype(np.float64))  # [K, W, A]
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    obs = part.obs
    for t in range(steps):
        out["obs"][:, t] = obs
        with torch.no_grad():
            x = pad_rows(torch.from_numpy(obs))
            features = agent.torso(x)
            heads = agent.option_heads(features, state.nets.termination, x)
        intra = heads.intra[:, :n_envs].numpy().astype(np.float64)  # [K, E, W, A]
        beta = heads.beta[:, :n_envs].numpy().astype(np.float64)
        mu = _softmax(heads.mu_logits[:, :n_envs].numpy().astype(np.float64))
        # Each trial draws the same numbers every step from its own stream, whatever happens: K-independent.
        draws = [rng.random((3, n_envs)) for rng in state.action_rngs]
        noise = np.stack([rng.standard_normal((n_envs, *act_shape)) for rng in state.action_rngs])
        u_term, u_option, u_action = (np.stack([d[i] for d in draws]) for i in range(3))
        option, fired = _choose_options(beta, mu, state.option, state.new_episode, u_term, u_option)
        out["options"][:, t], out["previous"][:, t] = option, state.option
        out["carried"][:, t], out["fired"][:, t] = ~state.new_episode, fired
        chosen = np.take_along_axis(intra, option[..., None, None], 2)[:, :, 0]  # [K, E, A]
        if agent.continuous:
            sd = np.take_along_axis(std[:, None], option[..., None, None], 2)[:, :, 0]
            action = chosen + sd * noise
            env_action = np.clip(action, low, high).reshape(k_trials * n_envs, *act_shape)
        else:
            action = _sample(_softmax(chosen), u_action)
            env_action = action.reshape(-1)
        out["actions"][:, t] = action
        if tracker is not None:  # mu was drawn where an episode started or a termination fired
            tracker.initiate(state.new_episode | fired, option, state.episode_return)
        # counts the steps and episodes, scales the rewards, updates the observation statistics
        raw_next, reward, terminated, truncated, done, info = state.step(envs, env_action)
        if tracker is not None:  # the episodes that end here, before their counters restart
            tracker.end(done, state.episode_return, out["after_initiation"])
        if state.return_rms is not None:
            reward = state.normalise_reward(reward, done)
        out["rewards"][:, t] = reward
        out["terminated"][:, t] = terminated
        if truncated.any():
            out["final_obs"][:, t][truncated] = state.final_obs(truncated, info)[truncated]
            out["truncated"][:, t] = truncated
        state.end_episodes(done, out["finished"])
        state.option, state.new_episode = option, done  # the option resets where an episode ended
        state.obs_raw = raw_next
        obs = normalise_obs(raw_next, state.obs_rms, config.clip_obs)
    part.obs = obs
    return out


class Minibatch(NamedTuple):
    """One minibatch of every trial, ``[K, B, ...]``: what the losses read."""

    obs: torch.Tensor
    actions: torch.Tensor
    options: torch.Tensor  # w_t, int64
    previous: torch.Tensor  # w_{t-1}, int64 (read where carried)
    logp_old: torch.Tensor
    q_old: torch.Tensor  # Q(s_t, w_t) of the rollout
    advantages: torch.Tensor  # A_Q - psi_w A_sigma
    q_targets: torch.Tensor
    sigma_targets: torch.Tensor
    termination: torch.Tensor  # eq. 6's A_Q - psi A_sigma + xi at (s_t, w_{t-1}); 0 at episode starts
    option: torch.Tensor  # eq. 7's X - baseline, [K, B, W]
    option_weight: torch.Tensor  # beta(s_t, w_{t-1}), or 1 at an episode start
    carried: torch.Tensor  # bool: s_t was entered by a running option (not an episode start)
    # with option_multi_update, [K, B, 4, W]: each option's weight, log_rho (multi_update_weights), log pi_w(a_t |
    # s_t) and Q(s_t, w) of the rollout; [K, B, 0] without
    multi: torch.Tensor


def weighted_surrogate(
    log_ratio: torch.Tensor, advantages: torch.Tensor, weight: torch.Tensor, config: Any
) -> torch.Tensor:
    """PPO's clipped surrogate of every option at once, per trial ``[K]``: ``mean_rows sum_w weight_w max(-A r_w,
    -A clip(r_w, 1 - eps, 1 + eps))``; ``log_ratio, weight``: ``[K, B, W]`` (``r_w`` includes the importance ratio),
    ``advantages``: ``[K, B]``, normalised per minibatch as :func:`safevar.deep.ppo.clipped_surrogate` does. With
    ``weight = onehot(w_t)`` it is that function on the running option's ratio."""
    adv = ppo.normalised_advantages(advantages, config)[..., None]
    return (weight * ppo.clipped_terms(log_ratio, adv, config)).sum(-1).mean(1)


def weighted_value_loss(
    new: torch.Tensor, old: torch.Tensor, targets: torch.Tensor, weight: torch.Tensor, config: Any
) -> torch.Tensor:
    """:func:`safevar.deep.ppo.value_loss` of every option at once, ``[K]``: ``new, old, weight`` ``[K, B, W]``,
    ``targets`` ``[K, B]`` (the running option's target serves every option, as in MOC)."""
    return 0.5 * (weight * ppo.value_errors(new, old, targets[..., None], config)).sum(-1).mean(1)


def losses(config: Config, nets: Networks, mb: Minibatch) -> dict[str, torch.Tensor]:
    """Every loss of one minibatch, per trial ``[K]``; ``total`` is what the update minimises.

    ``total = policy - ent_coef entropy + vf_coef value + variance + termination + option_policy
    - option_ent_coef option_policy_entropy``.
    """
    features = nets.agent.torso(mb.obs)
    heads = nets.agent.option_heads(features, nets.termination, mb.obs)
    # Intra-option policies (eq. 5): PPO's clipped surrogate on the penalised advantage.
    log_ratio = nets.agent.log_prob(heads, mb.options, mb.actions) - mb.logp_old
    multi = config.option_multi_update > 0
    if multi:  # every option on every sample (MOC), weighted by multi_update_weights
        weight, log_rho, logp_old, q_old = mb.multi.unbind(2)
        critic_weight = weight * log_rho.exp()
        log_ratio_all = nets.agent.log_prob_all(heads, mb.actions) - logp_old + log_rho
        policy = weighted_surrogate(log_ratio_all, mb.advantages, weight, config)
    else:
        policy = ppo.clipped_surrogate(log_ratio, mb.advantages, config)
    entropy = nets.agent.entropy(heads, mb.options)
    # Critics.
    q_all = nets.agent.q(mb.obs, features)
    if multi:
        value = weighted_value_loss(q_all, q_old, mb.q_targets, critic_weight, config)
    else:
        q = q_all.gather(-1, mb.options[..., None]).squeeze(-1)
        value = ppo.value_loss(q, mb.q_old, mb.q_targets, config)
    variance = torch.zeros_like(value)
    if nets.sigma is not None:
        sigma_all = nets.sigma(mb.obs, features)
        if multi:
            variance = 0.5 * (critic_weight * (sigma_all - mb.sigma_targets[..., None]) ** 2).sum(-1).mean(1)
        else:
            sigma = sigma_all.gather(-1, mb.options[..., None]).squeeze(-1)
            variance = 0.5 * ((sigma - mb.sigma_targets) ** 2).mean(1)
    # Terminations (eq. 6): the gradient of beta(s, w) (A_Q - psi_w A_sigma + xi), at the states w entered.
    beta = heads.beta.gather(-1, mb.previous[..., None]).squeeze(-1)
    termination = (beta * mb.termination).mean(1)
    # Policy over options (eq. 7): the weight times sum_w' grad mu(w'|s) (X(s, w') - baseline).
    option_adv = mb.option
    if config.norm_adv and config.norm_option_adv:
        option_adv = option_adv / (option_adv.flatten(1).std(1)[:, None, None] + 1e-8)
    logp_mu = heads.mu_logits.log_softmax(-1)
    mu = logp_mu.exp()
    option_policy = -(mb.option_weight * (mu * option_adv).sum(-1)).mean(1)
    if config.option_entropy == "combined":  # DAC: (1 - c) onehot(w_prev) + c mu, c = beta(s, w_prev) or 1
        c = torch.where(mb.carried, beta, torch.ones_like(beta))[..., None]
        onehot = nn.functional.one_hot(mb.previous, mu.shape[-1]).to(mu.dtype)
        high = (1.0 - c) * onehot + c * mu
        option_entropy = -(high * high.clamp_min(1e-30).log()).sum(-1).mean(1)
    else:
        option_entropy = -(mu * logp_mu).sum(-1).mean(1)
    total = config.vf_coef * value + variance
    if config.learn_options:  # (off: policy evaluation of fixed options, e.g. against the exact option model)
        total = total + policy + termination + option_policy
        if config.ent_coef:
            total = total - config.ent_coef * entropy
        if config.option_ent_coef:
            total = total - config.option_ent_coef * option_entropy
    return {
        "total": total,
        "policy_loss": policy,
        "value_loss": value,
        "variance_loss": variance,
        "termination_loss": termination,
        "option_policy_loss": option_policy,
        "entropy": entropy,
        "option_policy_entropy": option_entropy,
        **ppo.kl_and_clip(log_ratio, config),
    }


def _learn(part: _Group, rollout: dict[str, Any]) -> dict[str, Any]:
    """The rollout's critics and option heads at once, the advantages and targets, then the update."""
    state = part.state
    config = state.configs[0]
    nets = state.nets
    k_trials, n_envs, steps = state.k, state.e, config.num_steps
    rows = steps * n_envs
    obs_shape = state.obs_raw.shape[2:]
    flat_obs = torch.from_numpy(rollout["obs"].reshape(k_trials, rows, *obs_shape))
    flat_act = torch.from_numpy(rollout["actions"].reshape(k_trials, rows, *rollout["actions"].shape[3:]))
    flat_opt = torch.from_numpy(rollout["options"].reshape(k_trials, rows))

    def numpy64(x: torch.Tensor, n: int) -> np.ndarray:
        return x[:, :n].numpy().astype(np.float64)

    with torch.no_grad():
        seen = pad_rows(torch.cat([flat_obs, torch.from_numpy(part.obs)], dim=1))  # S_0 .. S_T
        heads, q, sigma = nets.evaluate(seen)
        n = rows + n_envs
        q_all, sigma_all, beta_all = numpy64(q, n), numpy64(sigma, n), numpy64(heads.beta, n)
        mu_all = _softmax(numpy64(heads.mu_logits, n))
        padded = (
            pad_rows(torch.cat([flat_opt, flat_opt[:, :n_envs]], 1)),
            pad_rows(torch.cat([flat_act, flat_act[:, :n_envs]], 1)),
        )
        logp_old = nets.agent.log_prob(heads, *padded)[:, :rows]
        logp_all = (
            numpy64(nets.agent.log_prob_all(heads, padded[1]), rows) if config.option_multi_update else None
        )
        final = None
        if rollout["truncated"].any():
            final_in = pad_rows(torch.from_numpy(rollout["final_obs"].reshape(k_trials, rows, *obs_shape)))
            f_heads, f_q, f_sigma = nets.evaluate(final_in)
            final = (numpy64(f_q, rows), numpy64(f_sigma, rows), numpy64(f_heads.beta, rows),
                     _softmax(numpy64(f_heads.mu_logits, rows)))  # fmt: skip

    # [K, length * E, ...] -> [length, K, E, ...]
    def time_major(x: np.ndarray, length: int = steps) -> np.ndarray:
        return np.moveaxis(x.reshape(k_trials, length, n_envs, *x.shape[2:]), 1, 0)

    q_t, sigma_t, beta_t, mu_t = (time_major(a, steps + 1) for a in (q_all, sigma_all, beta_all, mu_all))
    options = rollout["options"].transpose(1, 0, 2)  # [T, K, E]
    u, u_sigma, _, _ = option_values(q_t[1:], sigma_t[1:], beta_t[1:], mu_t[1:], options)
    truncated = rollout["truncated"].transpose(1, 0, 2)
    if final is not None:
        f_u, f_u_sigma, _, _ = option_values(*(time_major(a) for a in final), options)
        u, u_sigma = np.where(truncated, f_u, u), np.where(truncated, f_u_sigma, u_sigma)
    pick = lambda x: np.take_along_axis(x, options[..., None], -1)[..., 0]  # noqa: E731
    psi_t = state.psi[np.arange(k_trials)[None, :, None], options]  # psi_{w_t}, [T, K, E]
    terminated = rollout["terminated"].transpose(1, 0, 2)
    rewards = rollout["rewards"].transpose(1, 0, 2)
    if config.deliberation_reward:
        beta_next = pick(beta_t[1:])  # beta(s_{t+1}, w_t); at a truncation, at the final observation
        if final is not None:
            beta_next = np.where(truncated, pick(time_major(final[2])), beta_next)
        fired = rollout["fired"].transpose(1, 0, 2)
        rewards = rewards - switch_costs(fired, beta_next, terminated, truncated, config.deliberation_cost)
    targets = option_advantages(
        rewards, terminated, truncated,
        pick(q_t[:-1]), u, pick(sigma_t[:-1]), u_sigma,
        gamma=config.gamma, gae_lambda=config.gae_lambda, variance_lambda=config.variance_lambda, psi=psi_t,
    )  # fmt: skip
    previous = rollout["previous"].transpose(1, 0, 2)
    carried = rollout["carried"].transpose(1, 0, 2)
    margin = config.deliberation_cost  # with termination_target, plus each option's own xi_w
    if state.margins is not None:
        margin = config.deliberation_cost + state.margins[None, :, None, :]
    heads_t = option_targets(
        q_t[:-1], sigma_t[:-1], beta_t[:-1], mu_t[:-1], previous, carried, state.psi[None, :, None, :], margin
    )  # fmt: skip

    def trial_major(x: np.ndarray) -> torch.Tensor:  # [T, K, E, ...] -> [K, T * E, ...] float32
        x = np.ascontiguousarray(np.moveaxis(x, 0, 1), np.float32)
        return torch.from_numpy(x.reshape(k_trials, rows, *x.shape[3:]))

    old_q = pick(q_t[:-1])
    multi = np.zeros((steps, k_trials, n_envs, 0))
    if logp_all is not None:
        logp_t = time_major(logp_all)
        weight, log_rho = multi_update_weights(
            beta_t[:-1], mu_t[:-1], previous, carried, options, logp_t, config.option_multi_update
        )
        multi = np.stack([weight, log_rho, logp_t, q_t[:-1]], axis=-2)  # [T, K, E, 4, W]
    data = Minibatch(
        obs=flat_obs, actions=flat_act, options=flat_opt,
        previous=torch.from_numpy(rollout["previous"].reshape(k_trials, rows)), logp_old=logp_old,
        q_old=trial_major(old_q), advantages=trial_major(targets["advantages"]),
        q_targets=trial_major(targets["q_targets"]), sigma_targets=trial_major(targets["sigma_targets"]),
        termination=trial_major(heads_t["termination"]), option=trial_major(heads_t["option"]),
        option_weight=trial_major(heads_t["option_weight"]),
        carried=torch.from_numpy(rollout["carried"].reshape(k_trials, rows)), multi=trial_major(multi),
    )  # fmt: skip
    stats = _update(config, state, rollout["lrs"], data)
    explained = {
        "explained_variance_value": (old_q, targets["q_targets"]),
        "explained_variance_sigma": (pick(sigma_t[:-1]), targets["sigma_targets"]),
    }
    for name, (old, target) in explained.items():
        old, target = np.moveaxis(old, 1, 0), np.moveaxis(target, 1, 0)  # [K, T, E]
        stats[name] = np.array([explained_variance(old[k], target[k]) for k in range(k_trials)])
    if nets.sigma is None:
        stats["explained_variance_sigma"][:] = np.nan
    log_std = nets.agent.actor_logstd.detach().numpy().astype(np.float64) if nets.agent.continuous else None
    divergence = action_divergence(numpy64(heads.intra, rows), log_std)
    if state.multipliers is not None:  # the budget's step, after the update: psi_w for the next iteration
        per_trial = (
            rollout["after_initiation"]
            if state.initiations is not None
            else [[returns] for returns in rollout["finished"]]
        )
        stats.update(budget.step_all(state.multipliers, per_trial))
        state.psi[:] = state.multipliers.psi
    diagnostics = option_diagnostics(rollout, beta_t[:-1], mu_t[:-1])
    # termination_target, after the update: the margins of the next iteration from this rollout's betas
    if state.margins is not None:
        measured = np.stack([diagnostics[f"beta_option_{w}"] for w in range(state.w)], -1)  # [K, W]
        state.margins = termination_margins(
            state.margins, measured, config.termination_target, config.termination_target_gain
        )
        stats.update({f"termination_margin_option_{w}": state.margins[:, w].copy() for w in range(state.w)})
    return {**stats, **diagnostics, "option_action_divergence": divergence}


def action_divergence(intra: np.ndarray, log_std: np.ndarray | None) -> np.ndarray:
    """How far apart the options' action distributions are at the same states, per trial ``[K]`` (NaN for one
    option): the mean over the states and the unordered option pairs ``(i, j)`` of, for Gaussians (``log_std
    [K, W, A]``, ``intra [K, n, W, A]`` the means), the symmetric KL ``KL(pi_i || pi_j) + KL(pi_j || pi_i) =
    sum_a [(s_i^2 + d^2) / (2 s_j^2) + (s_j^2 + d^2) / (2 s_i^2) - 1]`` with ``d = m_i - m_j`` (the policies
    before the env's action clip); for a Discrete space (``log_std`` None, ``intra`` the logits) the total
    variation ``0.5 sum_a |pi_i(a|s) - pi_j(a|s)|`` in [0, 1]."""
    k, w = intra.shape[0], intra.shape[2]
    if w < 2:
        return np.full(k, np.nan)
    i, j = np.triu_indices(w, 1)
    if log_std is None:
        probs = _softmax(intra)
        apart = 0.5 * np.abs(probs[:, :, i] - probs[:, :, j]).sum(-1)  # [K, n, pairs]
    else:
        var = np.exp(2.0 * log_std)[:, None]  # [K, 1, W, A]
        d2 = (intra[:, :, i] - intra[:, :, j]) ** 2
        var_i, var_j = var[:, :, i], var[:, :, j]
        apart = (0.5 * ((var_i + d2) / var_j + (var_j + d2) / var_i) - 1.0).sum(-1)
    return apart.mean((1, 2))


def option_diagnostics(rollout: dict[str, Any], beta: np.ndarray, mu: np.ndarray) -> dict[str, np.ndarray]:
    """Per trial ``[K]``: each option's share of the steps, its mean beta at the states it entered, the rate at
    which terminations fired, the mean option duration (steps per activation: an episode start or a fired
    termination), the entropy of mu over the rollout's states, and the mean beta (for the saturation warning).

    ``beta, mu``: ``[T, K, E, W]`` at the rollout's states; the rest from the rollout (``[K, T, E]``).
    """
    options, previous, carried, fired = (rollout[n] for n in ("options", "previous", "carried", "fired"))
    beta = np.moveaxis(beta, 0, 1)  # [K, T, E, W]
    entered_beta = np.take_along_axis(beta, previous[..., None], -1)[..., 0]  # beta(s_t, w_{t-1})
    rows = options[0].size
    activations = (~carried).sum((1, 2)) + fired.sum((1, 2))
    out = {"option_policy_entropy": -(mu * np.log(np.maximum(mu, 1e-300))).sum(-1).mean((0, 2))}
    with np.errstate(invalid="ignore", divide="ignore"):  # NaN where nothing was entered
        out["termination_rate"] = fired.sum((1, 2)) / carried.sum((1, 2))
        out["mean_option_duration"] = np.where(activations > 0, rows / np.maximum(activations, 1), np.nan)
        out["mean_beta"] = (entered_beta * carried).sum((1, 2)) / carried.sum((1, 2))
        for w in range(beta.shape[-1]):
            out[f"usage_option_{w}"] = (options == w).mean((1, 2))
            entered = carried & (previous == w)
            out[f"beta_option_{w}"] = (entered_beta * entered).sum((1, 2)) / entered.sum((1, 2))
    return out


def _update(config: Config, state: _Trials, lrs: list[float], data: Minibatch) -> dict[str, np.ndarray]:
    """The PPO epochs over the batch (:func:`safevar.deep.ppo.update`) with :func:`losses`; the option policy's
    entropy is a loss term, not a reported statistic."""
    nets = state.nets
    stats = ppo.update(
        config, state.minibatch_rngs, state.optimizer, nets.buffers, lrs, data,
        lambda mb: losses(config, nets, Minibatch(*mb)), untracked=("option_policy_entropy",),
    )  # fmt: skip
    if nets.sigma is None:
        stats["variance_loss"] = np.full(data.advantages.shape[0], np.nan)
    return stats


def _warn(state: _Trials, k: int, row: dict[str, float], mean_beta: float) -> None:
    """Log (once per trial and kind) an option that takes over the steps, or terminations that saturate."""
    config = state.configs[k]
    usage = [row[f"usage_option_{w}"] for w in range(state.w)]
    where = f"deep Safe OC (psi {config.psi}, seed {config.seed}), iteration {state.iteration}"
    if state.w > 1 and max(usage) >= USAGE_WARNING and "usage" not in state.warned[k]:
        state.warned[k].add("usage")
        log.warning("%s: option %d takes %.0f%% of the steps", where, int(np.argmax(usage)), 100 * max(usage))
    if math.isfinite(mean_beta) and not BETA_SATURATION <= mean_beta <= 1 - BETA_SATURATION:
        if "beta" not in state.warned[k]:
            state.warned[k].add("beta")
            log.warning("%s: the terminations saturate (mean beta %.4f)", where, mean_beta)


# ------------------------------------------------------------------------------------------------- evaluation
def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and validate a deep Safe OC checkpoint; a corrupt or foreign file is a ValueError."""
    return ckpt_io.load_checkpoint(path, CHECKPOINT_FORMAT, (CHECKPOINT_VERSION,), name="deep Safe OC")


def policy_from_checkpoint(ckpt: dict[str, Any]) -> tuple[Config, Networks, RunningMeanStd | None, gym.Space]:
    """The config, the networks (a batch of one), the frozen observation statistics and the action space."""
    try:
        config = config_from_dict(Config, ckpt["config"])
        envs = make_vector_env(dataclasses.replace(config, async_envs=False), num_envs=1)
        obs_shape, space = tuple(envs.single_observation_space.shape), envs.single_action_space
        envs.close()
        nets = Networks(config, [0], obs_shape, space)
        nets.load_trial_state(0, ckpt["networks"])
        rms = None
        if normalises_obs(config, obs_shape):
            rms = RunningMeanStd(1, obs_shape)
            rms.load_trial_state(0, ckpt["obs_rms"])
    except (KeyError, RuntimeError, TypeError, AttributeError) as exc:
        raise ValueError(
            f"checkpoint is incomplete or inconsistent: {' '.join(str(exc).split())[:200]}"
        ) from None
    return config, nets, rms, space


def evaluate(
    ckpt: dict[str, Any],
    episodes: int = 100,
    *,
    seed: int = 10_000,
    deterministic: bool = False,
    num_envs: int = 10,
) -> np.ndarray:
    """Raw returns of ``episodes`` fresh episodes of the checkpoint's options, with frozen obs statistics.

    The episodes are split evenly over ``num_envs`` envs, each counting only its own quota; each episode starts
    with an option drawn from mu, which then terminates and is redrawn as in training. ``deterministic`` takes the
    policies' means (or most likely actions), mu's most likely option and terminates where ``beta > 0.5``.
    """
    quota = episode_quotas(episodes, num_envs)
    config, nets, rms, space = policy_from_checkpoint(ckpt)
    envs = make_vector_env(dataclasses.replace(config, async_envs=False), num_envs=len(quota))
    rng = np.random.default_rng(seed)
    n = len(quota)
    agent = nets.agent
    returns: list[float] = []
    counts, running = np.zeros(n, np.int64), np.zeros(n)
    option, new_episode = np.zeros((1, n), np.int64), np.ones((1, n), bool)
    try:
        obs, _ = envs.reset(seed=seed)
        while (counts < quota).any():
            with torch.no_grad():
                x = torch.from_numpy(normalise_obs(obs[None].astype(np.float64), rms, config.clip_obs))
                heads = agent.option_heads(agent.torso(x), nets.termination, x)
            intra = heads.intra.numpy().astype(np.float64)
            beta, mu = (
                heads.beta.numpy().astype(np.float64),
                _softmax(heads.mu_logits.numpy().astype(np.float64)),
            )
            u = rng.random((3, 1, n))
            if deterministic:
                u[0], mu = 0.5, (mu == mu.max(-1, keepdims=True)).astype(float)
            option, _ = _choose_options(beta, mu, option, new_episode, u[0], u[1])
            chosen = np.take_along_axis(intra, option[..., None, None], 2)[0, :, 0]
            if agent.continuous:
                std = np.exp(agent.actor_logstd.detach().numpy()[0].astype(np.float64))[option[0]]
                action = chosen if deterministic else chosen + std * rng.standard_normal(chosen.shape)
                action = np.clip(action, space.low, space.high)
            else:
                probs = _softmax(chosen)
                action = probs.argmax(-1) if deterministic else _sample(probs, u[2, 0])
            obs, reward, terminated, truncated, _ = envs.step(action)
            running += reward
            new_episode = (terminated | truncated)[None]
            for i in np.flatnonzero(new_episode[0]):
                if counts[i] < quota[i]:
                    returns.append(float(running[i]))
                    counts[i] += 1
                running[i] = 0.0
    finally:
        envs.close()
    return np.asarray(returns)


def tabular_options(
    nets: Networks, observations: np.ndarray, rms: RunningMeanStd | None = None, clip_obs: float = 10.0
) -> dict[str, np.ndarray]:
    """The options (and critics) of trial 0 of ``nets`` as tables over the states of a tabular model.

    ``observations [S, *obs_shape]``: the raw observation of each tabular state (a one-hot vector, or the state's
    image), normalised with ``rms`` as in training. Returns ``intra_policy [S, W, A]`` (Discrete actions only),
    ``termination [S, W]``, ``option_policy [S, W]``, ``q [S, W]`` and ``sigma [S, W]`` in float64, ready for
    :func:`safevar.tabular.option_model.option_model` and :mod:`safevar.exact`: the learned options evaluated
    exactly.
    """
    if nets.agent.continuous:
        raise ValueError("tabular options need a Discrete action space")
    x = normalise_obs(np.asarray(observations, np.float64)[None], rms, clip_obs)
    with torch.no_grad():
        heads, q, sigma = nets.evaluate(pad_rows(torch.from_numpy(x)))
    n = len(observations)
    as64 = lambda t: t[0, :n].numpy().astype(np.float64)  # noqa: E731
    return {
        "intra_policy": _softmax(as64(heads.intra)),
        "termination": as64(heads.beta),
        "option_policy": _softmax(as64(heads.mu_logits)),
        "q": as64(q),
        "sigma": as64(sigma),
    }
