"""How an algorithm describes itself to the commands, and the registry of algorithms that every command reads.

Each algorithm's runner module (``safe_ac_run``, ``safe_oc_run``, ``safe_ppo_run``, ``deep_safe_oc_run``) defines
one module-level ``ALGORITHM = Algorithm(...)``: its config class, how one job runs, how a grid point's job arrays
summarise and draw, what a report reads from them, how a ``train`` run directory reads back and, for a deep agent,
its checkpoint format and the module that evaluates it. The module is also its ``safevar train NAME`` command
(``add_arguments``, ``run``). Everything else (the grid, job files, resume, retries, backends, progress,
``summary.json``) is :mod:`safevar.sweep`'s, the same for every algorithm.

Every command dispatches on what a file records, never on which reader does not raise: ``train NAME`` and
``sweep`` on the name, ``report`` on the algorithm a run directory records (:func:`recorded_algorithm`),
``evaluate`` on a checkpoint's format tag (:func:`by_checkpoint_format`). A new algorithm is one runner module
plus one line in :data:`REGISTRY`.

A *point* is one config of a grid (every field fixed, the trials included); a *job* is a batch of trials of one
point. Tabular agents batch all the trials of a point in one compiled call, so a point is one job; the deep agents
split a point into jobs of :attr:`Algorithm.trials_per_job` trials (up to 20, each job one batch; a sweep file's
``trials_per_job`` asks for smaller ones).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from safevar.io import read_json


class Entry(NamedTuple):
    """One registered algorithm: its runner module (imported only when a command needs it, so that torch stays
    unloaded for the tabular agents) and the one line ``safevar train --help`` shows."""

    module: str
    summary: str


# name -> its entry; `safevar train NAME`, sweep files' `algorithm = NAME`, run directories' records
BUILTIN: dict[str, Entry] = {
    "safe-ac": Entry("safevar.runs.safe_ac_run", "tabular Safe Actor-Critic, one batch per psi"),
    "safe-oc": Entry("safevar.runs.safe_oc_run", "tabular Safe Option-Critic, one batch per psi"),
    "safe-ppo": Entry("safevar.runs.safe_ppo_run", "Safe PPO on a Box-action Gymnasium env"),
    "deep-safe-oc": Entry(
        "safevar.runs.deep_safe_oc_run",
        "deep Safe Option-Critic on a Gymnasium env (Box or Discrete actions)",
    ),
}
# Agents of other packages: an entry point `NAME = "their.runner_module"` in the group "safevar.algorithms" (their
# pyproject.toml's [project.entry-points."safevar.algorithms"]) registers NAME as a built-in line here would; a
# plugin never replaces a built-in agent.
PLUGIN_GROUP = "safevar.algorithms"


def plugins() -> dict[str, Entry]:
    """The agents registered through the ``safevar.algorithms`` entry points of the installed packages (and of
    the distributions on ``sys.path``), by name; built-in names are skipped."""
    from importlib.metadata import entry_points

    found = {}
    for point in entry_points(group=PLUGIN_GROUP):
        if point.name not in BUILTIN and point.name not in found:
            found[point.name] = Entry(point.value, f"{point.name} (an agent of {point.value})")
    return found


REGISTRY: dict[str, Entry] = {**BUILTIN, **plugins()}

# The record files of a `train` (or `reproduce fig1|oc`) run directory, read in this order for its "algorithm".
RUN_RECORDS = ("config.json", "sweep.json")
# A sweep.json without "algorithm" was written by `train safe-ppo` before run directories recorded it.
LEGACY_SWEEP_ALGORITHM = "safe-ppo"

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
class BudgetData:
    """A budgeted point's figures for ``safevar report``: what each trial's final policy measured against B."""

    budget: np.ndarray  # [C]: the std budget, one per constraint (one for all options, or one per option)
    measured: np.ndarray  # [trials, C]: each trial's std of what the budget constrains, at the end
    measure: str  # how ``measured`` was taken, in words ("exact std of G", "std of the 100 test episodes")
    tolerance: float  # the share "within tolerance x B" is reported beside "at most B"
    psi_final: np.ndarray  # [trials, W]: each trial's final multiplier(s)
    capped: np.ndarray  # [trials]: whether a trial's multiplier reached psi_max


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
    budget: BudgetData | None = None  # a point trained with a std budget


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
    - ``risk_knobs``: the config fields that set how much risk counts (psi; Safe PPO's MVPI objective adds
      mv_lambda): ``safevar report`` compares each point with the point where all of them are 0 and every other grid
      value is the same.
    - ``checkpoint_format`` and ``agent``: for ``safevar evaluate``, the format tag of the agent's checkpoints and
      the module with ``load_checkpoint(path)`` and ``evaluate(ckpt, episodes, seed=, deterministic=)``.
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
    checkpoint_format: str | None = None  # the "format" tag of the agent's checkpoints (deep agents)
    risk_knobs: tuple[str, ...] = ("psi",)  # the config fields whose value 0 is the risk-neutral baseline
    agent: str | None = None  # the module that loads (load_checkpoint) and evaluates (evaluate) them


def get(name: str) -> Algorithm:
    """The registered algorithm ``name``; ValueError names the known ones."""
    if name not in REGISTRY:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(sorted(REGISTRY))}")
    return importlib.import_module(REGISTRY[name].module).ALGORITHM


def runner(name: str) -> Any:
    """The runner module of the registered algorithm ``name`` (its ``train`` command, ``print_summary``, ...)."""
    get(name)  # the one-line error for an unknown name
    return importlib.import_module(REGISTRY[name].module)


def recorded_algorithm(out: Path) -> str | None:
    """The algorithm a ``train`` or ``reproduce`` run directory records (``config.json``'s or ``sweep.json``'s
    ``"algorithm"``); None when ``out`` holds no such record. A record naming an algorithm this safevar does not
    know is a one-line ValueError, not a guess."""
    for name in RUN_RECORDS:
        path = out / name
        if not path.is_file():
            continue
        record = read_json(path)  # a corrupt record is read_json's one-line ValueError
        found = record.get("algorithm") if isinstance(record, dict) else None
        if found is None and name == "sweep.json" and isinstance(record, dict) and "psi" in record:
            found = LEGACY_SWEEP_ALGORITHM
        if found is None:
            continue
        if found not in REGISTRY:
            raise ValueError(f"{path} records algorithm {found!r}, unknown to this safevar (known: "
                             f"{', '.join(sorted(REGISTRY))})")  # fmt: skip
        return str(found)
    return None


def by_checkpoint_format(tag: Any) -> Algorithm | None:
    """The registered algorithm whose checkpoints carry the format tag ``tag``; None if none does."""
    for name in REGISTRY:
        algorithm = get(name)
        if algorithm.checkpoint_format is not None and algorithm.checkpoint_format == tag:
            return algorithm
    return None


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
