"""Random numbers and model sampling shared by the compiled tabular kernels.

Each trial owns a 64-bit splitmix64 stream (Steele, Lea and Flood 2014), so trials run in parallel threads yet give
the same numbers bit for bit whatever the thread count: the seed alone fixes every draw. The reference (plain
Python) implementations call these same compiled functions, so a fast kernel and its reference see the same draws.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TO_UNIT = 1.0 / 9007199254740992.0  # 2^-53


def trial_seeds(seed: int, trials: int, stream: int = 0) -> np.ndarray:
    """Independent ``uint64`` stream states for ``trials`` trials of one seed (numpy's SeedSequence).

    ``stream`` > 0 gives further independent families from the same seed (e.g. for test-phase rollouts).
    """
    entropy = int(seed) if stream == 0 else [int(seed), int(stream)]
    return np.random.SeedSequence(entropy).generate_state(trials, dtype=np.uint64)


@njit(cache=True)
def uniform(rng, t):
    """Advance stream ``rng[t]`` (a ``uint64`` array entry) and return a uniform on [0, 1) with 53 bits."""
    state = rng[t] + _GOLDEN
    rng[t] = state
    z = (state ^ (state >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    z = z ^ (z >> _S31)
    return float(z >> _S11) * _TO_UNIT


@njit(cache=True)
def normal(rng, t):
    """Standard normal by Box-Muller; always consumes two uniforms."""
    u1 = uniform(rng, t)
    u2 = uniform(rng, t)
    return np.sqrt(-2.0 * np.log(1.0 - u1)) * np.cos(2.0 * np.pi * u2)


@njit(cache=True)
def sample_cumulative(cum, u):
    """Index of the first entry of the cumulative row ``cum`` that exceeds ``u`` (the last entry is 1)."""
    k = 0
    n = cum.shape[0]
    while k < n - 1 and u >= cum[k]:
        k += 1
    return k


@njit(cache=True)
def softmax_row(prefs, temperature, out):
    """``out = softmax(prefs / temperature)``, shifted by the maximum for stability."""
    top = prefs[0]
    for b in range(1, prefs.shape[0]):
        if prefs[b] > top:
            top = prefs[b]
    total = 0.0
    for b in range(prefs.shape[0]):
        out[b] = np.exp((prefs[b] - top) / temperature)
        total += out[b]
    for b in range(prefs.shape[0]):
        out[b] /= total


@njit(cache=True)
def sample_probs(rng, t, probs):
    """Draw an index from the probability vector ``probs``."""
    u = uniform(rng, t)
    acc = 0.0
    n = probs.shape[0]
    for b in range(n - 1):
        acc += probs[b]
        if u < acc:
            return b
    return n - 1


@njit(cache=True)
def sample_start(rng, t, start_cum):
    return sample_cumulative(start_cum, uniform(rng, t))


@njit(cache=True)
def sample_step(rng, t, s, a, next_state, cum_prob, reward_mean, reward_std):
    """One environment transition from the sparse model: ``(s', reward)``."""
    k = sample_cumulative(cum_prob[s, a], uniform(rng, t))
    reward = reward_mean[s, a, k]
    if reward_std[s, a, k] > 0.0:
        reward += reward_std[s, a, k] * normal(rng, t)
    return next_state[s, a, k], reward
