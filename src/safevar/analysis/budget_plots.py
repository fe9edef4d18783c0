"""The variance budget drawn: each trial's multiplier psi and its running std estimate against the budget B."""

from __future__ import annotations

import numpy as np


def budget_traces(
    psi, return_std, budget: float, *, axes=None, title: str = "", smoothing: int = 1, x=None,
    x_label: str = "episode", std_label: str = "running std of G",
):  # fmt: skip
    """Two panels over episodes (or over ``x``, labelled ``x_label``): every trial's psi ``[trials, episodes]``
    (thin lines, the mean thick) and its running std of the return ``return_std [trials, episodes]`` (named
    ``std_label``) with the budget as a dashed line. ``axes`` is a pair of matplotlib axes (made when None);
    returns it."""
    import matplotlib.pyplot as plt

    if axes is None:
        _, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    psi, return_std = np.asarray(psi, dtype=float), np.asarray(return_std, dtype=float)
    episodes = np.arange(1, psi.shape[1] + 1) if x is None else np.asarray(x)
    step = max(1, int(smoothing))
    shown = episodes[::step]
    for ax, values, label in (
        (axes[0], psi, "psi (the multiplier)"),
        (axes[1], return_std, std_label),
    ):
        for trial in values:
            ax.plot(shown, trial[::step], color="tab:blue", alpha=0.15, linewidth=0.7)
        finite = np.isfinite(values)  # a deep trial has no spread estimate before its first episodes end
        counts = finite.sum(axis=0)
        mean = np.where(counts > 0, np.where(finite, values, 0.0).sum(axis=0) / np.maximum(counts, 1), np.nan)
        ax.plot(shown, mean[::step], color="tab:blue", linewidth=2.0, label="mean over trials")
        ax.set_xlabel(x_label)
        ax.set_ylabel(label)
    axes[1].axhline(budget, color="tab:red", linestyle="--", label=f"budget B = {budget:g}")
    axes[1].legend(loc="upper right")
    axes[0].set_title(f"{title}: psi of each trial" if title else "psi of each trial")
    axes[1].set_title("spread estimate against the budget")
    return axes
