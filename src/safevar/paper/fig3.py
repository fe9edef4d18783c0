"""``safevar reproduce fig3``: the paper's Fig. 3 (Safe PPO on MuJoCo) at the paper's number of trials, with the
statistics that say whether the variance penalty really lowers the spread.

The training is data: the shipped sweep ``reproduce-fig3-<scale>.toml`` (``full``: HalfCheetah-v5, 20 trials x psi
{0, 0.1, 0.15, 0.2}, and Humanoid-v5, 5 trials x psi {0, 0.05, 0.1}, 1M steps each; ``quick``: a minutes-long
version on HalfCheetah-v5), run by the sweep engine into ``DIR`` and resumable at any point (``--resume``). Then,
per environment:

1. every trial's final policy is evaluated on fresh episodes (``safevar evaluate``'s rollouts; 100 episodes at
   ``full``), once: the evaluation is saved beside the trial and reused on resume;
2. the small per-trial files (``metrics.csv``, ``episodes.csv``, ``evaluation.json``; no checkpoints) are copied to
   ``DIR/results/<env>/psi-<psi>/trial-<k>/``: this tree is what ``benchmarks/results/fig3/`` commits;
3. :func:`analyse` reads that tree only, and writes ``DIR/<env>/summary.json``, ``fig3.png`` (the learning curves,
   mean +- 1 std across trials per psi, with the bar chart of the across-trial std averaged over training beside them, the paper's inset),
   ``score.png`` and ``score_std.png``. ``safevar reproduce fig3 --redraw RESULTS`` redraws from such a tree without
   training, and ``safevar reproduce fig3 --finished --out DIR`` does steps 1-3 for the batches that have finished
   while the others still train.

``summary.json`` per psi: the final score (mean return of the last 100 training episodes) mean and across-trial
std (sample std, ddof 1) with a bootstrap 95% interval, the within-policy std and CVaR(10%) of the evaluation
returns (means over trials, bootstrap intervals), and for each psi > 0 the test of "the spread across trials is
lower than at psi = 0": the one-sided Brown-Forsythe p-value and the bootstrap interval of the std ratio, and
beside them what they could have found (``detectable_std_ratio``, :func:`stats.detectable_ratios`): the std ratio
each detects with 80% power at these numbers of trials, simulated from the two psi's pooled, centred scores.
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from safevar.analysis.risk import CVAR_ALPHA
from safevar.io import read_json, save_figure, write_json
from safevar.runs.psi_runs import psi_folder, trial_folder

SCALES = ("full", "quick")
EVAL_EPISODES = {"full": 100, "quick": 10}
EVAL_SEED = 10_000
EVALUATION_FILE = "evaluation.json"
SMALL_FILES = ("metrics.csv", "episodes.csv", EVALUATION_FILE, "config.json")
RESULTS_DIR = "results"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``reproduce fig3`` (added to ``safevar reproduce``)."""
    parser.add_argument(
        "--scale",
        choices=SCALES,
        help="fig3: full (hours) or quick (minutes); needed to start one, not to --resume",
    )
    parser.add_argument("--resume", action="store_true", help="fig3: continue an interrupted reproduction")
    parser.add_argument(
        "--workers", type=int, help="fig3: training processes at once (default: one per core)"
    )
    parser.add_argument(
        "--redraw",
        metavar="RESULTS",
        type=Path,
        help="fig3: redraw the figures and summary from a results tree (e.g. benchmarks/results/fig3); no training",
    )
    parser.add_argument(
        "--finished",
        action="store_true",
        help="fig3: evaluate, export and draw the batches of DIR that have finished so far, while the rest trains "
        "(or after an interruption); no training",
    )


# ----------------------------------------------------------------------------------------------- reproduce
def scale_of(out: Path) -> str | None:
    """The scale of the fig3 reproduction in ``out`` (from its plan), or None when ``out`` holds none."""
    from safevar import sweep

    plan = out / sweep.PLAN_FILE
    if not plan.is_file():
        return None
    scale = str(read_json(plan).get("sweep", "")).removeprefix("reproduce-fig3-")
    return scale if scale in SCALES else None


def reproduce(
    out: Path, scale: str = "full", *, resume: bool = False, workers: int | None = None, progress: bool = True
) -> dict[str, Any]:
    """Train (or resume) the shipped fig3 sweep into ``out``, evaluate, export the small files and analyse."""
    from safevar import sweep

    if scale not in SCALES:
        raise ValueError(f"--scale must be one of {', '.join(SCALES)}, got {scale!r}")
    name = f"reproduce-fig3-{scale}"
    spec = sweep.parse(sweep.shipped_sweep(name + ".toml"), name + ".toml")
    if not resume and (out / sweep.PLAN_FILE).is_file():
        raise ValueError(f"{out} holds a fig3 reproduction already: pass --resume to continue it")
    sweep.run_sweep(spec, out, workers=workers, resume=resume, progress=progress)
    summaries = {}
    for experiment in spec.experiments:
        export(out, experiment, EVAL_EPISODES[scale], progress=progress)
        summaries[experiment.name] = analyse(out / RESULTS_DIR / experiment.name, out / experiment.name)
    write_json(out / "fig3_summary.json", {"scale": scale, "environments": summaries})
    return summaries


def export_finished(out: Path, *, progress: bool = True) -> dict[str, Any]:
    """Evaluate, export and analyse the batches of the reproduction in ``out`` that have finished, training none.

    For committing results while a full run is still training: the evaluations are the ones :func:`reproduce`
    would make (same episodes and seed; it reuses them), and ``fig3_summary.json`` says which psi are in it.
    """
    from safevar import sweep

    plan = out / sweep.PLAN_FILE
    if not plan.is_file():
        raise FileNotFoundError(f"--finished: {out} holds no fig3 reproduction (no {sweep.PLAN_FILE})")
    name = str(read_json(plan)["sweep"])
    scale = name.removeprefix("reproduce-fig3-")
    own = (
        out / "sweep.toml"
    )  # a variant of the shipped files (benchmarks/results/fig3-4m/fig3-4m.toml) ran its own
    if scale not in SCALES and not (name.startswith("reproduce-fig3-") and own.is_file()):
        raise ValueError(f"--finished: {out} holds the sweep {name!r}, not a fig3 reproduction")
    if scale in SCALES:
        spec = sweep.parse(sweep.shipped_sweep(name + ".toml"), name + ".toml")
    else:  # the full protocol's evaluation (100 episodes per trial) for the variant's own sweep file
        spec, scale = sweep.parse(own.read_text(encoding="utf-8"), str(own)), "full"
    summaries, finished = {}, {}
    for experiment in spec.experiments:
        trials = _trial_dirs(out, experiment, finished_only=True)
        if not trials:
            continue
        export(out, experiment, EVAL_EPISODES[scale], progress=progress, finished_only=True)
        summaries[experiment.name] = analyse(out / RESULTS_DIR / experiment.name, out / experiment.name)
        finished[experiment.name] = sorted({psi for psi, _, _ in trials})
    if not summaries:
        raise FileNotFoundError(f"--finished: no batch of {out} has finished yet")
    write_json(
        out / "fig3_summary.json",
        {"scale": scale, "partial": True, "finished_psi": finished, "environments": summaries},
    )
    return summaries


def _trial_dirs(out: Path, experiment: Any, finished_only: bool = False) -> list[tuple[float, int, Path]]:
    """(psi, trial, folder) of every trial of an experiment of a sweep, from its plan; with ``finished_only``,
    only the trials of the jobs that have finished."""
    from safevar.sweep import PLAN_FILE
    from safevar.sweep.jobs import DONE

    rows = []
    for job in read_json(out / PLAN_FILE)["jobs"]:
        if job["experiment"] != experiment.name:
            continue
        if finished_only and not (out / job["state"] / DONE).is_file():
            continue
        for k in job["trials"]:
            rows.append((float(job["config"]["psi"]), int(k), out / job["workdir"] / trial_folder(k)))
    return sorted(rows)


def export(
    out: Path, experiment: Any, episodes: int, progress: bool = True, finished_only: bool = False
) -> Path:
    """Evaluate each trial's final policy (once; the result is kept beside its checkpoint) and copy the small
    per-trial files to ``out/results/<experiment>/psi-<psi>/trial-<k>/``."""
    from tqdm import tqdm

    trials = _trial_dirs(out, experiment, finished_only)
    root = out / RESULTS_DIR / experiment.name
    for psi, k, folder in tqdm(
        trials, desc=f"evaluate {experiment.name}", disable=None if progress else True, unit="trial"
    ):
        evaluation = folder / EVALUATION_FILE
        if not evaluation.is_file() or read_json(evaluation).get("episodes") != episodes:
            write_json(evaluation, evaluate_trial(folder, episodes))
        target = root / psi_folder(psi) / trial_folder(k)
        target.mkdir(parents=True, exist_ok=True)
        for name in SMALL_FILES:
            if (folder / name).is_file():
                shutil.copyfile(folder / name, target / name)
    return root


def evaluate_trial(folder: Path, episodes: int) -> dict[str, Any]:
    """Fresh episodes of one trial's final policy (observation statistics frozen, actions sampled)."""
    from safevar.analysis.risk import cvar
    from safevar.deep.safe_ppo import CHECKPOINT_NAME, evaluate, load_checkpoint

    ckpt = load_checkpoint(folder / CHECKPOINT_NAME)
    returns = np.asarray(evaluate(ckpt, episodes, seed=EVAL_SEED), dtype=float)
    return {
        "env_id": ckpt["config"]["env"],
        "psi": float(ckpt["config"]["psi"]),
        "seed": int(ckpt["config"]["seed"]),
        "trained_steps": int(ckpt["global_step"]),
        "episodes": int(returns.size),
        "eval_seed": EVAL_SEED,
        "mean": float(returns.mean()),
        "std": float(returns.std(ddof=1)) if returns.size > 1 else float("nan"),
        "cvar_10": cvar(returns, CVAR_ALPHA),
        "returns": returns.tolist(),
    }


# ------------------------------------------------------------------------------------------------- analyse
def load_results(root: Path) -> dict[float, list[dict[str, Any]]]:
    """The per-trial files of one environment: ``{psi: [{"trial", "steps", "score", "final_score",
    "evaluation"}, ...]}``, trials in order."""
    from safevar.runs.psi_runs import load_trial

    if not root.is_dir():
        raise NotADirectoryError(f"no results folder {root}")
    found: dict[float, list[dict[str, Any]]] = {}
    for psi_dir in sorted(root.glob("psi-*")):
        psi = float(psi_dir.name[len("psi-") :])
        trial_dirs = sorted(psi_dir.glob("trial-*"), key=lambda p: int(re.sub(r"\D", "", p.name) or 0))
        for trial_dir in trial_dirs:
            if not (trial_dir / "metrics.csv").is_file():
                continue
            trial = load_trial(trial_dir)
            evaluation = trial_dir / EVALUATION_FILE
            trial["trial"] = trial_dir.name
            trial["evaluation"] = read_json(evaluation) if evaluation.is_file() else None
            found.setdefault(psi, []).append(trial)
    if not found:
        raise FileNotFoundError(f"no psi-*/trial-*/metrics.csv below {root}")
    return dict(sorted(found.items()))


def analyse(root: Path, out: Path, *, reps: int = 2000, env_id: str | None = None) -> dict[str, Any]:
    """Fig. 3 and its statistics from a results tree ``root`` (one environment); written to ``out``."""
    from safevar.analysis import stats
    from safevar.analysis.risk import std_across_trials

    results = load_results(root)
    if env_id is None:
        first = next(iter(results.values()))[0]["evaluation"]
        env_id = first["env_id"] if first else root.name
    finals = {psi: np.array([t["final_score"] for t in trials]) for psi, trials in results.items()}
    curves, per_psi = {}, []
    for psi, trials in results.items():
        length = min(len(t["score"]) for t in trials)
        steps = trials[0]["steps"][:length]
        scores = np.stack([t["score"][:length] for t in trials])
        curves[psi] = (steps, scores)
        band = std_across_trials(scores) if len(trials) > 1 else np.full(length, np.nan)
        valid = np.isfinite(band)
        entry: dict[str, Any] = {
            "psi": psi,
            "trials": len(trials),
            "steps": int(steps[-1]) if length else 0,
            "final_scores": finals[psi].tolist(),
            "final_score_mean": float(finals[psi].mean()),
            "final_score_std": float(np.std(finals[psi], ddof=1)) if len(trials) > 1 else float("nan"),
            "averaged_across_trial_std": float(band[valid].mean()) if valid.any() else float("nan"),
        }
        if len(trials) > 1:
            interval = stats.std_interval(finals[psi], reps=reps)
            entry["final_score_std_ci95"] = [interval.low, interval.high]
        evaluations = [t["evaluation"] for t in trials]
        if all(e is not None and len(e.get("returns", [])) > 1 for e in evaluations) and len(trials) > 1:
            width = min(len(e["returns"]) for e in evaluations)
            risk = stats.within_policy(
                np.array([e["returns"][:width] for e in evaluations]), CVAR_ALPHA, reps=reps
            )
            entry.update(
                {
                    "evaluation_episodes": width,
                    "evaluation_mean": float(np.mean([e["mean"] for e in evaluations])),
                    "within_policy_std": risk.std.value,
                    "within_policy_std_ci95": [risk.std.low, risk.std.high],
                    "cvar_10": risk.cvar.value,
                    "cvar_10_ci95": [risk.cvar.low, risk.cvar.high],
                }
            )
        per_psi.append(entry)
    base = finals.get(0.0)
    for entry in per_psi:
        if entry["psi"] == 0 or base is None or len(base) < 2 or entry["trials"] < 2:
            continue
        test = stats.brown_forsythe(base, finals[entry["psi"]])
        ratio = stats.std_ratio(base, finals[entry["psi"]], reps=reps)
        entry["spread_test"] = {
            "hypothesis": "the final score spreads less across trials than at psi = 0",
            "brown_forsythe_statistic": test.statistic,
            "p_value_one_sided": test.p_less,
            "p_value_two_sided": test.p_two_sided,
            "std_ratio": ratio.value,
            "std_ratio_ci95": [ratio.low, ratio.high],
        }
        detectable = stats.detectable_ratios(base, finals[entry["psi"]])
        if detectable is not None:  # what the test could have found at this number of trials
            entry["spread_test"]["detectable_std_ratio"] = detectable.to_json()
    summary = {
        "env": env_id,
        "score": "mean raw return of the last 100 training episodes; std: sample std (ddof=1) across trials",
        "intervals": "percentile bootstrap over trials, 95%",
        "psi": per_psi,
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "summary.json", summary)
    _draw(curves, per_psi, env_id, out)
    return summary


def _draw(curves: dict, per_psi: list[dict[str, Any]], env_id: str, out: Path) -> None:
    import matplotlib.pyplot as plt

    from safevar.runs.deep_family import psi_colour, score_axes, std_axes

    save_figure(score_axes(curves, env_id).figure, out / "score.png", dpi=100)
    save_figure(std_axes(per_psi, env_id).figure, out / "score_std.png", dpi=100)
    # The paper's inset bar chart, as a panel of its own beside the curves: inside the axes it covered the bands.
    fig, (ax, bars_ax) = plt.subplots(1, 2, figsize=(10, 4.2), gridspec_kw={"width_ratios": [3, 1]})
    score_axes(curves, env_id, ax=ax)
    ax.set_title(f"Fig. 3, Safe PPO on {env_id}: score, mean \u00b11 std across trials")
    values = [row["averaged_across_trial_std"] for row in per_psi]
    colours = [psi_colour(row["psi"], [r["psi"] for r in per_psi]) for row in per_psi]
    bars = bars_ax.bar(range(len(values)), values, color=colours)
    bars_ax.bar_label(bars, fmt="%.0f", fontsize=8)
    finite = [v for v in values if np.isfinite(v)]
    if finite and max(finite) > 0:
        bars_ax.set_ylim(0, 1.2 * max(finite))
    bars_ax.set_xticks(range(len(values)), [f"{row['psi']:g}" for row in per_psi])
    bars_ax.set_title("across-trial std,\naveraged over training", fontsize=10)
    bars_ax.set_xlabel("psi")
    bars_ax.set_ylabel("std of score across trials")
    fig.tight_layout()
    save_figure(fig, out / "fig3.png", dpi=110)
    plt.close("all")


def print_summary(summaries: dict[str, dict[str, Any]], file: Any = None) -> None:
    file = sys.stdout if file is None else file
    for name, summary in summaries.items():
        print(f"{name} ({summary['env']})", file=file)
        print(
            f"{'psi':>6} {'trials':>6} {'score':>9} {'std [95% CI]':>24} {'within std':>11} {'CVaR10':>9} "
            f"{'p(std<)':>8}",
            file=file,
        )
        for row in summary["psi"]:
            ci = row.get("final_score_std_ci95", [float("nan")] * 2)
            p = row.get("spread_test", {}).get("p_value_one_sided", float("nan"))
            std_text = f"{row['final_score_std']:.1f} [{ci[0]:.1f}, {ci[1]:.1f}]"
            print(
                f"{row['psi']:>6g} {row['trials']:>6d} {row['final_score_mean']:>9.1f} {std_text:>24} "
                f"{row.get('within_policy_std', float('nan')):>11.1f} {row.get('cvar_10', float('nan')):>9.1f} "
                f"{p:>8.3f}",
                file=file,
            )
        for row in summary["psi"]:
            power = row.get("spread_test", {}).get("detectable_std_ratio")
            if power is not None:
                print(f"psi {row['psi']:g} against psi 0: {power['sentence']}", file=file)
