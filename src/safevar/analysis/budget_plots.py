"""The variance budget drawn: each trial's multiplier psi and its running std estimate against the budget B."""

from __future__ import annotations

import numpy as np


def budget_traces(
    psi, return_std, budget: float, *, axes=None, title: str = "", smoothing: int = 1, x=None,
    x_label: str = "episode", std_label: str = "running std of G",
):  # fmt: skip
    """Two panels over episodes (or over ``x``, labelled ``x_label``): every trial's psi ``[trials, episodes]``
    (thin lines, the median thick) and its running std of the return ``return_std [trials, episodes]`` (named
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
        ax.plot(shown, _median(values)[::step], color="tab:blue", linewidth=2.0, label="median over trials")
        ax.set_xlabel(x_label)
        if x is not None:  # environment steps: 50k, 1M
            from matplotlib.ticker import EngFormatter

            ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.set_ylabel(label)
    axes[1].axhline(budget, color="tab:red", linestyle="--", label=f"budget B = {budget:g}")
    axes[1].legend(loc="upper right")
    axes[0].set_title(f"{title}\npsi of each trial" if title else "psi of each trial", fontsize=10)
    axes[1].set_title("\nspread estimate against the budget", fontsize=10)
    return axes


def _median(values: np.ndarray) -> np.ndarray:
    """The median over trials (axis 0) of the finite values; NaN where none is (a deep trial has no spread estimate
    before its first episodes end). The median, not the mean: one trial stuck far from the others does not drag it."""
    out = np.full(values.shape[1], np.nan)
    for j in range(values.shape[1]):
        column = values[:, j][np.isfinite(values[:, j])]
        if column.size:
            out[j] = float(np.median(column))
    return out
