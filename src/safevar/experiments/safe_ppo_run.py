"""``safevar train safe-ppo``: Safe PPO trials for several psi in a local process pool, then the Fig. 3
summary.

Layout of ``--out DIR``::

    DIR/sweep.json                    the base config, the psi values and the number of trials (used by
    --resume) DIR/psi-<psi>/trial-<k>/          one folder per (psi, trial); trial k uses seed + k for every
    psi
        config.json  metrics.csv  episodes.csv  checkpoint.pt  tensorboard/
    DIR/summary.json                  per psi: mean and across-trial std of the final score
    DIR/score.png  DIR/score_std.png  the paper's Fig. 3: score vs steps with +-1 std bands; averaged std per
    psi

The score is the mean raw return of the last 100 training episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from safevar.config import add_config_arguments, config_from_args, config_from_dict, config_to_dict
from safevar.io import read_json, save_figure, write_json

SWEEP_FILE = "sweep.json"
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
    return out / f"psi-{psi:g}" / f"trial-{trial}"


def run(args: argparse.Namespace) -> int:
    from safevar.deep.safe_ppo import Config, make_vector_env

    out: Path = args.out
    if args.resume:
        sweep_path = out / SWEEP_FILE
        if not sweep_path.is_file():
            raise FileNotFoundError(f"nothing to resume: no {SWEEP_FILE} in {out}")
        given = [f.name for f in dataclasses.fields(Config) if getattr(args, f.name, None) is not None]
        if given or args.psi is not None or args.trials is not None:
            raise ValueError("--resume continues the run as it was configured; pass only --out and --workers")
        sweep = read_json(sweep_path)
        try:
            base = config_from_dict(Config, sweep["config"])
            psis, trials = [float(p) for p in sweep["psi"]], int(sweep["trials"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{sweep_path} is not a Safe PPO sweep file ({exc})") from None
    else:
        if (out / SWEEP_FILE).exists():
            raise ValueError(
                f"{out} already holds a run: pass --resume to continue it, or choose another --out"
            )
        psis = list(args.psi) if args.psi is not None else [0.0]
        trials = 1 if args.trials is None else args.trials
        if trials < 1:
            raise ValueError(f"--trials must be >= 1, got {trials}")
        if len(set(psis)) != len(psis):
            raise ValueError("--psi values must be distinct")
        for psi in psis:  # validate every config before anything starts
            config_from_args(Config, args, psi=psi)
        base = config_from_args(Config, args, psi=psis[0])
        make_vector_env(
            dataclasses.replace(base, async_envs=False), num_envs=1
        ).close()  # a bad env fails here
        write_json(out / SWEEP_FILE, {"config": config_to_dict(base), "psi": psis, "trials": trials})
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")

    jobs = [
        (dataclasses.replace(base, psi=psi, seed=base.seed + k), trial_dir(out, psi, k))
        for k in range(trials)
        for psi in psis
    ]
    _run_jobs(jobs, workers, args.resume)
    summary = summarise(out, psis, trials)
    _print_summary(summary)
    return 0


# --------------------------------------------------------------------------------------------------- the pool
def _trial(config_dict: dict[str, Any], directory: str, resume: bool, queue: Any = None) -> str:
    """One (psi, trial): train, or resume, or skip if its checkpoint says it has finished."""
    from safevar.deep.safe_ppo import CHECKPOINT_NAME, Config, load_checkpoint, train

    config = config_from_dict(Config, config_dict)
    path = Path(directory)
    ckpt = path / CHECKPOINT_NAME
    if resume and ckpt.is_file():
        saved = load_checkpoint(ckpt)
        if saved["finished"]:
            if queue is not None:
                queue.put(config.num_iterations * config.batch_size)
            return directory
        if queue is not None:
            queue.put(int(saved["global_step"]))
        train(config, run_dir=path, resume=True, progress=queue.put if queue is not None else False)
    else:
        train(config, run_dir=path, progress=queue.put if queue is not None else False)
    return directory


def _run_jobs(jobs: list[tuple[Any, Path]], workers: int, resume: bool) -> None:
    from tqdm.auto import tqdm

    total = sum(c.num_iterations * c.batch_size for c, _ in jobs)
    if workers == 1 or len(jobs) == 1:
        with tqdm(total=total, unit="step", desc="safe-ppo", disable=None) as bar:
            for config, directory in jobs:
                _trial(config_to_dict(config), str(directory), resume, _BarQueue(bar))
        return
    import multiprocessing as mp

    context = mp.get_context("spawn")  # no forked torch or MuJoCo state; each trial sets its own threads
    with context.Manager() as manager, tqdm(total=total, unit="step", desc="safe-ppo", disable=None) as bar:
        queue = manager.Queue()
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context) as pool:
            futures = [pool.submit(_trial, config_to_dict(c), str(d), resume, queue) for c, d in jobs]
            pending = set(futures)
            while pending:
                done = {f for f in pending if f.done()}
                for future in done:
                    if future.exception() is not None:  # a failed trial stops the sweep with its own error
                        pool.shutdown(wait=False, cancel_futures=True)
                        raise future.exception()
                pending -= done
                _drain(queue, bar, timeout=0.5)
            _drain(queue, bar, timeout=0.0)


class _BarQueue:
    def __init__(self, bar: Any) -> None:
        self.bar = bar

    def put(self, steps: int) -> None:
        self.bar.update(steps)


def _drain(queue: Any, bar: Any, timeout: float) -> None:
    import queue as queue_module

    try:
        bar.update(queue.get(timeout=timeout) if timeout else queue.get_nowait())
        while True:
            bar.update(queue.get_nowait())
    except queue_module.Empty:
        pass


# -------------------------------------------------------------------------------------------------- summary
def _read_table(path: Path) -> tuple[list[str], np.ndarray]:
    import csv

    with open(path, newline="", encoding="utf-8") as handle:
        rows = list(csv.reader(handle))
    header, body = rows[0], rows[1:]
    return header, np.array([[float(v) for v in row] for row in body], np.float64).reshape(-1, len(header))


def load_trial(directory: Path) -> dict[str, np.ndarray]:
    """Steps, score curve and episode returns of one finished trial, from its CSV files."""
    from safevar.deep.safe_ppo import SCORE_WINDOW

    header, metrics = _read_table(directory / "metrics.csv")
    _, episodes = _read_table(directory / "episodes.csv")
    returns = episodes[:, 1]
    return {
        "steps": metrics[:, header.index("global_step")],
        "score": metrics[:, header.index("score")],
        "final_score": float(np.mean(returns[-SCORE_WINDOW:])) if returns.size else float("nan"),
    }


def summarise(out: Path, psis: list[float], trials: int) -> dict[str, Any]:
    """Write summary.json, score.png and score_std.png for a finished sweep; return the summary."""
    from safevar.analysis.risk import std_across_trials

    per_psi = []
    curves: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    for psi in psis:
        runs = [load_trial(trial_dir(out, psi, k)) for k in range(trials)]
        length = min(len(r["score"]) for r in runs)
        steps = runs[0]["steps"][:length]
        scores = np.stack([r["score"][:length] for r in runs])  # (trials, iterations)
        curves[psi] = (steps, scores)
        finals = np.array([r["final_score"] for r in runs])
        band = std_across_trials(scores) if trials > 1 else np.full(length, np.nan)
        valid = np.isfinite(band)
        per_psi.append(
            {
                "psi": psi,
                "trials": trials,
                "steps": int(steps[-1]) if length else 0,
                "final_score_mean": float(np.mean(finals)),
                "final_score_std": std_across_trials(finals),
                "averaged_across_trial_std": float(np.mean(band[valid])) if valid.any() else float("nan"),
                "final_scores": finals.tolist(),
            }
        )
    summary = {
        "score": "mean raw return of the last 100 training episodes; std: sample std (ddof=1) across trials",
        "psi": per_psi,
    }
    write_json(out / SUMMARY_FILE, summary)
    env_id = read_json(out / SWEEP_FILE)["config"]["env"] if (out / SWEEP_FILE).is_file() else ""
    save_figure(score_figure(curves, env_id), out / "score.png", dpi=100)
    save_figure(std_figure(per_psi, env_id), out / "score_std.png", dpi=100)
    return summary


SAFE_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def _colour(psi: float, psis: list[float]) -> str:
    """Black for the baseline psi = 0, as in the paper's Fig. 3; red first for the safe runs."""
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
        ax.plot(steps, mean, color=colour, label=f"psi = {psi:g} ({scores.shape[0]} trials)")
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


def std_axes(per_psi: list[dict[str, Any]], env_id: str = "", ax: Any = None) -> Any:
    """Bar chart of the across-trial std of the score, averaged over training, per psi."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(4.5, 3.5))
    labels = [f"psi = {row['psi']:g}" for row in per_psi]
    values = [row["averaged_across_trial_std"] for row in per_psi]
    colours = [_colour(row["psi"], [r["psi"] for r in per_psi]) for row in per_psi]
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


def std_figure(per_psi: list[dict[str, Any]], env_id: str = "") -> Any:
    return std_axes(per_psi, env_id).figure


def _print_summary(summary: dict[str, Any]) -> None:
    print(f"{'psi':>6} {'trials':>6} {'steps':>9} {'score mean':>11} {'std':>9} {'avg std':>9}")
    for row in summary["psi"]:
        print(
            f"{row['psi']:>6g} {row['trials']:>6d} {row['steps']:>9d} {row['final_score_mean']:>11.1f} "
            f"{row['final_score_std']:>9.1f} {row['averaged_across_trial_std']:>9.1f}"
        )
    sys.stdout.flush()
