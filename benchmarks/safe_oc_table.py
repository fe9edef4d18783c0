"""The Safe OC reproduction's table from a run directory of ``safevar reproduce oc`` (or ``train safe-oc``).

One row per psi: last-100-episode return and discounted return (mean, std across trials), the test-phase
frozen-visit fraction, the exact start return of the final options (mean ± std), the last-100 episode length, and
three hot-spot ratios over the free cells outside the frozen region (the goal excluded), each the largest over those
cells of the row's figure to the first psi's (the risk-neutral run):

- ``test visits``: the test-phase visits summed over trials (the issue's measure);
- ``exact visits``: the expected visits per episode of each trial's final options, summed over trials (the same
  measure without sampling noise), which factors into ``reach`` (the probability that an episode enters the cell)
  times ``linger`` (the expected visits of an episode that enters it);
- ``linger``: visits per entering episode, pooled over trials. A detour raises a cell's reach (more episodes pass
  it) but not its linger ratio; options that stay in a cell or dither around it raise its linger ratio.

The exact figures evaluate the chain over (state, option) pairs that the final options induce
(``safevar.tabular.safe_oc.cell_visits``), without the time limit. Not a test.

    PYTHONPATH=src .venv/bin/python benchmarks/safe_oc_table.py RUN_DIR
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from safevar.envs.model import TabularModel, make_model
from safevar.tabular.safe_oc import cell_visits


def hot_spot_ratios(test_visits, free: np.ndarray) -> np.ndarray:
    """``[P]``: per psi, the largest ratio over ``free`` cells of its summed test visits to the first psi's."""
    visits = np.asarray(test_visits, dtype=float).sum(axis=1)  # [P, S]
    ratio = visits[:, free] / np.maximum(visits[0, free], 1.0)
    return ratio.max(axis=1)


def exact_hot_spots(model: TabularModel, runs: list[tuple]) -> list[dict]:
    """Per run ``(pi, beta, mu)`` with a leading trials axis: pooled exact visits and reach, and per row the largest
    ``exact visits`` and ``linger`` ratios to the first run's over the free cells outside the frozen region."""
    free = ~model.frozen & ~model.terminal
    pooled = []
    for pi, beta, mu in runs:
        per_trial = [cell_visits(model, p, b, m) for p, b, m in zip(pi, beta, mu, strict=True)]
        pooled.append((sum(v for v, _ in per_trial), sum(r for _, r in per_trial)))
    v0, r0 = pooled[0]
    rows = []
    for v, r in pooled:
        visit_ratio = v[free] / v0[free]
        linger_ratio = (v[free] / r[free]) / (v0[free] / r0[free])
        rows.append({
            "visits": (float(visit_ratio.max()), int(np.argmax(visit_ratio))),
            "linger": (float(linger_ratio.max()), int(np.argmax(linger_ratio))),
        })  # fmt: skip
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    args = parser.parse_args()
    summary = json.loads((args.run_dir / "summary.json").read_text())
    config = json.loads((args.run_dir / "config.json").read_text())
    data = np.load(args.run_dir / "returns.npz")
    model = make_model(summary["env"], **config.get("env_kwargs", {}))
    free = ~model.frozen & ~model.terminal
    ratios = hot_spot_ratios(data["test_visits"], free)
    cell = np.asarray(data["test_visits"], float).sum(axis=1)[:, free]
    worst = np.argmax(cell / np.maximum(cell[0], 1.0), axis=1)
    cells = model.cells[free]
    where = lambda k: tuple(int(x) for x in cells[k])  # noqa: E731
    exact = exact_hot_spots(
        model, list(zip(data["intra_policy"], data["termination"], data["option_policy"], strict=True))
    )
    print(
        "| psi | return | std | discounted | std | frozen fraction | exact G mean ± std | episode length | "
        "hot spot: test visits (cell) | exact visits (cell) | linger (cell) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for k, run in enumerate(summary["runs"]):
        (vr, vk), (lr, lk) = exact[k]["visits"], exact[k]["linger"]
        print(
            f"| {run['psi']} | {run['mean_return_last100']:.2f} | {run['across_trial_std_last100']:.2f} | "
            f"{run['mean_discounted_return_last100']:.2f} | {run['across_trial_std_discounted_last100']:.2f} | "
            f"{run['frozen_visit_fraction']:.3f} | {run['exact_start_return_mean']:.2f} ± "
            f"{run['exact_start_return_std']:.2f} | {run['mean_episode_length_last100']:.1f} | "
            f"{ratios[k]:.2f} {where(worst[k])} | {vr:.2f} {where(vk)} | {lr:.2f} {where(lk)} |"
        )


if __name__ == "__main__":
    main()
