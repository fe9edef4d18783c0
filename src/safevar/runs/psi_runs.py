"""The folders and files of runs with trials per psi, which the deep family
(:mod:`safevar.runs.deep_family`) and ``reproduce fig3`` share: the folder names (:func:`psi_folder`,
:func:`trial_folder`), the collecting of a finished run for ``safevar report`` (:func:`collect_run`, with the
evaluation episodes of ``safevar evaluate``, :func:`with_evaluation`) and the reading of a trial folder
(:func:`read_table`, :func:`load_trial`, :func:`merge_point`).
"""

from __future__ import annotations

import csv
import dataclasses
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from safevar.config import psi_text
from safevar.io import read_json
from safevar.runs.algorithms import Point
from safevar.runs.evaluate_run import EVALUATION_FILE

SWEEP_FILE = "sweep.json"


def collect_run(
    out: Path,
    experiment: Any,
    workdir_of: Callable[[Path], Any],
    jobs_dir: str = ".jobs",
    read_trials: Callable[[Any], dict[str, np.ndarray]] | None = None,
) -> list[Point]:
    """The points of the finished run ``experiment`` in ``out`` (its job files), for ``safevar report``; a one-line
    ValueError naming the first unfinished job if any has not finished. A run without job records at all (a copy
    of its trial folders, as committed results are) is read through ``read_trials(job)`` where given, with a line
    on stderr saying so."""
    from safevar import sweep
    from safevar.sweep.jobs import DONE

    jobs = sweep.plan(experiment, out, workdir_of=workdir_of(out), state_root=out / jobs_dir)
    if read_trials is not None and not (out / jobs_dir).exists():
        print(
            f"safevar: {out} has no job records ({jobs_dir}/): read from its trial folders, without what needs "
            "the final checkpoints",
            file=sys.stderr,
        )
        return with_evaluation(
            out, sweep.collect(experiment, jobs, lambda job, state: read_trials(job)), jobs
        )
    missing = [job.id for job, state in jobs if not (state / DONE).is_file()]
    if missing:
        raise ValueError(
            f"{out}: {len(missing)} of {len(jobs)} jobs have not finished (first: {missing[0]}); "
            f"see safevar status {out}"
        )
    return with_evaluation(out, sweep.collect(experiment, jobs), jobs)


def psi_folder(psi: float | Sequence[float]) -> str:
    """The folder of one psi inside a run: ``psi-0.1`` for a number, ``psi-0_0_0.1_0.1`` for one value per option."""
    return "psi-" + psi_text(psi).replace(",", "_")


def trial_folder(trial: int) -> str:
    """The folder of trial ``trial`` inside its psi folder, ``trial-<k>``: the one place the name is written."""
    return f"trial-{trial}"


def with_evaluation(out: Path, points: list[Point], jobs: list[tuple[Any, Path]]) -> list[Point]:
    """``points`` with each trial's evaluation episodes (``test_returns [trials, episodes]`` in its job's arrays)
    from ``out/evaluation.json`` (``safevar evaluate``), where that file has every trial of a point with the same
    number of episodes and the run has no test rollouts of its own (FrozenPointMass's ``test_episodes`` stay); the
    other points, and every point when there is no such file, are returned as they are."""
    path = out / EVALUATION_FILE
    if not path.is_file():
        return points
    try:
        rows = read_json(path)["trials"]
        found = {row["trial"]: np.asarray(row["returns"], np.float64) for row in rows if "returns" in row}
    except (ValueError, KeyError, TypeError) as bad:
        raise ValueError(f"{path}: not an evaluation file of safevar evaluate ({bad})") from None
    result = []
    for point in points:
        mine = sorted((job for job, _ in jobs if job.point == point.index), key=lambda job: job.trials)
        folders = [
            [str((Path(job.workdir) / trial_folder(k)).relative_to(out)) for k in job.trials] for job in mine
        ]
        episodes = {found[f].size if f in found else 0 for trials in folders for f in trials}
        own = any("test_returns" in a for a in point.arrays)
        if own or len(mine) != len(point.arrays) or len(episodes) != 1 or 0 in episodes:
            result.append(point)
            continue
        arrays = [{**a, "test_returns": np.stack([found[f] for f in trials])}
                  for a, trials in zip(point.arrays, folders, strict=True)]  # fmt: skip
        result.append(dataclasses.replace(point, arrays=arrays))
    return result


# ------------------------------------------------------------------------------------------- trial folders
def read_table(path: Path) -> tuple[list[str], np.ndarray]:
    """The header and the rows (float64) of a CSV file of numbers (``metrics.csv``, ``episodes.csv``)."""
    with open(path, newline="", encoding="utf-8") as handle:
        rows = list(csv.reader(handle))
    if not rows:
        raise ValueError(f"{path} is empty (no header)")
    header, body = rows[0], rows[1:]
    for line, row in enumerate(body, start=2):
        if len(row) != len(header):  # a truncated last line, most often
            raise ValueError(f"{path}, line {line}: {len(row)} values for {len(header)} columns (truncated?)")
    try:
        table = np.array([[float(v) for v in row] for row in body], np.float64)
    except ValueError as exc:
        raise ValueError(f"{path}: not a table of numbers ({exc})") from None
    return header, table.reshape(-1, len(header))


def load_trial(directory: Path) -> dict[str, np.ndarray]:
    """Steps, score curve and final score (mean return of the last 100 episodes) of one finished trial, from its
    CSV files; in a trial folder without ``episodes.csv`` (copies of early runs kept metrics.csv alone) the final
    score is the last iteration's score, the same mean as metrics.csv records it."""
    from safevar.deep.batch import SCORE_WINDOW

    header, metrics = read_table(directory / "metrics.csv")
    score = metrics[:, header.index("score")]
    if (directory / "episodes.csv").is_file():
        _, episodes = read_table(directory / "episodes.csv")
        returns = episodes[:, 1]
        final = float(np.mean(returns[-SCORE_WINDOW:])) if returns.size else float("nan")
    else:
        final = float(score[-1]) if score.size else float("nan")
    return {"steps": metrics[:, header.index("global_step")], "score": score, "final_score": final}


def merge_point(point: Point) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steps, scores [trials, iterations] and final scores [trials] of a point, over its jobs."""
    length = min(a["score"].shape[1] for a in point.arrays)
    steps = point.arrays[0]["steps"][:length]
    scores = np.concatenate([a["score"][:, :length] for a in point.arrays])
    finals = np.concatenate([a["final_score"] for a in point.arrays])
    return steps, scores, finals
