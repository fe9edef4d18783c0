"""Issue 25's transfer test: deep Safe OC with live options against its one-option configuration on Four Rooms whose
goal moves mid-training (``four_rooms_goal_switch.py``). Per trial, from ``episodes.csv``: the mean episode length
(steps to the goal; 500 where an episode was cut) of the episodes that ended in each window of summed env steps:

* ``before``: the last 20k steps before the switch (how well the first goal was learnt);
* ``after``: the first 50k steps after the switch, from ``SWITCH + 4k`` on (every env has reset onto the moved goal
  by then: 8 envs x at most 500 steps), the recovery this test is about;
* ``final``: the last 20k steps of training;

the number of episodes finished after the switch, and the policies' entropy over the ``before`` window (the
``entropy`` column of ``metrics.csv``; how random the agent still is when the goal moves); and, exactly, of each trial's final options as tables on the
moved goal's map (``safevar.runs.deep_oc_four_rooms.checkpoint_arrays``, the deep Four Rooms runs' own evaluation):
the start return (``exact_mean``), its within-policy std, and where the options end (``ends / passes``: their
share of terminations over their share of arrivals near the hallways; above 1 is the Option-Critic picture).
Per configuration: the mean over trials with a 95% bootstrap
interval (``safevar.analysis.stats.bootstrap``), and the exact one-sided Mann-Whitney p that the first
configuration's trials are better (shorter episodes, more of them, a higher exact return, a lower std) than each
other configuration's. Writes ``table.md`` (per trial and summary), ``goal_switch.json`` and
``goal_switch.png`` (mean episode length against steps, mean and range over trials, the switch marked).

    PYTHONPATH=src:benchmarks .venv/bin/python benchmarks/goal_switch_table.py RUN_A[,RUN_A2] RUN_B[,RUN_B2] ... \\
        [--names "4 options" "1 option" ...] [--title TEXT] \\
        [--out benchmarks/results/deep_safe_oc/four_rooms_goal_switch]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.stats import mannwhitneyu

from safevar.analysis.stats import bootstrap
from safevar.io import atomic_open, save_figure, write_json
from safevar.runs.psi_runs import read_table

SWITCH = 100_000  # summed steps: 12,500 per env, 8 envs
SETTLE = 4_000  # 8 envs x at most 500 steps: every env is on the moved goal
WINDOWS = {"before": (SWITCH - 20_000, SWITCH), "after": (SWITCH + SETTLE, SWITCH + SETTLE + 50_000)}
FINAL = 20_000
BIN = 5_000


def trials_of(runs: str) -> list[Path]:
    """The trial folders of one configuration: ``runs`` is a run folder, or several joined by commas (batches of
    other seeds)."""
    folders = []
    for run in runs.split(","):
        found = sorted(p.parent for p in Path(run).glob("psi-*/trial-*/episodes.csv"))
        if not found:
            raise SystemExit(f"error: no psi-*/trial-*/episodes.csv under {run}")
        folders += found
    return folders


def episodes_of(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """A trial's episodes from ``episodes.csv``: the summed step each ended at, and its length."""
    header, episodes = read_table(folder / "episodes.csv")
    return episodes[:, header.index("global_step")], episodes[:, header.index("length")]


def trial_figures(folder: Path, step: np.ndarray, length: np.ndarray) -> dict[str, float]:
    end = float(step.max())
    windows = {**WINDOWS, "final": (end - FINAL, end + 1)}
    out = {name: float(length[(step >= a) & (step < b)].mean()) for name, (a, b) in windows.items()}
    out["episodes_after_switch"] = int((step >= SWITCH + SETTLE).sum())
    header, metrics = read_table(folder / "metrics.csv")
    at = metrics[:, header.index("global_step")]
    before = (at >= WINDOWS["before"][0]) & (at < WINDOWS["before"][1])
    out["entropy_before"] = float(metrics[before, header.index("entropy")].mean())
    return out


def exact_figures(folders: list[Path]) -> list[dict[str, float]]:
    """Each trial's final options on the moved goal's map, exactly (needs the trials' checkpoint.pt)."""
    from types import SimpleNamespace

    import gymnasium as gym

    import four_rooms_goal_switch  # noqa: F401  (registers the envs)
    from safevar.runs.deep_oc_four_rooms import FourRooms, checkpoint_arrays

    if not all((f / "checkpoint.pt").exists() for f in folders):
        return [{} for _ in folders]
    configs = [SimpleNamespace(**json.loads((f / "config.json").read_text())) for f in folders]
    switching = gym.make(configs[0].env.rpartition(":")[2]).unwrapped  # this run's two maps
    env = FourRooms(switching.maps[1].model, "onehot", 500, switching.moved_layout)
    arrays = checkpoint_arrays(folders, env, configs)
    ends, passes = arrays["hallway_termination_share_pooled"], arrays["hallway_arrival_share_pooled"]
    return [
        {"exact_mean": float(m), "exact_std": float(s), "ends_over_passes": float(e / p)}
        for m, s, e, p in zip(arrays["exact_mean"], arrays["exact_std"], ends, passes, strict=True)
    ]


def curve(step: np.ndarray, length: np.ndarray, end: int) -> np.ndarray:
    """The mean episode length in each :data:`BIN` of summed steps up to ``end`` (NaN where none ended)."""
    bins = np.arange(0, end + BIN, BIN)
    which = np.digitize(step, bins) - 1
    return np.array(
        [length[which == b].mean() if (which == b).any() else np.nan for b in range(len(bins) - 1)]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "runs", nargs="+", help="two or more configurations' run folders (each: DIR or DIR,DIR,...)"
    )
    parser.add_argument("--names", nargs="+", default=None, help="one name per configuration")
    parser.add_argument("--title", default="Four Rooms, goal moved mid-training: deep Safe OC, psi 0")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if len(args.runs) < 2:
        parser.error("needs at least two configurations to compare")
    args.names = args.names or [f"run {i}" for i in range(len(args.runs))]
    if len(args.names) != len(args.runs):
        parser.error(f"{len(args.runs)} configurations need {len(args.runs)} --names, got {len(args.names)}")
    per_run, episodes = {}, {}
    for name, run in zip(args.names, args.runs, strict=True):
        folders = trials_of(run)
        try:
            episodes[name] = [episodes_of(f) for f in folders]
            rows = [trial_figures(f, *e) for f, e in zip(folders, episodes[name], strict=True)]
        except (OSError, ValueError) as exc:  # a missing or truncated CSV: one line, nothing written
            raise SystemExit(f"error: {name}: {' '.join(str(exc).split())}") from None
        per_run[name] = [{**row, **e} for row, e in zip(rows, exact_figures(folders), strict=True)]
    keys = ["before", "after", "final", "episodes_after_switch", "entropy_before"]
    if all("exact_mean" in row for rows in per_run.values() for row in rows):
        keys += ["exact_mean", "exact_std", "ends_over_passes"]
    higher = {"episodes_after_switch", "exact_mean", "ends_over_passes", "entropy_before"}  # tested as higher
    lines = ["| run | trial | " + " | ".join(keys) + " |", "|---" * (len(keys) + 2) + "|"]
    for name, rows in per_run.items():
        for k, row in enumerate(rows):
            cells = [f"{row[key]:.2f}" if key != "episodes_after_switch" else str(row[key]) for key in keys]
            lines.append(f"| {name} | {k} | " + " | ".join(cells) + " |")
    summary: dict[str, dict] = {}
    lines += ["", "| run | " + " | ".join(f"{key} (mean, 95% interval)" for key in keys) + " |"]
    lines.append("|---" * (len(keys) + 1) + "|")
    for name, rows in per_run.items():
        cells, summary[name] = [], {"per_trial": rows}
        for key in keys:
            values = np.array([row[key] for row in rows], np.float64)
            est = bootstrap(values, lambda x: x.mean(-2)[..., 0])
            summary[name][key] = {"mean": est.value, "low": est.low, "high": est.high}
            cells.append(f"{est.value:.2f} [{est.low:.2f}, {est.high:.2f}]")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    a = args.names[0]
    tests: dict[str, dict[str, float]] = {}
    for b in args.names[1:]:
        tests[b] = {}
        for key in keys:
            x = [row[key] for row in per_run[a]]
            y = [row[key] for row in per_run[b]]
            alternative = "greater" if key in higher else "less"
            tests[b][key] = float(mannwhitneyu(x, y, alternative=alternative, method="exact").pvalue)
        lines += ["", f"exact one-sided Mann-Whitney p that {a} is better (higher entropy) than {b}: "
                  + ", ".join(f"{key} {p:.3f}" for key, p in tests[b].items())]  # fmt: skip
    text = "\n".join(lines)
    print(text)
    if args.out is None:
        return
    args.out.mkdir(parents=True, exist_ok=True)
    with atomic_open(args.out / "table.md", "w", encoding="utf-8") as handle:
        handle.write(text + "\n")
    write_json(args.out / "goal_switch.json", {"runs": summary, f"mann_whitney_p_{a}_better_than": tests,
                                                      "switch": SWITCH, "windows": WINDOWS, "final": FINAL})  # fmt: skip
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.8))
    for i, (name, trials) in enumerate(episodes.items()):
        end = int(max(step.max() for step, _ in trials))
        curves = np.array([curve(step, length, end) for step, length in trials])
        x = (np.arange(curves.shape[1]) + 0.5) * BIN
        colour = f"C{i}"
        ax.plot(x, np.nanmean(curves, 0), color=colour, label=f"{name} (mean of {len(trials)} trials)")
        ax.fill_between(x, np.nanmin(curves, 0), np.nanmax(curves, 0), color=colour, alpha=0.2)
    ax.axvline(SWITCH, color="k", ls="--", lw=1, label="goal moves")
    ax.set(xlabel="env steps (summed over 8 envs)", ylabel=f"mean episode length ({BIN // 1000}k-step bins)",
           yscale="log")  # fmt: skip
    ax.set_title(args.title, fontsize=10)
    ax.legend(title="band: range over trials", fontsize=8, loc="center right")
    fig.tight_layout()
    save_figure(fig, args.out / "goal_switch.png")


if __name__ == "__main__":
    main()
