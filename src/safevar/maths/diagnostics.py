"""Diagnostics of a fit: how much of a target's spread a prediction explains."""

from __future__ import annotations

import numpy as np


def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    """``1 - Var[target - pred] / Var[target]`` over all elements (NaN when the target is constant).

    1 is a perfect prediction, 0 is no better than the target's mean, negative is worse than it.
    """
    var = float(np.var(target))
    return float("nan") if var == 0 else 1.0 - float(np.var(target - pred)) / var
