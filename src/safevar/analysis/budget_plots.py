"""The variance budget drawn: each trial's multiplier psi and its running std estimate against the budget B."""

from __future__ import annotations

import numpy as np


def budget_traces(psi, return_std, budget: float, *, axes=None, title: str = "", smoothing: int = 1):
    """Two panels over episodes: every trial's psi ``[trials, episodes]`` (thin lines, the mean thick) and its
    running std of the discounted return ``return_std [trials, episodes]`` with the budget as a dashed line.
    ``axes`` is a pair of matplotlib axes (made when None); returns it."""
    import matplotlib.pyplot as plt

    if axes is None:
        _, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    psi, return_std = np.asarray(psi, dtype=float), np.asarray(return_std, dtype=float)
    episodes = np.arange(1, psi.shape[1] + 1)
    step = max(1, int(smoothing))
    shown = episodes[::step]
    for ax, values, label in (
        (axes[0], psi, "psi (the multiplier)"),
        (axes[1], return_std, "running std of G"),
    ):
        for trial in values:
            ax.plot(shown, trial[::step], color="tab:blue", alpha=0.15, linewidth=0.7)
        ax.plot(shown, values.mean(axis=0)[::step], color="tab:blue", linewidth=2.0, label="mean over trials")
        ax.set_xlabel("episode")
        ax.set_ylabel(label)
    axes[1].axhline(budget, color="tab:red", linestyle="--", label=f"budget B = {budget:g}")
    axes[1].legend(loc="upper right")
    axes[0].set_title(f"{title}: psi of each trial" if title else "psi of each trial")
    axes[1].set_title("spread estimate against the budget")
    return axes
