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


# ---------------------------------------------------------------------------------------------------------------
# The exact risk frontier: the best mean start return at a given spread


@dataclass(frozen=True, eq=False)
class Frontier:
    """Policies that trade mean for variance, each evaluated exactly, and their upper envelope.

    Every row is one policy: ``policies[i]`` ``[S, A]`` has the start return ``mean[i] ± std[i]`` (the mean and
    std of the discounted return from the start distribution, :func:`start_return`: the std includes the spread of
    the values across start states). ``family[i]`` says how it was found (``"penalised"``, ``"mean-variance"`` or
    ``"mixture"``) and ``weight[i]`` its parameter in that family (the reward penalty ``c``, the variance weight
    ``k``, or the mixture weight ``p``). ``envelope`` indexes the Pareto-optimal rows, std ascending: no other row
    has a larger mean at a std no larger. ``penalties`` and ``variance_weights`` are the grids that were run.
    """

    mean: NDArray[np.float64]
    std: NDArray[np.float64]
    policies: NDArray[np.float64]
    family: tuple[str, ...]
    weight: NDArray[np.float64]
    envelope: NDArray[np.int64]
    penalties: NDArray[np.float64]
    variance_weights: NDArray[np.float64]
    gamma: float

    @property
    def envelope_mean(self) -> NDArray[np.float64]:
        return self.mean[self.envelope]

    @property
    def envelope_std(self) -> NDArray[np.float64]:
        return self.std[self.envelope]


def frontier(
    model: TabularModel,
    gamma: float,
    *,
    penalties: NDArray | None = None,
    variance_weights: NDArray | None = None,
    mixtures: int = 8,
    max_switches: int | None = None,
) -> Frontier:
    """The exact mean-std frontier of the start return: how good a policy can be at a given spread.

    The question is ``max_pi E[G]`` subject to ``Std[G] <= s`` for the discounted return ``G`` from the start
    distribution. Over Markov policies it is NP-hard in general (Mannor and Tsitsiklis 2011), so the frontier is the
    upper envelope of three families of policies, every one evaluated exactly (:func:`start_return`); it is
    therefore an achieved lower bound on the true frontier, tight where the families reach the optimum:

    1. **Penalised rewards** (``penalties``, ``c >= 0``): the optimal deterministic policy (policy iteration with
       linear solves) of the reward ``r(s, a) - c * sum_s' P(s'|s, a) reward_var(s, a, s')``, which charges the
       variance-producing transitions (Four Rooms' frozen cells). ``c = 0`` is the risk-neutral optimum, the
       frontier's high end. This family sees only reward noise, not the spread from slips or path lengths.
    2. **Mean-variance local optima** (``variance_weights``, ``k >= 0``): for each ``k``, starting from the best
       policy found so far for ``J_k = E[G] - k Var[G]``, change the action of one state at a time, always the
       change that raises ``J_k`` most, until none does. Every point that maximises ``J_k`` over all policies lies
       on the frontier (it is the supporting line of slope ``k`` in the (variance, mean) plane), so these are the
       frontier's supported points wherever the local optimum is the global one; they see every source of
       variance, slips and the spread across start states included. All neighbours of a policy are scored at once
       and exactly by rank-one (Sherman-Morrison) updates of the two linear systems of the mean and the second
       moment ``M = E[G^2]``: ``v = (I - gamma P_pi)^-1 r_pi`` and
       ``M = (I - gamma^2 P_pi)^-1 (E[R^2]_pi + 2 gamma (P r_mean)_pi v)``.
    3. **Mixtures**: between each pair of neighbouring envelope points, the stochastic policies
       ``(1 - p) pi_1 + p pi_2`` (state by state) for ``mixtures`` values of ``p`` in (0, 1), which fill the gaps
       between deterministic policies with Markov stochastic ones (the kind the softmax agents learn).

    The default grids are ``c, k in {0} U geomspace(1e-3, 1e3, 25) / R`` with ``R`` the largest absolute mean
    reward (both are in units of 1 / reward). ``max_switches`` (default ``4 S``) bounds each local search; each
    switch costs ``O(S^3)`` (measured here: the paper's 104-state map takes under a second in all, FrozenLake 8x8
    two seconds, a 500-state Taxi about 0.3 s per switch). ``gamma`` must be < 1 (with ``gamma = 1`` a switch can
    make the return infinite).

    The frontier is over Markov policies of ``model``. A Safe OC agent's options act on ``(state, option)``, a
    policy with memory on ``model``, which a mean-variance criterion can in principle exploit: such a policy may
    lie above this frontier (none did in the runs measured here).
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"the frontier needs gamma in [0, 1), got {gamma}")
    if mixtures < 0:
        raise ValueError(f"mixtures must be >= 0, got {mixtures}")
    scale = float(np.max(np.abs(model.reward_mean))) or 1.0
    grid = np.concatenate([[0.0], np.geomspace(1e-3, 1e3, 25) / scale])
    penalties = grid if penalties is None else np.asarray(penalties, dtype=float).ravel()
    variance_weights = grid if variance_weights is None else np.asarray(variance_weights, dtype=float).ravel()
    if np.any(penalties < 0) or np.any(variance_weights < 0):
        raise ValueError("penalties and variance weights must be >= 0")
    max_switches = 4 * model.n_states if max_switches is None else int(max_switches)
    mdp = _FrontierMDP(model, float(gamma))
    actions, family, weight, means, variances = [], [], [], [], []

    def add(a, fam, w):
        mean, var = mdp.start_moments(a)
        actions.append(a)
        family.append(fam)
        weight.append(float(w))
        means.append(mean)
        variances.append(var)

    for c in penalties:
        add(mdp.optimal(mdp.r - c * mdp.noise), "penalised", c)
    for k in variance_weights:
        scores = np.asarray(means) - k * np.asarray(variances)
        best = actions[int(np.argmax(scores))]
        add(mdp.local_search(best, k, max_switches), "mean-variance", k)
    policies = [mdp.policy(a) for a in actions]
    mean, std = np.asarray(means), np.sqrt(np.maximum(variances, 0.0))
    envelope = _envelope(mean, std)
    mixed = []
    for i, j in zip(envelope[:-1], envelope[1:], strict=True):
        for p in np.arange(1, mixtures + 1) / (mixtures + 1):
            pi = (1.0 - p) * policies[i] + p * policies[j]
            start = start_return(model, pi, gamma)
            mixed.append((pi, start.mean, start.std, p))
    if mixed:
        policies += [m[0] for m in mixed]
        mean = np.concatenate([mean, [m[1] for m in mixed]])
        std = np.concatenate([std, [m[2] for m in mixed]])
        family += ["mixture"] * len(mixed)
        weight += [m[3] for m in mixed]
    return Frontier(
        mean=mean,
        std=std,
        policies=np.stack(policies),
        family=tuple(family),
        weight=np.asarray(weight),
        envelope=_envelope(mean, std),
        penalties=penalties,
        variance_weights=variance_weights,
        gamma=float(gamma),
    )


def _envelope(mean: NDArray, std: NDArray) -> NDArray[np.int64]:
    """Indices of the Pareto-optimal points (no other point has a larger mean at a std no larger), std ascending."""
    order = np.lexsort((-mean, std))  # std ascending, the larger mean first among equal stds
    keep: list[int] = []
    for i in order:
        if not keep or mean[i] > mean[keep[-1]] + 1e-9 * max(1.0, abs(mean[keep[-1]])):
            keep.append(int(i))
    return np.asarray(keep, dtype=np.int64)


def frontier_mean_at(front: Frontier, std) -> NDArray[np.float64] | float:
    """The best mean of the frontier at a std no larger than ``std`` (NaN below the frontier's smallest std).

    A staircase over the envelope: every value is the exact mean of a policy of the frontier, so it never claims
    more than a policy achieves; it is non-decreasing in ``std``. With the mixtures the steps are small.
    """
    s = np.asarray(std, dtype=float)
    env_std, env_mean = front.envelope_std, front.envelope_mean
    k = np.searchsorted(env_std, s * (1 + 1e-12) + 1e-12, side="right") - 1
    out = np.where(k >= 0, env_mean[np.clip(k, 0, None)], np.nan)
    out = np.where(np.isnan(s), np.nan, out)
    return float(out) if out.ndim == 0 else out


def frontier_distance(front: Frontier, mean, std) -> NDArray[np.float64] | float:
    """The mean return lost at the same spread: ``frontier_mean_at(std) - mean`` (negative: above the frontier)."""
    out = np.asarray(frontier_mean_at(front, std)) - np.asarray(mean, dtype=float)
    return float(out) if out.ndim == 0 else out


class _FrontierMDP:
    """The model's arrays for deterministic policies ``a[S]``: exact start moments, policy iteration, local search."""

    def __init__(self, model: TabularModel, gamma: float) -> None:
        live = ~model.terminal
        self.S, self.A = model.n_states, model.n_actions
        self.gamma, self.live, self.start = gamma, live, model.start
        self.P = model.P * live[None, None, :]
        self.P[~live] = 0.0
        r = model.expected_reward()
        r[~live] = 0.0
        self.r = r
        self.noise = np.einsum("sat,sat->sa", model.P, model.reward_var)
        self.noise[~live] = 0.0
        second = np.einsum("sat,sat->sa", model.P, model.reward_var + model.reward_mean**2)
        second[~live] = 0.0
        self.e2 = second  # E[R^2 | s, a]
        self.Rm = model.P * model.reward_mean * live[None, None, :]  # E[R v(S')] = Rm[s, a] @ v
        self.Rm[~live] = 0.0
        self.rows = np.arange(self.S)
        self.eye = np.eye(self.S)

    def policy(self, a: NDArray) -> NDArray[np.float64]:
        out = np.zeros((self.S, self.A))
        out[self.rows, a] = 1.0
        return out

    def _solve(self, a: NDArray):
        P_pi = self.P[self.rows, a]
        with threadpool_limits(limits=1, user_api="blas"):
            N = np.linalg.inv(self.eye - self.gamma * P_pi)
            K = np.linalg.inv(self.eye - self.gamma**2 * P_pi)
        v = N @ self.r[self.rows, a]
        m = self.e2[self.rows, a] + 2.0 * self.gamma * self.Rm[self.rows, a] @ v
        return P_pi, N, K, v, K @ m

    def start_moments(self, a: NDArray) -> tuple[float, float]:
        _, _, _, v, M = self._solve(a)
        mean = float(self.start @ v)
        return mean, max(float(self.start @ M) - mean**2, 0.0)

    def optimal(self, reward: NDArray) -> NDArray[np.int64]:
        """Policy iteration on ``reward[S, A]``; an action changes only when another is better by > 1e-10."""
        a = np.argmax(reward, axis=1)
        for _ in range(10 * self.S):
            with threadpool_limits(limits=1, user_api="blas"):
                v = np.linalg.solve(self.eye - self.gamma * self.P[self.rows, a], reward[self.rows, a])
            q = reward + self.gamma * self.P @ v
            better = q.max(axis=1) > q[self.rows, a] + 1e-10 * max(1.0, float(np.abs(v).max()))
            if not better.any():
                break
            a = np.where(better, np.argmax(q, axis=1), a)
        return a

    def neighbours(self, a: NDArray) -> tuple[NDArray, NDArray]:
        """Exact start mean and variance ``[S, A]`` of every policy that differs from ``a`` in one state.

        Switching state ``s`` to action ``b`` changes row ``s`` of ``P_pi`` by ``u = P[s, b] - P[s, a(s)]``:
        ``v' = v + n_s A / (1 - gamma u n_s)`` with ``n_s = N[:, s]`` and the advantage ``A = q(s, b) - v(s)``, and
        the second moment follows from the same rank-one update of ``(I - gamma^2 P_pi)^-1``.
        """
        g = self.gamma
        P_pi, N, K, v, M = self._solve(a)
        U = self.P - P_pi[:, None, :]  # [s, b, y]
        adv = self.r - self.r[self.rows, a][:, None] + g * U @ v
        u_n = np.einsum("sby,ys->sb", U, N)
        alpha = adv / (1.0 - g * u_n)
        v_new = v[None, None, :] + alpha[:, :, None] * N.T[:, None, :]  # [s, b, x]: v' of each neighbour
        mean = np.einsum("x,sbx->sb", self.start, v_new)
        # m' = m + 2 gamma alpha (Rm_pi n_s) + e_s c_s,  c_s = row s's change of E[R^2] + 2 gamma Rm v'
        Rm_pi = self.Rm[self.rows, a]
        G = K @ Rm_pi @ N  # column s: K (Rm_pi n_s)
        rm_v = np.einsum("sby,sby->sb", self.Rm, v_new)
        rm_v_old = np.einsum("sy,sby->sb", Rm_pi, v_new)
        c = self.e2 - self.e2[self.rows, a][:, None] + 2.0 * g * (rm_v - rm_v_old)
        k_s = K.T  # row s: K[:, s]
        rho_KM = (
            self.start @ M + 2.0 * g * alpha * (self.start @ G)[:, None] + c * (k_s @ self.start)[:, None]
        )
        u_KM = U @ M + 2.0 * g * alpha * np.einsum("sby,ys->sb", U, G) + c * np.einsum("sby,sy->sb", U, k_s)
        u_k = np.einsum("sby,sy->sb", U, k_s)
        second = rho_KM + g**2 * (self.start @ K)[:, None] * u_KM / (1.0 - g**2 * u_k)
        return mean, second - mean**2

    def local_search(self, a: NDArray, k: float, max_switches: int) -> NDArray[np.int64]:
        a = a.copy()
        mean, var = self.start_moments(a)
        score = mean - k * var
        for _ in range(max_switches):
            means, variances = self.neighbours(a)
            scores = means - k * variances
            scores[~self.live] = -np.inf
            s, b = np.unravel_index(int(np.argmax(scores)), scores.shape)
            if scores[s, b] <= score + 1e-10 * max(1.0, abs(score)):
                break
            a[s] = b
            mean, var = self.start_moments(a)  # exact again, so round-off never accumulates
            score = mean - k * var
        return a
