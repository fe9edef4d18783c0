"""TD errors, the direct-variance target, GAE and variance-GAE.

Every function works on numpy arrays whose leading axis is time; any trailing axes (parallel environments, trials)
are carried through untouched.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def gamma_bar(gamma: float, lam: float) -> float:
    """Discount of the variance critic: ``gamma_bar = (gamma * lambda)^2`` (paper eq. 1; Sherstan et al. 2018)."""
    return float((gamma * lam) ** 2)


def td_error(r_t: ArrayLike, discount_t: ArrayLike, v_t: ArrayLike, v_tm1: ArrayLike) -> NDArray[np.float64]:
    """One-step TD error ``delta_t = r_t + discount_t * v_t - v_tm1``.

    ``discount_t`` is ``gamma`` on a continuing step, ``0`` on a terminal one (no bootstrap); on a truncated step it
    stays ``gamma`` and ``v_t`` is the value of the state where the time limit cut the episode.
    """
    return (
        np.asarray(r_t, float)
        + np.asarray(discount_t, float) * np.asarray(v_t, float)
        - np.asarray(v_tm1, float)
    )


def variance_td_target(
    delta_t: ArrayLike, discount_bar_t: ArrayLike, sigma_t: ArrayLike
) -> NDArray[np.float64]:
    """Direct-variance TD target ``delta_t^2 + gamma_bar_t * sigma_t`` (paper eq. 1 and 4).

    ``discount_bar_t`` is ``gamma_bar = (gamma * lambda)^2`` on a continuing step and ``0`` on a terminal one. Its
    fixed point is the variance of the lambda-return when the value estimate is exact; with lambda = 1 it is Var[G].
    """
    delta_t = np.asarray(delta_t, float)
    return delta_t * delta_t + np.asarray(discount_bar_t, float) * np.asarray(sigma_t, float)


def _next_values(values: NDArray, next_values: ArrayLike | None, ends: NDArray | None) -> NDArray:
    """``V(S_{t+1})`` for every step: ``values[1:]``, except where an episode ended inside the rollout.

    There ``values[t + 1]`` belongs to the next episode, so the bootstrap is ``next_values[t]`` when given and 0
    otherwise (the same rule as :func:`discounted_returns`).
    """
    nxt = values[1:].copy()
    if next_values is not None and ends is None:
        raise ValueError("next_values needs ends: it only replaces values where an episode ended")
    if ends is not None:
        replacement = 0.0 if next_values is None else np.asarray(next_values, float)
        nxt = np.where(ends, replacement, nxt)
    return nxt


def gae(
    rewards: ArrayLike,
    discounts: ArrayLike,
    values: ArrayLike,
    lam: float,
    *,
    ends: ArrayLike | None = None,
    next_values: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Generalised advantage estimation (Schulman et al. 2016).

    ``A_t = delta_t + discount_t * lam * (1 - end_t) * A_{t+1}`` with
    ``delta_t = r_t + discount_t * V(S_{t+1}) - V(S_t)``.

    Args:
        rewards: ``[T, ...]`` rewards ``R_{t+1}``.
        discounts: ``[T, ...]`` ``gamma * (1 - terminated_t)``: termination stops the bootstrap.
        values: ``[T + 1, ...]`` values of ``S_0 .. S_T``; the last one bootstraps the end of the rollout.
        lam: GAE lambda in [0, 1].
        ends: optional ``[T, ...]`` bool, True where an episode ended at step t (terminated or truncated) inside the
            rollout: the accumulation never crosses an episode boundary.
        next_values: optional ``[T, ...]`` ``V`` of the state an ended episode reached (for a truncation, the value
            of the final observation, which bootstraps it); used only where ``ends`` is True. Without it an ended
            step bootstraps from 0.

    Returns:
        ``[T, ...]`` advantages.
    """
    rewards = np.asarray(rewards, float)
    discounts = np.broadcast_to(np.asarray(discounts, float), rewards.shape)
    values = np.asarray(values, float)
    if values.shape[0] != rewards.shape[0] + 1:
        raise ValueError(
            f"values must be one step longer than rewards: {values.shape[0]} vs {rewards.shape[0]}"
        )
    ends_arr = None if ends is None else np.broadcast_to(np.asarray(ends, bool), rewards.shape)
    nxt = _next_values(values, next_values, ends_arr)
    deltas = rewards + discounts * nxt - values[:-1]
    carry = discounts * lam if ends_arr is None else discounts * lam * (~ends_arr)
    advantages = np.empty_like(deltas)
    acc = np.zeros(deltas.shape[1:])
    for t in range(deltas.shape[0] - 1, -1, -1):
        acc = deltas[t] + carry[t] * acc
        advantages[t] = acc
    return advantages


def lambda_returns(
    rewards: ArrayLike,
    discounts: ArrayLike,
    values: ArrayLike,
    lam: float,
    *,
    ends: ArrayLike | None = None,
    next_values: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Lambda-returns ``G^lambda_t = A_t + V(S_t)``, the regression target of a critic trained with GAE."""
    values = np.asarray(values, float)
    return gae(rewards, discounts, values, lam, ends=ends, next_values=next_values) + values[:-1]


def variance_gae(
    deltas: ArrayLike,
    discounts_bar: ArrayLike,
    sigmas: ArrayLike,
    lam: float,
    *,
    ends: ArrayLike | None = None,
    next_sigmas: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Variance-GAE: GAE run on the variance critic, whose reward is ``delta_t^2`` and discount ``gamma_bar``.

    ``A^sigma_t = sum_k (gamma_bar * lam)^k * (delta_{t+k}^2 + gamma_bar * sigma(S_{t+k+1}) - sigma(S_{t+k}))``.

    Args:
        deltas: ``[T, ...]`` TD errors of the value critic.
        discounts_bar: ``[T, ...]`` ``gamma_bar * (1 - terminated_t)``.
        sigmas: ``[T + 1, ...]`` variance-critic outputs for ``S_0 .. S_T``.
        lam: the lambda of this GAE (not the lambda inside ``gamma_bar``).
        ends, next_sigmas: as ``ends`` and ``next_values`` in :func:`gae`.
    """
    deltas = np.asarray(deltas, float)
    return gae(deltas * deltas, discounts_bar, sigmas, lam, ends=ends, next_values=next_sigmas)


def discounted_returns(
    rewards: ArrayLike,
    discounts: ArrayLike,
    bootstrap: ArrayLike = 0.0,
    *,
    ends: ArrayLike | None = None,
    next_values: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Discounted returns ``G_t = r_t + discount_t * G_{t+1}``, ``G_T = bootstrap``.

    Where ``ends`` is True the return restarts: ``G_t = r_t + discount_t * next_values_t`` (0 if not given).
    """
    rewards = np.asarray(rewards, float)
    discounts = np.broadcast_to(np.asarray(discounts, float), rewards.shape)
    out = np.empty_like(rewards)
    acc = np.broadcast_to(np.asarray(bootstrap, float), rewards.shape[1:]).copy()
    ends_arr = None if ends is None else np.broadcast_to(np.asarray(ends, bool), rewards.shape)
    nv = None if next_values is None else np.broadcast_to(np.asarray(next_values, float), rewards.shape)
    for t in range(rewards.shape[0] - 1, -1, -1):
        if ends_arr is not None:
            restart = 0.0 if nv is None else nv[t]
            acc = np.where(ends_arr[t], restart, acc)
        acc = rewards[t] + discounts[t] * acc
        out[t] = acc
    return out
