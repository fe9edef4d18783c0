"""The deep family: what every deep agent's ``safevar train NAME`` command and sweep description share, written
once. An agent's runner module (``safe_ppo_run``, ``deep_safe_oc_run``) holds one :class:`DeepFamily` that names its
agent module and says only what differs (its psi syntax, its extra job arrays, its summary and figures); the family
gives it the command (``add_arguments``, ``run``: start or ``--resume`` a run of trials per psi in ``--out`` on the
local pool of :mod:`safevar.sweep`), the run directory's ``sweep.json`` and job folders, a job's batch
with resume from its checkpoints, the checks, the reading back for ``safevar report``, and the
:class:`~safevar.runs.algorithms.Algorithm` for the registry.

The agent module (``safevar.deep.safe_ppo``, ``safevar.deep.safe_oc``) provides ``Config``, ``CHECKPOINT_NAME``,
``load_checkpoint(path)``, ``train_batch(configs, run_dirs=, resume=, progress=)``, ``evaluate(ckpt, episodes, ...)``
and ``make_vector_env(config, num_envs)``; it is imported only when a command needs it (torch stays unloaded).

Layout of ``--out DIR``::

    DIR/sweep.json                    the algorithm, the base config, the psi values and the number of trials
    DIR/psi-<psi>/trial-<k>/          one folder per (psi, trial); trial k uses seed + k for every psi
        config.json  metrics.csv  episodes.csv  checkpoint.pt  tensorboard/
    DIR/.jobs/                        each job's state: done.json once finished (see safevar.sweep.jobs)
    DIR/summary.json, DIR/*.png       the agent's summary and figures (its write_outputs)
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import shutil
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any

import numpy as np

from safevar.config import add_config_arguments, config_from_args, config_from_dict, config_to_dict, psi_text
from safevar.io import read_json, write_json
from safevar.maths.budget import budgets as budget_of  # a config's std budgets (empty without one); no torch
from safevar.runs import psi_runs
from safevar.runs.algorithms import LEGACY_SWEEP_ALGORITHM, Algorithm, JobSpec, Point, ReportData
from safevar.runs.psi_runs import SWEEP_FILE, load_trial, merge_point, psi_folder, trial_folder
from safevar.sweep import TRAIN_JOBS_DIR as JOBS_DIR  # the job state; the trials stay in the psi folders

TRIALS_PER_JOB = (
    20  # trials of one psi train in one process as one batch, up to 20 a job (the paper's 20 per psi)
)
SCORE_NOTE = "mean raw return of the last 100 training episodes; std: sample std (ddof=1) across trials"


def _identity(value: Any) -> Any:
    return value


@dataclasses.dataclass(frozen=True)
class DeepFamily:
    """One deep agent, described by what differs from the others.

    - ``name``: the registry name (``safevar train NAME``, ``sweep.json``'s ``"algorithm"``); ``title`` its name in
      messages and help (``"Safe PPO"``).
    - ``agent``: the agent module (see the module docstring); ``checkpoint_format`` its checkpoints' format tag.
    - ``parse_psi`` and ``psi_help``: the ``--psi`` syntax (one number, or one per option); ``distinct(psi)``: two
      psi values with one key are refused (the same folder).
    - ``job_arrays(job, config, configs, paths, length, checkpoints=True)``: the agent's arrays of a finished job
      beyond the steps, score and final score (option usage, test rollouts, ...); with ``checkpoints`` False only
      those its trial folders' CSV files give (a copy of the run without checkpoints).
    - ``write_outputs``, ``report``, ``print_summary``: the summary and figures of a point list, what
      ``safevar report`` reads from a point, the table a train command prints.
    - ``options``: the experiment options of its sweeps, with their defaults; ``risk_knobs``: the config fields
      whose 0 is the risk-neutral baseline of ``safevar report``'s comparisons.
    """

    name: str
    title: str
    agent: str
    checkpoint_format: str
    write_outputs: Callable[..., dict]
    report: Callable[[Point], ReportData]
    print_summary: Callable[[dict[str, Any]], None]
    job_arrays: Callable[..., dict[str, np.ndarray]]
    parse_psi: Callable[[str], Any] = float
    psi_help: str = "psi values (default: 0)"
    distinct: Callable[[Any], Hashable] = _identity
    options: dict[str, Any] = dataclasses.field(default_factory=lambda: {"trials": 1})
    trials_per_job: int = TRIALS_PER_JOB
    risk_knobs: tuple[str, ...] = ("psi",)

    # ------------------------------------------------------------------------------------------ the agent
    def module(self) -> Any:
        return importlib.import_module(self.agent)

    def config_class(self) -> type:
        return self.module().Config

    # ---------------------------------------------------------------------------------------- the command
    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--psi", type=self.parse_psi, nargs="+", default=None, metavar="PSI", help=self.psi_help
        )
        parser.add_argument(
            "--trials",
            type=int,
            default=None,
            help="trials per psi, seeds seed .. seed+trials-1 (default: 1)",
        )
        parser.add_argument(
            "--out",
            type=Path,
            default=Path(f"runs/{self.name}"),
            help=f"run directory (default: runs/{self.name})",
        )
        parser.add_argument(
            "--resume", action="store_true", help="continue the run in --out from its checkpoints"
        )
        parser.add_argument(
            "--workers", type=int, default=None, help="processes at once (default: the number of cores)"
        )
        add_config_arguments(
            parser, self.config_class(), exclude=("psi",), group_title=f"{self.title} config"
        )

    def run(self, args: argparse.Namespace) -> int:
        """Start the run ``args`` describe in ``args.out`` (``--psi``, ``--trials`` and the config flags), or with
        ``--resume`` continue the one there as it was configured; then print its summary. Every config is built
        (and so checked) before anything is written."""
        from safevar import sweep

        config_class = self.config_class()
        out: Path = args.out
        workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
        if workers < 1:
            raise ValueError(f"--workers must be >= 1, got {workers}")
        if args.resume:
            if not (out / SWEEP_FILE).is_file():
                raise FileNotFoundError(f"nothing to resume: no {SWEEP_FILE} in {out}")
            given = [
                f.name for f in dataclasses.fields(config_class) if getattr(args, f.name, None) is not None
            ]
            if given or args.psi is not None or args.trials is not None:
                raise ValueError(
                    "--resume continues the run as it was configured; pass only --out and --workers"
                )
            base, psis, trials = self.read_sweep_file(out)
        else:
            if (out / SWEEP_FILE).exists():
                raise ValueError(
                    f"{out} already holds a run: pass --resume to continue it, or choose another --out"
                )
            psis = list(args.psi) if args.psi is not None else [0.0]
            trials = 1 if args.trials is None else args.trials
            if trials < 1:
                raise ValueError(f"--trials must be >= 1, got {trials}")
            if len({self.distinct(p) for p in psis}) != len(psis):
                raise ValueError("--psi values must be distinct")
            for psi in psis:
                config_from_args(config_class, args, psi=psi)
            base = config_from_args(config_class, args, psi=psis[0])
            self.check(base, base.env, {}, {"trials": trials})  # a bad env fails here
            record = {"algorithm": self.name, "config": config_to_dict(base), "psi": psis, "trials": trials}
            write_json(out / SWEEP_FILE, record)
        jobs = len(psis) * -(-trials // self.trials_per_job)
        summary = sweep.run_here(
            self.experiment_of(base, psis, trials), out, out / JOBS_DIR, workdir_of=self.workdir_of(out),
            workers=min(workers, jobs),
        )  # fmt: skip
        self.print_summary(summary)
        return 0

    # ------------------------------------------------------------------------------------ the run directory
    def read_sweep_file(self, out: Path) -> tuple[Any, list[Any], int]:
        """The base config, psi values and number of trials of the run in ``out`` (its ``sweep.json``)."""
        path = out / SWEEP_FILE
        record = read_json(path)
        recorded = record.get("algorithm", LEGACY_SWEEP_ALGORITHM) if isinstance(record, dict) else None
        if recorded != self.name:
            raise ValueError(f"{path} is not a {self.title} run file (it records algorithm {recorded!r})")
        try:
            base = config_from_dict(self.config_class(), record["config"])
            psis = [tuple(float(v) for v in p) if isinstance(p, list) else float(p) for p in record["psi"]]
            trials = int(record["trials"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{path} is not a {self.title} run file ({exc})") from None
        return base, psis, trials

    def experiment_of(self, base: Any, psis: list[Any], trials: int) -> Any:
        """A train run as a one-experiment sweep (one point per psi)."""
        from safevar import sweep

        return sweep.Experiment(
            self.name, self.name, base.env, {}, {"trials": trials},
            [(config_to_dict(dataclasses.replace(base, psi=psi)), {"psi": psi}) for psi in psis],
        )  # fmt: skip

    def workdir_of(self, out: Path) -> Callable[..., str]:
        return lambda experiment, index, values: str(out / psi_folder(values["psi"]))

    def read_run(self, out: Path) -> tuple[str, list[Point]] | None:
        """The points of a finished train directory, for ``safevar report``; None when ``out`` has no sweep.json."""
        if not (out / SWEEP_FILE).is_file():
            return None
        base, psis, trials = self.read_sweep_file(out)
        experiment = self.experiment_of(base, psis, trials)
        return base.env, psi_runs.collect_run(out, experiment, self.workdir_of, JOBS_DIR, self.read_trials)

    # ------------------------------------------------------------------------------------------- one job
    def run_job(self, job: JobSpec, config: Any, workdir: Path, progress: Any) -> tuple[dict, dict]:
        """The trials ``job.trials`` of one config as one batch (the agent's ``train_batch``): trial k trains with
        seed + k in ``workdir/trial-<k>``. A retry after a crash continues the batch from its checkpoints (a batch
        checkpoints as a whole); a batch killed before every trial had its first checkpoint starts again, which
        gives the same numbers; a finished batch is only read."""
        agent = self.module()
        configs = [dataclasses.replace(config, seed=config.seed + k) for k in job.trials]
        paths = [workdir / trial_folder(k) for k in job.trials]
        checkpoints = [p / agent.CHECKPOINT_NAME for p in paths]
        saved = [agent.load_checkpoint(c) if c.is_file() else None for c in checkpoints]
        resumed: dict[str, int] = {}
        if all(c is not None for c in saved):
            if not all(c["finished"] for c in saved):
                resumed = {str(k): int(c["global_step"]) for k, c in zip(job.trials, saved, strict=True)}
                agent.train_batch(configs, run_dirs=paths, resume=True, progress=bool(progress))
        else:
            # An attempt that died before its first checkpoint: start the batch again. Its CSV files are rewritten
            # whole at each checkpoint; only its TensorBoard events would be doubled. (The folder may also hold
            # the job's own state files, so it is not removed.)
            for path in paths:
                shutil.rmtree(path / "tensorboard", ignore_errors=True)
            agent.train_batch(configs, run_dirs=paths, progress=bool(progress))
        return self.job_result(job, config, paths), ({"resumed_from_step": resumed} if resumed else {})

    def job_result(self, job: JobSpec, config: Any, paths: list[Path], checkpoints: bool = True) -> dict:
        """The arrays of the finished job ``job`` (config ``config``) from its trial folders ``paths``: steps, score
        per iteration and final score per trial, the agent's own arrays (:attr:`job_arrays`) and a budget's; with
        ``checkpoints`` False (the folders of a copy without them) those that need a final checkpoint are left
        out (the test episodes a budget draws, and what the agent's ``job_arrays`` leaves out then)."""
        configs = [dataclasses.replace(config, seed=config.seed + k) for k in job.trials]
        runs = [load_trial(path) for path in paths]
        length = min(len(r["score"]) for r in runs)
        arrays = {
            "steps": runs[0]["steps"][:length],
            "score": np.stack([r["score"][:length] for r in runs]),  # [trials, iterations]
            "final_score": np.array([r["final_score"] for r in runs]),  # [trials]
        }
        arrays.update(self.job_arrays(job, config, configs, paths, length, checkpoints=checkpoints))
        if budget_of(config):  # the multipliers' course, and the test episodes that say whether B was met
            arrays.update(budget_arrays(paths, length))
            if "test_returns" not in arrays and checkpoints:
                agent = self.module()
                ckpts = [agent.load_checkpoint(p / agent.CHECKPOINT_NAME) for p in paths]
                arrays["test_returns"] = np.stack([agent.evaluate(c, BUDGET_TEST_EPISODES) for c in ckpts])
        return arrays

    def read_trials(self, job: JobSpec) -> dict:
        """A finished job's arrays read again from its trial folders alone, for a copy of a run without its job
        records and checkpoints (committed results): :meth:`job_result` without what needs a checkpoint. A
        one-line ValueError when a trial folder lacks its metrics or has not run every iteration."""
        config = config_from_dict(self.config_class(), job.config)
        paths = [Path(job.workdir) / trial_folder(k) for k in job.trials]
        for path in paths:
            if not (path / "metrics.csv").is_file():
                what = "no metrics.csv" if path.is_dir() else "no such trial folder"
                raise ValueError(f"{path}: {what}, and the run has no job records: nothing to report from")
            header, metrics = psi_runs.read_table(path / "metrics.csv")
            done = int(metrics[-1, header.index("iteration")]) if len(metrics) else 0
            if done < config.num_iterations:
                raise ValueError(
                    f"{path}: {done} of {config.num_iterations} iterations, an unfinished trial (and the run "
                    "has no job records)"
                )
        return self.job_result(job, config, paths, checkpoints=False)

    def check(self, config: Any, env: str, env_kwargs: dict, options: dict) -> None:
        """Beyond the config's own checks: no env_kwargs, trials >= 1, test_episodes >= 0, and the environment
        exists and suits the agent (made once per id and process)."""
        if env_kwargs:
            raise ValueError(f"{self.name} takes no env_kwargs (the environment is a Gymnasium id)")
        if options["trials"] < 1:
            raise ValueError(f"trials must be >= 1, got {options['trials']}")
        if options.get("test_episodes", 0) < 0:
            raise ValueError(f"test_episodes must be >= 0, got {options['test_episodes']}")
        key = (self.agent, config.env)
        if key not in _CHECKED_ENVS:  # a bad env (or one of the wrong action space) fails here
            self.module().make_vector_env(dataclasses.replace(config, async_envs=False), num_envs=1).close()
            _CHECKED_ENVS.add(key)

    def algorithm(self) -> Algorithm:
        """The family's description of the agent to the sweep layer (its runner module's ``ALGORITHM``)."""
        return Algorithm(
            name=self.name, config_class=self.config_class, run_job=self.run_job,
            write_outputs=self.write_outputs, report=self.report, options=dict(self.options), check=self.check,
            trials_per_job=self.trials_per_job, read_run=self.read_run,
            checkpoint_format=self.checkpoint_format, agent=self.agent, risk_knobs=self.risk_knobs,
        )  # fmt: skip


_CHECKED_ENVS: set[tuple[str, str]] = set()


# ------------------------------------------------------------------------------------------------ the budget
BUDGET_TEST_EPISODES = (
    100  # a budgeted job's test episodes per trial (test_episodes, where set, takes their place)
)


def budget_arrays(paths: list[Path], length: int) -> dict[str, np.ndarray]:
    """A budgeted job's ``psi_trace`` and ``return_std_trace`` ``[trials, iterations, C]`` and ``psi_capped
    [trials]``, from each trial's metrics.csv (the columns of :func:`safevar.deep.budget.metric_names`)."""
    psi, spread, capped = [], [], []
    for path in paths:
        header, rows = psi_runs.read_table(path / "metrics.csv")
        columns = [i for i, name in enumerate(header) if name == "psi" or name.startswith("psi_option_")]
        stds = [
            i for i, name in enumerate(header) if name == "return_std" or name.startswith("return_std_option")
        ]
        flags = [i for i, name in enumerate(header) if name.startswith("psi_capped")]
        psi.append(rows[:length, columns])
        spread.append(rows[:length, stds])
        capped.append(bool(rows[:, flags].any()) if rows.size else False)
    return {"psi_trace": np.stack(psi), "return_std_trace": np.stack(spread), "psi_capped": np.array(capped)}


def budget_data(point: Point) -> Any:
    """The :class:`~safevar.runs.algorithms.BudgetData` of a budgeted point (None without a budget): each trial's
    within-policy std of its test episodes against B; with one budget per option, the running estimate of each
    option's spread at the end (the test episodes do not record the returns after each initiation)."""
    from safevar.maths.budget import DEEP_TOLERANCE
    from safevar.runs.algorithms import BudgetData

    budgets = budget_of(point.config)
    if not budgets or "psi_trace" not in point.arrays[0]:
        return None
    psi = np.concatenate([a["psi_trace"][:, -1] for a in point.arrays])
    estimate = np.concatenate([a["return_std_trace"][:, -1] for a in point.arrays])
    capped = np.concatenate([a["psi_capped"] for a in point.arrays])
    if len(budgets) == 1 and "test_returns" in point.arrays[0]:
        returns = np.concatenate([a["test_returns"] for a in point.arrays])
        measured = np.std(returns, axis=1, ddof=1)[:, None]
        measure = f"std of the {returns.shape[1]} test episodes of the final policy (ddof 1)"
    else:
        measured = estimate
        measure = "running std of the training returns after each option's initiations, at the end (estimate)"
    return BudgetData(np.array(budgets), measured, measure, DEEP_TOLERANCE, psi, capped)


def budget_fields(point: Point) -> dict[str, Any]:
    """The budget's ``summary.json`` fields of a point (empty without one): the share of trials whose final policy
    meets B (and 1.1 B), with Wilson 95% intervals, how that was measured, each trial's final psi and spread
    estimate, and how many trials' multipliers reached psi_max."""
    from safevar.maths.budget import wilson_interval

    data = budget_data(point)
    if data is None:
        return {}
    n = data.measured.shape[0]
    met = int(np.all(data.measured <= data.budget, axis=1).sum())
    within = int(np.all(data.measured <= data.tolerance * data.budget, axis=1).sum())
    budgets = data.budget.tolist()
    estimate = np.concatenate([a["return_std_trace"][:, -1] for a in point.arrays])
    return {
        "std_budget": budgets[0] if len(budgets) == 1 else budgets,
        "budget_measure": data.measure,
        "budget_measured_std_per_trial": data.measured[:, 0].tolist()
        if len(budgets) == 1
        else data.measured.tolist(),
        "budget_met_share": met / n,
        "budget_met_interval": list(wilson_interval(met, n)),
        f"budget_within_{round(100 * (data.tolerance - 1))}pct_share": within / n,
        f"budget_within_{round(100 * (data.tolerance - 1))}pct_interval": list(wilson_interval(within, n)),
        "psi_final_per_trial": data.psi_final[:, 0].tolist()
        if data.psi_final.shape[1] == 1
        else data.psi_final.tolist(),
        "psi_final_mean": float(data.psi_final.mean()),
        "psi_at_cap_trials": int(data.capped.sum()),
        "return_std_estimate_final_per_trial": estimate[:, 0].tolist()
        if len(budgets) == 1
        else estimate.tolist(),
    }


def draw_budgets(out: Path, points: list[Point], labels: list[str], agent: str, env_id: str) -> None:
    """``budget.png``: for every budgeted point, each trial's psi and running std of its episode returns against
    B over training (one row per point and constraint); nothing without a budget."""
    from safevar.analysis.budget_plots import budget_traces
    from safevar.io import save_figure

    rows = [(p, label, c) for p, label in zip(points, labels, strict=True) if "psi_trace" in p.arrays[0]
            for c in range(len(budget_of(p.config)))]  # fmt: skip
    if not rows:
        return
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 4.2 * len(rows)), squeeze=False)
    for row, (point, label, c) in zip(axes, rows, strict=True):
        steps, _, _ = merge_point(point)
        length = steps.size
        psi = np.concatenate([a["psi_trace"][:, :length, c] for a in point.arrays])
        spread = np.concatenate([a["return_std_trace"][:, :length, c] for a in point.arrays])
        budgets = budget_of(point.config)
        which = f", option {c}" if len(budgets) > 1 else ""
        budget_traces(psi, spread, budgets[c], axes=row, x=steps, x_label="environment steps",
                      std_label="running std of the episode return" if len(budgets) == 1 else
                      "running std of the return after an initiation",
                      title=f"{agent} on {env_id}, std budget {budgets[c]:g}{which} ({label})")  # fmt: skip
    save_figure(fig, out / "budget.png", dpi=100)


def print_budgets(summary: dict[str, Any]) -> None:
    """One line per budgeted point of a deep summary: the share of trials that meet B by their test episodes."""
    for row in summary.get("psi", []):
        if row.get("std_budget") is None:
            continue
        low, high = row["budget_met_interval"]
        within = next(k for k in row if k.startswith("budget_within_") and k.endswith("_share"))
        print(
            f"std budget {psi_text(row['std_budget'])}: {row['budget_met_share']:.0%} of "
            f"{row['trials']} trials meet it (95% interval {low:.0%}-{high:.0%}), {row[within]:.0%} within "
            f"{within.split('_')[2].replace('pct', '%')} of it; final psi {row['psi_final_mean']:.3g} on average, "
            f"{row['psi_at_cap_trials']} trials at psi_max ({row['budget_measure']})"
        )


# ----------------------------------------------------------------------------------------- summary and figures
def score_entry(point: Point) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Steps, scores ``[trials, iterations]`` and the summary entry every deep agent writes for a point: psi,
    trials, steps, the final score's mean and across-trial std (ddof 1), the across-trial std averaged over
    training, and each trial's final score."""
    from safevar.analysis.risk import std_across_trials

    steps, scores, finals = merge_point(point)
    trials, length = scores.shape
    band = std_across_trials(scores) if trials > 1 else np.full(length, np.nan)
    valid = np.isfinite(band)
    psi = point.config.psi
    entry = {
        "psi": list(psi) if isinstance(psi, tuple) else psi,
        "trials": trials,
        "steps": int(steps[-1]) if length else 0,
        "final_score_mean": float(np.mean(finals)),
        "final_score_std": std_across_trials(finals),
        "averaged_across_trial_std": float(np.mean(band[valid])) if valid.any() else float("nan"),
        "final_scores": finals.tolist(),
    }
    return steps, scores, entry


def score_report(point: Point) -> ReportData:
    """The score per iteration; final: each trial's final score (mean return of its last 100 episodes); the test
    rollouts' returns where the job has them (``test_returns``), and FrozenPointMass's frozen share per trial."""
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
                      rollouts=rollouts, per_trial=per_trial, budget=budget_data(point))  # fmt: skip


SAFE_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def psi_colour(psi: Any, psis: list[Any]) -> str:
    """Black for the baseline psi = 0, as in the paper's Fig. 3; red first for the safe runs (labels of other
    grids take the colours in order)."""
    if isinstance(psi, str):
        return SAFE_COLOURS[psis.index(psi) % len(SAFE_COLOURS)]
    safe = [p for p in psis if p != 0]
    return "black" if psi == 0 else SAFE_COLOURS[safe.index(psi) % len(SAFE_COLOURS)]


def score_axes(
    curves: dict[Any, tuple[np.ndarray, np.ndarray]],
    env_id: str = "",
    ax: Any = None,
    agent: str = "Safe PPO",
) -> Any:
    """Mean score vs steps per psi (or label) with a +-1 across-trial std band (the paper's Fig. 3)."""
    import matplotlib.pyplot as plt

    from safevar.analysis.risk import std_across_trials

    if ax is None:
        _, ax = plt.subplots(figsize=(7, 4.2))
    for psi, (steps, scores) in curves.items():
        colour = psi_colour(psi, list(curves))
        mean = scores.mean(axis=0)  # NaN until every trial has finished an episode
        name = psi if isinstance(psi, str) else f"psi = {psi:g}"
        ax.plot(steps, mean, color=colour, label=f"{name} ({scores.shape[0]} trials)")
        if scores.shape[0] > 1:
            std = std_across_trials(scores)
            ax.fill_between(steps, mean - std, mean + std, color=colour, alpha=0.2, linewidth=0)
    ax.set_title(f"{agent}{' on ' + env_id if env_id else ''}: score, mean \u00b11 std across trials")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("score (mean return of last 100 episodes)")
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    return ax


def std_axes(
    per_psi: list[dict[str, Any]], env_id: str = "", ax: Any = None, labels: list[str] | None = None
) -> Any:
    """Bar chart of the across-trial std of the score, averaged over training, per psi (or per ``labels``)."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(4.5, 3.5) if labels is None else (1.6 * len(labels) + 2, 3.5))
    values = [row["averaged_across_trial_std"] for row in per_psi]
    if labels is None:
        colours = [psi_colour(row["psi"], [r["psi"] for r in per_psi]) for row in per_psi]
        labels = [f"psi = {row['psi']:g}" for row in per_psi]
    else:
        colours = [psi_colour(label, labels) for label in labels]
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
