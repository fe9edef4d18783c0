"""State-visitation heat maps of a point mass on a Four Rooms map (the paper's Fig. 2, in continuous space).

Every plot function is ``f(data, ax=None) -> ax`` and never saves by itself.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import PowerNorm  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402


@dataclasses.dataclass(frozen=True)
class MapVisits:
    """Visits of test rollouts on a map: what :func:`visitation_heatmap` draws."""

    visits: np.ndarray  # [rows * bins_per_cell, cols * bins_per_cell] counts of the steps' start positions
    walls: np.ndarray  # [rows, cols] bool
    frozen: np.ndarray  # [rows, cols] bool
    goal: tuple[int, int]  # (row, col)
    label: str  # e.g. "psi = 0.1"
    frozen_fraction: float  # share of the steps that start in a frozen cell
    episodes: int  # test episodes behind the counts (summed over trials)

    @property
    def bins_per_cell(self) -> int:
        return self.visits.shape[0] // self.walls.shape[0]


def visitation_heatmap(data: MapVisits, ax=None, vmax: float | None = None):
    """Share of test steps per bin on the map, walls dark grey, frozen cells outlined in red, the goal marked G; the
    title gives the frozen share of the steps. The colour scale is a square root up to ``vmax`` (default: the 99th
    percentile of the visited bins, since a policy that pushes against a wall piles its steps into a few bins),
    so that the routes show; brighter bins are drawn at the top colour."""
    if ax is None:
        _, ax = plt.subplots(figsize=(5.2, 4.6))
    rows, cols = data.walls.shape
    b = data.bins_per_cell
    share = data.visits / max(int(data.visits.sum()), 1)
    wall_bins = np.repeat(np.repeat(data.walls, b, axis=0), b, axis=1)
    shown = np.ma.masked_where(wall_bins, share)
    cmap = plt.get_cmap("Blues").with_extremes(bad="0.25")
    top = vmax if vmax is not None else colour_limit([data])
    image = ax.imshow(
        shown,
        cmap=cmap,
        norm=PowerNorm(0.5, vmin=0.0, vmax=top),
        extent=(0, cols, rows, 0),
        interpolation="nearest",
    )
    extend = "max" if share.max() > top else "neither"
    plt.colorbar(image, ax=ax, fraction=0.046, pad=0.04, label="share of test steps", extend=extend)
    for i, j in np.argwhere(data.frozen):
        ax.add_patch(Rectangle((j, i), 1, 1, fill=False, edgecolor="red", lw=1.2))
    gi, gj = data.goal
    ax.text(gj + 0.5, gi + 0.5, "G", ha="center", va="center", fontsize=10, weight="bold", color="darkgreen")
    ax.add_patch(Rectangle((0, 0), 0, 0, fill=False, edgecolor="red", lw=1.2, label="frozen cells"))
    ax.legend(loc="lower left", fontsize="x-small", framealpha=0.8)
    ax.set_xlim(0, cols)
    ax.set_ylim(rows, 0)
    ax.set_xlabel("x (cells)")
    ax.set_ylabel("y (cells)")
    ax.set_title(f"{data.label}: {100 * data.frozen_fraction:.1f}% of steps frozen", fontsize="medium")
    return ax


def colour_limit(panels: Sequence[MapVisits], percentile: float = 99.0) -> float:
    """The ``percentile`` of the visited bins' shares over all panels (the top of the shared colour scale)."""
    shares = [p.visits[p.visits > 0] / p.visits.sum() for p in panels if p.visits.sum() > 0]
    if not shares:
        return 1.0
    return float(max(np.percentile(np.concatenate(shares), percentile), 1e-12))


def visitation_figure(panels: Sequence[MapVisits], title: str):
    """One heat map per panel (up to three a row), on a shared colour scale."""
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.8 * cols, 4.4 * rows), squeeze=False)
    vmax = colour_limit(panels)
    for panel, ax in zip(panels, axes.ravel(), strict=False):
        visitation_heatmap(panel, ax=ax, vmax=vmax)
    for ax in axes.ravel()[len(panels) :]:
        ax.set_axis_off()
    fig.suptitle(title)
    fig.tight_layout()
    return fig
