"""Tabular Safe Actor-Critic (paper section 3, equations 1-3).

A softmax actor ``pi(a|s) = softmax(theta[s] / temperature)`` follows the gradient of the safe objective
``sum_a pi(a|s) (Q(s, a) - psi * sigma(s, a))``. Two critics learn on-policy (SARSA-style) from the same stream:

- ``Q``:     ``delta_t = r + gamma * Q(s', a') - Q(s, a)``; no bootstrap when ``s'`` is terminal, a bootstrap when the
  time limit truncates the episode (a time limit is not a terminal state).
- ``sigma``: ``delta^sigma_t = delta_t^2 + gamma_bar * sigma(s', a') - sigma(s, a)``, ``gamma_bar = (gamma*lambda)^2``
  (eq. 1, the direct estimate of Sherstan et al. 2018).
- Actor:     ``theta[s] += lr_theta * (Q(s, a) - psi * sigma(s, a)) * grad log pi(a|s)``, with
  ``grad_theta[s, b] log pi(a|s) = (1[b = a] - pi(b|s)) / temperature`` (eq. 3).

Choices the paper leaves open, and where this differs from the authors' code (REFERENCE.md):

- ``traces=True`` (the 2019 code): accumulating eligibility traces on both critics, decaying by ``gamma * lambda``
  for Q and by ``gamma_bar`` for sigma, reset at each episode start. A pair whose two traces have both decayed
  below ``trace_cutoff`` (1e-12) is dropped, which bounds the work per step (a trace of 1e-12 moves Q by less than
  1e-10); ``trace_cutoff=0`` keeps every trace to the end of the episode. ``traces=False``: one-step critics (the 2021
  VPAC variant, which also used lambda = 1 so that ``gamma_bar = gamma^2``).
- Each bootstrap is discounted once. The authors' critic targets multiplied it by gamma twice (an effective
  ``gamma^2`` for Q); that defect is not reproduced.
- Per step: sample ``s', r``; sample ``a'`` from the current policy at ``s'``; update both critics; then the actor at
  ``s`` with the critics' updated ``Q(s, a)`` and ``sigma(s, a)``. The actor uses no baseline (eq. 3 as written).
- ``variance="indirect"`` replaces sigma by the indirect estimate of Tamar et al. / Prashanth and Ghavamzadeh: a
  second-moment critic ``M(s, a) <- r^2 + 2 gamma r Q(s', a') + gamma^2 M(s', a')`` (same traces, step size
  ``lr_sigma``) and the variance ``M - Q^2``, which can go negative. ``Result.sigma`` then holds ``M - Q^2``.
- Each trial has its own random stream (:mod:`safevar.tabular.sampling`) and all trials run in parallel threads of
  one compiled kernel; the same config and seed give the same arrays bit for bit. :func:`train_reference` is the
  same algorithm as plain Python, one step at a time, and the tests hold the fast kernel to it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from safevar.config import arg, check
from safevar.envs.model import TabularModel, make_model
from safevar.tabular.sampling import sample_probs, sample_start, sample_step, softmax_row, trial_seeds

VARIANCE_ESTIMATORS = ("direct", "indirect")
DEFAULT_ENV = "safevar/FourRooms-v0"


@dataclass(frozen=True)
class Config:
    psi: float = arg(0.0, "variance penalty psi >= 0 (0 is the risk-neutral actor-critic)")
    gamma: float = arg(0.99, "discount factor in [0, 1]")
    lam: float = arg(0.6, "trace decay lambda in [0, 1]; also sets gamma_bar = (gamma * lambda)^2")
    lr_critic: float | None = arg(
        None, "step size of Q; unset: the paper's 0.05 for psi = 0 and 0.1 for psi > 0"
    )
    lr_sigma: float = arg(0.02, "step size of the variance critic (or of M for the indirect estimator)")
    lr_theta: float = arg(
        0.001, "step size of the actor; 0 keeps the initial (uniform) policy: policy evaluation"
    )
    temperature: float = arg(0.05, "softmax temperature of the actor (> 0)")
    trials: int = arg(50, "independent trials, run together in one compiled batch")
    episodes: int = arg(2000, "episodes per trial")
    max_steps: int = arg(500, "time limit: an episode is truncated (not terminated) after this many steps")
    traces: bool = arg(True, "accumulating eligibility traces on both critics (false: one-step critics)")
    trace_cutoff: float = arg(
        1e-12,
        "a pair whose Q and sigma traces are both below this is dropped (0 keeps all; its effect is < 1e-10)",
    )
    variance: str = arg("direct", "variance estimator: direct (sigma, eq. 1) or indirect (M - Q^2)")
    theta_init: float = arg(0.5, "initial actor preference (all equal: a uniform policy)")
    q_init: float = arg(0.5, "initial Q")
    sigma_init: float = arg(0.0, "initial sigma (or M for the indirect estimator)")
    seed: int = arg(0, "seed of every random draw; each trial gets its own stream from it")

    def __post_init__(self) -> None:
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
    sigma: NDArray[np.float64]  # [trials, S, A]: the variance estimate (M - Q^2 for the indirect estimator)
    theta: NDArray[np.float64]  # [trials, S, A]
    policy: NDArray[np.float64]  # [trials, S, A]
    returns: NDArray[np.float64]  # [trials, episodes], undiscounted
    discounted_returns: NDArray[np.float64]  # [trials, episodes], sum of gamma^t r
    episode_lengths: NDArray[np.int64]  # [trials, episodes]
    frozen_steps: NDArray[np.int64]  # [trials, episodes]: steps that started in a frozen cell
    steps: NDArray[np.int64]  # [trials]: transitions per trial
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


def _initial_tables(config: Config, model: TabularModel):
    shape = (config.trials, model.n_states, model.n_actions)
    return np.full(shape, config.q_init), np.full(shape, config.sigma_init), np.full(shape, config.theta_init)


def _outputs(config: Config):
    shape = (config.trials, config.episodes)
    return np.zeros(shape), np.zeros(shape), np.zeros(shape, np.int64), np.zeros(shape, np.int64)


def _result(config, model, q, second, theta, outs, steps, seconds) -> Result:
    sigma = second - q * q if config.variance == "indirect" else second
    returns, discounted, lengths, frozen = outs
    return Result(
        q=q,
        sigma=sigma,
        theta=theta,
        policy=policy_from_theta(theta, config.temperature),
        returns=returns,
        discounted_returns=discounted,
        episode_lengths=lengths,
        frozen_steps=frozen,
        steps=steps,
        config=config,
        seed=config.seed,
        seconds=seconds,
        model=model,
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
    sp = model.sparse()
    q, second, theta = _initial_tables(config, model)
    outs = _outputs(config)
    steps = np.zeros(config.trials, np.int64)
    rng = trial_seeds(config.seed, config.trials)
    started = time.perf_counter()
    bar = tqdm(total=config.episodes, desc=f"safe-ac psi={config.psi:g}", unit="ep", disable=not progress)
    for first in range(0, config.episodes, chunk_episodes):
        count = min(chunk_episodes, config.episodes - first)
        _train_kernel(
            sp.next_state, sp.cum_prob, sp.reward_mean, sp.reward_std, sp.terminal, sp.start_cum, sp.frozen,
            q, second, theta, rng, first, count, config.max_steps,
            *(float(x) for x in (config.gamma, config.gamma_bar, config.critic_lr, config.lr_sigma)),
            *(float(x) for x in (config.lr_theta, config.temperature, config.psi)),
            float(config.gamma * config.lam), float(config.gamma_bar), float(config.trace_cutoff),
            bool(config.traces), config.variance == "indirect",
            *outs, steps,
        )  # fmt: skip
        bar.update(count)
    bar.close()
    return _result(config, model, q, second, theta, outs, steps, time.perf_counter() - started)


@njit(cache=True)
def _run_trial(
    t, next_state, cum_prob, r_mean, r_std, terminal, start_cum, frozen,
    q, second, theta, rng, first, count, max_steps,
    gamma, gamma_bar, lr_q, lr_s, lr_theta, temperature, psi, decay_q, decay_s, cutoff, traces, indirect,
    returns, discounted, lengths, frozen_steps, steps,
):  # fmt: skip
    S, A = q.shape
    q_flat, second_flat = q.reshape(S * A), second.reshape(S * A)  # views of the same tables
    # pi[s] is kept equal to softmax(theta[s] / temperature): recomputed only when the actor changes theta[s].
    pi = np.empty((S, A))
    for state in range(S):
        softmax_row(theta[state], temperature, pi[state])
    trace_q = np.zeros(S * A)
    trace_s = np.zeros(S * A)
    listed = np.zeros(S * A, np.bool_)
    active = np.empty(S * A, np.int64)  # the pairs with a non-zero trace this episode, in first-visit order
    for ep in range(first, first + count):
        s = sample_start(rng, t, start_cum)
        a = sample_probs(rng, t, pi[s])
        ret, disc_ret, discount, n_active, n_frozen, k = 0.0, 0.0, 1.0, 0, 0, 0
        while k < max_steps:
            s2, r = sample_step(rng, t, s, a, next_state, cum_prob, r_mean, r_std)
            k += 1
            if frozen[s]:
                n_frozen += 1
            ret += r
            disc_ret += discount * r
            discount *= gamma
            done = terminal[s2]
            a2, q_next, second_next = 0, 0.0, 0.0
            if not done:
                a2 = sample_probs(rng, t, pi[s2])
                q_next, second_next = q[s2, a2], second[s2, a2]
            delta = r + gamma * q_next - q[s, a]
            if indirect:
                delta_s = r * r + 2.0 * gamma * r * q_next + gamma * gamma * second_next - second[s, a]
            else:
                delta_s = delta * delta + gamma_bar * second_next - second[s, a]
            if traces:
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
                    q_flat[idx] += lr_q * delta * trace_q[idx]
                    second_flat[idx] += lr_s * delta_s * trace_s[idx]
                    trace_q[idx] *= decay_q
                    trace_s[idx] *= decay_s
                    if (
                        trace_q[idx] < cutoff and trace_s[idx] < cutoff
                    ):  # drop it: swap in the last active pair
                        trace_q[idx] = 0.0
                        trace_s[idx] = 0.0
                        listed[idx] = False
                        n_active -= 1
                        active[j] = active[n_active]
                    else:
                        j += 1
            else:
                q[s, a] += lr_q * delta
                second[s, a] += lr_s * delta_s
            variance = second[s, a] - q[s, a] * q[s, a] if indirect else second[s, a]
            step = lr_theta * (q[s, a] - psi * variance)
            for b in range(A):
                indicator = 1.0 if b == a else 0.0
                theta[s, b] += step * (indicator - pi[s, b])
            softmax_row(theta[s], temperature, pi[s])
            s, a = s2, a2
            if done:
                break
        for j in range(n_active):
            idx = active[j]
            trace_q[idx] = 0.0
            trace_s[idx] = 0.0
            listed[idx] = False
        returns[t, ep] = ret
        discounted[t, ep] = disc_ret
        lengths[t, ep] = k
        frozen_steps[t, ep] = n_frozen
        steps[t] += k


@njit(parallel=True, cache=True)
def _train_kernel(
    next_state, cum_prob, r_mean, r_std, terminal, start_cum, frozen,
    q, second, theta, rng, first, count, max_steps,
    gamma, gamma_bar, lr_q, lr_s, lr_theta, temperature, psi, decay_q, decay_s, cutoff, traces, indirect,
    returns, discounted, lengths, frozen_steps, steps,
):  # fmt: skip
    for t in prange(q.shape[0]):
        _run_trial(
            t, next_state, cum_prob, r_mean, r_std, terminal, start_cum, frozen,
            q[t], second[t], theta[t], rng, first, count, max_steps,
            gamma, gamma_bar, lr_q, lr_s, lr_theta, temperature, psi, decay_q, decay_s, cutoff, traces, indirect,
            returns, discounted, lengths, frozen_steps, steps,
        )  # fmt: skip


def train_reference(config: Config, env: str | TabularModel = DEFAULT_ENV, **env_kwargs) -> Result:
    """The same algorithm as :func:`train`, written plainly: one trial, one step at a time, dense traces.

    It draws from the same random streams in the same order, so on the same seed it takes the same actions and
    computes the same tables; the tests compare the two step for step. It is slow (pure Python): use it to read or to
    check the algorithm, not to run experiments.
    """
    model = make_model(env, **env_kwargs)
    _check_model(model)
    sp = model.sparse()
    S, A = model.n_states, model.n_actions
    q_all, second_all, theta_all = _initial_tables(config, model)
    returns, discounted, lengths, frozen_steps = outs = _outputs(config)
    steps = np.zeros(config.trials, np.int64)
    rng = trial_seeds(config.seed, config.trials)
    gamma, gamma_bar, psi, temperature = config.gamma, config.gamma_bar, config.psi, config.temperature
    indirect = config.variance == "indirect"
    started = time.perf_counter()
    for t in range(config.trials):
        q, second, theta = q_all[t], second_all[t], theta_all[t]
        probs = np.empty(A)

        def act(state: int, theta=theta, probs=probs, t=t) -> int:
            softmax_row(theta[state], temperature, probs)
            return sample_probs(rng, t, probs)

        for ep in range(config.episodes):
            trace_q = np.zeros((S, A))
            trace_s = np.zeros((S, A))
            s = sample_start(rng, t, sp.start_cum)
            a = act(s)
            discount = 1.0
            for k in range(1, config.max_steps + 1):
                s2, r = sample_step(rng, t, s, a, sp.next_state, sp.cum_prob, sp.reward_mean, sp.reward_std)
                frozen_steps[t, ep] += int(model.frozen[s])
                returns[t, ep] += r
                discounted[t, ep] += discount * r
                discount *= gamma
                done = bool(model.terminal[s2])
                a2 = 0 if done else act(s2)
                q_next = 0.0 if done else q[s2, a2]
                second_next = 0.0 if done else second[s2, a2]
                # Critics: TD errors of Q and of the variance (or second moment) critic.
                delta = r + gamma * q_next - q[s, a]
                if indirect:
                    delta_s = r * r + 2.0 * gamma * r * q_next + gamma * gamma * second_next - second[s, a]
                else:
                    delta_s = delta * delta + gamma_bar * second_next - second[s, a]
                if config.traces:
                    trace_q[s, a] += 1.0
                    trace_s[s, a] += 1.0
                    q += config.critic_lr * delta * trace_q
                    second += config.lr_sigma * delta_s * trace_s
                    trace_q *= config.gamma * config.lam
                    trace_s *= gamma_bar
                    negligible = (trace_q < config.trace_cutoff) & (trace_s < config.trace_cutoff)
                    trace_q[negligible] = 0.0
                    trace_s[negligible] = 0.0
                else:
                    q[s, a] += config.critic_lr * delta
                    second[s, a] += config.lr_sigma * delta_s
                # Actor: theta[s] += lr * (Q - psi * variance) * grad log pi(a|s).
                variance = second[s, a] - q[s, a] ** 2 if indirect else second[s, a]
                step = config.lr_theta * (q[s, a] - psi * variance)
                pi_s = np.empty(A)
                softmax_row(theta[s], temperature, pi_s)
                theta[s] += step * (np.eye(A)[a] - pi_s)
                s, a = s2, a2
                lengths[t, ep] = k
                if done:
                    break
            steps[t] += lengths[t, ep]
    return _result(config, model, q_all, second_all, theta_all, outs, steps, time.perf_counter() - started)
