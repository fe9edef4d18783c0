"""The sweep engine, and ``safevar sweep SWEEP.toml``: a grid over config fields, for any registered algorithm, on
any backend. Every run of safevar goes through it (``safevar train`` runs its psi values as a one-experiment sweep
in this process). Its parts: this module (sweep files, the grid, plans, resume, the command), :mod:`.jobs` (one
job's files), :mod:`.backends` (in-process, the local pool, Ray), :mod:`.cluster` (Ray without a shared
filesystem) and :mod:`.status` (``safevar status``).

A sweep file (TOML) lists experiments; each names an algorithm, an environment, fixed config fields and a grid
whose cartesian product is run (``docs/experiments.md`` has the format)::

    name = "example"
    [[experiment]]
    name = "four-rooms"
    algorithm = "safe-ac"
    env = "safevar/FourRooms-v0"
    test_episodes = 100          # an algorithm option (not a config field)
    [experiment.config]
    trials = 10
    [experiment.grid]
    psi = [0.0, 0.1]
    lr_sigma = [0.01, 0.02]

Everything is checked before anything runs; a bad name, field or value is one line naming the file's line.

``DIR`` (``--out``) holds ``plan.json`` (every job), ``jobs/<experiment>/<point>/`` (each job's state files and
result, see :mod:`safevar.sweep.jobs`), one folder per experiment with the algorithm's own files (its
``summary.json`` and figures), ``summary.json`` (all experiments) and ``timings.json`` (wall-clock seconds per
job; kept out of the summaries so that those depend only on the configs: they are the same bit for bit on every
backend and number of workers).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.resources
import itertools
import json
import os
import re
import sys
import tomllib
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from safevar import __version__
from safevar.config import config_from_dict, config_to_dict
from safevar.io import read_json, write_json
from safevar.runs.algorithms import REGISTRY, Algorithm, JobSpec, Point, get
from safevar.sweep import backends, cluster
from safevar.sweep.jobs import DONE, load_result

PLAN_FILE, SUMMARY_FILE, TIMINGS_FILE, JOBS_DIR = "plan.json", "summary.json", "timings.json", "jobs"
TRAIN_JOBS_DIR = ".jobs"  # the job state of a `train` or `reproduce` run directory (a sweep's is JOBS_DIR)
EXPERIMENT_KEYS = {"name", "algorithm", "env", "env_kwargs", "config", "grid", "trials_per_job"}
TOP_KEYS = {"name", "experiment"}


@dataclasses.dataclass(frozen=True)
class Experiment:
    """One algorithm on one environment over a grid of configs."""

    name: str
    algorithm: str
    env: str
    env_kwargs: dict[str, Any]
    options: dict[str, Any]
    points: list[tuple[dict[str, Any], dict[str, Any]]]  # (config dict, grid values) per point
    trials_per_job: int | None = None  # a smaller batch than the algorithm's (shorter jobs, each resumable)

    def configs(self) -> list[Any]:
        cls = get(self.algorithm).config_class()
        return [config_from_dict(cls, c) for c, _ in self.points]


@dataclasses.dataclass(frozen=True)
class Sweep:
    name: str
    experiments: list[Experiment]
    source: str = ""  # the TOML text


# --------------------------------------------------------------------------------------------------- parsing
class _Lines:
    """Line numbers of keys in a sweep file, for error messages (tomllib gives values, not positions)."""

    def __init__(self, text: str, path: str) -> None:
        self.lines = text.splitlines()
        self.path = path
        self.headers = [
            i for i, line in enumerate(self.lines) if re.match(r"^\s*\[\[\s*experiment\s*\]\]", line)
        ]

    def find(self, experiment: int | None, key: str | None = None, section: str | None = None) -> int:
        if experiment is None or experiment >= len(self.headers):
            lo, hi = 0, (self.headers[0] if self.headers else len(self.lines))
        else:
            lo = self.headers[experiment]
            hi = self.headers[experiment + 1] if experiment + 1 < len(self.headers) else len(self.lines)
        if section is not None:
            for i in range(lo, hi):
                if re.match(rf"^\s*\[\s*experiment\.{re.escape(section)}\s*\]", self.lines[i]):
                    lo = i
                    break
            else:  # an inline table: "grid = { ... }"
                for i in range(lo, hi):
                    if re.match(rf"^\s*{re.escape(section)}\s*=", self.lines[i]):
                        lo = i
                        break
        if key is not None:
            pattern = re.compile(rf"(^|[\s{{,]){re.escape(key)}\s*=")
            for i in range(lo, hi):
                if pattern.search(self.lines[i]):
                    return i + 1
        return lo + 1

    def error(self, message: str, experiment: int | None, key: str | None = None, section: str | None = None):
        return ValueError(f"{self.path}:{self.find(experiment, key, section)}: {message}")


def _unwrap(tp: Any) -> list[Any]:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return list(typing.get_args(tp))
    return [tp]


def coerce(tp: Any, value: Any) -> Any:
    """A TOML value as a config field of type ``tp`` wants it; ValueError when it is not of that type."""
    for option in _unwrap(tp):
        with_type = _coerce_one(option, value)
        if with_type is not _NO:
            return with_type
    shown = " or ".join(getattr(t, "__name__", str(t)) for t in _unwrap(tp))
    raise ValueError(f"expected {shown}, got {json.dumps(value)}")


_NO = object()


def _coerce_one(tp: Any, value: Any) -> Any:
    if tp is type(None):
        return _NO
    if tp is bool:
        return value if isinstance(value, bool) else _NO
    if tp is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else _NO
    if tp is float:
        return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else _NO
    if tp is str:
        return value if isinstance(value, str) else _NO
    if typing.get_origin(tp) is tuple:
        inner = typing.get_args(tp)[0] if typing.get_args(tp) else Any
        if not isinstance(value, list):
            return _NO
        items = [_coerce_one(inner, v) if inner is not Any else v for v in value]
        return _NO if any(i is _NO for i in items) else tuple(items)
    return value


def slug(values: dict[str, Any]) -> str:
    """A folder name for a grid point: ``{"psi": 0.05, "lr_sigma": 0.02}`` -> ``psi0p05-lr_sigma0p02``."""

    def text(v: Any) -> str:
        if isinstance(v, bool):
            return str(v).lower()
        if isinstance(v, float):
            return f"{v:g}"
        if isinstance(v, list | tuple):
            return "_".join(text(x) for x in v)
        return str(v)

    parts = [f"{k}{text(v)}" for k, v in values.items()]
    name = "-".join(parts) if parts else "run"
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name.replace(".", "p"))


def parse(text: str, path: str = "<sweep>") -> Sweep:
    """Parse and check a sweep file; every config of every point is built (and so validated) here."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    lines = _Lines(text, path)
    for key in data:
        if key not in TOP_KEYS:
            raise lines.error(f"unknown key {key!r} (expected: name, [[experiment]])", None, key)
    name = data.get("name", Path(path).stem)
    if not isinstance(name, str) or not name:
        raise lines.error("name must be a non-empty string", None, "name")
    raw = data.get("experiment", [])
    if not isinstance(raw, list) or not raw:
        raise ValueError(f"{path}: no [[experiment]] table")
    experiments: list[Experiment] = []
    for index, table in enumerate(raw):
        experiments.append(_experiment(table, index, lines))
    names = [e.name for e in experiments]
    for index, e in enumerate(experiments):
        if names.count(e.name) > 1:
            raise lines.error(f"experiment name {e.name!r} is used twice", index, "name")
    return Sweep(name, experiments, text)


def _experiment(table: dict[str, Any], index: int, lines: _Lines) -> Experiment:
    algorithm_name = table.get("algorithm")
    if algorithm_name is None:
        raise lines.error("an experiment needs algorithm = ...", index)
    if algorithm_name not in REGISTRY:
        raise lines.error(
            f"unknown algorithm {algorithm_name!r}; known: {', '.join(sorted(REGISTRY))}", index, "algorithm"
        )
    algorithm = get(algorithm_name)
    for key in table:
        if key not in EXPERIMENT_KEYS and key not in algorithm.options:
            known = sorted(EXPERIMENT_KEYS | set(algorithm.options))
            raise lines.error(
                f"unknown key {key!r} for {algorithm_name} (known: {', '.join(known)})", index, key
            )
    name = table.get("name", algorithm_name if index == 0 else f"{algorithm_name}-{index}")
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise lines.error(f"experiment name must be letters, digits, '_', '.', '-': {name!r}", index, "name")
    options = dict(algorithm.options)
    for key in algorithm.options:
        if key in table:
            value = table[key]
            default = algorithm.options[key]
            if type(value) is not type(default):
                raise lines.error(
                    f"{key} must be {type(default).__name__}, got {json.dumps(value)}", index, key
                )
            options[key] = value
    cls = algorithm.config_class()
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    fixed: dict[str, Any] = {}
    for section in ("config", "grid"):
        if not isinstance(table.get(section, {}), dict):
            raise lines.error(f"{section} must be a table", index, section)
    for key, value in table.get("config", {}).items():
        if key not in fields:
            raise lines.error(f"{cls.__module__}.Config has no field {key!r}", index, key, "config")
        try:
            fixed[key] = coerce(hints[key], value)
        except ValueError as exc:
            raise lines.error(f"config.{key}: {exc}", index, key, "config") from None
    grid: dict[str, list[Any]] = {}
    for key, values in table.get("grid", {}).items():
        if key not in fields:
            raise lines.error(f"{cls.__module__}.Config has no field {key!r}", index, key, "grid")
        if key in fixed:
            raise lines.error(f"{key} is both in config and in grid", index, key, "grid")
        if not isinstance(values, list) or not values:
            raise lines.error(f"grid.{key} must be a non-empty list of values", index, key, "grid")
        try:
            grid[key] = [coerce(hints[key], v) for v in values]
        except ValueError as exc:
            raise lines.error(f"grid.{key}: {exc}", index, key, "grid") from None
    default_env = algorithm.default_env
    if "env" in fields and not default_env:
        default_env = next(f.default for f in dataclasses.fields(cls) if f.name == "env")
    env = table.get("env", default_env)
    env_kwargs = table.get("env_kwargs", {})
    if not isinstance(env, str) or not env or not isinstance(env_kwargs, dict):
        raise lines.error("env must be a non-empty string and env_kwargs a table", index, "env")
    if "env" in fields:  # the environment is a config field (Safe PPO): the experiment's env sets it
        if "env" in fixed or "env" in grid:
            raise lines.error(
                "give the environment as the experiment's env, not as a config field", index, "env"
            )
        fixed["env"] = coerce(hints["env"], env)
    points: list[tuple[dict[str, Any], dict[str, Any]]] = []
    for combination in itertools.product(*grid.values()):
        values = dict(zip(grid, combination, strict=True))
        try:
            config = cls(**fixed, **values)
        except (ValueError, TypeError) as exc:
            raise lines.error(str(exc), index, *_culprit(cls, fixed, values)) from None
        points.append((config_to_dict(config), {k: config_to_dict(config)[k] for k in values}))
    if algorithm.check is not None:  # the environment exists and suits the algorithm, ...
        for config_dict, _ in points:
            try:
                algorithm.check(config_from_dict(cls, config_dict), env, env_kwargs, options)
            except ValueError as exc:
                raise lines.error(str(exc), index, "env" if "env" in table else None) from None
    per_job = table.get("trials_per_job")
    if per_job is not None:
        most = algorithm.trials_per_job
        if most is None:
            raise lines.error(
                f"{algorithm_name} runs a point as one job: no trials_per_job", index, "trials_per_job"
            )
        if type(per_job) is not int or not 1 <= per_job <= most:
            raise lines.error(
                f"trials_per_job must be an integer from 1 to {most}, got {json.dumps(per_job)}",
                index,
                "trials_per_job",
            )
    return Experiment(name, algorithm_name, env, env_kwargs, options, points, per_job)


def _culprit(cls: type, fixed: dict, values: dict) -> tuple[str | None, str | None]:
    """The grid key (or config key) that makes a config invalid, for the error's line number."""
    for key, value in values.items():
        try:
            cls(**fixed, **{key: value})
        except (ValueError, TypeError):
            return key, "grid"
    return (next(iter(fixed)), "config") if fixed else (None, None)


def load(path: str | os.PathLike) -> Sweep:
    path = Path(path)
    if not path.is_file():
        shipped = shipped_sweep(str(path))
        if shipped is None:
            raise FileNotFoundError(f"no such sweep file: {path} (shipped: {', '.join(shipped_names())})")
        return parse(shipped, f"{path.name}")
    return parse(path.read_text(encoding="utf-8"), str(path))


def shipped_names() -> list[str]:
    folder = importlib.resources.files("safevar.paper") / "sweeps"
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".toml"))


def shipped_sweep(name: str) -> str | None:
    """The text of a sweep file shipped in the package (``example-safe-ac`` or ``example-safe-ac.toml``)."""
    name = name if name.endswith(".toml") else f"{name}.toml"
    resource = importlib.resources.files("safevar.paper") / "sweeps" / Path(name).name
    return resource.read_text(encoding="utf-8") if resource.is_file() else None


# -------------------------------------------------------------------------------------------------- planning
WorkdirOf = Callable[[Experiment, int, dict[str, Any]], str]


def plan(
    experiment: Experiment, out: Path, workdir_of: WorkdirOf | None = None, state_root: Path | None = None
) -> list[tuple[JobSpec, Path]]:
    """The jobs of an experiment and their state folders (under ``state_root``, by default ``out/jobs``)."""
    algorithm = get(experiment.algorithm)
    state_root = out / JOBS_DIR if state_root is None else state_root
    slugs: list[str] = []
    for _, values in experiment.points:
        s = slug(values)
        slugs.append(s if s not in slugs else f"{s}-{len(slugs)}")
    jobs = []
    for index, ((config, values), point_slug) in enumerate(zip(experiment.points, slugs, strict=True)):
        point_id = f"{experiment.name}/{point_slug}"
        workdir = (
            workdir_of(experiment, index, values) if workdir_of is not None else str(state_root / point_id)
        )
        if algorithm.trials_per_job is None:
            groups: list[tuple[int, ...]] = [()]
        else:
            trials = int(experiment.options["trials"])
            k = experiment.trials_per_job or algorithm.trials_per_job
            groups = [tuple(range(i, min(i + k, trials))) for i in range(0, trials, k)]
        for group in groups:
            job_id = point_id if not group else f"{point_id}/trial-{group[0]}"
            job = JobSpec(
                id=job_id, experiment=experiment.name, algorithm=experiment.algorithm, env=experiment.env,
                env_kwargs=experiment.env_kwargs, config=config, options=experiment.options, point=index,
                trials=group, workdir=workdir,
            )  # fmt: skip
            jobs.append((job, state_root / job_id))
    if experiment.trials_per_job is not None:  # an explicit split runs group by group: every point's first
        order = {j.id: (j.trials[0], j.point) for j, _ in jobs}  # batch, then every point's second, ...
        jobs.sort(key=lambda pair: order[pair[0].id])
    return jobs


def _plan_record(sweep: Sweep, jobs: list[tuple[JobSpec, Path]], out: Path) -> dict[str, Any]:
    def relative(path: str | Path) -> str:
        return os.path.relpath(path, out)

    return {
        "sweep": sweep.name,
        "safevar_version": __version__,
        "jobs": [{**j.to_dict(), "workdir": relative(j.workdir), "state": relative(s)} for j, s in jobs],
    }


def _comparable(record: dict[str, Any]) -> list[Any]:
    """The jobs of a plan record as resume compares them: the workdir aside, and each config (and the options)
    with the defaults of the fields it lacks, so that a plan written before a config gained a field (at its
    default, which keeps the old numbers) still resumes."""
    jobs = []
    for job in record["jobs"]:
        job = {k: v for k, v in job.items() if k != "workdir"}
        try:
            algorithm = get(job["algorithm"])
            job["config"] = config_to_dict(config_from_dict(algorithm.config_class(), job["config"]))
            if "options" in job:  # options added since, at their defaults
                job["options"] = {**algorithm.options, **job["options"]}
        except (KeyError, TypeError, ValueError):
            pass  # an unknown algorithm or a config this safevar cannot read: compared as written
        jobs.append(job)
    return jobs


# ---------------------------------------------------------------------------------------------------- running
def execute_jobs(
    jobs: list[tuple[JobSpec, Path]],
    *,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: bool = True,
    in_process: bool = False,
    retries: int = 2,
    context: dict[str, Any] | None = None,
    connect_timeout: float = backends.CONNECT_TIMEOUT,
) -> dict[str, dict[str, Any]]:
    """Run every job that has not finished; return the status of each job by id. ``context``: the Ray backend's
    (:func:`safevar.sweep.cluster.prepare`)."""
    statuses: dict[str, dict[str, Any]] = {}
    todo = []
    for job, state in jobs:
        if (state / DONE).is_file():
            statuses[job.id] = {"status": "done", "skipped": True, **read_json(state / DONE)}
        else:
            todo.append((job.to_dict(), str(state)))
    if not todo:
        return statuses
    from tqdm.auto import tqdm

    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), unit="job", desc="sweep",
               disable=None if (progress and not in_process) else True)  # fmt: skip

    def report(job: dict[str, Any], status: dict[str, Any]) -> None:
        statuses[job["id"]] = status
        bar.update(1)
        if status["status"] == "failed" and not in_process:  # in process, run_here's error says it once
            bar.write(f"safevar: job {job['id']} failed: {status.get('reason')}", file=sys.stderr)

    try:
        if in_process:
            backends.run_in_process(todo, report, progress=progress)
        elif backend == "local":
            backends.run_local(todo, report, workers or os.cpu_count() or 1, retries=retries)
        elif backend == "ray":
            backends.run_ray(todo, report, workers, address=address, retries=retries, context=context,
                             connect_timeout=connect_timeout)  # fmt: skip
        else:
            raise ValueError(f"unknown backend {backend!r}; known: {', '.join(backends.BACKENDS)}")
    finally:
        bar.close()
    return statuses


def strip_timing(data: Any, fields: Sequence[str]) -> Any:
    """``data`` without the wall-clock fields (recursively), so that it depends only on the configs."""
    if isinstance(data, dict):
        return {k: strip_timing(v, fields) for k, v in data.items() if k not in fields}
    if isinstance(data, list):
        return [strip_timing(v, fields) for v in data]
    return data


TIMING_FIELDS = ("seconds",)


def collect(
    experiment: Experiment,
    jobs: list[tuple[JobSpec, Path]],
    load: Callable[[JobSpec, Path], dict[str, Any]] | None = None,
) -> list[Point]:
    """The points of an experiment with their jobs' arrays, in grid order and trial order: each job's arrays
    from its state folder's result file, or ``load(job, state)`` where given."""
    cls = get(experiment.algorithm).config_class()
    load = load if load is not None else lambda job, state: load_result(state)
    points = []
    for index, (config, values) in enumerate(experiment.points):
        mine = sorted(
            ((j, s) for j, s in jobs if j.experiment == experiment.name and j.point == index),
            key=lambda pair: pair[0].trials,
        )
        points.append(Point(index, config_from_dict(cls, config), values, [load(j, s) for j, s in mine]))
    return points


def write_experiment(
    experiment: Experiment, jobs: list[tuple[JobSpec, Path]], out: Path, timing: bool
) -> dict[str, Any]:
    """Write one experiment's run directory from its finished jobs; return its summary."""
    algorithm: Algorithm = get(experiment.algorithm)
    points = collect(experiment, jobs)
    summary = algorithm.write_outputs(
        out, experiment.env, experiment.env_kwargs, experiment.options, points, timing
    )
    if not timing:
        summary = strip_timing(summary, TIMING_FIELDS)
    write_json(out / SUMMARY_FILE, summary)
    return summary


def run_sweep(
    sweep: Sweep,
    out: Path,
    *,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    resume: bool = False,
    progress: bool = True,
    retries: int = 2,
    storage: str | None = None,
    connect_timeout: float = backends.CONNECT_TIMEOUT,
) -> dict[str, Any]:
    """Run a sweep into ``out`` (resuming it when asked); return the combined summary.

    Without ``resume`` the folder must be new or empty; with it, it must hold a plan of the same sweep, and only the
    jobs without ``done.json`` run. On Ray, ``storage`` is where the jobs keep their checkpoints (a place every node
    reaches; :mod:`safevar.sweep.cluster`); the cluster is reached (``connect_timeout``) before anything is
    written.
    """
    if workers is not None and workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    if backend not in backends.BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; known: {', '.join(backends.BACKENDS)}")
    if backend == "ray":
        backends.import_ray()  # a missing Ray is a one-line error before anything is written
    jobs = [pair for experiment in sweep.experiments for pair in plan(experiment, out)]
    record = _plan_record(sweep, jobs, out)
    if resume:
        if not (out / PLAN_FILE).is_file():
            raise FileNotFoundError(f"nothing to resume: no {PLAN_FILE} in {out}")
        if _comparable(read_json(out / PLAN_FILE)) != _comparable(record):
            raise ValueError(
                f"{out} holds a different sweep's plan; resume it with the sweep file it was run with"
            )
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(
            f"--out {out} already holds results; pass --resume to continue it, or choose another"
        )
    if storage is not None:
        cluster.open_storage(storage)  # an unknown scheme is one line before anything is written
    ray = backend == "ray"
    with backends.ray_session(address, workers, connect_timeout) if ray else contextlib.nullcontext():
        if not resume:
            write_json(out / PLAN_FILE, record)
            (out / "sweep.toml").write_text(sweep.source, encoding="utf-8")
        context = cluster.prepare(out, sweep.name, address, storage, resume) if ray else None
        statuses = execute_jobs(jobs, backend=backend, workers=workers, address=address, progress=progress,
                                retries=retries, context=context, connect_timeout=connect_timeout)  # fmt: skip
    failed = sorted(job_id for job_id, s in statuses.items() if s["status"] != "done")
    write_json(out / TIMINGS_FILE, {
        job.id: {k: statuses[job.id].get(k) for k in ("seconds", "attempts", "host", "finished")}
        for job, _ in jobs if job.id in statuses and statuses[job.id]["status"] == "done"
    })  # fmt: skip
    if failed:
        raise JobsFailed(f"{len(failed)} of {len(jobs)} jobs failed (first: {failed[0]}: "
                         f"{statuses[failed[0]].get('reason')}); see safevar status {out}")  # fmt: skip
    experiments = []
    for experiment in sweep.experiments:
        summary = write_experiment(experiment, jobs, out / experiment.name, timing=False)
        experiments.append({"name": experiment.name, "algorithm": experiment.algorithm, "env": experiment.env,
                            "summary": summary})  # fmt: skip
    combined = {"sweep": sweep.name, "experiments": experiments}
    write_json(out / SUMMARY_FILE, combined)
    return combined


class JobsFailed(RuntimeError):
    """Some jobs failed; the others are finished and kept."""


def run_here(
    experiment: Experiment, out: Path, state_root: Path, *, progress: bool = True, timing: bool = True,
    workdir_of: WorkdirOf | None = None, workers: int = 1,
) -> dict[str, Any]:  # fmt: skip
    """Run one experiment for a ``train``/``reproduce`` command and write its run directory into ``out``.

    ``workers`` 1 runs the jobs in this process (with the algorithm's own progress bars); more use the local pool.
    ``out`` is locked meanwhile (:func:`safevar.runs.rundir.run_lock`: a second process is refused).
    """
    from safevar.runs.rundir import run_lock

    with run_lock(out):
        jobs = plan(experiment, out, workdir_of=workdir_of, state_root=state_root)
        write_json(
            state_root / PLAN_FILE, _plan_record(Sweep(experiment.name, [experiment]), jobs, state_root)
        )
        statuses = execute_jobs(jobs, workers=workers, progress=progress, in_process=workers == 1)
        for job, _ in jobs:
            status = statuses[job.id]
            if status["status"] != "done":
                raise JobsFailed(f"{job.id}: {status.get('reason')}")
        return write_experiment(experiment, jobs, out, timing=timing)


# ------------------------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    shipped = ", ".join(name.removesuffix(".toml") for name in shipped_names())
    parser.add_argument(
        "sweep", metavar="SWEEP.toml", help=f"a sweep file, or the name of a shipped one ({shipped})"
    )
    parser.add_argument("--out", type=Path, help="sweep directory (default: runs/<sweep name>)")
    parser.add_argument("--backend", choices=backends.BACKENDS, default="local",
                        help="local: a process pool on this machine (default); ray: Ray tasks")  # fmt: skip
    parser.add_argument("--address", help="ray: address of an existing cluster (default: a local instance)")
    parser.add_argument("--storage", metavar="URI",
                        help="ray: where jobs keep their checkpoints, a place every node reaches (a shared path, "
                        "file://, s3://, gs://); without it a retry on another node starts its job again")  # fmt: skip
    parser.add_argument("--connect-timeout", type=float, default=backends.CONNECT_TIMEOUT, metavar="S",
                        help="ray: seconds to wait for the address to answer and for a free CPU (default 30)")  # fmt: skip
    parser.add_argument(
        "--workers", type=int, help="jobs at once (default: one per core / the cluster's CPUs)"
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue the sweep in --out; finished jobs stay"
    )
    parser.add_argument(
        "--retries", type=int, default=2, help="retries of a job whose worker died (default 2)"
    )
    parser.add_argument("--check", action="store_true", help="check the file and list the jobs; run nothing")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    sweep = load(args.sweep)
    out = args.out if args.out is not None else Path("runs") / sweep.name
    if args.address and args.backend != "ray":
        raise ValueError("--address is for --backend ray")
    if args.storage and args.backend != "ray":
        raise ValueError("--storage is for --backend ray (the local pool keeps checkpoints in --out)")
    if not args.connect_timeout > 0:
        raise ValueError(f"--connect-timeout must be > 0 seconds, got {args.connect_timeout:g}")
    if args.retries < 0:
        raise ValueError(f"--retries must be >= 0, got {args.retries}")
    if args.check:
        for experiment in sweep.experiments:
            for job, _ in plan(experiment, out):
                print(job.id)
        return 0
    from safevar.runs.rundir import run_lock

    try:
        with run_lock(out):  # a second sweep or --resume on the same folder is refused, not raced
            combined = run_sweep(sweep, out, backend=args.backend, workers=args.workers, address=args.address,
                                 resume=args.resume, progress=not args.quiet, retries=args.retries,
                                 storage=args.storage, connect_timeout=args.connect_timeout)  # fmt: skip
    except JobsFailed as exc:
        print(f"safevar: {exc}", file=sys.stderr)
        return 1
    for entry in combined["experiments"]:
        print(f"{entry['name']}: {entry['algorithm']} -> {out / entry['name']}")
    print(f"summary: {out / SUMMARY_FILE}")
    return 0
