"""Risk metrics of episodic returns: pure functions of arrays.

Returns are rewards, so risk lives in the **lower** tail: ``cvar(returns, 0.1)`` is the mean of the worst 10%
of the returns (the expected shortfall of the empirical distribution), not of the best.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

CVAR_ALPHA = 0.1  # the tail every CVaR that safevar prints or writes averages: the worst 10% of the returns


def cvar(returns: ArrayLike, alpha: float = CVAR_ALPHA) -> float:
    """Conditional value at risk at level ``alpha``: the mean of the worst ``alpha`` fraction of ``returns``.

    Convention: the exact expected shortfall of the empirical distribution, ``(1 / (alpha n)) * (sum of the k
    worst returns + (alpha n - k) * the (k+1)-th worst)`` with ``k = floor(alpha n)``. When ``alpha n`` is a
    whole number (100 episodes, alpha 0.1) this is the plain mean of the ``alpha n`` worst returns; otherwise
    the next return enters with the fractional weight, so the value moves continuously with ``alpha``.
    ``cvar(x, 1) == mean(x)``.
    """
    values = np.sort(np.asarray(returns, dtype=float).reshape(-1))
    if values.size == 0:
        raise ValueError("cvar needs at least one return")
    if not 0 < alpha <= 1:
        raise ValueError(f"alpha must be in (0, 1], got {alpha}")
    if not np.all(np.isfinite(values)):
        raise ValueError("cvar needs finite returns")
    tail = alpha * values.size
    k = min(int(math.floor(tail + 1e-12)), values.size)
    total = values[:k].sum()
    if k < values.size and tail - k > 1e-12:
        total += (tail - k) * values[k]
    return float(total / tail)


def std_across_trials(scores: ArrayLike, axis: int = 0, ddof: int = 1) -> np.ndarray | float:
    """Standard deviation across trials (axis 0 by default), the sample std (``ddof=1``) unless told
    otherwise.

    With a single trial the spread is unknown: the result is NaN rather than a misleading 0.
    """
    scores = np.asarray(scores, dtype=float)
    if scores.shape[axis] <= ddof:
        out = np.full(np.delete(np.array(scores.shape), axis), np.nan)
        return float(out) if out.ndim == 0 else out
    out = np.std(scores, axis=axis, ddof=ddof)
    return float(out) if np.ndim(out) == 0 else out
