"""How an algorithm describes itself to the sweep layer, and the registry of algorithms.

Each algorithm's runner module (``safe_ac_run``, ``safe_oc_run``, ``safe_ppo_run``) defines one module-level
``ALGORITHM = Algorithm(...)``: its config class, how one job runs, how a grid point's job arrays summarise and
draw, and what a report reads from them. Everything else (the grid, job files, resume, retries, backends,
progress, ``summary.json``) is :mod:`safevar.experiments.sweep`'s, the same for every algorithm. A new algorithm is
one new runner module plus one line in :data:`REGISTRY`.

A *point* is one config of a grid (every field fixed, the trials included); a *job* is a batch of trials of one
point. Tabular agents batch all the trials of a point in one compiled call, so a point is one job; Safe PPO splits
a point into jobs of :attr:`Algorithm.trials_per_job` trials (up to 20, each job one batch).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

# name -> the runner module that defines ALGORITHM; imported only when a sweep names it (torch stays unloaded)
REGISTRY: dict[str, str] = {
    "safe-ac": "safevar.experiments.safe_ac_run",
    "safe-oc": "safevar.experiments.safe_oc_run",
    "deep-safe-oc": "safevar.experiments.deep_safe_oc_run",  # before safe-ppo: report asks it first (same layout)
    "safe-ppo": "safevar.experiments.safe_ppo_run",
}

Arrays = dict[str, np.ndarray]


@dataclasses.dataclass(frozen=True)
class JobSpec:
    """One job, as plain data (it crosses process and machine boundaries and is written to ``plan.json``)."""

    id: str  # unique in the sweep, also the name of its folder: "<experiment>/<point slug>[/trial-<k>]"
    experiment: str
    algorithm: str
    env: str
    env_kwargs: dict[str, Any]
    config: dict[str, Any]  # config_to_dict of the point's config
    options: dict[str, Any]  # the algorithm's experiment options (test_episodes, trials, ...)
    point: int  # index of the point in its experiment's grid
    trials: tuple[int, ...]  # trial indices this job runs; () for all of the point's trials in one batch
    workdir: str  # where the job may write its own files (checkpoints, logs); kept between attempts

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["trials"] = list(self.trials)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> JobSpec:
        return cls(**{**data, "trials": tuple(data["trials"])})


@dataclasses.dataclass(frozen=True)
class Point:
    """One grid point of an experiment, handed to :attr:`Algorithm.write_outputs`."""

    index: int
    config: Any  # the config instance
    values: dict[str, Any]  # the grid's values at this point (what distinguishes it from the other points)
    arrays: list[Arrays]  # the arrays of the point's jobs, in trial order


@dataclasses.dataclass(frozen=True)
class ReportData:
    """What a report reads from a point: per-trial numbers, all with a leading trials axis."""

    curves: np.ndarray  # [trials, T]: the learning curve of each trial
    final: np.ndarray  # [trials]: each trial's final performance (higher is better)
    x: np.ndarray  # [T]: the curve's x axis
    x_label: str
    y_label: str
    spread: (
        np.ndarray
    )  # [trials, K]: the values whose across-trial std is the variance statistic (paper's bands)
    rollouts: np.ndarray | None = None  # [trials, episodes]: returns of each final policy's test rollouts
    # further per-trial figures of the final policies (name -> [trials]), e.g. FrozenPointMass's frozen share
    per_trial: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """An algorithm's description of itself to the sweep layer.

    - ``config_class()``: its frozen config dataclass (a function, so that torch loads only when needed).
    - ``options``: experiment-level settings that are not config fields, with their defaults.
    - ``check(config, env, env_kwargs, options)``: validation beyond the config's own (the env exists, ...);
      raises ``ValueError``.
    - ``run_job(job, config, workdir, progress) -> (arrays, info)``: run one job; ``arrays`` have a leading trials
      axis, ``info`` is a small JSON-able dict for ``done.json`` (e.g. the step a retry resumed from). It may
      keep files in ``workdir`` to continue after a crash (the next attempt gets the same folder).
    - ``write_outputs(out, env, env_kwargs, options, points, timing) -> summary``: write the run directory of one
      experiment (npz, figures) and return its summary dict; the sweep layer writes it to ``summary.json``.
      ``timing`` False drops wall-clock fields, so that the summary depends only on the configs.
    - ``report(point) -> ReportData``: the per-trial numbers that ``safevar report`` analyses.
    - ``read_run(dir) -> (env, points) | None``: the points of a finished ``safevar train`` (or ``reproduce``) run
      directory of this algorithm, with the arrays ``report`` reads; None when ``dir`` is not one. ``safevar
      report`` takes such directories as well as sweeps.
    - ``default_env``: the environment of an experiment that names none.
    - ``trials_per_job``: None batches all of a point's trials in one job; k splits them into jobs of k trials
      (``options["trials"]`` of them in all).
    """

    name: str
    config_class: Callable[[], type]
    run_job: Callable[..., tuple[Arrays, dict[str, Any]]]
    write_outputs: Callable[..., dict[str, Any]]
    report: Callable[[Point], ReportData]
    options: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    check: Callable[..., None] | None = None
    trials_per_job: int | None = None
    default_env: str = ""  # the env of an experiment that names none (Safe PPO's env is a config field)
    read_run: Callable[[Path], tuple[str, list[Point]] | None] | None = None


def get(name: str) -> Algorithm:
    """The registered algorithm ``name``; ValueError names the known ones."""
    if name not in REGISTRY:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(sorted(REGISTRY))}")
    return importlib.import_module(REGISTRY[name]).ALGORITHM


def pack(obj: Any, prefix: str) -> Arrays:
    """Every array field of a result dataclass as ``{prefix + name: array}`` (for a job's ``result.npz``)."""
    out = {}
    for field in dataclasses.fields(obj):
        value = getattr(obj, field.name)
        if isinstance(value, np.ndarray):
            out[prefix + field.name] = value
    return out


def unpack(cls: type, arrays: Arrays, prefix: str, **rest: Any) -> Any:
    """Inverse of :func:`pack`: rebuild ``cls`` from its array fields plus the non-array ones in ``rest``."""
    values = {}
    for field in dataclasses.fields(cls):
        if prefix + field.name in arrays:
            values[field.name] = arrays[prefix + field.name]
    return cls(**values, **rest)


def workdir_path(job: JobSpec) -> Path:
    return Path(job.workdir)
