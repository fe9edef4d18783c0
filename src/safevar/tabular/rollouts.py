"""Test-phase rollouts of learned tabular agents: visit counts, frozen-visit fraction, sampled trajectories.

Two samplers fill one :class:`Rollouts`: :func:`sample_rollouts` for flat policies ``pi[trials, S, A]`` (Safe AC) and
:func:`sample_option_rollouts` for options ``pi(a|s, w)``, ``beta(s, w)``, ``mu(w|s)`` (Safe OC), which also counts
the steps each option ran, the option switches, and records one trajectory per trial. Each draws from its own
random-stream family of the seed, apart from training's (stream 0), so test rollouts never shift training's draws.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from safevar.envs.model import TabularModel
from safevar.tabular.sampling import sample_probs, sample_start, sample_step, trial_seeds, uniform

POLICY_STREAM = 7  # the random-stream family of flat-policy test rollouts
OPTION_STREAM = 11  # the random-stream family of option test rollouts


@dataclass(frozen=True, eq=False)
class Rollouts:
    """``episodes`` test trajectories per trial (the policies as learned, sampled, no learning).

    The option fields are None for flat policies.
    """

    visits: NDArray[np.int64]  # [trials, S]: steps that started in each state
    returns: NDArray[np.float64]  # [trials, episodes], undiscounted
    discounted_returns: NDArray[np.float64]  # [trials, episodes]
    lengths: NDArray[np.int64]  # [trials, episodes]
    frozen: NDArray[np.bool_]  # [S]
    # [trials, S, W]: steps begun in each state with each option active
    option_visits: NDArray[np.int64] | None = None
    # [trials, episodes]: changes of the active option
    option_switches: NDArray[np.int64] | None = None
    # [trials, max_steps + 1]: one trajectory per trial, -1 after its end, and the option active in each state
    trajectory_states: NDArray[np.int64] | None = None
    trajectory_options: NDArray[np.int64] | None = None

    @property
    def frozen_visit_fraction(self) -> NDArray[np.float64]:
        """Per trial: the fraction of steps that started in a frozen cell."""
        return self.visits[:, self.frozen].sum(axis=1) / np.maximum(self.visits.sum(axis=1), 1)

    @property
    def option_frozen_fraction(self) -> NDArray[np.float64]:
        """``[trials, W]``: of the steps each option ran, the fraction that started in a frozen cell."""
        if self.option_visits is None:
            raise ValueError("these rollouts are of flat policies: they have no options")
        return self.option_visits[:, self.frozen].sum(axis=1) / np.maximum(self.option_visits.sum(axis=1), 1)


def sample_rollouts(
    model: TabularModel,
    policies: NDArray,
    episodes: int = 100,
    *,
    seed: int = 0,
    gamma: float = 0.99,
    max_steps: int = 500,
) -> Rollouts:
    """Sample ``episodes`` trajectories from each of ``policies[trials, S, A]`` on ``model``."""
    policies = np.ascontiguousarray(policies, dtype=float)
    if policies.ndim != 3 or policies.shape[1:] != (model.n_states, model.n_actions):
        raise ValueError(
            f"policies must be [trials, {model.n_states}, {model.n_actions}], got {policies.shape}"
        )
    sp = model.sparse()
    trials = policies.shape[0]
    visits = np.zeros((trials, model.n_states), np.int64)
    returns = np.zeros((trials, episodes))
    discounted = np.zeros((trials, episodes))
    lengths = np.zeros((trials, episodes), np.int64)
    rng = trial_seeds(seed, trials, stream=POLICY_STREAM)
    _policy_kernel(
        sp.next_state, sp.cum_prob, sp.reward_mean, sp.reward_std, sp.terminal, sp.start_cum,
        policies, rng, episodes, max_steps, float(gamma), visits, returns, discounted, lengths,
    )  # fmt: skip
    return Rollouts(visits, returns, discounted, lengths, model.frozen.copy())


@njit(parallel=True, cache=True)
def _policy_kernel(
    next_state, cum_prob, r_mean, r_std, terminal, start_cum,
    policies, rng, episodes, max_steps, gamma, visits, returns, discounted, lengths,
):  # fmt: skip
    for t in prange(policies.shape[0]):
        for ep in range(episodes):
            s = sample_start(rng, t, start_cum)
            ret, disc, discount, k = 0.0, 0.0, 1.0, 0
            while k < max_steps:
                a = sample_probs(rng, t, policies[t, s])
                s2, r = sample_step(rng, t, s, a, next_state, cum_prob, r_mean, r_std)
                visits[t, s] += 1
                ret += r
                disc += discount * r
                discount *= gamma
                k += 1
                s = s2
                if terminal[s]:
                    break
            returns[t, ep] = ret
            discounted[t, ep] = disc
            lengths[t, ep] = k


def sample_option_rollouts(
    model: TabularModel,
    intra_policy: NDArray,
    termination: NDArray,
    option_policy: NDArray,
    episodes: int = 100,
    *,
    seed: int = 0,
    gamma: float = 0.99,
    max_steps: int = 500,
    trajectory_start: int | None = 0,
) -> Rollouts:
    """``episodes`` test trajectories per trial of the options ``pi [trials, S, W, A]``, ``beta`` and ``mu``
    ``[trials, S, W]`` from the start distribution, plus one recorded trajectory per trial.

    Each step: act ``a ~ pi(.|s, w)``; in a non-terminal ``s'`` the option ends with probability ``beta(s', w)`` and
    ``w' ~ mu(.|s')``. The recorded trajectory (for Fig. 5) begins in ``trajectory_start`` (default state 0, the
    top-left corner of Four Rooms, from where the shortest way to the goal crosses the frozen hallway), or in a
    start-distribution state when it is None; it is not counted in the statistics.
    """
    if episodes < 1:
        raise ValueError(f"test episodes must be >= 1, got {episodes}")
    if trajectory_start is not None and not (
        0 <= trajectory_start < model.n_states and not model.terminal[trajectory_start]
    ):
        raise ValueError(
            f"trajectory_start must be a non-terminal state in [0, {model.n_states}), got {trajectory_start}"
        )
    sp = model.sparse()
    T, S, W, _ = intra_policy.shape
    L = max_steps + 1
    option_visits = np.zeros((T, S, W), np.int64)
    returns, discounted = np.zeros((T, episodes)), np.zeros((T, episodes))
    lengths, switches = np.zeros((T, episodes), np.int64), np.zeros((T, episodes), np.int64)
    states, options = np.full((T, L), -1, np.int64), np.full((T, L), -1, np.int64)
    rng = trial_seeds(seed, T, stream=OPTION_STREAM)
    _option_kernel(
        sp.next_state, sp.cum_prob, sp.reward_mean, sp.reward_std, sp.terminal, sp.start_cum,
        intra_policy, termination, option_policy, rng, episodes, max_steps, float(gamma),
        -1 if trajectory_start is None else int(trajectory_start),
        option_visits, returns, discounted, lengths, switches, states, options,
    )  # fmt: skip
    return Rollouts(
        visits=option_visits.sum(axis=2), returns=returns, discounted_returns=discounted, lengths=lengths,
        frozen=model.frozen.copy(), option_visits=option_visits, option_switches=switches,
        trajectory_states=states, trajectory_options=options,
    )  # fmt: skip


@njit(parallel=True, cache=True)
def _option_kernel(
    next_state, cum_prob, r_mean, r_std, terminal, start_cum, pi, beta, mu, rng, episodes, max_steps, gamma,
    trajectory_start, visits, returns, discounted, lengths, switches, states, options,
):  # fmt: skip
    for t in prange(pi.shape[0]):
        # The last episode is the recorded trajectory, not counted in the statistics.
        for ep in range(episodes + 1):
            record = ep == episodes
            s = sample_start(rng, t, start_cum)
            if record and trajectory_start >= 0:
                s = trajectory_start
            w = sample_probs(rng, t, mu[t, s])
            ret, disc, discount, k, n_switch = 0.0, 0.0, 1.0, 0, 0
            if record:
                states[t, 0], options[t, 0] = s, w
            while k < max_steps:
                a = sample_probs(rng, t, pi[t, s, w])
                s2, r = sample_step(rng, t, s, a, next_state, cum_prob, r_mean, r_std)
                if not record:
                    visits[t, s, w] += 1
                ret += r
                disc += discount * r
                discount *= gamma
                k += 1
                s = s2
                if terminal[s]:
                    if record:
                        states[t, k], options[t, k] = s, w
                    break
                if uniform(rng, t) < beta[t, s, w]:
                    w2 = sample_probs(rng, t, mu[t, s])
                    n_switch += int(w2 != w)
                    w = w2
                if record:
                    states[t, k], options[t, k] = s, w
            if not record:
                returns[t, ep] = ret
                discounted[t, ep] = disc
                lengths[t, ep] = k
                switches[t, ep] = n_switch
