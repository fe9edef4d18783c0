"""How far each trial's final policy is from the exact risk frontier: ``summary.json`` fields and ``frontier.png``.

The runners of ``train safe-ac`` and ``train safe-oc`` call :func:`add_frontier` once, with the per-trial exact
start returns that :func:`safevar.runs.rundir.exact_summary` recorded.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from safevar import exact
from safevar.envs.model import TabularModel
from safevar.io import save_figure

MEANS, STDS = "exact_start_return_mean_per_trial", "exact_start_return_std_per_trial"
MAX_STATES = 256  # above this the local searches of exact.frontier take minutes (each switch costs O(S^3))


def frontier_fields(front: exact.Frontier, means: Sequence[float], stds: Sequence[float]) -> dict:
    """``frontier_distance``: the mean over trials of ``frontier_mean_at(std) - mean`` of each final policy (the
    mean return lost at the same spread); ``frontier_mean_at_std``: the frontier's best mean at the trials' mean std.
    """
    means, stds = np.asarray(means, dtype=float), np.asarray(stds, dtype=float)
    distance = exact.frontier_distance(front, means, stds)
    return {
        "frontier_distance": float(np.mean(distance)),
        "frontier_mean_at_std": float(exact.frontier_mean_at(front, float(np.mean(stds)))),
    }


def add_frontier(
    out: Path, model: TabularModel, gammas: Sequence[float], runs: list[dict], labels: Sequence[str]
) -> None:
    """Add :func:`frontier_fields` to every run of ``runs`` (in place; ``gammas[i]`` is run ``i``'s discount) and
    draw ``out/frontier.png`` (when all runs share one discount, so that one frontier serves them all).

    ``model`` is the environment's own model (a Safe OC run's options are compared with the frontier of the MDP
    they act in). With ``gamma = 1`` there is no frontier (:func:`safevar.exact.frontier`), and models of more than
    :data:`MAX_STATES` states are skipped for time: the fields are then None.
    """
    fronts: dict[float, exact.Frontier | None] = {}
    for gamma in gammas:
        if gamma not in fronts:
            fronts[gamma] = (
                exact.frontier(model, gamma) if gamma < 1.0 and model.n_states <= MAX_STATES else None
            )
    points = {}
    for run, label, gamma in zip(runs, labels, gammas, strict=True):
        front = fronts[gamma]
        if front is None:
            run.update(frontier_distance=None, frontier_mean_at_std=None)
            if run.get("std_budget") is not None:
                run["budget_frontier_gap"] = None
            continue
        run.update(frontier_fields(front, run[MEANS], run[STDS]))
        if isinstance(run.get("std_budget"), list):  # budgets per option: none is on the start return
            run["budget_frontier_gap"] = None
        elif run.get("std_budget") is not None:  # what the budget's best policy would have: the frontier at B
            best = exact.frontier_mean_at(front, run["std_budget"])
            run["budget_frontier_gap"] = float(np.mean(best - np.asarray(run[MEANS], dtype=float)))
        points[label] = list(zip(run[MEANS], run[STDS], strict=True))
    if len(fronts) != 1 or not points:
        return
    import matplotlib.pyplot as plt

    from safevar.analysis.frontier_plots import frontier_axes

    ((gamma, front),) = fronts.items()
    fig, ax = plt.subplots(figsize=(7, 5))
    frontier_axes(front, points, ax=ax, title=f"Exact risk frontier, {model.name} (gamma {gamma:g})")
    save_figure(fig, out / "frontier.png")
