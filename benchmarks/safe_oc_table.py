"""The Safe OC reproduction's table from a run directory of ``safevar reproduce oc`` (or ``train safe-oc``).

One row per psi: last-100-episode return and discounted return (mean, std across trials), the test-phase
frozen-visit fraction, the exact start return of the final options (mean ± std), the last-100 episode length, and
the largest hot-spot ratio: over the free cells outside the frozen region (the goal excluded), the largest ratio of
test-phase visits to the first psi's (the risk-neutral run). Not a test.

    PYTHONPATH=src .venv/bin/python benchmarks/safe_oc_table.py RUN_DIR
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from safevar.envs.model import make_model


def hot_spot_ratios(test_visits, free: np.ndarray) -> np.ndarray:
    """``[P]``: per psi, the largest ratio over ``free`` cells of its summed test visits to the first psi's."""
    visits = np.asarray(test_visits, dtype=float).sum(axis=1)  # [P, S]
    ratio = visits[:, free] / np.maximum(visits[0, free], 1.0)
    return ratio.max(axis=1)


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
    print(
        "| psi | return | std | discounted | std | frozen fraction | exact G mean ± std | episode length | "
        "max hot-spot ratio (cell) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for k, run in enumerate(summary["runs"]):
        print(
            f"| {run['psi']} | {run['mean_return_last100']:.2f} | {run['across_trial_std_last100']:.2f} | "
            f"{run['mean_discounted_return_last100']:.2f} | {run['across_trial_std_discounted_last100']:.2f} | "
            f"{run['frozen_visit_fraction']:.3f} | {run['exact_start_return_mean']:.2f} ± "
            f"{run['exact_start_return_std']:.2f} | {run['mean_episode_length_last100']:.1f} | "
            f"{ratios[k]:.2f} {tuple(int(x) for x in cells[worst[k]])} |"
        )


if __name__ == "__main__":
    main()
