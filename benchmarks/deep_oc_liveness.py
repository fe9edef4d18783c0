"""Issue 25's diagnosis: which change keeps the deep Safe OC's options alive on HalfCheetah-v5 (2 options, psi 0).

Each variant is one ``safevar train deep-safe-oc`` run (5 trials, 300k steps, one batch) with one change against
today's defaults (:data:`VARIANTS`); this script prints the command of each, and, given the run folders, the table
per trial: each option's share of the steps and the mean option duration over the last 10% of training
(:func:`safevar.runs.deep_safe_oc_run.final_option_usage`), the option-action divergence and mu's entropy then, the
score (mean raw return of the last 100 training episodes); with ``--copy-to`` also the runs' small files
(summary.json, sweep.json, figures, each trial's config.json, metrics.csv and episodes.csv, the job records that
``safevar report`` reads; never checkpoints).

    PYTHONPATH=src .venv/bin/python benchmarks/deep_oc_liveness.py --commands OUT
    PYTHONPATH=src .venv/bin/python benchmarks/deep_oc_liveness.py OUT/a-baseline OUT/b-deliberation ... \\
        --copy-to benchmarks/results/deep_safe_oc/liveness
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

from safevar.runs.deep_safe_oc_run import LIVE_DURATION, LIVE_SHARE, final_option_usage
from safevar.runs.psi_runs import load_trial, read_table
from safevar.sweep import PLAN_FILE, TRAIN_JOBS_DIR
from safevar.sweep.jobs import DONE, RESULT

BASE = (
    "nice -n 5 .venv/bin/safevar train deep-safe-oc --env HalfCheetah-v5 --options 2 --psi 0 --trials 5 "
    "--total-steps 300000 --tensorboard false --workers 1"
)
VARIANTS = {  # one change at a time against the defaults (a-d, f-h), combinations (e, i), controls (j, k)
    "a-baseline": "",
    "b-deliberation": "--deliberation-cost 0.1 --deliberation-reward true",  # Harb et al.; PPOC's and MOC's 0.1
    "c-dac-init": "--option-head-scale 0.001",  # DAC's mu and beta heads at scale 1e-3
    "d-combined-entropy": "--option-entropy combined",  # DAC's entropy of (1 - beta) onehot(prev) + beta mu
    "e-deliberation+combined": "--deliberation-cost 0.1 --deliberation-reward true --option-entropy combined",
    "f-raw-option-adv": "--norm-option-adv false",  # eq. 7's advantages not divided by their std
    "g-deliberation0.5": "--deliberation-cost 0.5 --deliberation-reward true",
    "h-margin-only0.1": "--deliberation-cost 0.1",  # today's margin-only cost, for the reward charge's share
    "i-deliberation+raw-option-adv": "--deliberation-cost 0.1 --deliberation-reward true --norm-option-adv false",
    # controls: terminations not learned (fixed beta 0.1, mu on raw advantages); terminations learned 10x slower
    "j-fixed-beta0.1+raw-option-adv": "--termination-learning-rate 0 --initial-beta 0.1 --norm-option-adv false",
    "k-deliberation+tlr1e-5": "--deliberation-cost 0.1 --deliberation-reward true --termination-learning-rate 1e-5",
    # after the table: a termination floor, then MOC's multi-updates alone and with the others
    "l-floor0.1": "--termination-floor 0.1",
    "l-floor0.05": "--termination-floor 0.05",
    "m-multi1": "--option-multi-update 1",
    "n-multi1+floor0.1": "--option-multi-update 1 --termination-floor 0.1",
    "o-multi0.5": "--option-multi-update 0.5",
    "p-multi1+deliberation": "--option-multi-update 1 --deliberation-cost 0.1 --deliberation-reward true",
    "q-1option": "--options 1",  # the same code with one option (PPO with a termination head): the score's anchor
    # five more seeds (6-10) of the best so far and of the baseline, for 10 trials each
    "m-multi1-seeds6-10": "--option-multi-update 1 --seed 6",
    "a-baseline-seeds6-10": "--seed 6",
    # plain gradient steps on the terminations (Adam's step is scale-free in eq. 6's advantage)
    "r-termination-sgd0.01": "--termination-optimizer sgd --termination-learning-rate 0.01",
    "r-termination-sgd0.1": "--termination-optimizer sgd --termination-learning-rate 0.1",
    "s-sgd0.1+deliberation0.1": "--termination-optimizer sgd --termination-learning-rate 0.1 "
    "--deliberation-cost 0.1 --deliberation-reward true",
    "s-sgd0.1+deliberation0.5": "--termination-optimizer sgd --termination-learning-rate 0.1 "
    "--deliberation-cost 0.5 --deliberation-reward true",
    "s-sgd0.1+deliberation0.03": "--termination-optimizer sgd --termination-learning-rate 0.1 "
    "--deliberation-cost 0.03 --deliberation-reward true",
    # a target termination rate per option (each option's eq. 6 margin from its own mean beta)
    "v-target0.05-gain1": "--termination-target 0.05 --termination-target-gain 1",
    "v-target0.05-gain5": "--termination-target 0.05 --termination-target-gain 5",
    "v-target0.02-gain1": "--termination-target 0.02 --termination-target-gain 1",
    "v-target0.1-gain1": "--termination-target 0.1 --termination-target-gain 1",
}
SMALL = (
    "summary.json",
    "sweep.json",
    "evaluation.json",
    "options.png",
    "option_usage.png",
    "score.png",
    "score_std.png",
)
TRIAL_FILES = ("config.json", "metrics.csv", "episodes.csv")


def finite_mean(x: np.ndarray) -> float:
    """The mean of the finite entries (NaN where an option entered no state), NaN if there are none."""
    finite = x[np.isfinite(x)]
    return float(finite.mean()) if finite.size else float("nan")


def trial_rows(run: Path) -> list[dict[str, float | str]]:
    """One row per trial of every psi folder of ``run``."""
    rows = []
    for trial in sorted(run.glob("psi-*/trial-*")):
        header, metrics = read_table(trial / "metrics.csv")
        columns = dict(zip(header, metrics.T, strict=True))
        column = columns.__getitem__
        options = sum(name.startswith("usage_option_") for name in header)
        usage = np.stack([column(f"usage_option_{w}") for w in range(options)], 1)[None]
        divergence = (
            column("option_action_divergence")[None] if "option_action_divergence" in header else None
        )
        final = final_option_usage(usage, column("mean_option_duration")[None], divergence)
        window = final["iterations"]
        rows.append({
            "trial": f"{trial.parent.name}/{trial.name}",
            "steps": int(column("global_step")[-1]),
            "usage": " / ".join(f"{u:.2f}" for u in final["share"][0]),
            "duration": float(final["duration"][0]),
            "beta": " / ".join(
                f"{finite_mean(column(f'beta_option_{w}')[-window:]):.3f}" for w in range(options)
            ),
            "divergence": float(final["divergence"][0]) if divergence is not None else float("nan"),
            "mu_entropy": float(column("option_policy_entropy")[-window:].mean()),
            "termination_rate": finite_mean(column("termination_rate")[-window:]),
            "score": float(load_trial(trial)["final_score"]),
            "live": bool(final["live"][0]),
        })  # fmt: skip
    return rows


def table(runs: list[Path]) -> str:
    lines = [
        "| variant | trial | steps | final usage | mean duration | beta per option | divergence | mu entropy "
        "| termination rate | score | live |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        rows = trial_rows(run)
        for row in rows:
            lines.append(
                f"| {run.name} | {row['trial']} | {row['steps']:,} | {row['usage']} | {row['duration']:.1f} | {row['beta']} | "
                f"{row['divergence']:.3f} | {row['mu_entropy']:.3f} | {row['termination_rate']:.3f} | "
                f"{row['score']:.0f} | {'yes' if row['live'] else 'no'} |"
            )
        if rows:
            scores = np.array([r["score"] for r in rows])
            lines.append(
                f"| {run.name} | all {len(rows)} | | live (every option >= {LIVE_SHARE:.0%}, duration >= "
                f"{LIVE_DURATION:g}): {sum(r['live'] for r in rows)} of {len(rows)} | | | | | | "
                f"{scores.mean():.0f} +- {scores.std(ddof=1) if len(rows) > 1 else float('nan'):.0f} | |"
            )
    return "\n".join(lines)


def draw_options(run: Path, path: Path) -> None:
    """The runner's options.png (:func:`safevar.runs.deep_safe_oc_run.options_figure`) from the trial CSVs."""
    from safevar.io import save_figure
    from safevar.runs.deep_safe_oc_run import load_columns, options_figure

    lives = {}
    for folder in sorted(run.glob("psi-*")):
        trials = sorted(folder.glob("trial-*"))
        options = len([c for c in read_table(trials[0] / "metrics.csv")[0] if c.startswith("usage_option_")])
        names = ["global_step", "mean_option_duration", *(f"usage_option_{w}" for w in range(options))]
        columns = [load_columns(t, names, optional=names[:2]) for t in trials]  # one read each
        length = min(len(c) for c in columns)
        columns = np.stack([c[:length] for c in columns])  # [trials, iterations, names]
        lives[folder.name] = (columns[0, :, 0], columns[..., 2:], columns[..., 1])
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(options_figure(lives, run.name), path, dpi=100)


def copy_small(run: Path, dest: Path) -> None:
    """The run's small files into ``dest/<run name>/`` (same layout; no checkpoints, no TensorBoard), with the job
    records ``safevar report`` reads (``.jobs/plan.json`` and each finished job's ``done.json`` and ``result.npz``),
    so that the copy can be reported again."""
    out = dest / run.name
    for name in SMALL:
        if (run / name).is_file():
            out.mkdir(parents=True, exist_ok=True)
            shutil.copy2(run / name, out / name)
    jobs = run / TRAIN_JOBS_DIR
    for record in sorted([jobs / PLAN_FILE, *jobs.glob(f"**/{DONE}"), *jobs.glob(f"**/{RESULT}")]):
        if record.is_file():
            target = out / record.relative_to(run)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(record, target)
    if not (run / "options.png").is_file():  # a run begun before the runner drew it: drawn here from its CSVs
        draw_options(run, out / "options.png")
    for trial in sorted(run.glob("psi-*/trial-*")):
        target = out / trial.relative_to(run)
        target.mkdir(parents=True, exist_ok=True)
        for name in TRIAL_FILES:
            if (trial / name).is_file():
                shutil.copy2(trial / name, target / name)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="*", type=Path, help="run folders (one per variant)")
    parser.add_argument(
        "--commands", type=Path, help="print each variant's command, writing under this folder"
    )
    parser.add_argument("--copy-to", type=Path, help="copy each run's small files into this folder")
    args = parser.parse_args()
    if args.commands:
        for name, flags in VARIANTS.items():
            print(f"{BASE} --out {args.commands / name} {flags}".rstrip())
    if args.runs:
        print(table(args.runs))
    if args.copy_to:
        for run in args.runs:
            copy_small(run, args.copy_to)


if __name__ == "__main__":
    main()
