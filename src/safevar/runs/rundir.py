"""Run directories that never lose results: everything is written to a staging folder beside ``DIR`` and moved into
place only when the run has finished, so a crash or Ctrl-C leaves an earlier ``DIR`` untouched.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from safevar import __version__, exact
from safevar.analysis.metrics import across_trial_std, window_mean
from safevar.config import psi_text
from safevar.envs import ENV_ID
from safevar.envs.four_rooms import MAPS
from safevar.envs.model import TabularModel, make_model
from safevar.io import make_temp_dir, read_json, read_npz

# What a staging folder's name adds to the run's (".NAME.partial-XXXXXXXX"), and its lock file's (".NAME.lock").
_STAGE_EXTRA = len(".") + len(".partial-") + 8


def check_destination(out: str | os.PathLike, overwrite: bool) -> Path:
    """Refuse, before any work is done, to replace a directory that already holds something, the current
    directory (or one above it), or a name too long for the staging folder beside it."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    absolute = Path(os.path.abspath(out))
    blocking = next((p for p in absolute.parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise ValueError(f"--out {out}: {blocking} is a file, not a folder")
    if absolute == Path.cwd() or absolute in Path.cwd().parents:
        raise ValueError(
            f"--out {out} is the current directory or holds it; name a new folder, e.g. --out {out}/run"
        )
    parent = _existing_parent(absolute)
    longest = _name_max(parent) - _STAGE_EXTRA
    if len(os.fsencode(absolute.name)) > longest:
        raise ValueError(f"--out {out}: the folder name is too long for this filesystem ({len(os.fsencode(absolute.name))}"
                         f" bytes; at most {longest}, since the staging folder beside it adds {_STAGE_EXTRA})")  # fmt: skip
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ValueError(f"--out {out} already holds results; choose another directory or pass --overwrite")
    return out


def _existing_parent(path: Path) -> Path:
    for parent in path.parents:
        if parent.is_dir():
            return parent
    return Path("/")  # pragma: no cover - the root always exists


def _name_max(directory: Path) -> int:
    try:
        return os.pathconf(directory, "PC_NAME_MAX")
    except (OSError, ValueError):  # not told: the usual limit
        return 255


_HELD: dict[Path, int] = {}  # run directories this process has locked, and how many times (a lock nests)


@contextlib.contextmanager
def run_lock(out: str | os.PathLike) -> Iterator[None]:
    """Hold the lock of the run directory ``out`` for the block, so that a second safevar process on it (a second
    ``train`` to the same ``--out``, two ``--resume`` of one run) is refused with one line instead of racing this
    one. The lock is an ``flock`` on ``.NAME.lock`` beside ``out``: the OS releases it when the process dies, so a
    crash or a kill never leaves a stale lock. It nests within one process."""
    absolute = Path(os.path.abspath(out))
    if absolute in _HELD:
        _HELD[absolute] += 1
        try:
            yield
        finally:
            _HELD[absolute] -= 1
        return
    path = absolute.parent / f".{absolute.name}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode("ascii", "replace").strip()
            os.close(fd)
            who = f" (pid {holder})" if holder else ""
            raise ValueError(f"{out} is in use by another safevar process{who}; wait for it to finish, or choose "
                             "another directory") from None  # fmt: skip
        try:
            current = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if current:
            break
        os.close(fd)  # its holder removed this file as it let go: lock the new one
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode("ascii"))
    _HELD[absolute] = 1
    try:
        yield
    finally:
        del _HELD[absolute]
        with contextlib.suppress(FileNotFoundError):
            os.unlink(
                path
            )  # before the unlock: a process waiting on this file sees it gone and opens a new one
        os.close(fd)


@contextlib.contextmanager
def staged_run(out: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a staging directory; on success it replaces ``out`` (the old one is removed only after the move).

    ``out`` is locked meanwhile (:func:`run_lock`). A directory that was empty or absent at the start and holds
    something at the end (filled by another program) is never replaced: the run is kept beside it instead."""
    out = check_destination(out, overwrite)
    with run_lock(out):
        out = check_destination(out, overwrite)  # again, now that no other safevar process can change it
        held_results = out.exists() and any(out.iterdir())
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = make_temp_dir(f".{Path(os.path.abspath(out)).name}.partial-", out.parent)
        try:
            yield stage
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        if out.exists() and any(out.iterdir()) and not held_results and not overwrite:
            kept = out.parent / f"{Path(os.path.abspath(out)).name}.kept-{stage.name.rsplit('-', 1)[-1]}"
            os.replace(stage, kept)
            raise ValueError(f"--out {out} was filled by another program while this run trained; it is left as it "
                             f"is, and this run's results are in {kept}")  # fmt: skip
        old = None
        if out.exists():
            old = make_temp_dir(f".{Path(os.path.abspath(out)).name}.old-", out.parent)
            os.replace(out, old / "run")
        os.replace(stage, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def add_env_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("environment")
    group.add_argument(
        "--env", default=ENV_ID, help=f"Gymnasium id of a discrete environment (default: {ENV_ID})"
    )
    group.add_argument(
        "--layout",
        metavar="FILE|NAME",
        help=f"ASCII map file for safevar/FourRooms-v0 (see README), or a map name: {', '.join(MAPS)}",
    )
    group.add_argument(
        "--slip", type=float, help="FourRooms: probability that a move goes astray (default 0.2)"
    )
    group.add_argument(
        "--slip-mode",
        choices=("action", "neighbour"),
        help="FourRooms: how a move goes astray (default action)",
    )
    group.add_argument(
        "--frozen-std", type=float, help="FourRooms: std of the frozen cells' reward (default 8)"
    )


def env_kwargs_from_args(args: argparse.Namespace) -> dict[str, Any]:
    kwargs: dict[str, Any] = {}
    if args.layout is not None:
        path = Path(args.layout)
        if path.is_file():
            kwargs["layout"] = path.read_text(encoding="utf-8")
        elif args.layout in MAPS:
            kwargs["layout"] = args.layout
        else:
            raise ValueError(f"--layout {path}: no such file, nor a map name ({', '.join(MAPS)})")
    for name in ("slip", "slip_mode", "frozen_std"):
        if getattr(args, name, None) is not None:
            kwargs[name] = getattr(args, name)
    if kwargs and args.env != ENV_ID:
        raise ValueError(f"--layout/--slip/--slip-mode/--frozen-std apply to {ENV_ID}, not to {args.env}")
    return kwargs


def model_from_args(args: argparse.Namespace) -> tuple[TabularModel, dict[str, Any]]:
    kwargs = env_kwargs_from_args(args)
    return make_model(args.env, **kwargs), kwargs


_MODELS: dict[tuple[str, str], TabularModel] = {}


def _model_key(env: str, env_kwargs: dict[str, Any]) -> tuple[str, str]:
    return env, json.dumps(env_kwargs, sort_keys=True)


def model_for(env: str, env_kwargs: dict[str, Any]) -> TabularModel:
    """The environment's tabular model, built once per process (every tabular algorithm's jobs share it)."""
    key = _model_key(env, env_kwargs)
    if key not in _MODELS:
        _MODELS[key] = make_model(env, **env_kwargs)
    return _MODELS[key]


def remember_model(env: str, env_kwargs: dict[str, Any], model: TabularModel) -> None:
    """Make ``model`` the one :func:`model_for` gives for ``(env, env_kwargs)`` (a caller that built it already)."""
    _MODELS[_model_key(env, env_kwargs)] = model


def check_tabular(config: Any, env: str, env_kwargs: dict, options: dict) -> None:
    """The sweep-time check of a tabular algorithm's experiment: test episodes, and an env and map that load."""
    if options["test_episodes"] < 1:
        raise ValueError(f"test_episodes must be >= 1, got {options['test_episodes']}")
    model_for(env or ENV_ID, env_kwargs)  # an unknown env or a bad map fails here


def psi_label(psi: float | tuple[float, ...]) -> str:
    """``psi=0.1``; one value per option: ``psi=0,0.1``."""
    return "psi=" + psi_text(psi)


def psi_slug(psi: float | tuple[float, ...]) -> str:
    """A file-name part: ``psi0p1``; one value per option: ``psi0_0p1``."""
    return "psi" + psi_text(psi).replace(",", "_").replace(".", "p")


def config_record(
    algorithm: str, config: dict, psis: list, env: str, env_kwargs: dict, test_episodes: int
) -> dict:
    """The ``config.json`` of a tabular sweep: ``config`` is one run's config dict, ``psi`` becomes the list run."""
    return {
        "algorithm": algorithm,
        "safevar_version": __version__,
        "env": env,
        "env_kwargs": env_kwargs,
        "config": {**config, "psi": psis},
        "test_episodes": test_episodes,
    }


def learning_summary(returns: np.ndarray, discounted_returns: np.ndarray) -> dict:
    """The paper's statistics of ``[trials, episodes]`` curves over the last 100 episodes."""
    return {
        "mean_return_last100": window_mean(returns),
        "across_trial_std_last100": across_trial_std(returns),
        "mean_discounted_return_last100": window_mean(discounted_returns),
        "across_trial_std_discounted_last100": across_trial_std(discounted_returns),
    }


def exact_summary(models_and_policies, gamma: float) -> dict:
    """Exact mean and std of the start-state return of each trial's final policy, averaged over trials, and the
    per-trial figures (``*_per_trial``, lists).

    A trial whose figure is infinite (gamma = 1 and a policy that may never terminate) counts as NaN.
    """
    means, stds = [], []
    for model, policy in models_and_policies:
        try:
            start = exact.start_return(model, policy, gamma)
            means.append(start.mean)
            stds.append(start.std)
        except ValueError:
            means.append(float("nan"))
            stds.append(float("nan"))
    return {
        "exact_start_return_mean": float(np.mean(means)),
        "exact_start_return_std": float(np.mean(stds)),
        "exact_start_return_mean_per_trial": means,
        "exact_start_return_std_per_trial": stds,
    }


def read_tabular_run(
    out: Path, algorithm: str
) -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, Any]], dict[str, np.ndarray]] | None:
    """A tabular run directory written by ``algorithm`` (``config.json`` and ``returns.npz``), read back:
    ``(record, configs, values, arrays)``, with each point's config dict and the values that tell the points
    apart (psi first, then every other field that varies); None when ``out`` is not such a directory."""
    path = out / "config.json"
    if not path.is_file() or not (out / "returns.npz").is_file():
        return None
    record = read_json(path)
    if not isinstance(record, dict) or record.get("algorithm") != algorithm:
        return None
    try:
        if "points" in record:
            configs = [dict(c) for c in record["points"]]
        else:
            configs = [{**record["config"], "psi": psi} for psi in record["config"]["psi"]]
    except (KeyError, TypeError, ValueError):
        configs = []
    if not configs or any(key not in record for key in ("env", "env_kwargs", "test_episodes")):
        raise ValueError(f"{path} is not the config of a {algorithm} run")
    varying = [k for k in configs[0] if k != "psi" and any(c.get(k) != configs[0][k] for c in configs)]
    values = [{"psi": c["psi"], **{k: c[k] for k in varying}} for c in configs]
    arrays = read_npz(out / "returns.npz")
    if arrays.get("discounted_returns", np.empty(0)).shape[:1] != (len(configs),):
        raise ValueError(f"{out / 'returns.npz'} does not hold the {len(configs)} points of {path}")
    return record, configs, values, arrays


def read_tabular_points(
    out: Path,
    algorithm: str,
    config_cls: type,
    sample: Callable[[TabularModel, dict[str, np.ndarray], int, Any, int], Any],
) -> tuple[str, list] | None:
    """The points of a tabular run directory, for ``safevar report``; None when ``out`` is not one of
    ``algorithm``'s. The directory keeps each trial's curves and final policy, not its test rollouts:
    ``sample(model, arrays, index, config, test_episodes)`` draws them again from point ``index``'s saved final
    policies with the run's seed, which gives the run's own rollouts. They are checked against the test visits the
    run saved; where they differ the point has no rollouts, and the report no within-policy figures."""
    from safevar.config import config_from_dict
    from safevar.runs.algorithms import Point

    found = read_tabular_run(out, algorithm)
    if found is None:
        return None
    record, configs, values, arrays = found
    from safevar.tabular import budget

    model = model_for(record["env"], record["env_kwargs"])
    summary = out / "summary.json"
    entries = read_json(summary).get("runs", []) if summary.is_file() else []
    points = []
    for index, (config_dict, point_values) in enumerate(zip(configs, values, strict=True)):
        config = config_from_dict(config_cls, config_dict)
        rollouts = sample(model, arrays, index, config, record["test_episodes"])
        job = {"result.discounted_returns": arrays["discounted_returns"][index]}
        if budget.budgeted(config) and index < len(entries):  # the budget's exact figures, from the summary
            job.update(budget.report_arrays(entries[index], config))
        if np.array_equal(rollouts.visits, arrays["test_visits"][index]):
            job["rollouts.discounted_returns"] = rollouts.discounted_returns
        points.append(Point(index, config, point_values, [job]))
    return record["env"], points
