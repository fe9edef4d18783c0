"""Plots of tabular runs; every function is ``f(data, ..., ax=None) -> ax`` and never saves by itself."""

from __future__ import annotations

from collections.abc import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from safevar.analysis.metrics import mean_and_band, smooth  # noqa: E402
from safevar.envs.model import TabularModel  # noqa: E402

ARROWS = np.array([(0.0, -1.0), (0.0, 1.0), (-1.0, 0.0), (1.0, 0.0)])  # (dx, dy) in image coordinates
PSI_COLOURS = ["black", "tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown"]


def _axes(ax):
    if ax is None:
        _, ax = plt.subplots(figsize=(6.4, 4.2))
    return ax


def colour(i: int) -> str:
    return PSI_COLOURS[i % len(PSI_COLOURS)]


def learning_curves(
    curves: Mapping[str, np.ndarray],
    *,
    ax=None,
    title: str = "Learning curves",
    ylabel: str = "return",
    xlabel: str = "episode",
    smoothing: int = 1,
):
    """Mean over trials with a +-1 std band across trials, one line per label (Fig. 1a, Fig. 4)."""
    ax = _axes(ax)
    for i, (label, data) in enumerate(curves.items()):
        mean, std = mean_and_band(data)
        mean, std = smooth(mean, smoothing), smooth(std, smoothing)
        x = np.arange(1, mean.shape[0] + 1)
        ax.plot(x, mean, color=colour(i), label=label, lw=1.3)
        ax.fill_between(x, mean - std, mean + std, color=colour(i), alpha=0.12, lw=0)
        # each band's edges in its own colour: where two bands overlap their fills blend into one colour
        ax.plot(x, mean - std, color=colour(i), lw=0.7, ls=(0, (4, 2)), alpha=0.9)
        ax.plot(x, mean + std, color=colour(i), lw=0.7, ls=(0, (4, 2)), alpha=0.9)
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel + (f" (moving average of {smoothing})" if smoothing > 1 else ""))
    ax.legend(title="mean (line) ± 1 std across trials (dashed)", fontsize="small")
    ax.grid(alpha=0.3)
    return ax


def _require_grid(model: TabularModel) -> None:
    if model.grid_shape is None or model.cells is None:
        raise ValueError(f"{model.name} has no map geometry to draw on")


def draw_map(model: TabularModel, *, ax=None, title: str | None = None, frozen_colour: str = "#e9a3a3"):
    """Walls, free cells, the frozen (unsafe) region coloured, the goal marked."""
    _require_grid(model)
    ax = _axes(ax)
    rows, cols = model.grid_shape
    image = np.ones((rows, cols, 3))
    if model.walls is not None:
        image[model.walls] = (0.2, 0.2, 0.25)
    ax.imshow(image, interpolation="nearest")
    for s, (i, j) in enumerate(model.cells):
        if model.frozen[s]:
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, color=frozen_colour, lw=0))
        if model.terminal[s]:
            ax.text(j, i, "G", ha="center", va="center", fontsize=10, weight="bold", color="darkgreen")
    _grid_style(ax, rows, cols)
    if title:
        ax.set_title(title)
    return ax


def _grid_style(ax, rows: int, cols: int) -> None:
    ax.set_xticks(np.arange(-0.5, cols, 1), minor=True)
    ax.set_yticks(np.arange(-0.5, rows, 1), minor=True)
    ax.grid(which="minor", color="0.85", lw=0.5)
    ax.tick_params(which="both", length=0)
    ax.set_xticks(range(cols))
    ax.set_yticks(range(rows))
    ax.set_xlabel("column")
    ax.set_ylabel("row")


def policy_arrows(model: TabularModel, policy: np.ndarray, *, ax=None, title: str = "Policy"):
    """The policy on the map: one arrow per action, length proportional to its probability (Fig. 1b, 1c)."""
    ax = draw_map(model, ax=ax, title=title)
    for s, (i, j) in enumerate(model.cells):
        if model.terminal[s]:
            continue
        for a in range(min(4, model.n_actions)):
            p = float(policy[s, a])
            if p < 0.05:
                continue
            dx, dy = ARROWS[a] * 0.42 * p
            ax.arrow(
                j, i, dx, dy, head_width=0.12 * max(p, 0.4), length_includes_head=True, color="navy", lw=0.8
            )
    return ax


def outline_frozen(model: TabularModel, ax, colour: str = "red") -> None:
    for s, (i, j) in enumerate(model.cells):
        if model.frozen[s]:
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor=colour, lw=1.4))


def state_heatmap(
    model: TabularModel,
    values: np.ndarray,
    *,
    ax=None,
    title: str = "State visitation",
    label: str = "visits",
    vmax: float | None = None,
):
    """A per-state quantity on the map (darker is more), walls blank, frozen region outlined (Fig. 2)."""
    _require_grid(model)
    ax = _axes(ax)
    rows, cols = model.grid_shape
    grid = np.full((rows, cols), np.nan)
    grid[model.cells[:, 0], model.cells[:, 1]] = values
    cmap = plt.get_cmap("Blues").with_extremes(bad="0.25")
    im = ax.imshow(grid, cmap=cmap, interpolation="nearest", vmin=0, vmax=vmax)
    plt.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label=label)
    outline_frozen(model, ax)
    for s, (i, j) in enumerate(model.cells):
        if model.terminal[s]:
            ax.text(j, i, "G", ha="center", va="center", fontsize=10, weight="bold", color="darkgreen")
    _grid_style(ax, rows, cols)
    ax.set_title(title)
    return ax
