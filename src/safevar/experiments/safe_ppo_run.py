"""``safevar train safe-ppo``: Safe PPO trials for several psi, one job per (psi, trial) on the local pool of
:mod:`safevar.experiments.sweep`, then the Fig. 3 summary. This module is also Safe PPO's description of itself to
the sweeps (:data:`ALGORITHM`).

Layout of ``--out DIR``::

    DIR/sweep.json                    the base config, the psi values and the number of trials (used by --resume)
    DIR/psi-<psi>/trial-<k>/          one folder per (psi, trial); trial k uses seed + k for every psi
        config.json  metrics.csv  episodes.csv  checkpoint.pt  tensorboard/
    DIR/.jobs/                        each job's state: done.json once finished (see safevar.experiments.jobs)
    DIR/summary.json                  per psi: mean and across-trial std of the final score
    DIR/score.png  DIR/score_std.png  the paper's Fig. 3: score vs steps with +-1 std bands; averaged std per psi
    DIR/visitation.png                on safevar/FrozenPointMass-v0 only: test-rollout heat maps, one per psi
                                      (and the frozen share of the test steps in summary.json; see point_mass_visits)

The score is the mean raw return of the last 100 training episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np

from safevar.config import add_config_arguments, config_from_dict, config_to_dict
from safevar.experiments import point_mass_visits, psi_runs
from safevar.experiments.algorithms import Algorithm, JobSpec, Point, ReportData
from safevar.experiments.psi_runs import SWEEP_FILE, load_trial, merge_point, psi_folder, trial_folder
from safevar.io import read_json, save_figure

SUMMARY_FILE = "summary.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from safevar.deep.safe_ppo import Config

    parser.add_argument(
        "--psi", type=float, nargs="+", default=None, metavar="PSI", help="psi values (default: 0)"
    )
    parser.add_argument(
        "--trials", type=int, default=None, help="trials per psi, seeds seed .. seed+trials-1 (default: 1)"
    )
    parser.add_argument(
        "--out", type=Path, default=Path("runs/safe-ppo"), help="run directory (default: runs/safe-ppo)"
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its checkpoints"
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="processes at once (default: the number of cores)"
    )
    add_config_arguments(parser, Config, exclude=("psi",), group_title="Safe PPO config")


def trial_dir(out: Path, psi: float, trial: int) -> Path:
    return out / psi_folder(psi) / trial_folder(trial)


def run(args: argparse.Namespace) -> int:
    from safevar.deep.safe_ppo import Config

    return psi_runs.run_command(
        args, Config, read_sweep_file=read_sweep_file, experiment_of=experiment_of, workdir_of=_workdir_of,
        check=check, print_summary=_print_summary, jobs_at_once=lambda psis, trials: psis * trials,
        jobs_dir=JOBS_DIR,
    )  # fmt: skip


def read_sweep_file(out: Path) -> tuple[Any, list[float], int]:
    """The base config, psi values and number of trials of the run in ``out`` (its ``sweep.json``)."""
    from safevar.deep.safe_ppo import Config

    sweep_path = out / SWEEP_FILE
    record = read_json(sweep_path)
    try:
        base = config_from_dict(Config, record["config"])
        psis, trials = [float(p) for p in record["psi"]], int(record["trials"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{sweep_path} is not a Safe PPO sweep file ({exc})") from None
    return base, psis, trials


def experiment_of(base: Any, psis: list[float], trials: int) -> Any:
    """A ``train safe-ppo`` run as a one-experiment sweep (one point per psi)."""
    from safevar.experiments import sweep

    return sweep.Experiment(
        "safe-ppo", "safe-ppo", base.env, {}, {"trials": trials},
        [(config_to_dict(dataclasses.replace(base, psi=psi)), {"psi": psi}) for psi in psis],
    )  # fmt: skip


def _workdir_of(out: Path) -> Any:
    return lambda experiment, index, values: str(out / psi_folder(values["psi"]))


def read_run(out: Path) -> tuple[str, list[Point]] | None:
    """The points of a finished ``train safe-ppo`` directory (its ``sweep.json`` and job files), for ``safevar
    report``; None when ``out`` is not one."""
    if not (out / SWEEP_FILE).is_file():
        return None
    base, psis, trials = read_sweep_file(out)
    return base.env, psi_runs.collect_run(out, experiment_of(base, psis, trials), _workdir_of, JOBS_DIR)


# ------------------------------------------------------------------------------- the algorithm, for the sweeps
JOBS_DIR = (
    ".jobs"  # the job state files of a train safe-ppo run (done markers; the trials' files stay as before)
)
# Trials per job: up to 20 trials of a point (one psi) train in one process as one batch (the paper's 20
# HalfCheetah trials of a psi are one job; a larger point is split into batches of 20).
TRIALS_PER_JOB = 20


def run_job(job: JobSpec, config: Any, workdir: Path, progress: Any) -> tuple[dict, dict]:
    """The trials ``job.trials`` of one config as one batch (:func:`safevar.deep.safe_ppo.train_batch`): trial k
    trains with seed + k in ``workdir/trial-<k>``. A retry after a crash continues the batch from its checkpoints
    (a batch checkpoints as a whole); a batch killed before every trial had its first checkpoint starts again, which
    gives the same numbers; a finished batch is only read."""
    import shutil

    from safevar.deep.safe_ppo import CHECKPOINT_NAME, evaluate, load_checkpoint, train_batch

    configs = [dataclasses.replace(config, seed=config.seed + k) for k in job.trials]
    paths = [workdir / trial_folder(k) for k in job.trials]
    saved = [load_checkpoint(p / CHECKPOINT_NAME) if (p / CHECKPOINT_NAME).is_file() else None for p in paths]
    resumed: dict[str, int] = {}
    if all(c is not None for c in saved):
        if not all(c["finished"] for c in saved):
            resumed = {str(k): int(c["global_step"]) for k, c in zip(job.trials, saved, strict=True)}
            train_batch(configs, run_dirs=paths, resume=True, progress=bool(progress))
    else:
        # An attempt that died before its first checkpoint: start the batch again. Its CSV files are rewritten
        # whole at each checkpoint; only its TensorBoard events would be doubled. (The folder may also hold the
        # job's own state files, so it is not removed.)
        for path in paths:
            shutil.rmtree(path / "tensorboard", ignore_errors=True)
        train_batch(configs, run_dirs=paths, progress=bool(progress))
    runs = [load_trial(path) for path in paths]
    length = min(len(r["score"]) for r in runs)
    arrays = {
        "steps": runs[0]["steps"][:length],
        "score": np.stack([r["score"][:length] for r in runs]),  # [trials, iterations]
        "final_score": np.array([r["final_score"] for r in runs]),  # [trials]
    }
    geometry = point_mass_visits.point_mass_env(config.env)
    episodes = int(job.options.get("test_episodes", 0))
    if geometry is not None:  # FrozenPointMass: test rollouts for the heat maps and the frozen share
        ckpts = [load_checkpoint(p / CHECKPOINT_NAME) for p in paths]
        arrays.update(point_mass_visits.job_arrays(ckpts, geometry))
    elif episodes > 0:  # any other env: the final policies' test returns, as safevar evaluate draws them
        arrays["test_returns"] = np.stack(
            [evaluate(load_checkpoint(p / CHECKPOINT_NAME), episodes) for p in paths]
        )  # [trials, episodes]
    return arrays, ({"resumed_from_step": resumed} if resumed else {})


def write_outputs(
    out: Path, env: str, env_kwargs: dict, options: dict, points: list[Point], timing: bool
) -> dict:
    """score.png and score_std.png; returns the summary (per point: mean and across-trial std of the final
    score, the across-trial std averaged over training)."""
    from safevar.analysis.risk import std_across_trials

    per_psi = []
    curves: dict[Any, tuple[np.ndarray, np.ndarray]] = {}
    only_psi = all(set(p.values) <= {"psi"} for p in points)
    for point in points:
        steps, scores, finals = merge_point(point)
        trials, length = scores.shape
        key = point.config.psi if only_psi else _label(point.values)
        curves[key] = (steps, scores)
        band = std_across_trials(scores) if trials > 1 else np.full(length, np.nan)
        valid = np.isfinite(band)
        entry = {
            "psi": point.config.psi,
            "trials": trials,
            "steps": int(steps[-1]) if length else 0,
            "final_score_mean": float(np.mean(finals)),
            "final_score_std": std_across_trials(finals),
            "averaged_across_trial_std": float(np.mean(band[valid])) if valid.any() else float("nan"),
            "final_scores": finals.tolist(),
        }
        entry.update(point_mass_visits.summary_fields(point.arrays))
        if not only_psi:
            entry.update({k: v for k, v in point.values.items() if k != "psi"})
        per_psi.append(entry)
    summary = {
        "score": "mean raw return of the last 100 training episodes; std: sample std (ddof=1) across trials",
        "psi": per_psi,
    }
    out.mkdir(parents=True, exist_ok=True)
    save_figure(score_figure(curves, env), out / "score.png", dpi=100)
    labels = None if only_psi else [_label(p.values) for p in points]
    save_figure(std_figure(per_psi, env, labels), out / "score_std.png", dpi=100)
    if "test_visits" in points[0].arrays[0]:
        names = labels or [_objective_label(p.config) for p in points]
        point_mass_visits.draw(points, names, env, out / "visitation.png")
    return summary


def _objective_label(config: Any) -> str:
    if config.objective == "mvpi":
        return f"MVPI, mv_lambda = {config.mv_lambda:g}"
    return f"psi = {config.psi:g}"


def _label(values: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}" for k, v in values.items())


def report_data(point: Point) -> ReportData:
    """The score per iteration; final: each trial's final score (mean return of its last 100 episodes); on
    FrozenPointMass also the test rollouts' returns and each trial's share of test steps in the frozen region."""
    steps, scores, finals = merge_point(point)
    rollouts, per_trial = None, {}
    if "test_returns" in point.arrays[0]:
        rollouts = np.concatenate([a["test_returns"] for a in point.arrays])
    if "test_frozen_fraction" in point.arrays[0]:
        per_trial["frozen share of test steps"] = np.concatenate(
            [a["test_frozen_fraction"] for a in point.arrays]
        )
    return ReportData(curves=scores, final=finals, x=steps, x_label="environment steps",
                      y_label="score (mean return of the last 100 episodes)", spread=finals[:, None],
                      rollouts=rollouts, per_trial=per_trial)  # fmt: skip


_CHECKED_ENVS: set[str] = set()


def check(config: Any, env: str, env_kwargs: dict, options: dict) -> None:
    from safevar.deep.safe_ppo import make_vector_env

    if env_kwargs:
        raise ValueError("safe-ppo takes no env_kwargs (the environment is a Gymnasium id)")
    if options["trials"] < 1:
        raise ValueError(f"trials must be >= 1, got {options['trials']}")
    if options.get("test_episodes", 0) < 0:
        raise ValueError(f"test_episodes must be >= 0, got {options['test_episodes']}")
    if config.env not in _CHECKED_ENVS:  # a bad env (or a discrete one) fails here
        make_vector_env(dataclasses.replace(config, async_envs=False), num_envs=1).close()
        _CHECKED_ENVS.add(config.env)


def _config_class() -> type:
    from safevar.deep.safe_ppo import Config

    return Config


ALGORITHM = Algorithm(
    name="safe-ppo",
    config_class=_config_class,
    run_job=run_job,
    write_outputs=write_outputs,
    report=report_data,
    # test_episodes: fresh test episodes of each trial's final policy (safevar evaluate's), kept as the job's
    # test_returns for the report's risk table; FrozenPointMass always draws its 100 (with the heat maps)
    options={"trials": 1, "test_episodes": 0},
    check=check,
    trials_per_job=TRIALS_PER_JOB,
    read_run=read_run,
)


# -------------------------------------------------------------------------------------------------- summary
SAFE_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def _colour(psi: Any, psis: list[Any]) -> str:
    """Black for the baseline psi = 0, as in the paper's Fig. 3; red first for the safe runs (labels of other
    grids take the colours in order)."""
    if isinstance(psi, str):
        return SAFE_COLOURS[psis.index(psi) % len(SAFE_COLOURS)]
    safe = [p for p in psis if p != 0]
    return "black" if psi == 0 else SAFE_COLOURS[safe.index(psi) % len(SAFE_COLOURS)]


def score_axes(curves: dict[float, tuple[np.ndarray, np.ndarray]], env_id: str = "", ax: Any = None) -> Any:
    """Mean score vs steps per psi with a +-1 across-trial std band (the paper's Fig. 3)."""
    import matplotlib.pyplot as plt

    from safevar.analysis.risk import std_across_trials

    if ax is None:
        _, ax = plt.subplots(figsize=(7, 4.2))
    for psi, (steps, scores) in curves.items():
        colour = _colour(psi, list(curves))
        mean = scores.mean(axis=0)  # NaN until every trial has finished an episode
        name = psi if isinstance(psi, str) else f"psi = {psi:g}"
        ax.plot(steps, mean, color=colour, label=f"{name} ({scores.shape[0]} trials)")
        if scores.shape[0] > 1:
            std = std_across_trials(scores)
            ax.fill_between(steps, mean - std, mean + std, color=colour, alpha=0.2, linewidth=0)
    ax.set_title(f"Safe PPO{' on ' + env_id if env_id else ''}: score, mean \u00b11 std across trials")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("score (mean return of last 100 episodes)")
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    return ax


def score_figure(curves: dict[float, tuple[np.ndarray, np.ndarray]], env_id: str = "") -> Any:
    return score_axes(curves, env_id).figure


def std_axes(
    per_psi: list[dict[str, Any]], env_id: str = "", ax: Any = None, labels: list[str] | None = None
) -> Any:
    """Bar chart of the across-trial std of the score, averaged over training, per psi (or per ``labels``)."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(4.5, 3.5) if labels is None else (1.6 * len(labels) + 2, 3.5))
    values = [row["averaged_across_trial_std"] for row in per_psi]
    if labels is None:
        colours = [_colour(row["psi"], [r["psi"] for r in per_psi]) for row in per_psi]
        labels = [f"psi = {row['psi']:g}" for row in per_psi]
    else:
        colours = [_colour(label, labels) for label in labels]
    bars = ax.bar(labels, values, color=colours, label="averaged across-trial std")
    ax.bar_label(bars, fmt="%.0f")
    ax.set_title(f"Averaged std of the score across trials{' (' + env_id + ')' if env_id else ''}")
    ax.set_xlabel("variance penalty")
    ax.set_ylabel("std of score across trials")
    finite = [v for v in values if np.isfinite(v)]
    if finite:
        ax.set_ylim(0, 1.25 * max(finite))
    ax.legend(loc="upper right")
    return ax


def std_figure(per_psi: list[dict[str, Any]], env_id: str = "", labels: list[str] | None = None) -> Any:
    return std_axes(per_psi, env_id, labels=labels).figure


def _print_summary(summary: dict[str, Any]) -> None:
    print(f"{'psi':>6} {'trials':>6} {'steps':>9} {'score mean':>11} {'std':>9} {'avg std':>9}")
    for row in summary["psi"]:
        print(
            f"{row['psi']:>6g} {row['trials']:>6d} {row['steps']:>9d} {row['final_score_mean']:>11.1f} "
            f"{row['final_score_std']:>9.1f} {row['averaged_across_trial_std']:>9.1f}"
        )
    sys.stdout.flush()
