"""Plots of option policies on the map; every function is ``f(data, ..., ax=None) -> ax`` and never saves."""

from __future__ import annotations

import numpy as np
from matplotlib.lines import Line2D

from safevar.analysis.plots import _axes, draw_map, state_heatmap
from safevar.envs.model import TabularModel

OPTION_COLOURS = [
    "tab:blue",
    "tab:orange",
    "tab:green",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
]


def option_colour(w: int) -> str:
    return OPTION_COLOURS[w % len(OPTION_COLOURS)]


def option_trajectory(
    model: TabularModel,
    states: np.ndarray,
    options: np.ndarray,
    *,
    ax=None,
    title: str = "Sampled trajectory",
):
    """One trajectory drawn on the map, each move coloured by the option active when it was taken (Fig. 5).

    ``states`` and ``options`` are padded with -1 after the end of the trajectory.
    """
    ax = draw_map(model, ax=_axes(ax), title=title)
    states = np.asarray(states)
    length = int(np.sum(states >= 0))
    states, options = states[:length], np.asarray(options)[:length]
    rng = np.random.default_rng(0)  # a small fixed jitter keeps repeated visits of a cell apart
    points = model.cells[states][:, ::-1].astype(float) + rng.uniform(-0.18, 0.18, size=(length, 2))
    for k in range(length - 1):
        ax.plot(
            points[k : k + 2, 0],
            points[k : k + 2, 1],
            color=option_colour(int(options[k])),
            lw=2.0,
            alpha=0.85,
        )
    if length:
        ax.plot(*points[0], marker="o", color="black", ms=7, zorder=5)
    used = sorted({int(w) for w in options[: max(length - 1, 1)]})
    handles = [Line2D([], [], color=option_colour(w), lw=2.5, label=f"option {w}") for w in used]
    handles.append(Line2D([], [], color="black", marker="o", lw=0, label="start"))
    ax.legend(handles=handles, fontsize="small", loc="lower left", framealpha=0.9)
    return ax


def termination_map(
    model: TabularModel, termination: np.ndarray, option: int, *, ax=None, title: str | None = None
):
    """``beta(s, w)`` of one option on the map (0 to 1), frozen region outlined."""
    return state_heatmap(
        model,
        np.asarray(termination)[:, option],
        ax=ax,
        vmax=1.0,
        label="termination probability beta(s, w)",
        title=title or f"Termination of option {option}",
    )
