"""Test-phase rollouts of learned tabular policies: visit counts, frozen-visit fraction, sampled trajectories."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from safevar.envs.model import TabularModel
from safevar.tabular.sampling import sample_probs, sample_start, sample_step, trial_seeds

TEST_STREAM = 7  # the random-stream family of test rollouts, apart from training's


@dataclass(frozen=True, eq=False)
class Rollouts:
    """``episodes`` trajectories per trial from each trial's policy."""

    visits: NDArray[np.int64]  # [trials, S]: steps that started in each state
    returns: NDArray[np.float64]  # [trials, episodes]
    discounted_returns: NDArray[np.float64]  # [trials, episodes]
    lengths: NDArray[np.int64]  # [trials, episodes]
    frozen: NDArray[np.bool_]  # [S]

    @property
    def frozen_visit_fraction(self) -> NDArray[np.float64]:
        """Per trial: the fraction of steps that started in a frozen cell."""
        return self.visits[:, self.frozen].sum(axis=1) / np.maximum(self.visits.sum(axis=1), 1)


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
    rng = trial_seeds(seed, trials, stream=TEST_STREAM)
    _rollout_kernel(
        sp.next_state, sp.cum_prob, sp.reward_mean, sp.reward_std, sp.terminal, sp.start_cum,
        policies, rng, episodes, max_steps, float(gamma), visits, returns, discounted, lengths,
    )  # fmt: skip
    return Rollouts(visits, returns, discounted, lengths, model.frozen.copy())


@njit(parallel=True, cache=True)
def _rollout_kernel(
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
