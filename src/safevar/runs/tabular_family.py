"""The tabular family: what the tabular agents' ``safevar train NAME`` commands and sweep descriptions share, written
once. An agent's runner module (``safe_ac_run``, ``safe_oc_run``) holds one :class:`TabularFamily` that names its
agent module (:mod:`safevar.tabular.safe_ac`, :mod:`safevar.tabular.safe_oc`) and says only what differs: its psi
syntax, how its test rollouts are drawn, its ``returns.npz`` arrays, its summary entry and its figures. The family
gives it the command (``add_arguments``, ``run``: one batch of trials per psi, in this process, into a staged run
directory), a job (all the trials of one config in one compiled call, then the test rollouts), the run directory's
``config.json``, ``returns.npz``, ``summary.json`` and frontier figure, the reading back for ``safevar report``, and
the :class:`~safevar.runs.algorithms.Algorithm` for the registry.

Files in ``DIR/`` (every tabular agent):

- ``config.json``: the algorithm, its config (``psi`` as the list of values run), the environment and its kwargs.
- ``returns.npz``: ``psi``, the per-episode arrays ``[P, trials, episodes]``, the final tables of each trial and
  the test phase's ``test_visits [P, trials, S]`` (the agent's :attr:`TabularFamily.returns_arrays`).
- ``summary.json``: ``{"algorithm", "env", "runs": [...]}``, one entry per psi (the agent's ``summarise``).
- ``frontier.png``: the exact risk frontier with every trial's final policy as a point, per psi
  (:mod:`safevar.runs.frontier_report`, which also adds ``frontier_distance`` to each summary entry).
- the agent's figures (its ``draw_figures``).
- with a std budget (``std_budget``, :mod:`safevar.tabular.budget`) on any point: ``returns.npz`` also holds
  ``std_budget [P]`` (0: none), ``psi_trace`` and ``return_std_trace`` ``[P, trials, episodes]``; ``budget.png``
  draws them per trial against B; each budgeted summary entry has the share of trials that meet B (exactly, with a
  Wilson interval) and ``budget_frontier_gap``; a budget below the map's frontier is refused before training.
- with one budget per option (Safe OC, ``std_budget = (B_0, ..)``) on any point: ``returns.npz`` also holds
  ``option_std_budget [P, W]`` (0: none; ``std_budget`` is NaN for such a point), ``option_psi_trace`` and
  ``option_std_trace`` ``[P, trials, episodes, W]``; ``budget.png`` has a row per option.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from safevar.analysis.metrics import last_window
from safevar.config import add_config_arguments, config_from_args, config_to_dict
from safevar.envs.model import TabularModel
from safevar.io import save_figure, write_json, write_npz
from safevar.runs.algorithms import Algorithm, JobSpec, Point, ReportData, pack, unpack
from safevar.runs.frontier_report import add_frontier
from safevar.runs.rundir import (
    add_env_arguments,
    check_tabular,
    config_record,
    model_for,
    model_from_args,
    psi_label,
    read_tabular_points,
    remember_model,
    staged_run,
)
from safevar.tabular import budget
from safevar.tabular.presets import PRESETS, preset_overrides
from safevar.tabular.rollouts import Rollouts

TEST_EPISODES = 100  # test trajectories per trial, sampled from its final policy


@dataclasses.dataclass(frozen=True)
class TabularFamily:
    """One tabular agent, described by what differs from the others.

    - ``name``: the registry name; ``title`` its name in help texts (``"Safe AC"``); ``agent``: its module, with
      ``Config``, ``Result``, ``DEFAULT_ENV`` and ``train(config, model, progress=)``.
    - ``paper_psis``: the default ``--psi`` values; ``parse_psi(text)`` reads one (a number, or one per option),
      ``psi_type`` is argparse's ``type`` for the flag (None: read by ``parse_psi`` in :meth:`run`).
    - ``hooks``: the agent's runner module, which defines what differs:

      - ``sample(model, result, config, episodes) -> Rollouts``: a job's test rollouts of its trials' final
        policies; ``resample(model, arrays, index, config, episodes) -> Rollouts``: the same drawn again from point
        ``index`` of a run directory's ``returns.npz`` (for ``safevar report``);
      - ``returns_arrays(configs, results) -> dict``: the arrays of ``returns.npz``, in order;
      - ``summarise(result, rollouts) -> dict``: one ``summary.json`` entry; ``draw_figures(out, model, results,
        labels)``; ``print_summary(summary, out, file=None)``.
    - ``presets``: the agent whose named settings ``--preset`` offers, when not its own (a variant's).
    """

    name: str
    title: str
    agent: Any
    paper_psis: tuple[Any, ...]
    parse_psi: Callable[[Any], Any]
    psi_type: Callable[[str], Any] | None
    psi_help: str
    hooks: Any
    presets: str = (
        ""  # whose named settings --preset offers (safevar.tabular.presets.PRESETS); "" for its own
    )

    @property
    def preset_family(self) -> str:
        return self.presets or self.name

    # ---------------------------------------------------------------------------------------- the command
    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--psi", type=self.psi_type, nargs="+", default=list(self.paper_psis), help=self.psi_help
        )
        parser.add_argument(
            "--out", default=f"runs/{self.name}", help=f"run directory (default runs/{self.name})"
        )
        parser.add_argument(
            "--overwrite", action="store_true", help="replace a run directory that holds results"
        )
        parser.add_argument(
            "--test-episodes", type=int, default=TEST_EPISODES, help="test trajectories per trial"
        )
        parser.add_argument("--quiet", action="store_true", help="no progress bars")
        parser.add_argument(
            "--preset",
            default="paper",
            help=f"named setting: {', '.join(PRESETS[self.preset_family])} (default paper; flags override it)",
        )
        add_env_arguments(parser)
        add_config_arguments(parser, self.agent.Config, exclude=("psi",), group_title=f"{self.title} config")

    def run(self, args: argparse.Namespace) -> int:
        psis = [self.parse_psi(p) for p in args.psi]
        config_class = self.agent.Config
        given = {**vars(args), "psi": psis[0]}
        preset = preset_overrides(self.preset_family, args.preset, config_class, given)
        base = config_from_args(config_class, args, exclude=("psi",), psi=psis[0], **preset)
        configs = [dataclasses.replace(base, psi=p) for p in psis]  # validates every psi before any work
        if args.test_episodes < 1:
            raise ValueError(f"--test-episodes must be >= 1, got {args.test_episodes}")
        model, env_kwargs = model_from_args(args)
        for config in configs:  # an unreachable std budget is refused before any training
            budget.check_feasible(config, model)
        summary = self.run_sweep(
            configs, model, Path(args.out), env=args.env, env_kwargs=env_kwargs, overwrite=args.overwrite,
            test_episodes=args.test_episodes, progress=not args.quiet,
        )  # fmt: skip
        self.hooks.print_summary(summary, Path(args.out))
        print_budgets(summary)
        return 0

    def run_sweep(
        self,
        configs: list[Any],
        model: TabularModel,
        out: Path,
        *,
        env: str | None = None,
        env_kwargs: dict[str, Any] | None = None,
        overwrite: bool = False,
        test_episodes: int = TEST_EPISODES,
        progress: bool = True,
    ) -> dict:
        """Train every config (one job each, in this process), measure, and write the run directory (staged
        beside ``out`` and moved into place when finished); returns the summary."""
        from safevar import sweep

        env = env or self.agent.DEFAULT_ENV
        env_kwargs = env_kwargs or {}
        remember_model(env, env_kwargs, model)
        experiment = sweep.Experiment(
            self.name, self.name, env, env_kwargs, {"test_episodes": test_episodes},
            [(config_to_dict(c), {"psi": config_to_dict(c)["psi"]}) for c in configs],
        )  # fmt: skip
        with staged_run(out, overwrite) as stage:
            summary = sweep.run_here(experiment, stage, stage / sweep.TRAIN_JOBS_DIR, progress=progress)
            shutil.rmtree(stage / sweep.TRAIN_JOBS_DIR)
        return summary

    # ------------------------------------------------------------------------------------------- one job
    def run_job(self, job: JobSpec, config: Any, workdir: Path, progress: Any) -> tuple[dict, dict]:
        """One job: all the trials of one config in one compiled batch, then the test rollouts of every trial."""
        model = model_for(job.env, job.env_kwargs)
        result = self.agent.train(config, model, progress=bool(progress))
        rollouts = self.hooks.sample(model, result, config, job.options["test_episodes"])
        arrays = {
            **pack(result, "result."),
            **pack(rollouts, "rollouts."),
            "seconds": np.array(result.seconds),
        }
        if budget.budgeted(config):  # what safevar report's budget table reads: each trial's exact std vs B
            arrays.update(budget.report_arrays(self.hooks.summarise(result, rollouts), config))
        return arrays, {}

    def load_point(self, point: Point, model: TabularModel) -> tuple[Any, Rollouts]:
        """The ``(Result, Rollouts)`` of a finished point, rebuilt from its job's arrays."""
        arrays = point.arrays[0]
        if "result.option_psi_trace" not in arrays and "options" in {
            f.name for f in dataclasses.fields(point.config)
        }:
            # a Safe OC job written before per-option budgets: its options' traces are unknown (NaN), one slot
            trials, options = arrays["result.returns"].shape[0], point.config.options
            unknown = np.full((trials, 1, options), np.nan)
            arrays = {**arrays, "result.option_psi_trace": unknown, "result.option_std_trace": unknown}
        result = unpack(self.agent.Result, arrays, "result.", config=point.config, seed=point.config.seed,
                        seconds=float(arrays["seconds"]), model=model)  # fmt: skip
        return result, unpack(Rollouts, arrays, "rollouts.")

    # ------------------------------------------------------------------------------------ the run directory
    def write_outputs(
        self, out: Path, env: str, env_kwargs: dict, options: dict, points: list[Point], timing: bool
    ) -> dict:
        """config.json, returns.npz and the figures of finished points; returns the summary (``summary.json``)."""
        env = env or self.agent.DEFAULT_ENV
        model = model_for(env, env_kwargs)
        configs = [p.config for p in points]
        record = config_record(
            self.name, config_to_dict(configs[0]), [config_to_dict(c)["psi"] for c in configs], env, env_kwargs,
            options["test_episodes"],
        )  # fmt: skip
        if any(set(p.values) - {"psi"} for p in points):
            record["points"] = [config_to_dict(c) for c in configs]
        write_json(out / "config.json", record)
        results = [self.load_point(p, model) for p in points]
        runs = [self.hooks.summarise(result, rollouts) for result, rollouts in results]
        arrays = self.hooks.returns_arrays(configs, results)
        if any(budget.budgeted(c) for c in configs):  # the multipliers' course, where a budget moved them
            arrays["std_budget"] = np.array([c.std_budget or 0.0 for c in configs], dtype=float)
            arrays["psi_trace"] = np.stack([r.psi_trace for r, _ in results])
            arrays["return_std_trace"] = np.stack([r.return_std_trace for r, _ in results])
        if any(budget.budgeted(c) and budget.per_option(c) for c in configs):  # each option's psi_w, estimate
            per_point = [np.nan if budget.per_option(c) else c.std_budget or 0.0 for c in configs]
            arrays["std_budget"] = np.array(per_point, dtype=float)
            arrays["option_std_budget"] = np.stack([budget.option_budgets(c, c.options) for c in configs])
            arrays["option_psi_trace"] = np.stack([r.option_psi_trace for r, _ in results])
            arrays["option_std_trace"] = np.stack([r.option_std_trace for r, _ in results])
        write_npz(out / "returns.npz", **arrays)
        labels = point_labels(points)
        legend = [psi_label(c.psi) for c in configs] if labels is None else [label for label, _ in labels]
        add_frontier(out, model, [c.gamma for c in configs], runs, legend)
        self.hooks.draw_figures(out, model, results, labels)
        draw_budgets(out, self.title, results, legend)
        return {"algorithm": self.name, "env": env, "runs": runs}

    def read_run(self, out: Path) -> tuple[str, list[Point]] | None:
        """The points of a ``train`` (or ``reproduce``) directory of this agent, for ``safevar report``; None when
        ``out`` is not one (:func:`safevar.runs.rundir.read_tabular_points`)."""
        return read_tabular_points(out, self.name, self.agent.Config, self.hooks.resample)

    def algorithm(self) -> Algorithm:
        """The family's description of the agent to the sweep layer (its runner module's ``ALGORITHM``)."""
        return Algorithm(
            name=self.name, config_class=lambda: self.agent.Config, run_job=self.run_job,
            write_outputs=self.write_outputs, report=report_data, options={"test_episodes": TEST_EPISODES},
            check=check_with_budget, default_env=self.agent.DEFAULT_ENV, read_run=self.read_run,
        )  # fmt: skip


def _report_budget(arrays: dict) -> Any:
    from safevar.runs.algorithms import BudgetData

    if "budget.budget" not in arrays:
        return None
    budgets, measured = arrays["budget.budget"], arrays["budget.measured"]
    if budgets.size > 1:  # per option: only the options with a budget count
        keep = budgets > 0
        budgets, measured = budgets[keep], measured[:, keep]
    return BudgetData(budgets, measured, "exact std of the final policy's discounted return (G)"
                      + (" after each option's initiations" if arrays["budget.budget"].size > 1 else ""),
                      budget.TOLERANCE, arrays["budget.psi_final"], arrays["budget.capped"])  # fmt: skip


def report_data(point: Point) -> ReportData:
    """Discounted return per episode; final score: the mean over the last 100 episodes of each trial; the test
    rollouts' discounted returns where the point has them."""
    arrays = point.arrays[0]
    curves = arrays["result.discounted_returns"]
    return ReportData(curves=curves, final=last_window(curves).mean(axis=1), x=np.arange(1, curves.shape[1] + 1),
                      x_label="episode", y_label="discounted return", spread=last_window(curves),
                      rollouts=arrays.get("rollouts.discounted_returns"),
                      budget=_report_budget(arrays))  # fmt: skip


def point_labels(points: list[Point]) -> list[tuple[str, str]] | None:
    """Labels and file-name slugs of points that differ in more than psi (None: psi alone tells them apart)."""
    from safevar.sweep import slug

    if all(set(p.values) <= {"psi"} for p in points) and len({p.config.psi for p in points}) == len(points):
        return None
    return [(", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.values.items()),
             slug(p.values)) for p in points]  # fmt: skip


def check_with_budget(config: Any, env: str, env_kwargs: dict, options: dict) -> None:
    """The sweep-time check: :func:`~safevar.runs.rundir.check_tabular`, then a std budget that the map's
    exact frontier reaches (:func:`safevar.tabular.budget.check_feasible`)."""
    from safevar.envs import ENV_ID

    check_tabular(config, env, env_kwargs, options)
    if budget.budgeted(config):
        budget.check_feasible(config, model_for(env or ENV_ID, env_kwargs))


def draw_budgets(out: Path, title: str, results: list, legend: list[str]) -> None:
    """``budget.png``: for every point with a std budget, each trial's psi and running std against B."""
    pairs = zip(results, legend, strict=True)
    budgeted = [(r, label) for (r, _), label in pairs if budget.budgeted(r.config)]
    if not budgeted:
        return
    import matplotlib.pyplot as plt

    from safevar.analysis.budget_plots import budget_traces

    rows = []  # (psi [trials, episodes], std estimate, B, title, what the estimate is of), one per budget
    for result, label in budgeted:
        config = result.config
        if not budget.per_option(config):
            rows.append((result.psi_trace, result.return_std_trace, config.std_budget,
                         f"{title}, std budget {config.std_budget:g} ({label})", "running std of G"))  # fmt: skip
            continue
        for w, b in enumerate(config.std_budget):  # each option's multiplier against its own budget
            rows.append((result.option_psi_trace[..., w], result.option_std_trace[..., w], b,
                         f"{title}, option {w}, std budget {b:g} ({label})",
                         f"running std after option {w}'s initiations"))  # fmt: skip
    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 4.2 * len(rows)), squeeze=False)
    for row, (psi, spread, b, row_title, std_label) in zip(axes, rows, strict=True):
        smoothing = max(1, psi.shape[1] // 500)
        budget_traces(psi, spread, b, axes=row, title=row_title, smoothing=smoothing)
        row[1].set_ylabel(std_label)
    fig.tight_layout()
    save_figure(fig, out / "budget.png")


def print_budgets(summary: dict, file=None) -> None:
    """One line per point with a std budget: the share of trials whose final policy meets it, exactly."""
    import sys

    file = sys.stdout if file is None else file
    for run in summary["runs"]:
        if run.get("std_budget") is None:
            continue
        if isinstance(run["std_budget"], list):
            print_option_budgets(run, file)
            continue
        low, high = run["budget_met_interval"]
        gap = run.get("budget_frontier_gap")
        gap_text = "" if gap is None else f"; frontier mean at B minus the mean: {gap:.2f}"
        print(
            f"std budget {run['std_budget']:g}: {run['budget_met_share']:.0%} of {run['trials']} trials meet it "
            f"exactly (95% interval {low:.0%}-{high:.0%}), {run['budget_within_5pct_share']:.0%} within 1.05 B; "
            f"final psi {run['psi_final_mean']:.4g} on average, {run['psi_at_cap_trials']} at psi_max{gap_text}",
            file=file,
        )


def print_option_budgets(run: dict, file) -> None:
    """One line per point with a budget per option: the share of trials where every option meets its budget, and
    each option's share, by the exact std of the return after its initiations."""
    budgets = run["std_budget"]
    low, high = run["budget_met_interval"]
    each = ", ".join(
        f"option {w} (B {b:g}) {share:.0%}" for w, (b, share) in enumerate(zip(budgets, run["option_budget_met_share"],
                                                                              strict=True)) if share is not None
    )  # fmt: skip
    psi = ",".join(f"{p:.3g}" for p in run["psi_final_mean_per_option"])
    print(
        f"std budget per option {','.join(f'{b:g}' for b in budgets)}: {run['budget_met_share']:.0%} of "
        f"{run['trials']} trials meet every option's exactly (95% interval {low:.0%}-{high:.0%}); {each}; final psi "
        f"per option {psi} on average, {run['psi_at_cap_trials']} trials at psi_max",
        file=file,
    )
