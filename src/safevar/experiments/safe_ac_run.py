"""``safevar train safe-ac``: one batch of trials per psi, written to a run directory.

Files in ``DIR/``:
- ``config.json``: the algorithm, its config (``psi`` as the list of values run), the environment and its kwargs.
- ``returns.npz``: ``psi [P]``, ``returns``, ``discounted_returns``, ``episode_lengths``, ``frozen_steps``
  ``[P, trials, episodes]``, and the final tables ``q``, ``sigma``, ``policy`` ``[P, trials, S, A]``.
- ``summary.json``: ``{"runs": [...]}``, one entry per psi (fields in :func:`summarise`).
- ``learning_curves.png`` (Fig. 1a), ``policy_<psi>.png`` for psi = 0 and the largest psi (Fig. 1b, 1c),
  ``visitation_<psi>.png`` for every psi.
- ``frontier.png``: the exact risk frontier with every trial's final policy as a point, per psi
  (:mod:`safevar.experiments.frontier_report`, which also adds ``frontier_distance`` to each summary entry).
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from safevar.analysis.metrics import last_window, window_mean
from safevar.config import add_config_arguments, config_from_args, config_to_dict
from safevar.envs.model import TabularModel
from safevar.experiments.algorithms import Algorithm, JobSpec, Point, ReportData, pack, unpack
from safevar.experiments.frontier_report import add_frontier
from safevar.experiments.rundir import (
    add_env_arguments,
    check_tabular,
    config_record,
    exact_summary,
    learning_summary,
    model_for,
    model_from_args,
    psi_label,
    psi_slug,
    read_tabular_points,
    remember_model,
    staged_run,
)
from safevar.io import save_figure, write_json, write_npz
from safevar.tabular import safe_ac
from safevar.tabular.presets import PRESETS, preset_overrides
from safevar.tabular.rollouts import Rollouts, sample_rollouts

PAPER_PSIS = (0.0, 0.05, 0.1)
TEST_EPISODES = 100


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--psi",
        type=float,
        nargs="+",
        default=list(PAPER_PSIS),
        help="psi values, one batch each (default 0 0.05 0.1)",
    )
    parser.add_argument("--out", default="runs/safe-ac", help="run directory (default runs/safe-ac)")
    parser.add_argument("--overwrite", action="store_true", help="replace a run directory that holds results")
    parser.add_argument(
        "--test-episodes", type=int, default=TEST_EPISODES, help="test trajectories per trial"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument(
        "--preset",
        default="paper",
        help=f"named setting: {', '.join(PRESETS['safe-ac'])} (default paper; flags override it)",
    )
    add_env_arguments(parser)
    add_config_arguments(parser, safe_ac.Config, exclude=("psi",), group_title="Safe AC config")


def run(args: argparse.Namespace) -> int:
    preset = preset_overrides("safe-ac", args.preset, safe_ac.Config, vars(args))
    base = config_from_args(safe_ac.Config, args, exclude=("psi",), **preset)
    configs = [
        dataclasses.replace(base, psi=float(p)) for p in args.psi
    ]  # validates every psi before any work
    if args.test_episodes < 1:
        raise ValueError(f"--test-episodes must be >= 1, got {args.test_episodes}")
    model, env_kwargs = model_from_args(args)
    summary = run_sweep(
        configs, model, Path(args.out), env=args.env, env_kwargs=env_kwargs, overwrite=args.overwrite,
        test_episodes=args.test_episodes, progress=not args.quiet,
    )  # fmt: skip
    print_summary(summary, Path(args.out))
    return 0


def run_sweep(
    configs: list[safe_ac.Config],
    model: TabularModel,
    out: Path,
    *,
    env: str = safe_ac.DEFAULT_ENV,
    env_kwargs: dict[str, Any] | None = None,
    overwrite: bool = False,
    test_episodes: int = TEST_EPISODES,
    progress: bool = True,
) -> dict:
    """Train every config (one job each, in this process), measure, and write the run directory; returns the
    summary."""
    from safevar.experiments import sweep

    env_kwargs = env_kwargs or {}
    remember_model(env, env_kwargs, model)
    experiment = sweep.Experiment(
        "safe-ac", "safe-ac", env, env_kwargs, {"test_episodes": test_episodes},
        [(config_to_dict(c), {"psi": c.psi}) for c in configs],
    )  # fmt: skip
    with staged_run(out, overwrite) as stage:
        summary = sweep.run_here(experiment, stage, stage / ".jobs", progress=progress)
        shutil.rmtree(stage / ".jobs")
    return summary


# ------------------------------------------------------------------------------- the algorithm, for the sweeps


def run_job(job: JobSpec, config: safe_ac.Config, workdir: Path, progress: Any) -> tuple[dict, dict]:
    """One job: all the trials of one config in one compiled batch, then the test rollouts of every trial."""
    model = model_for(job.env, job.env_kwargs)
    result = safe_ac.train(config, model, progress=bool(progress))
    rollouts = sample_rollouts(
        model,
        result.policy,
        job.options["test_episodes"],
        seed=config.seed,
        gamma=config.gamma,
        max_steps=config.max_steps,
    )
    arrays = {**pack(result, "result."), **pack(rollouts, "rollouts."), "seconds": np.array(result.seconds)}
    return arrays, {}


def load_point(point: Point, model: TabularModel) -> tuple[safe_ac.Result, Rollouts]:
    """The ``(Result, Rollouts)`` of a finished point, rebuilt from its job's arrays."""
    arrays = point.arrays[0]
    result = unpack(safe_ac.Result, arrays, "result.", config=point.config, seed=point.config.seed,
                    seconds=float(arrays["seconds"]), model=model)  # fmt: skip
    return result, unpack(Rollouts, arrays, "rollouts.")


def point_labels(points: list[Point]) -> list[tuple[str, str]] | None:
    """Labels and file-name slugs of points that differ in more than psi (None: psi alone tells them apart)."""
    from safevar.experiments.sweep import slug

    if all(set(p.values) <= {"psi"} for p in points) and len({p.config.psi for p in points}) == len(points):
        return None
    return [(", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.values.items()),
             slug(p.values)) for p in points]  # fmt: skip


def frontier_labels(points: list[Point], labels: list[tuple[str, str]] | None) -> list[str]:
    """The legend entry of each point in ``frontier.png``."""
    return [psi_label(p.config.psi) for p in points] if labels is None else [label for label, _ in labels]


def write_outputs(
    out: Path, env: str, env_kwargs: dict, options: dict, points: list[Point], timing: bool
) -> dict:
    """config.json, returns.npz and the figures of finished points; returns the summary (``summary.json``)."""
    env = env or safe_ac.DEFAULT_ENV
    model = model_for(env, env_kwargs)
    configs = [p.config for p in points]
    test_episodes = options["test_episodes"]
    record = config_record(
        "safe-ac", config_to_dict(configs[0]), [c.psi for c in configs], env, env_kwargs, test_episodes
    )
    if any(set(p.values) - {"psi"} for p in points):
        record["points"] = [config_to_dict(c) for c in configs]
    write_json(out / "config.json", record)
    results = [load_point(p, model) for p in points]
    runs = [summarise(result, rollouts) for result, rollouts in results]
    write_npz(
        out / "returns.npz",
        psi=np.array([c.psi for c in configs]),
        returns=np.stack([r.returns for r, _ in results]),
        discounted_returns=np.stack([r.discounted_returns for r, _ in results]),
        episode_lengths=np.stack([r.episode_lengths for r, _ in results]),
        frozen_steps=np.stack([r.frozen_steps for r, _ in results]),
        q=np.stack([r.q for r, _ in results]),
        sigma=np.stack([r.sigma for r, _ in results]),
        policy=np.stack([r.policy for r, _ in results]),
        test_visits=np.stack([ro.visits for _, ro in results]),
    )
    labels = point_labels(points)
    add_frontier(out, model, [c.gamma for c in configs], runs, frontier_labels(points, labels))
    draw_figures(out, model, results, labels)
    return {"algorithm": "safe-ac", "env": env, "runs": runs}


def report_data(point: Point) -> ReportData:
    """Discounted return per episode; final score: the mean over the last 100 episodes of each trial."""
    arrays = point.arrays[0]
    curves = arrays["result.discounted_returns"]
    return ReportData(curves=curves, final=last_window(curves).mean(axis=1), x=np.arange(1, curves.shape[1] + 1),
                      x_label="episode", y_label="discounted return", spread=last_window(curves),
                      rollouts=arrays.get("rollouts.discounted_returns"))  # fmt: skip


def read_run(out: Path) -> tuple[str, list[Point]] | None:
    """The points of a ``train safe-ac`` or ``reproduce fig1`` directory, for ``safevar report``; None when ``out``
    is not one (:func:`safevar.experiments.rundir.read_tabular_points`)."""

    def sample(
        model: TabularModel, arrays: dict, index: int, config: safe_ac.Config, episodes: int
    ) -> Rollouts:
        return sample_rollouts(model, arrays["policy"][index], episodes, seed=config.seed, gamma=config.gamma,
                               max_steps=config.max_steps)  # fmt: skip

    return read_tabular_points(out, "safe-ac", safe_ac.Config, sample)


ALGORITHM = Algorithm(
    name="safe-ac",
    config_class=lambda: safe_ac.Config,
    run_job=run_job,
    write_outputs=write_outputs,
    report=report_data,
    options={"test_episodes": TEST_EPISODES},
    check=check_tabular,
    default_env=safe_ac.DEFAULT_ENV,
    read_run=read_run,
)


def summarise(result: safe_ac.Result, rollouts) -> dict:
    """One summary.json entry: the paper's statistics over the last 100 episodes, the test-phase frozen fraction,
    and the exact mean and std of the start-state return of each trial's final policy, averaged over trials."""
    config, model = result.config, result.model
    return {
        "psi": config.psi,
        "trials": config.trials,
        "episodes": config.episodes,
        **learning_summary(result.returns, result.discounted_returns),
        "frozen_visit_fraction": float(rollouts.frozen_visit_fraction.mean()),
        **exact_summary(((model, policy) for policy in result.policy), config.gamma),
        "transitions": int(result.steps.sum()),
        "seconds": round(result.seconds, 4),
        "lr_critic": config.critic_lr,
        "variance": config.variance,
        "traces": config.traces,
        "mean_episode_length_last100": window_mean(result.episode_lengths),
    }


def draw_figures(out: Path, model: TabularModel, results: list, labels: list | None = None) -> None:
    """The figures; ``labels`` gives each result's (label, file-name slug) when psi alone does not tell them apart."""
    import matplotlib.pyplot as plt

    from safevar.analysis import plots

    labels = labels or [(psi_label(r.config.psi), psi_slug(r.config.psi)) for r, _ in results]
    label_of = {id(r): pair for (r, _), pair in zip(results, labels, strict=True)}
    curves = {label_of[id(r)][0]: r.discounted_returns for r, _ in results}
    trials, episodes = results[0][0].returns.shape
    fig, ax = plt.subplots(figsize=(7, 4.5))
    plots.learning_curves(
        curves,
        ax=ax,
        title=f"Safe Actor-Critic, {model.name}: {trials} trials",
        ylabel="discounted return",
        smoothing=max(1, episodes // 100),
    )
    save_figure(fig, out / "learning_curves.png")
    if model.grid_shape is None:
        return
    ordered = sorted(results, key=lambda pair: pair[0].config.psi)
    for result, _ in {id(p): p for p in (ordered[0], ordered[-1])}.values():
        fig, ax = plt.subplots(figsize=(6, 6))
        plots.policy_arrows(
            model,
            result.policy[0],
            ax=ax,
            title=f"Policy of trial 0, {label_of[id(result)][0]} (frozen in red)",
        )
        save_figure(fig, out / f"policy_{label_of[id(result)][1]}.png")
    vmax = max(float(ro.visits.sum(axis=0).max()) for _, ro in results)
    for result, rollouts in results:
        fig, ax = plt.subplots(figsize=(6.5, 6))
        plots.state_heatmap(
            model,
            rollouts.visits.sum(axis=0),
            ax=ax,
            vmax=vmax,
            title=f"Test-phase visits, {label_of[id(result)][0]}: frozen fraction "
            f"{rollouts.frozen_visit_fraction.mean():.3f}",
        )
        save_figure(fig, out / f"visitation_{label_of[id(result)][1]}.png")


def print_summary(summary: dict, out: Path, file=None) -> None:
    file = sys.stdout if file is None else file
    header = f"{'psi':>6} {'mean R':>8} {'std R':>7} {'mean G':>8} {'std G':>7} {'frozen':>7} {'exact G':>8} {'±':>6}"
    print(f"{summary['algorithm']} on {summary['env']} -> {out}", file=file)
    print(header, file=file)
    for r in summary["runs"]:
        print(
            f"{r['psi']:>6g} {r['mean_return_last100']:>8.2f} {r['across_trial_std_last100']:>7.2f} "
            f"{r['mean_discounted_return_last100']:>8.2f} {r['across_trial_std_discounted_last100']:>7.2f} "
            f"{r['frozen_visit_fraction']:>7.3f} {r['exact_start_return_mean']:>8.2f} "
            f"{r['exact_start_return_std']:>6.2f}",
            file=file,
        )
    print(
        "R: return, G: discounted return, last 100 episodes; std across trials; frozen: test-phase fraction of steps "
        "in frozen cells; exact: start-state discounted return of the final policies (mean, std)",
        file=file,
    )
