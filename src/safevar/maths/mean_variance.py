"""MVPI's augmented reward: mean-variance policy iteration as a reward transformation (Zhang, Liu, Whiteson 2021)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def mvpi_reward(r_t: ArrayLike, y: ArrayLike, lam: float) -> NDArray[np.float64]:
    """MVPI's augmented reward ``r_hat_t = r_t - lam * r_t^2 + 2 * lam * r_t * y``.

    MVPI (Zhang, Liu and Whiteson 2021, "Mean-Variance Policy Iteration for Risk-Averse Reinforcement Learning")
    maximises the mean-variance objective of the *per-step* reward ``R`` under the policy's normalised state-action
    distribution, ``J(pi) = E[R] - lam * Var[R]``. Writing ``(E[R])^2 = max_y (2 y E[R] - y^2)`` (Fenchel duality)
    gives ``J = max_y E[R - lam R^2 + 2 lam R y] - lam y^2``: for fixed ``y`` the policy step is an ordinary RL
    problem on the reward ``r_hat``, and the best ``y`` is ``E[R]``, which the PPO variant (TRVO) estimates by the
    mean reward of the current rollout. The variance of the per-step reward bounds the variance of the normalised
    return (Bisi et al. 2020, used by MVPI), which is why penalising it is risk-averse.

    Args:
        r_t: rewards, any shape.
        y: the dual variable (the mean reward), broadcasting against ``r_t`` (one per trial, e.g. ``[1, K, 1]``).
        lam: the risk weight ``lambda >= 0``; 0 returns ``r_t`` unchanged.

    With ``y = mean(r)``, ``mean(r_hat) - lam * y^2 = mean(r) - lam * var(r)`` (population variance): the objective.
    """
    r_t = np.array(r_t, dtype=float)  # a new array, also when lam is 0
    if lam == 0:
        return r_t
    return r_t - lam * r_t * r_t + 2.0 * lam * r_t * np.asarray(y, float)
