"""The exact risk frontier with the learned policies beside it; ``f(data, ax=None) -> ax``, never saves by itself."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from safevar.analysis.plots import _axes, colour
from safevar.exact import Frontier


def frontier_axes(
    frontier: Frontier,
    points_by_psi: Mapping[str, Sequence[tuple[float, float]]],
    *,
    ax=None,
    title: str = "Exact risk frontier of the start return",
):
    """The frontier (best mean at a std no larger, std on x, mean on y) and every trial's final policy as a point.

    ``points_by_psi`` maps a label (``"psi=0.1"``) to the ``(mean, std)`` of each trial's final policy; each label
    gets one colour (black is the frontier's), and a larger marker at the mean over its trials. The frontier is drawn as the staircase that
    :func:`safevar.exact.frontier_mean_at` reads; its deterministic members are marked.
    """
    ax = _axes(ax)
    env_std, env_mean = frontier.envelope_std, frontier.envelope_mean
    points = [np.asarray(p, dtype=float).reshape(-1, 2) for p in points_by_psi.values()]
    finite = [p[np.all(np.isfinite(p), axis=1)] for p in points]
    right = max([float(env_std[-1])] + [float(p[:, 1].max()) for p in finite if len(p)])
    ax.step(
        np.append(env_std, right * 1.02),
        np.append(env_mean, env_mean[-1]),
        where="post",
        color="0.2",
        lw=1.6,
        label="frontier (best mean at a std no larger)",
    )
    deterministic = np.array([frontier.family[i] != "mixture" for i in frontier.envelope])
    ax.plot(
        env_std[deterministic],
        env_mean[deterministic],
        "o",
        ms=3.5,
        color="0.2",
        label="deterministic frontier policies",
    )
    for i, (label, p) in enumerate(zip(points_by_psi, finite, strict=True)):
        if not len(p):
            continue
        ax.scatter(
            p[:, 1], p[:, 0], s=14, color=colour(i + 1), alpha=0.55, lw=0, label=f"{label}: final policies"
        )
        ax.scatter(
            p[:, 1].mean(), p[:, 0].mean(), s=90, color=colour(i + 1), marker="X", edgecolor="white", lw=0.8,
            label=f"{label}: mean over trials",
        )  # fmt: skip
    ax.set_title(title)
    ax.set_xlabel("std of the discounted start return")
    ax.set_ylabel("mean of the discounted start return")
    ax.legend(fontsize="small", loc="best")
    ax.grid(alpha=0.3)
    return ax
