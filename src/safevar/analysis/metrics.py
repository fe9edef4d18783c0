"""Metrics over ``[trials, episodes]`` arrays (rliable style: pure functions, no state)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def last_window(curves: ArrayLike, window: int = 100) -> NDArray[np.float64]:
    """The last ``window`` episodes of ``[trials, episodes]`` (all of them when there are fewer)."""
    curves = np.asarray(curves, dtype=float)
    if curves.ndim != 2:
        raise ValueError(f"curves must be [trials, episodes], got shape {curves.shape}")
    return curves[:, -min(window, curves.shape[1]) :]


def window_mean(curves: ArrayLike, window: int = 100) -> float:
    """Mean over trials and the last ``window`` episodes."""
    return float(last_window(curves, window).mean())


def across_trial_std(curves: ArrayLike, window: int = 100) -> float:
    """The paper's bands: the std across trials of each episode's return, averaged over the last ``window`` episodes.

    With one trial this is 0 (no spread can be seen), not NaN.
    """
    tail = last_window(curves, window)
    if tail.shape[0] < 2:
        return 0.0
    return float(tail.std(axis=0, ddof=0).mean())


def mean_and_band(curves: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-episode mean and std across trials of ``[trials, episodes]``."""
    curves = np.asarray(curves, dtype=float)
    return curves.mean(axis=0), curves.std(axis=0, ddof=0)


def smooth(values: ArrayLike, width: int) -> NDArray[np.float64]:
    """Trailing moving average over the last axis (width 1 returns the input); the first points average fewer."""
    values = np.asarray(values, dtype=float)
    if width <= 1:
        return values
    cumsum = np.cumsum(values, axis=-1)
    out = np.empty_like(values)
    n = values.shape[-1]
    for i in range(n):
        lo = max(0, i - width + 1)
        total = cumsum[..., i] - (cumsum[..., lo - 1] if lo > 0 else 0.0)
        out[..., i] = total / (i - lo + 1)
    return out
