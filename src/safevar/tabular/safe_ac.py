"""Tabular Safe Actor-Critic (paper section 3, equations 1-3).

A softmax actor ``pi(a|s) = softmax(theta[s] / temperature)`` follows the gradient of the safe objective
``sum_a pi(a|s) (Q(s, a) - psi * sigma(s, a))``. Two critics learn on-policy (SARSA-style) from the same stream:

- ``Q``:     ``delta_t = r + gamma * Q(s', a') - Q(s, a)``; no bootstrap when ``s'`` is terminal, a bootstrap when the
  time limit truncates the episode (a time limit is not a terminal state).
- ``sigma``: ``delta^sigma_t = delta_t^2 + gamma_bar * sigma(s', a') - sigma(s, a)``, ``gamma_bar = (gamma*lambda)^2``
  (eq. 1, the direct estimate of Sherstan et al. 2018).
- Actor:     ``theta[s, b] += lr_theta * (Q(s, a) - psi * sigma(s, a)) * (1[b = a] - pi(b|s))`` (eq. 3): the
  gradient of ``log pi(a|s)`` with respect to the logits ``theta[s] / temperature``, as in the authors' code (the
  gradient with respect to ``theta`` itself is this divided by the temperature).

Choices the paper leaves open, and where this differs from the authors' code (docs/background.md):

- ``traces=True`` (the 2019 code): accumulating eligibility traces on both critics, decaying by ``gamma * lambda``
  for Q and by ``gamma_bar`` for sigma, reset at each episode start. A pair whose two traces have both decayed
  below ``trace_cutoff`` (1e-12) is dropped, which bounds the work per step (a trace of 1e-12 moves Q by less than
  1e-10); ``trace_cutoff=0`` keeps every trace to the end of the episode. ``traces=False``: one-step critics (the 2021
  VPAC variant, which also used lambda = 1 so that ``gamma_bar = gamma^2``).
- What sigma estimates. With the true Q, the fixed point of eq. 1 (traces or not) is the variance of the
  lambda-return, ``Var[G^lambda | s, a]`` (:func:`safevar.exact.lambda_return_variance`); only at lambda = 1 is it
  the variance of the return, ``Var[G | s, a]``. At the paper's lambda = 0.6 it is much smaller: under the uniform
  policy of the paper's map, summed over the pairs, ``Var[G^0.6]`` is 3.7% of ``Var[G]``. A learned Q adds its own
  error to ``delta^2``, so sigma comes out above its target. Measured by ``benchmarks/critic_bias.py`` (uniform
  policy, the paper's step sizes lr_critic 0.05 and lr_sigma 0.02, gamma 0.99, 20 trials x 2000 episodes; sum of
  the learned sigma over the pairs against the sum of the target):

  =================  =========================  =====================
  critics            paper's map (104 cells)    small map (12 cells)
  =================  =========================  =====================
  traces, lam 0.6    +11% (Q error 12%)         +8% (Q error 0.6%)
  traces, lam 1      +169% (Q error 11%)        +75% (Q error 5%)
  one-step, lam 1    -46% (Q error 43%)         +17% (Q error 5%)
  =================  =========================  =====================

  With traces at lambda = 1 the Q critic makes Monte-Carlo-like, noisy updates and that noise enters ``delta^2``
  (on the small map the excess falls from +75% to +16% and +3% as lr_critic goes from 0.05 to 0.01 and 0.002); the
  one-step Q on the paper's map has not converged after 2000 episodes, and sigma, which learns through
  ``gamma_bar = 0.98``, even less. Once the actor learns, traces at lambda = 1 with the paper's step sizes make Q
  diverge on the paper's map (it overflowed in 36 of 50 trials at psi 0 and in all 50 at psi 0.05 and 0.1); with
  lr_critic 0.01 it stays finite but the agents learn poorly (psi 0: 23.79 / 22.86, mean / across-trial std of the
  discounted return over the last 100 of 2000 episodes). What to choose: keep the paper's traces with lambda < 1
  (0.6) and read sigma as the variance of the lambda-return, a smaller, smoother risk signal; if the penalty must be
  on ``Var[G]`` itself, use lambda = 1 with one-step critics (``traces=False``), given enough episodes for Q to
  converge. Avoid traces at lambda = 1.
- Each bootstrap is discounted once. The authors' critic targets multiplied it by gamma twice (an effective
  ``gamma^2`` for Q); that defect is not reproduced.
- Per step: sample ``s', r``; sample ``a'`` from the current policy at ``s'``; update both critics; then the actor at
  ``s`` with the critics' updated ``Q(s, a)`` and ``sigma(s, a)``. The actor uses no baseline (eq. 3 as written).
- ``variance="indirect"`` replaces sigma by the indirect estimate of Tamar et al. / Prashanth and Ghavamzadeh: a
  second-moment critic ``M(s, a) <- r^2 + 2 gamma r Q(s', a') + gamma^2 M(s', a')`` (same traces, step size
  ``lr_sigma``) and the variance ``M - Q^2``, which can go negative. ``Result.sigma`` then holds ``M - Q^2``. It
  targets ``Var[G]`` whatever lambda is, so at lambda < 1 the same psi penalises it far more than sigma.
- ``variance="tamar"``: the Monte Carlo estimator and thresholded penalty of Tamar, Di Castro and Mannor (2012),
  kept per pair, as in the authors' "Tamar-style" baseline. Q is the same TD critic. At the end of each episode the
  discounted returns-to-go ``G_k = r_k + gamma G_{k+1}`` of its steps (a truncated episode's returns stop at the time
  limit) update, for every visit in the order of the visits, ``V(s, a) <- V + lr_sigma (G_k^2 - J^2 - V)`` and
  ``J(s, a) <- J + lr_sigma (G_k - J)`` (Tamar's two recursions, the ``J`` before its update; J starts at
  ``q_init``, V at ``sigma_init``). During the episode the actor uses the V of the episodes before it, with the
  penalty ``g(V) = max(0, V - b)^2``, ``b = tamar_threshold`` (50, as DeepRL): ``theta[s, b'] += lr_theta *
  (Q(s, a) - psi * max(0, V(s, a) - b)^2) * (1[b' = a] - pi(b'|s))``, the likelihood-ratio gradient with respect to
  the logits of ``sum_a pi(a|s) (Q(s, a) - psi g(V(s, a)))`` with the tables held fixed, the same form as the
  direct actor with ``sigma`` replaced by ``g(V)``. It is not Tamar's episodic gradient
  ``grad J - psi g'(V - b) grad V`` of the start-state moments. ``Result.sigma`` holds V. The penalty is in squared
  variance units, so psi must be far smaller than for the other estimators (see the README).
- Each trial has its own random stream (:mod:`safevar.tabular.sampling`) and all trials run in parallel threads of
  one compiled kernel; the same config and seed give the same arrays bit for bit. With ``std_budget`` set, psi is each trial's
own Lagrange multiplier, moved once per episode toward the spread the budget allows (:mod:`safevar.tabular.budget`);
without it every number is what it was before the budget existed. :func:`train_reference` is the
  same algorithm as plain Python, one step at a time, and the tests hold the fast kernel to it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from safevar.config import arg, check
from safevar.envs.model import TabularModel, make_model
from safevar.finite import run_episodes_checked
from safevar.tabular import budget
from safevar.tabular.sampling import sample_probs, sample_start, sample_step, softmax_row, trial_seeds

VARIANCE_ESTIMATORS = ("direct", "indirect", "tamar")
DEFAULT_ENV = "safevar/FourRooms-v0"


@dataclass(frozen=True)
class Config:
    psi: float = arg(
        0.0,
        "variance penalty psi >= 0 (0 is the risk-neutral actor-critic); with std_budget, the multiplier's start",
    )
    std_budget: float | None = arg(
        None,
        "std budget B on the discounted return from the start distribution (the units of the exact evaluator's G "
        "and summary.json's): psi becomes each trial's own multiplier, moved once per episode by projected dual "
        "ascent until the running std of the trial's discounted returns meets B (safevar.tabular.budget); unset "
        "or 0: a fixed psi",
    )
    lr_psi: float = arg(
        0.0001, "std_budget only: the multiplier's step per episode, psi += lr_psi (std_hat / B - 1)"
    )
    psi_max: float = arg(
        0.1,
        "std_budget only: the multiplier is kept in [0, psi_max]; a fixed psi of 0.15 already costs 5.7 of mean "
        "on the paper's map with the frontier preset and 0.2 costs 30 (benchmarks/budget_frontier.py)",
    )
    spread_rate: float = arg(
        0.01,
        "step of the running mean and second moment of each trial's discounted episode returns, whose variance is "
        "Var_hat (a window of about 1 / spread_rate episodes)",
    )
    gamma: float = arg(0.99, "discount factor in [0, 1]")
    lam: float = arg(
        0.6,
        "trace decay lambda in [0, 1]; also sets gamma_bar = (gamma * lambda)^2, so the direct sigma estimates "
        "Var[G^lambda], Var[G] only at 1 (at 0.6, 0.037 times it for the uniform policy of the paper's map)",
    )
    lr_critic: float | None = arg(
        None, "step size of Q; unset: the paper's 0.05 for psi = 0 and 0.1 for psi > 0"
    )
    lr_sigma: float = arg(
        0.02, "step size of the variance estimate: sigma (direct), M (indirect), or J and V (tamar)"
    )
    lr_theta: float = arg(
        0.001, "step size of the actor; 0 keeps the initial (uniform) policy: policy evaluation"
    )
    temperature: float = arg(0.05, "softmax temperature of the actor (> 0)")
    trials: int = arg(50, "independent trials, run together in one compiled batch")
    episodes: int = arg(2000, "episodes per trial")
    max_steps: int = arg(500, "time limit: an episode is truncated (not terminated) after this many steps")
    traces: bool = arg(
        True,
        "accumulating eligibility traces on both critics (false: one-step critics). With lambda = 1 and the "
        "paper's step sizes they make sigma 1.75 to 2.7 times too large, and on the paper's map Q diverges once the "
        "actor learns: for lambda = 1 use one-step critics (module docstring)",
    )
    trace_cutoff: float = arg(
        1e-12,
        "a pair whose Q and sigma traces are both below this is dropped (0 keeps all; its effect is < 1e-10)",
    )
    variance: str = arg(
        "direct",
        "variance estimator: direct (sigma, eq. 1), indirect (M - Q^2, M by TD) or tamar (Monte Carlo J and V, "
        "penalty max(0, V - tamar_threshold)^2)",
    )
    tamar_threshold: float = arg(
        50.0, "tamar only: the variance b above which the penalty max(0, V - b)^2 acts (DeepRL's 50)"
    )
    theta_init: float = arg(0.5, "initial actor preference (all equal: a uniform policy)")
    q_init: float = arg(0.5, "initial Q")
    sigma_init: float = arg(0.0, "initial sigma (or M for indirect, V for tamar; tamar's J starts at q_init)")
    seed: int = arg(0, "seed of every random draw; each trial gets its own stream from it")

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, float):
                check(math.isfinite(value), f"{field.name} must be a finite number, got {value}")
        check(self.psi >= 0, f"psi must be >= 0, got {self.psi}")
        check(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}")
        check(0.0 <= self.lam <= 1.0, f"lam (lambda) must be in [0, 1], got {self.lam}")
        check(self.lr_critic is None or self.lr_critic >= 0, f"lr_critic must be >= 0, got {self.lr_critic}")
        check(self.lr_sigma >= 0, f"lr_sigma must be >= 0, got {self.lr_sigma}")
        check(self.lr_theta >= 0, f"lr_theta must be >= 0, got {self.lr_theta}")
        check(self.temperature > 0, f"temperature must be > 0, got {self.temperature}")
        check(self.trials >= 1, f"trials must be >= 1, got {self.trials}")
        check(self.episodes >= 1, f"episodes must be >= 1, got {self.episodes}")
        check(self.max_steps >= 1, f"max_steps must be >= 1, got {self.max_steps}")
        check(
            self.variance in VARIANCE_ESTIMATORS,
            f"variance must be one of {', '.join(VARIANCE_ESTIMATORS)}, got {self.variance!r}",
        )
        check(self.seed >= 0, f"seed must be >= 0, got {self.seed}")
        check(self.trace_cutoff >= 0, f"trace_cutoff must be >= 0, got {self.trace_cutoff}")
        check(self.tamar_threshold >= 0, f"tamar_threshold must be >= 0, got {self.tamar_threshold}")
        budget.check_config(self)

    @property
    def gamma_bar(self) -> float:
        return (self.gamma * self.lam) ** 2

    @property
    def critic_lr(self) -> float:
        """``lr_critic``, or the paper's choice for this psi when it is unset."""
        if self.lr_critic is not None:
            return self.lr_critic
        return 0.05 if self.psi == 0 else 0.1


@dataclass(frozen=True, eq=False)
class Result:
    """What :func:`train` returns; every array has a leading trials axis."""

    q: NDArray[np.float64]  # [trials, S, A]
    sigma: NDArray[
        np.float64
    ]  # [trials, S, A]: the variance estimate: sigma, M - Q^2 (indirect) or V (tamar)
    theta: NDArray[np.float64]  # [trials, S, A]
    policy: NDArray[np.float64]  # [trials, S, A]
    returns: NDArray[np.float64]  # [trials, episodes], undiscounted
    discounted_returns: NDArray[np.float64]  # [trials, episodes], sum of gamma^t r
    episode_lengths: NDArray[np.int64]  # [trials, episodes]
    frozen_steps: NDArray[np.int64]  # [trials, episodes]: steps that started in a frozen cell
    steps: NDArray[np.int64]  # [trials]: transitions per trial
    # [trials, episodes]: psi after each episode's multiplier step (constant without std_budget) and the running std
    # of the discounted returns up to that episode (Var_hat's root, safevar.tabular.budget)
    psi_trace: NDArray[np.float64]
    return_std_trace: NDArray[np.float64]
    config: Config
    seed: int
    seconds: float
    model: TabularModel


def policy_from_theta(theta: NDArray, temperature: float) -> NDArray[np.float64]:
    """``softmax(theta / temperature)`` over the last axis."""
    z = (theta - theta.max(axis=-1, keepdims=True)) / temperature
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def _check_model(model: TabularModel) -> None:
    if model.n_actions < 2:
        raise ValueError("the environment needs at least two actions")


def _initial_tables(config: Config, model: TabularModel) -> Tables:
    shape = (config.trials, model.n_states, model.n_actions)
    return Tables(
        q=np.full(shape, config.q_init),
        sigma=np.full(shape, config.sigma_init),
        second_moment=np.full(shape, config.sigma_init),
        mc_mean=np.full(shape, config.q_init),
        mc_var=np.full(shape, config.sigma_init),
        theta=np.full(shape, config.theta_init),
        psi=np.full(config.trials, float(config.psi)),
        return_moments=np.zeros((config.trials, budget.MOMENTS)),
    )


def _outputs(config: Config):
    shape = (config.trials, config.episodes)
    ints = np.zeros(shape, np.int64), np.zeros(shape, np.int64)
    return np.zeros(shape), np.zeros(shape), *ints, np.zeros(shape), np.zeros(shape)


def _result(config: Config, model: TabularModel, tables: Tables, curves: Curves, seconds: float) -> Result:
    if config.variance == "indirect":
        variance = tables.second_moment - tables.q * tables.q
    elif config.variance == "tamar":
        variance = tables.mc_var
    else:
        variance = tables.sigma
    return Result(
        q=tables.q,
        sigma=variance,
        theta=tables.theta,
        policy=policy_from_theta(tables.theta, config.temperature),
        returns=curves.returns,
        discounted_returns=curves.discounted_returns,
        episode_lengths=curves.episode_lengths,
        frozen_steps=curves.frozen_steps,
        steps=curves.steps,
        psi_trace=curves.psi,
        return_std_trace=curves.return_std,
        config=config,
        seed=config.seed,
        seconds=seconds,
        model=model,
    )


class KernelModel(NamedTuple):
    """The environment as the compiled kernel samples it (the arrays of :class:`~safevar.envs.model.SparseModel`)."""

    next_state: NDArray[np.int64]  # [S, A, K]: the K possible successors of (s, a)
    cum_prob: NDArray[np.float64]  # [S, A, K]: their cumulative probabilities
    reward_mean: NDArray[np.float64]  # [S, A, K]
    reward_std: NDArray[np.float64]  # [S, A, K]
    terminal: NDArray[np.bool_]  # [S]
    start_cum: NDArray[np.float64]  # [S]: cumulative start distribution
    frozen: NDArray[np.bool_]  # [S]


class Hyper(NamedTuple):
    """The hyper-parameters of one run, in the kernel's terms (every field a plain float, int or bool)."""

    gamma: float
    gamma_bar: float
    lr_q: float
    lr_sigma: float
    lr_theta: float
    temperature: float
    decay_q: float  # trace decay of Q, gamma * lambda
    decay_sigma: float  # trace decay of the variance critic, gamma_bar
    trace_cutoff: float
    traces: bool
    estimator: int  # DIRECT, INDIRECT or TAMAR
    tamar_threshold: float
    max_steps: int
    budget: float  # B; 0: no budget, psi stays fixed
    lr_psi: float
    psi_max: float
    spread_rate: float


class Tables(NamedTuple):
    """The learned tables, ``[trials, S, A]`` each (psi and the return moments per trial); the kernel updates them
    in place.

    Each variance estimator learns its own tables and leaves the others at their initial values.
    """

    q: NDArray[np.float64]
    sigma: NDArray[np.float64]  # direct: the variance critic of eq. 1
    second_moment: NDArray[np.float64]  # indirect: M, the TD-learned second moment of the return
    mc_mean: NDArray[np.float64]  # tamar: J, the Monte Carlo mean of the return
    mc_var: NDArray[np.float64]  # tamar: V, the Monte Carlo variance of the return
    theta: NDArray[np.float64]
    psi: NDArray[np.float64]  # [trials]: each trial's psi (the multiplier, with std_budget)
    return_moments: NDArray[np.float64]  # [trials, 3]: the discounted returns' running moments (budget)


class Curves(NamedTuple):
    """Per-episode records ``[trials, episodes]`` and transitions per trial ``[trials]``, filled by the kernel."""

    returns: NDArray[np.float64]
    discounted_returns: NDArray[np.float64]
    episode_lengths: NDArray[np.int64]
    frozen_steps: NDArray[np.int64]
    psi: NDArray[np.float64]  # psi after the episode's multiplier step
    return_std: NDArray[np.float64]  # the running std of the discounted returns after the episode
    steps: NDArray[np.int64]


# The variance estimators as the kernel knows them (numba compares integers; one name per mode).
DIRECT = 0
INDIRECT = 1
TAMAR = 2
_ESTIMATOR_CODES = {"direct": DIRECT, "indirect": INDIRECT, "tamar": TAMAR}


def kernel_model(model: TabularModel) -> KernelModel:
    sp = model.sparse()
    return KernelModel(
        sp.next_state, sp.cum_prob, sp.reward_mean, sp.reward_std, sp.terminal, sp.start_cum, sp.frozen
    )


def hyper(config: Config) -> Hyper:
    """The kernel's view of ``config``: derived quantities computed once, as the reference computes them."""
    return Hyper(
        gamma=float(config.gamma),
        gamma_bar=float(config.gamma_bar),
        lr_q=float(config.critic_lr),
        lr_sigma=float(config.lr_sigma),
        lr_theta=float(config.lr_theta),
        temperature=float(config.temperature),
        decay_q=float(config.gamma * config.lam),
        decay_sigma=float(config.gamma_bar),
        trace_cutoff=float(config.trace_cutoff),
        traces=bool(config.traces),
        estimator=_ESTIMATOR_CODES[config.variance],
        tamar_threshold=float(config.tamar_threshold),
        max_steps=int(config.max_steps),
        budget=budget.kernel_budget(config),
        lr_psi=float(config.lr_psi),
        psi_max=float(config.psi_max),
        spread_rate=float(config.spread_rate),
    )


def train(
    config: Config,
    env: str | TabularModel = DEFAULT_ENV,
    *,
    progress: bool = False,
    chunk_episodes: int = 100,
    **env_kwargs,
) -> Result:
    """Run ``config.trials`` trials of Safe Actor-Critic together; ``env`` is a Gymnasium id or a model.

    The episodes run in chunks (for the progress bar); chunking does not change any number.
    """
    from tqdm.auto import tqdm

    model = make_model(env, **env_kwargs)
    _check_model(model)
    env_arrays, h = kernel_model(model), hyper(config)
    tables = _initial_tables(config, model)
    curves = Curves(*_outputs(config), np.zeros(config.trials, np.int64))
    rng = trial_seeds(config.seed, config.trials)
    started = time.perf_counter()
    bar = tqdm(
        total=config.episodes,
        desc=f"safe-ac psi={config.psi:g}",
        unit="ep",
        disable=None if progress else True,  # on a terminal only
    )

    def run(first: int, count: int) -> None:
        _train_kernel(env_arrays, h, tables, curves, rng, first, count)

    for first in range(0, config.episodes, chunk_episodes):
        count = min(chunk_episodes, config.episodes - first)
        run_episodes_checked(run, first, count, [*tables, rng, curves.steps], tables._asdict(),
                             f"safe-ac psi={config.psi:g}")  # fmt: skip
        bar.update(count)
    bar.close()
    return _result(config, model, tables, curves, time.perf_counter() - started)


@njit(cache=True)
def _run_trial(t, env, h, tables, curves, rng, first, count):
    q, theta = tables.q[t], tables.theta[t]
    # The table the TD variance critic learns: sigma (eq. 1) or the second moment M. Tamar's estimator has none
    # (its TD error is 0, so sigma keeps its initial value) and learns J and V at the end of each episode.
    critic = tables.second_moment[t] if h.estimator == INDIRECT else tables.sigma[t]
    mc_mean, mc_var = tables.mc_mean[t], tables.mc_var[t]
    moments = tables.return_moments[t]
    # The model's arrays as locals: read through the tuple inside the loop, each access costs a reference count
    # (measured: the traced kernel 4% slower).
    next_state, cum_prob, reward_mean, reward_std, terminal, start_cum, frozen = env
    S, A = q.shape
    q_flat, critic_flat = q.reshape(S * A), critic.reshape(S * A)  # views of the same tables
    # pi[s] is kept equal to softmax(theta[s] / temperature): recomputed only when the actor changes theta[s].
    pi = np.empty((S, A))
    for state in range(S):
        softmax_row(theta[state], h.temperature, pi[state])
    trace_q = np.zeros(S * A)
    trace_s = np.zeros(S * A)
    listed = np.zeros(S * A, np.bool_)
    active = np.empty(S * A, np.int64)  # the pairs with a non-zero trace this episode, in first-visit order
    tamar = h.estimator == TAMAR
    path_s = np.empty(h.max_steps if tamar else 0, np.int64)  # tamar: the episode's pairs and rewards
    path_a = np.empty(h.max_steps if tamar else 0, np.int64)
    path_r = np.empty(h.max_steps if tamar else 0)
    for ep in range(first, first + count):
        psi = tables.psi[t]  # the multiplier moves between episodes only
        s = sample_start(rng, t, start_cum)
        a = sample_probs(rng, t, pi[s])
        ret, disc_ret, discount, n_active, n_frozen, k = 0.0, 0.0, 1.0, 0, 0, 0
        while k < h.max_steps:
            s2, r = sample_step(rng, t, s, a, next_state, cum_prob, reward_mean, reward_std)
            if tamar:
                path_s[k], path_a[k], path_r[k] = s, a, r
            k += 1
            if frozen[s]:
                n_frozen += 1
            ret += r
            disc_ret += discount * r
            discount *= h.gamma
            done = terminal[s2]
            a2, q_next, critic_next = 0, 0.0, 0.0
            if not done:
                a2 = sample_probs(rng, t, pi[s2])
                q_next, critic_next = q[s2, a2], critic[s2, a2]
            delta = r + h.gamma * q_next - q[s, a]
            if h.estimator == DIRECT:
                delta_s = delta * delta + h.gamma_bar * critic_next - critic[s, a]
            elif h.estimator == INDIRECT:
                delta_s = r * r + 2.0 * h.gamma * r * q_next + h.gamma * h.gamma * critic_next - critic[s, a]
            else:
                delta_s = 0.0
            if h.traces:
                i = s * A + a
                if not listed[i]:
                    listed[i] = True
                    active[n_active] = i
                    n_active += 1
                trace_q[i] += 1.0
                trace_s[i] += 1.0
                j = 0
                while j < n_active:
                    idx = active[j]
                    q_flat[idx] += h.lr_q * delta * trace_q[idx]
                    critic_flat[idx] += h.lr_sigma * delta_s * trace_s[idx]
                    trace_q[idx] *= h.decay_q
                    trace_s[idx] *= h.decay_sigma
                    if trace_q[idx] < h.trace_cutoff and trace_s[idx] < h.trace_cutoff:
                        # drop it: swap in the last active pair
                        trace_q[idx] = 0.0
                        trace_s[idx] = 0.0
                        listed[idx] = False
                        n_active -= 1
                        active[j] = active[n_active]
                    else:
                        j += 1
            else:
                q[s, a] += h.lr_q * delta
                critic[s, a] += h.lr_sigma * delta_s
            # Actor: theta[s] += lr * (Q - psi * penalty) * (onehot(a) - pi(.|s)).
            if h.estimator == DIRECT:
                penalty = critic[s, a]
            elif h.estimator == INDIRECT:
                penalty = critic[s, a] - q[s, a] * q[s, a]
            else:
                penalty = threshold_penalty(mc_var[s, a], h.tamar_threshold)
            step = h.lr_theta * (q[s, a] - psi * penalty)
            for b in range(A):
                indicator = 1.0 if b == a else 0.0
                theta[s, b] += step * (indicator - pi[s, b])
            softmax_row(theta[s], h.temperature, pi[s])
            s, a = s2, a2
            if done:
                break
        for j in range(n_active):
            idx = active[j]
            trace_q[idx] = 0.0
            trace_s[idx] = 0.0
            listed[idx] = False
        if tamar:
            _monte_carlo_moments(mc_mean, mc_var, path_s, path_a, path_r, k, h.gamma, h.lr_sigma)
        curves.returns[t, ep] = ret
        curves.discounted_returns[t, ep] = disc_ret
        curves.episode_lengths[t, ep] = k
        curves.frozen_steps[t, ep] = n_frozen
        curves.steps[t] += k
        std_hat = budget.running_std(moments, disc_ret, h.spread_rate)
        psi = budget.dual_step(psi, std_hat, h.budget, h.lr_psi, h.psi_max)
        tables.psi[t] = psi
        curves.psi[t, ep] = psi
        curves.return_std[t, ep] = std_hat


@njit(cache=True)
def threshold_penalty(variance, threshold):
    """Tamar et al.'s penalty ``g(V - b) = max(0, V - b)^2``: zero below the threshold ``b``, quadratic above."""
    excess = variance - threshold
    return excess * excess if excess > 0.0 else 0.0


@njit(cache=True)
def _monte_carlo_moments(mc_mean, mc_var, path_s, path_a, path_r, n, gamma, lr):
    """Every-visit Monte Carlo update of J and V from one episode of ``n`` steps (Tamar et al. 2012, per pair).

    ``G_k = r_k + gamma * G_{k+1}`` (``G_n = 0``: a truncated episode's returns stop at the time limit); then, in the
    order the pairs were visited, ``V <- V + lr (G_k^2 - J^2 - V)`` and ``J <- J + lr (G_k - J)`` with the ``J``
    before its own update.
    """
    returns = np.empty(n)
    g = 0.0
    for k in range(n - 1, -1, -1):
        g = path_r[k] + gamma * g
        returns[k] = g
    for k in range(n):
        s, a, g = path_s[k], path_a[k], returns[k]
        mean = mc_mean[s, a]
        mc_var[s, a] += lr * (g * g - mean * mean - mc_var[s, a])
        mc_mean[s, a] += lr * (g - mean)


@njit(parallel=True, cache=True)
def _train_kernel(env, h, tables, curves, rng, first, count):
    for t in prange(tables.q.shape[0]):
        _run_trial(t, env, h, tables, curves, rng, first, count)


def train_reference(config: Config, env: str | TabularModel = DEFAULT_ENV, **env_kwargs) -> Result:
    """The same algorithm as :func:`train`, written plainly: one trial, one step at a time, dense traces.

    It draws from the same random streams in the same order, so on the same seed it takes the same actions and
    computes the same tables; the tests compare the two step for step. It is slow (pure Python): use it to read or to
    check the algorithm, not to run experiments.
    """
    model = make_model(env, **env_kwargs)
    _check_model(model)
    env_arrays, h = kernel_model(model), hyper(config)
    S, A = model.n_states, model.n_actions
    tables = _initial_tables(config, model)
    curves = Curves(*_outputs(config), np.zeros(config.trials, np.int64))
    rng = trial_seeds(config.seed, config.trials)
    started = time.perf_counter()
    for t in range(config.trials):
        q, sigma, second_moment, theta = (
            tables.q[t],
            tables.sigma[t],
            tables.second_moment[t],
            tables.theta[t],
        )
        mc_mean, mc_var = tables.mc_mean[t], tables.mc_var[t]
        moments = tables.return_moments[t]
        probs = np.empty(A)

        def act(state: int, theta=theta, probs=probs, t=t) -> int:
            softmax_row(theta[state], h.temperature, probs)
            return sample_probs(rng, t, probs)

        for ep in range(config.episodes):
            trace_q = np.zeros((S, A))
            trace_s = np.zeros((S, A))
            path = []  # (s, a, r) of every step, for the Monte Carlo estimator
            s = sample_start(rng, t, env_arrays.start_cum)
            a = act(s)
            discount = 1.0
            for k in range(1, h.max_steps + 1):
                s2, r = sample_step(
                    rng, t, s, a, env_arrays.next_state, env_arrays.cum_prob, env_arrays.reward_mean,
                    env_arrays.reward_std,
                )  # fmt: skip
                path.append((s, a, r))
                curves.frozen_steps[t, ep] += int(model.frozen[s])
                curves.returns[t, ep] += r
                curves.discounted_returns[t, ep] += discount * r
                discount *= h.gamma
                done = bool(model.terminal[s2])
                a2 = 0 if done else act(s2)
                q_next = 0.0 if done else q[s2, a2]
                # Q critic: delta = r + gamma Q(s', a') - Q(s, a); trace decay gamma * lambda.
                delta = r + h.gamma * q_next - q[s, a]
                if config.variance == "direct":  # eq. 1: reward delta^2, discount gamma_bar
                    sigma_next = 0.0 if done else sigma[s2, a2]
                    delta_s, learner = delta * delta + h.gamma_bar * sigma_next - sigma[s, a], sigma
                elif config.variance == "indirect":  # M(s, a) -> E[(r + gamma G')^2]
                    m_next = 0.0 if done else second_moment[s2, a2]
                    delta_s = (
                        r * r + 2.0 * h.gamma * r * q_next + h.gamma * h.gamma * m_next - second_moment[s, a]
                    )
                    learner = second_moment
                else:  # tamar: no TD variance critic
                    delta_s, learner = 0.0, sigma
                if h.traces:
                    trace_q[s, a] += 1.0
                    trace_s[s, a] += 1.0
                    q += h.lr_q * delta * trace_q
                    learner += h.lr_sigma * delta_s * trace_s
                    trace_q *= h.decay_q
                    trace_s *= h.decay_sigma
                    negligible = (trace_q < h.trace_cutoff) & (trace_s < h.trace_cutoff)
                    trace_q[negligible] = 0.0
                    trace_s[negligible] = 0.0
                else:
                    q[s, a] += h.lr_q * delta
                    learner[s, a] += h.lr_sigma * delta_s
                # Actor: theta[s] += lr * (Q - psi * penalty) * (onehot(a) - pi(.|s)).
                if config.variance == "direct":
                    penalty = sigma[s, a]
                elif config.variance == "indirect":
                    penalty = second_moment[s, a] - q[s, a] ** 2
                else:
                    excess = max(0.0, mc_var[s, a] - h.tamar_threshold)
                    penalty = excess * excess  # max(0, V - b)^2
                step = h.lr_theta * (q[s, a] - tables.psi[t] * penalty)
                pi_s = np.empty(A)
                softmax_row(theta[s], h.temperature, pi_s)
                theta[s] += step * (np.eye(A)[a] - pi_s)
                s, a = s2, a2
                curves.episode_lengths[t, ep] = k
                if done:
                    break
            curves.steps[t] += curves.episode_lengths[t, ep]
            # The multiplier: one projected dual-ascent step per episode on the running variance of the returns.
            std_hat = budget.running_std(moments, curves.discounted_returns[t, ep], h.spread_rate)
            tables.psi[t] = budget.dual_step(tables.psi[t], std_hat, h.budget, h.lr_psi, h.psi_max)
            curves.psi[t, ep], curves.return_std[t, ep] = tables.psi[t], std_hat
            if config.variance == "tamar":  # every-visit Monte Carlo J and V, in visiting order
                g, returns = 0.0, []
                for _, _, r in reversed(path):
                    g = r + h.gamma * g
                    returns.append(g)
                for (s, a, _), g in zip(path, reversed(returns), strict=True):
                    mean = mc_mean[s, a]
                    mc_var[s, a] += h.lr_sigma * (g * g - mean * mean - mc_var[s, a])
                    mc_mean[s, a] += h.lr_sigma * (g - mean)
    return _result(config, model, tables, curves, time.perf_counter() - started)
