"""``safevar train deep-safe-oc``: deep Safe Option-Critic trials for several psi, one job per (psi, batch of up to
20 trials) on the local pool of :mod:`safevar.experiments.sweep`, then the summary and figures. This module is also
the algorithm's description of itself to the sweeps (:data:`ALGORITHM`).

Layout of ``--out DIR`` (Safe PPO's, :mod:`safevar.experiments.safe_ppo_run`, plus the option-usage figure)::

    DIR/sweep.json                    the base config, the psi values and the number of trials (used by --resume)
    DIR/psi-<psi>/trial-<k>/          one folder per (psi, trial); trial k uses seed + k for every psi
        config.json  metrics.csv  episodes.csv  checkpoint.pt  tensorboard/
    DIR/.jobs/                        each job's state: done.json once finished
    DIR/summary.json                  per psi: mean and across-trial std of the final score, final option usage
    DIR/score.png  DIR/score_std.png  score vs steps with +-1 std bands; averaged across-trial std per psi
    DIR/option_usage.png              each option's share of the steps over training (mean over trials), per psi

On a Four Rooms env (one-hot or pixels, :mod:`.deep_oc_four_rooms`) each trial's final options are also evaluated
exactly as tables on the tabular model and sampled on it, as the tabular Safe OC's (``summary.json``: per psi
``exact_start_return_mean``/``_std``, ``exact_frozen_visit_fraction``, the test-phase ``frozen_visit_fraction``,
each with ``*_per_trial``), and the tabular agent's map figures are drawn::

    DIR/fig2_visitation.png           test-phase visits per state, one heat map per psi (frozen fractions in the title)
    DIR/fig5_trajectories.png         trial 0's recorded trajectory per psi, coloured by option
    DIR/terminations_<psi>.png        beta(s, w) of each option on the map, trial 0 (psi0p5 for psi 0.5)

``--psi`` takes one value per run: a number (one psi for every option) or a comma-separated list with one value per
option (``--psi 0 0.1 0,0,0.1,0.1`` is three runs). The folder of a number is ``psi-<number>`` (``psi-0.1``, as
Safe PPO's), that of a list ``psi-<v1>_<v2>_...`` (``psi-0_0_0.1_0.1``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np

from safevar.config import add_config_arguments, config_from_dict, config_to_dict, psi_text
from safevar.experiments import deep_oc_four_rooms, psi_runs
from safevar.experiments.algorithms import Algorithm, JobSpec, Point, ReportData
from safevar.experiments.psi_runs import SWEEP_FILE, load_trial, psi_folder, read_table, trial_folder
from safevar.experiments.safe_ppo_run import report_data as _score_report
from safevar.experiments.safe_ppo_run import score_axes, std_axes
from safevar.io import read_json, save_figure

NAME = "deep-safe-oc"
JOBS_DIR = ".jobs"
TRIALS_PER_JOB = 20  # trials of one psi train in one process as one batch, up to 20 a job

Psi = float | tuple[float, ...]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from safevar.deep.safe_oc import Config

    parser.add_argument(
        "--psi", type=parse_psi, nargs="+", default=None, metavar="PSI",
        help="psi values, one run each: a number, or a comma-separated list with one value per option (default: 0)",
    )  # fmt: skip
    parser.add_argument(
        "--trials", type=int, default=None, help="trials per psi, seeds seed .. seed+trials-1 (default: 1)"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("runs/deep-safe-oc"),
        help="run directory (default: runs/deep-safe-oc)",
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its checkpoints"
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="processes at once (default: the number of cores)"
    )
    add_config_arguments(parser, Config, exclude=("psi",), group_title="deep Safe OC config")


def parse_psi(text: str) -> Psi:
    """``"0.1"`` -> 0.1; ``"0,0,0.1,0.1"`` -> (0.0, 0.0, 0.1, 0.1)."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"psi must be a number or comma-separated numbers, got {text!r}"
        ) from None
    return values[0] if len(values) == 1 and "," not in text else values


def trial_dir(out: Path, psi: Psi, trial: int) -> Path:
    return out / psi_folder(psi) / trial_folder(trial)


def run(args: argparse.Namespace) -> int:
    from safevar.deep.safe_oc import Config

    return psi_runs.run_command(
        args, Config, read_sweep_file=read_sweep_file, experiment_of=experiment_of, workdir_of=_workdir_of,
        check=check, print_summary=_print_summary,
        jobs_at_once=lambda psis, trials: psis * -(-trials // TRIALS_PER_JOB),
        distinct=psi_folder, record={"algorithm": NAME}, jobs_dir=JOBS_DIR,
    )  # fmt: skip


def read_sweep_file(out: Path) -> tuple[Any, list[Psi], int]:
    """The base config, psi values and number of trials of the run in ``out`` (its ``sweep.json``)."""
    from safevar.deep.safe_oc import Config

    path = out / SWEEP_FILE
    record = read_json(path)
    if not isinstance(record, dict) or record.get("algorithm") != NAME:
        raise ValueError(f"{path} is not a deep Safe OC sweep file (no algorithm {NAME!r})")
    try:
        base = config_from_dict(Config, record["config"])
        psis = [tuple(float(v) for v in p) if isinstance(p, list) else float(p) for p in record["psi"]]
        trials = int(record["trials"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not a deep Safe OC sweep file ({exc})") from None
    return base, psis, trials


def experiment_of(base: Any, psis: list[Psi], trials: int) -> Any:
    """A ``train deep-safe-oc`` run as a one-experiment sweep (one point per psi)."""
    from safevar.experiments import sweep

    return sweep.Experiment(
        NAME, NAME, base.env, {}, {"trials": trials},
        [(config_to_dict(dataclasses.replace(base, psi=psi)), {"psi": psi}) for psi in psis],
    )  # fmt: skip


def _workdir_of(out: Path) -> Any:
    return lambda experiment, index, values: str(out / psi_folder(values["psi"]))


def read_run(out: Path) -> tuple[str, list[Point]] | None:
    """The points of a finished ``train deep-safe-oc`` directory, for ``safevar report``; None when ``out`` is not
    one (a Safe PPO run directory has the same files, but its sweep.json names no algorithm)."""
    if not (out / SWEEP_FILE).is_file():
        return None
    try:
        base, psis, trials = read_sweep_file(out)
    except ValueError:
        return None
    return base.env, psi_runs.collect_run(out, experiment_of(base, psis, trials), _workdir_of, JOBS_DIR)


# ------------------------------------------------------------------------------- the algorithm, for the sweeps
def run_job(job: JobSpec, config: Any, workdir: Path, progress: Any) -> tuple[dict, dict]:
    """The trials ``job.trials`` of one config as one batch (:func:`safevar.deep.safe_oc.train_batch`), trial k in
    ``workdir/trial-<k>`` with seed + k. A retry continues the batch from its checkpoints; a batch killed before
    every trial had its first checkpoint starts again (the same numbers); a finished batch is only read. On Four
    Rooms the final options are then evaluated exactly and sampled (:func:`.deep_oc_four_rooms.checkpoint_arrays`)."""
    import shutil

    from safevar.deep.safe_oc import CHECKPOINT_NAME, load_checkpoint, train_batch

    configs = [dataclasses.replace(config, seed=config.seed + k) for k in job.trials]
    paths = [workdir / trial_folder(k) for k in job.trials]
    saved = [load_checkpoint(p / CHECKPOINT_NAME) if (p / CHECKPOINT_NAME).is_file() else None for p in paths]
    resumed: dict[str, int] = {}
    if all(c is not None for c in saved):
        if not all(c["finished"] for c in saved):
            resumed = {str(k): int(c["global_step"]) for k, c in zip(job.trials, saved, strict=True)}
            train_batch(configs, run_dirs=paths, resume=True, progress=bool(progress))
    else:
        for (
            path
        ) in paths:  # CSVs are rewritten whole at each checkpoint; only TensorBoard events would double
            shutil.rmtree(path / "tensorboard", ignore_errors=True)
        train_batch(configs, run_dirs=paths, progress=bool(progress))
    runs = [load_trial(path) for path in paths]
    usage = [load_usage(path, config.options) for path in paths]
    length = min(len(r["score"]) for r in runs)
    arrays = {
        "steps": runs[0]["steps"][:length],
        "score": np.stack([r["score"][:length] for r in runs]),  # [trials, iterations]
        "final_score": np.array([r["final_score"] for r in runs]),  # [trials]
        "option_usage": np.stack([u[:length] for u in usage]),  # [trials, iterations, options]
    }
    rooms = deep_oc_four_rooms.four_rooms_env(config.env, config.max_episode_steps)
    if rooms is not None:
        arrays.update(deep_oc_four_rooms.checkpoint_arrays(paths, rooms, configs))
    return arrays, ({"resumed_from_step": resumed} if resumed else {})


def load_usage(directory: Path, options: int) -> np.ndarray:
    """``[iterations, options]``: each option's share of the steps per iteration, from ``metrics.csv``."""
    header, metrics = read_table(directory / "metrics.csv")
    return np.stack([metrics[:, header.index(f"usage_option_{w}")] for w in range(options)], axis=1)


def write_outputs(
    out: Path, env: str, env_kwargs: dict, options: dict, points: list[Point], timing: bool
) -> dict:
    """score.png, score_std.png and option_usage.png (on Four Rooms also the map figures); returns the summary (per
    psi: the final score's mean and across-trial std, the across-trial std averaged over training, the option usage
    of the last iteration; on Four Rooms the exact and test figures, :func:`.deep_oc_four_rooms.summary_fields`)."""
    from safevar.analysis.risk import std_across_trials

    scalar = all(not isinstance(p.config.psi, tuple) for p in points) and all(
        set(p.values) <= {"psi"} for p in points
    )
    per_psi, curves, usages = [], {}, {}
    for point in points:
        steps, scores, finals = psi_runs.merge_point(point)
        usage = np.concatenate([a["option_usage"][:, : scores.shape[1]] for a in point.arrays])
        trials, length = scores.shape
        key = point.config.psi if scalar else _label(point.values)
        curves[key], usages[_label(point.values)] = (steps, scores), (steps, usage)
        band = std_across_trials(scores) if trials > 1 else np.full(length, np.nan)
        valid = np.isfinite(band)
        entry = {
            "psi": list(point.config.psi) if isinstance(point.config.psi, tuple) else point.config.psi,
            "trials": trials,
            "steps": int(steps[-1]) if length else 0,
            "final_score_mean": float(np.mean(finals)),
            "final_score_std": std_across_trials(finals),
            "averaged_across_trial_std": float(np.mean(band[valid])) if valid.any() else float("nan"),
            "final_scores": finals.tolist(),
            "final_option_usage": usage[:, -1].mean(0).tolist() if length else [],
        }
        entry.update({k: v for k, v in point.values.items() if k != "psi"})
        entry.update(deep_oc_four_rooms.summary_fields(point))
        per_psi.append(entry)
    summary = {
        "score": "mean raw return of the last 100 training episodes; std: sample std (ddof=1) across trials",
        "option_usage": "each option's share of the last iteration's steps, mean over trials",
        "psi": per_psi,
    }
    maps = all(deep_oc_four_rooms.has_maps(p.arrays[0]) for p in points)
    if maps:
        summary["exact"] = deep_oc_four_rooms.EXACT_NOTE
    out.mkdir(parents=True, exist_ok=True)
    ax = score_axes(curves, env)
    ax.set_title(f"Deep Safe OC{' on ' + env if env else ''}: score, mean \u00b11 std across trials")
    save_figure(ax.figure, out / "score.png", dpi=100)
    labels = None if scalar else [_label(p.values) for p in points]
    save_figure(std_axes(per_psi, env, labels=labels).figure, out / "score_std.png", dpi=100)
    save_figure(usage_figure(usages, env), out / "option_usage.png", dpi=100)
    if maps:
        deep_oc_four_rooms.draw(out, env, points)
    return summary


def _label(values: dict[str, Any]) -> str:
    def text(v: Any) -> str:
        return psi_text(v) if isinstance(v, float | tuple | list) else str(v)

    return ", ".join(f"{k} = {text(v)}" for k, v in values.items())


def usage_axes(steps: np.ndarray, usage: np.ndarray, title: str = "", ax: Any = None) -> Any:
    """Each option's share of the steps vs steps (mean over trials, stacked), ``usage [trials, T, options]``."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.5))
    mean = usage.mean(axis=0)
    ax.stackplot(steps, mean.T, labels=[f"option {w}" for w in range(mean.shape[1])], alpha=0.85)
    ax.set_ylim(0, 1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"share of steps (mean of {usage.shape[0]} trials)")
    ax.set_title(title or "option usage")
    ax.legend(loc="upper left", fontsize="small", ncol=min(4, mean.shape[1]))
    return ax


def usage_figure(usages: dict[str, tuple[np.ndarray, np.ndarray]], env: str = "") -> Any:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(usages), figsize=(5.5 * len(usages), 3.8), squeeze=False)
    for ax, (label, (steps, usage)) in zip(axes[0], usages.items(), strict=True):
        usage_axes(steps, usage, f"Option usage{' on ' + env if env else ''}, {label}", ax)
    fig.tight_layout()
    return fig


def report_data(point: Point) -> ReportData:
    """As Safe PPO's: the score per iteration; final: each trial's final score; on Four Rooms also the test
    episodes' discounted returns (the risk table) and the frozen shares and exact std per trial."""
    data = _score_report(point)
    rollouts, per_trial = deep_oc_four_rooms.report_fields(point)
    if rollouts is None:
        return data
    return dataclasses.replace(data, rollouts=rollouts, per_trial=per_trial)


_CHECKED_ENVS: set[str] = set()


def check(config: Any, env: str, env_kwargs: dict, options: dict) -> None:
    from safevar.deep.safe_oc import make_vector_env

    if env_kwargs:
        raise ValueError("deep-safe-oc takes no env_kwargs (the environment is a Gymnasium id)")
    if options["trials"] < 1:
        raise ValueError(f"trials must be >= 1, got {options['trials']}")
    if config.env not in _CHECKED_ENVS:
        make_vector_env(dataclasses.replace(config, async_envs=False), num_envs=1).close()
        _CHECKED_ENVS.add(config.env)


def _config_class() -> type:
    from safevar.deep.safe_oc import Config

    return Config


ALGORITHM = Algorithm(
    name=NAME,
    config_class=_config_class,
    run_job=run_job,
    write_outputs=write_outputs,
    report=report_data,
    options={"trials": 1},
    check=check,
    trials_per_job=TRIALS_PER_JOB,
    read_run=read_run,
)


def _print_summary(summary: dict[str, Any]) -> None:
    print(
        f"{'psi':>14} {'trials':>6} {'steps':>9} {'score mean':>11} {'std':>9} {'avg std':>9}  option usage"
    )
    for row in summary["psi"]:
        usage = " ".join(f"{u:.2f}" for u in row["final_option_usage"])
        print(
            f"{psi_text(row['psi']):>14} {row['trials']:>6d} {row['steps']:>9d} {row['final_score_mean']:>11.1f} "
            f"{row['final_score_std']:>9.1f} {row['averaged_across_trial_std']:>9.1f}  {usage}"
        )
    for line in deep_oc_four_rooms.format_rows(summary):
        print(line)
    sys.stdout.flush()
