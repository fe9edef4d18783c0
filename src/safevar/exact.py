"""Exact evaluation of a tabular policy: values, variances of the return, visitation, by linear solves.

This is the ground truth that the tests, the benchmarks and every report use to say how good and how risky a policy
really is. For a stochastic policy ``pi[S, A]`` on a :class:`~safevar.envs.TabularModel` with discount ``gamma``:

- ``q(s, a) = r(s, a) + gamma * sum_s' P(s'|s, a) v(s')``, ``v(s) = sum_a pi(a|s) q(s, a)``, ``v = 0`` at terminals.
- The return ``G = R + gamma G'`` has, by the law of total variance over ``(R, S')`` given ``(s, a)``,
  ``var_q(s, a) = sum_s' P(s'|s,a) [reward_var(s,a,s') + (reward_mean(s,a,s') + gamma v(s') - q(s,a))^2
  + gamma^2 var_v(s')]`` and ``var_v(s) = sum_a pi(a|s) [var_q(s, a) + (q(s, a) - v(s))^2]``; one linear solve for
  ``var_v``, then ``var_q`` follows. Reward noise is included.
- The discounted state-visitation distribution from the start distribution,
  ``d ∝ start^T (I - gamma P_pi)^-1`` (with ``gamma = 1``: expected visits per episode, normalised).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from safevar.envs.model import TabularModel


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Exact values and return variances of one policy. Terminal states have zero value and variance."""

    v: NDArray[np.float64]
    q: NDArray[np.float64]
    var_v: NDArray[np.float64]
    var_q: NDArray[np.float64]
    visitation: NDArray[np.float64]
    gamma: float


@dataclass(frozen=True)
class StartReturn:
    """Mean and variance of the discounted return of an episode that begins in the start distribution."""

    mean: float
    var: float

    @property
    def std(self) -> float:
        return float(np.sqrt(max(self.var, 0.0)))


def _check(model: TabularModel, policy: NDArray, gamma: float) -> NDArray[np.float64]:
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    policy = np.asarray(policy, dtype=float)
    if policy.shape != (model.n_states, model.n_actions):
        raise ValueError(f"policy must be [S, A] = {(model.n_states, model.n_actions)}, got {policy.shape}")
    if np.any(policy < -1e-12) or not np.allclose(policy.sum(axis=1), 1.0, atol=1e-8):
        raise ValueError("policy rows must be probability distributions")
    return policy


def _solve(matrix: NDArray, rhs: NDArray, what: str) -> NDArray:
    # One BLAS thread: these systems are small, and OpenBLAS's threads only contend (measured: a 416-state solve
    # took 15 times longer with two threads on a busy two-core machine than with one).
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            out = np.linalg.solve(matrix, rhs)
    except np.linalg.LinAlgError:
        out = None
    if out is None or not np.all(np.isfinite(out)):
        raise ValueError(
            f"the {what} is infinite: with this gamma the policy can keep going forever without reaching a terminal "
            "state (use gamma < 1 or a policy that terminates)"
        )
    return out


def _check_termination(model: TabularModel, P_pi: NDArray) -> None:
    """With gamma = 1 every live state must reach a terminal state under the policy, or its return is infinite.

    Checked on the graph of the policy's non-zero transitions, since round-off can make a singular system look
    solvable.
    """
    reaches = model.terminal.copy()
    step = (P_pi > 0) | np.eye(model.n_states, dtype=bool)
    while True:
        grown = reaches | (step[:, reaches].any(axis=1))
        if np.array_equal(grown, reaches):
            break
        reaches = grown
    stuck = np.flatnonzero(~reaches)
    if len(stuck):
        raise ValueError(
            f"with gamma = 1 the return is infinite: the policy can keep going forever from state {int(stuck[0])} "
            f"(and {len(stuck) - 1} more) without reaching a terminal state (use gamma < 1 or a policy that terminates)"
        )


def evaluate(model: TabularModel, policy: NDArray, gamma: float, *, visitation: bool = True) -> Evaluation:
    """Exact ``v[S]``, ``q[S, A]``, ``var_v[S]``, ``var_q[S, A]`` and the discounted visitation of ``policy``.

    ``visitation=False`` skips the third linear solve; ``Evaluation.visitation`` is then all NaN.
    """
    policy = _check(model, policy, gamma)
    S = model.n_states
    live = ~model.terminal
    P = model.P * live[None, None, :]  # entering a terminal state ends the return
    P[~live] = 0.0
    P_pi = np.einsum("sa,sat->st", policy, P)
    if gamma == 1.0:
        _check_termination(model, np.einsum("sa,sat->st", policy, model.P))
    r = model.expected_reward()
    r[~live] = 0.0
    identity = np.eye(S)
    v = _solve(identity - gamma * P_pi, np.einsum("sa,sa->s", policy, r), "value")
    q = r + gamma * np.einsum("sat,t->sa", P, v)
    q[~live] = 0.0
    # One-step conditional variance of R + gamma v(S') given (s, a), noise included.
    target = model.reward_mean + gamma * (v * live)[None, None, :]
    local = np.einsum("sat,sat->sa", model.P, model.reward_var + (target - q[:, :, None]) ** 2)
    local[~live] = 0.0
    c = np.einsum("sa,sa->s", policy, local + (q - v[:, None]) ** 2)
    var_v = _solve(identity - gamma**2 * P_pi, c, "return variance")
    var_q = local + gamma**2 * np.einsum("sat,t->sa", P, var_v)
    var_q[~live] = 0.0
    var_v, var_q = np.maximum(var_v, 0.0), np.maximum(var_q, 0.0)  # round-off only
    if visitation:
        occupancy = _solve((identity - gamma * P_pi).T, model.start, "state visitation")
        visits = occupancy / occupancy.sum()
    else:
        visits = np.full(S, np.nan)
    return Evaluation(v=v, q=q, var_v=var_v, var_q=var_q, visitation=visits, gamma=float(gamma))


def start_return(model: TabularModel, policy: NDArray, gamma: float) -> StartReturn:
    """Mean and variance of the return from the start distribution (law of total variance over start states)."""
    ev = evaluate(model, policy, gamma, visitation=False)
    mean = float(model.start @ ev.v)
    second = float(model.start @ (ev.var_v + ev.v**2))
    return StartReturn(mean=mean, var=max(second - mean**2, 0.0))


def lambda_return_variance(
    model: TabularModel, policy: NDArray, gamma: float, lam: float
) -> NDArray[np.float64]:
    """``Var[G^lambda | s, a]`` ``[S, A]``: the fixed point of the direct variance critic when Q is the true q.

    The lambda-return of SARSA, ``G^lambda_t = R_{t+1} + gamma [(1 - lambda) q(S', A') + lambda G^lambda_{t+1}]``
    (0 after a terminal state), satisfies ``G^lambda_t - q(S_t, A_t) = sum_k (gamma lambda)^k delta_{t+k}`` with
    ``delta_t = R_{t+1} + gamma q(S', A') - q(S_t, A_t)``. With the true q the TD errors are martingale differences,
    so the cross terms vanish and (Sherstan et al. 2018, "Directly estimating the variance of the lambda-return
    using temporal-difference methods")

        sigma(s, a) = E[delta^2 | s, a] + gamma_bar * sum_s' P(s'|s, a) sum_a' pi(a'|s') sigma(s', a'),
        gamma_bar = (gamma * lambda)^2,

    the fixed point of ``sigma <- sigma + lr (delta^2 + gamma_bar sigma(S', A') - sigma)``, with or without traces.
    ``E[delta^2 | s, a] = sum_s' P(s'|s, a) [reward_var + (reward_mean + gamma v(s') - q(s, a))^2
    + gamma^2 sum_a' pi(a'|s') (q(s', a') - v(s'))^2]``: reward noise, the successor, and the choice of A'. One linear
    solve over states. With ``lam = 1`` it equals :func:`evaluate`'s ``var_q``; with ``lam < 1`` it is smaller.
    """
    if not 0.0 <= lam <= 1.0:
        raise ValueError(f"lam (lambda) must be in [0, 1], got {lam}")
    ev = evaluate(model, policy, gamma, visitation=False)
    policy = np.asarray(policy, dtype=float)
    live = ~model.terminal
    P = model.P * live[None, None, :]  # nothing follows a terminal state
    P[~live] = 0.0
    action_spread = np.einsum("sa,sa->s", policy, (ev.q - ev.v[:, None]) ** 2) * live  # Var[q(s', A')]
    target = model.reward_mean + gamma * (ev.v * live)[None, None, :]
    local = np.einsum(
        "sat,sat->sa", model.P, model.reward_var + (target - ev.q[:, :, None]) ** 2 + gamma**2 * action_spread
    )
    local[~live] = 0.0
    gamma_bar = (gamma * lam) ** 2
    P_pi = np.einsum("sa,sat->st", policy, P)
    sigma_v = _solve(
        np.eye(model.n_states) - gamma_bar * P_pi, np.einsum("sa,sa->s", policy, local), "variance"
    )
    sigma = local + gamma_bar * np.einsum("sat,t->sa", P, sigma_v)
    sigma[~live] = 0.0
    return np.maximum(sigma, 0.0)  # round-off only


def uniform_policy(model: TabularModel) -> NDArray[np.float64]:
    return np.full((model.n_states, model.n_actions), 1.0 / model.n_actions)


def greedy_policy(q: NDArray) -> NDArray[np.float64]:
    """Deterministic policy that takes the first best action of ``q[S, A]``."""
    q = np.asarray(q)
    out = np.zeros(q.shape)
    out[np.arange(q.shape[0]), np.argmax(q, axis=1)] = 1.0
    return out
