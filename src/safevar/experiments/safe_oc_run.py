"""``safevar train safe-oc``: one batch of trials per psi, written to a run directory (as ``train safe-ac``).

``--psi`` takes several values, one batch each; a value is a number (the same psi for every option) or one number per
option joined by commas (``--psi 0 0.01 0,0,0.02,0.02``).

Files in ``DIR/``:
- ``config.json``: the algorithm, its config (``psi`` as the list of values run), the environment and its kwargs.
- ``returns.npz``: ``psi [P, W]`` (per option), ``returns``, ``discounted_returns``, ``abs_td_errors``,
  ``option_switches``, ``episode_lengths``, ``frozen_steps`` ``[P, trials, episodes]``; the final tables ``theta``,
  ``q_u``, ``sigma``, ``intra_policy`` ``[P, trials, S, W, A]`` and ``nu``, ``kappa``, ``q_omega``, ``termination``,
  ``option_policy`` ``[P, trials, S, W]``; the test phase's ``test_visits [P, trials, S]``,
  ``test_trajectory_states`` and ``test_trajectory_options`` ``[P, trials, max_steps + 1]`` (-1 after the end).
- ``summary.json``: ``{"runs": [...]}``, one entry per psi (fields in :func:`summarise`).
- ``fig2_visitation.png`` (test-phase visit counts, one heatmap per psi), ``fig4_learning_curves.png`` (return and
  sum of |TD errors| per episode), ``fig5_trajectories.png`` (one sampled trajectory per psi coloured by option),
  ``terminations_<psi>.png`` (beta of each option on the map, trial 0), ``frontier.png`` (the exact risk frontier
  of the MDP with every trial's final options as a point; :mod:`safevar.experiments.frontier_report`).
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
from safevar.config import add_config_arguments, config_from_args, config_to_dict, psi_text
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
from safevar.tabular import option_model, safe_oc
from safevar.tabular.presets import PRESETS, preset_overrides
from safevar.tabular.rollouts import Rollouts, sample_option_rollouts

PAPER_PSIS = (0.0, 0.01)
TEST_EPISODES = 100


def parse_psi(text: str) -> float | tuple[float, ...]:
    """``"0.1"`` -> 0.1; ``"0,0,0.1,0.1"`` -> one value per option."""
    try:
        values = tuple(float(x) for x in str(text).split(","))
    except ValueError:
        raise ValueError(f"--psi {text!r}: expected a number or numbers joined by commas") from None
    return values[0] if len(values) == 1 else values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--psi",
        nargs="+",
        default=[str(p) for p in PAPER_PSIS],
        help="psi values, one batch each; a value is a number or one number per option joined by commas "
        "(default 0 0.01)",
    )
    parser.add_argument("--out", default="runs/safe-oc", help="run directory (default runs/safe-oc)")
    parser.add_argument("--overwrite", action="store_true", help="replace a run directory that holds results")
    parser.add_argument(
        "--test-episodes", type=int, default=TEST_EPISODES, help="test trajectories per trial"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument(
        "--preset",
        default="paper",
        help=f"named setting: {', '.join(PRESETS['safe-oc'])} (default paper; flags override it)",
    )
    add_env_arguments(parser)
    add_config_arguments(parser, safe_oc.Config, exclude=("psi",), group_title="Safe OC config")


def run(args: argparse.Namespace) -> int:
    psis = [parse_psi(p) for p in args.psi]
    preset = preset_overrides("safe-oc", args.preset, safe_oc.Config, {**vars(args), "psi": psis[0]})
    base = config_from_args(
        safe_oc.Config, args, psi=psis[0], **preset
    )  # --psi is ours, not the config's list
    configs = [dataclasses.replace(base, psi=p) for p in psis]  # validates every psi before any work
    if args.test_episodes < 1:
        raise ValueError(f"--test-episodes must be >= 1, got {args.test_episodes}")
    model, env_kwargs = model_from_args(args)
    summary = run_sweep(
        configs, model, Path(args.out), env=args.env, env_kwargs=env_kwargs, overwrite=args.overwrite,
        test_episodes=args.test_episodes, progress=not args.quiet,
    )  # fmt: skip
    print_summary(summary, Path(args.out))
    return 0


def reproduce_oc(out_dir: str | Path, progress: bool = True, overwrite: bool = False) -> dict:
    """The paper's Safe OC setting: Four Rooms, 4 options, psi 0 and 0.01, 100 trials of the default config
    (the shipped sweep ``reproduce-oc.toml``)."""
    from safevar.experiments import reproduce

    return reproduce.run_target("oc", Path(out_dir), progress=progress, overwrite=overwrite)


def run_sweep(
    configs: list[safe_oc.Config],
    model: TabularModel,
    out: Path,
    *,
    env: str = safe_oc.DEFAULT_ENV,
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
        "safe-oc", "safe-oc", env, env_kwargs, {"test_episodes": test_episodes},
        [(config_to_dict(c), {"psi": config_to_dict(c)["psi"]}) for c in configs],
    )  # fmt: skip
    with staged_run(out, overwrite) as stage:
        summary = sweep.run_here(experiment, stage, stage / ".jobs", progress=progress)
        shutil.rmtree(stage / ".jobs")
    return summary


# ------------------------------------------------------------------------------- the algorithm, for the sweeps


def run_job(job: JobSpec, config: safe_oc.Config, workdir: Path, progress: Any) -> tuple[dict, dict]:
    """One job: all the trials of one config in one compiled batch, then the test rollouts of every trial."""
    model = model_for(job.env, job.env_kwargs)
    result = safe_oc.train(config, model, progress=bool(progress))
    rollouts = safe_oc.sample_rollouts(result, job.options["test_episodes"])
    arrays = {**pack(result, "result."), **pack(rollouts, "rollouts."), "seconds": np.array(result.seconds)}
    return arrays, {}


def load_point(point: Point, model: TabularModel) -> tuple[safe_oc.Result, Rollouts]:
    """The ``(Result, Rollouts)`` of a finished point, rebuilt from its job's arrays."""
    arrays = point.arrays[0]
    result = unpack(safe_oc.Result, arrays, "result.", config=point.config, seed=point.config.seed,
                    seconds=float(arrays["seconds"]), model=model)  # fmt: skip
    return result, unpack(Rollouts, arrays, "rollouts.")


def write_outputs(
    out: Path, env: str, env_kwargs: dict, options: dict, points: list[Point], timing: bool
) -> dict:
    """config.json, returns.npz and the figures of finished points; returns the summary (``summary.json``)."""
    env = env or safe_oc.DEFAULT_ENV
    model = model_for(env, env_kwargs)
    configs = [p.config for p in points]
    test_episodes = options["test_episodes"]
    record = config_record(
        "safe-oc", config_to_dict(configs[0]), [config_to_dict(c)["psi"] for c in configs], env, env_kwargs,
        test_episodes,
    )  # fmt: skip
    if any(set(p.values) - {"psi"} for p in points):
        record["points"] = [config_to_dict(c) for c in configs]
    write_json(out / "config.json", record)
    results = [load_point(p, model) for p in points]
    runs = [summarise(result, rollouts) for result, rollouts in results]
    stack = lambda name: np.stack([getattr(r, name) for r, _ in results])  # noqa: E731
    write_npz(
        out / "returns.npz",
        psi=np.stack([c.psi_per_option for c in configs]),
        **{
            name: stack(name)
            for name in (
                "returns",
                "discounted_returns",
                "abs_td_errors",
                "option_switches",
                "episode_lengths",
                "frozen_steps",
                "theta",
                "nu",
                "kappa",
                "q_u",
                "q_omega",
                "sigma",
                "intra_policy",
                "termination",
                "option_policy",
            )
        },  # fmt: skip
        test_visits=np.stack([ro.visits for _, ro in results]),
        test_trajectory_states=np.stack([ro.trajectory_states for _, ro in results]),
        test_trajectory_options=np.stack([ro.trajectory_options for _, ro in results]),
    )
    from safevar.experiments.safe_ac_run import point_labels

    labels = point_labels(points)
    legend = [psi_label(c.psi) for c in configs] if labels is None else [label for label, _ in labels]
    add_frontier(out, model, [c.gamma for c in configs], runs, legend)
    draw_figures(out, model, results, labels)
    return {"algorithm": "safe-oc", "env": env, "runs": runs}


def report_data(point: Point) -> ReportData:
    """Discounted return per episode; final score: the mean over the last 100 episodes of each trial."""
    arrays = point.arrays[0]
    curves = arrays["result.discounted_returns"]
    return ReportData(curves=curves, final=last_window(curves).mean(axis=1), x=np.arange(1, curves.shape[1] + 1),
                      x_label="episode", y_label="discounted return", spread=last_window(curves),
                      rollouts=arrays.get("rollouts.discounted_returns"))  # fmt: skip


def read_run(out: Path) -> tuple[str, list[Point]] | None:
    """The points of a ``train safe-oc`` or ``reproduce oc`` directory, for ``safevar report``; None when ``out``
    is not one (:func:`safevar.experiments.rundir.read_tabular_points`)."""

    def sample(
        model: TabularModel, arrays: dict, index: int, config: safe_oc.Config, episodes: int
    ) -> Rollouts:
        return sample_option_rollouts(
            model, arrays["intra_policy"][index], arrays["termination"][index], arrays["option_policy"][index],
            episodes, seed=config.seed, gamma=config.gamma, max_steps=config.max_steps,
        )  # fmt: skip

    return read_tabular_points(out, "safe-oc", safe_oc.Config, sample)


ALGORITHM = Algorithm(
    name="safe-oc",
    config_class=lambda: safe_oc.Config,
    run_job=run_job,
    write_outputs=write_outputs,
    report=report_data,
    options={"test_episodes": TEST_EPISODES},
    check=check_tabular,
    default_env=safe_oc.DEFAULT_ENV,
    read_run=read_run,
)


def summarise(result: safe_oc.Result, rollouts: Rollouts) -> dict:
    """One summary.json entry: the fields of safe-ac's (last 100 training episodes, test-phase frozen fraction,
    exact start return of each trial's final options averaged over trials) plus the option statistics."""
    config = result.config
    # The options induce a flat policy pi(a|s, w) on the MDP over z = (s, w) of option_model.option_model (transitions
    # include each option's termination and the policy over options' choice), which is Markov in z: exact.
    option_models = (
        (option_model.option_model(result.model, beta, mu), option_model.flat_policy(pi))
        for pi, beta, mu in zip(result.intra_policy, result.termination, result.option_policy, strict=True)
    )
    return {
        "psi": config_to_dict(config)["psi"],
        "trials": config.trials,
        "episodes": config.episodes,
        **learning_summary(result.returns, result.discounted_returns),
        "frozen_visit_fraction": float(rollouts.frozen_visit_fraction.mean()),
        **exact_summary(option_models, config.gamma),
        "transitions": int(result.steps.sum()),
        "seconds": round(result.seconds, 4),
        "option_switches_per_episode": window_mean(result.option_switches),
        "test_option_switches_per_episode": float(rollouts.option_switches.mean()),
        "test_mean_discounted_return": float(rollouts.discounted_returns.mean()),
        "options": config.options,
        "policy_over_options": config.policy_over_options,
        "mean_episode_length_last100": window_mean(result.episode_lengths),
        "mean_abs_td_last100": window_mean(result.abs_td_errors),
    }


def draw_figures(out: Path, model: TabularModel, results: list, labels: list | None = None) -> None:
    """The figures; ``labels`` gives each result's (label, file-name slug) when psi alone does not tell them apart."""
    import matplotlib.pyplot as plt

    from safevar.analysis import plots

    labels = labels or [(psi_label(r.config.psi), psi_slug(r.config.psi)) for r, _ in results]
    label_of = {id(r): pair for (r, _), pair in zip(results, labels, strict=True)}

    trials, episodes = results[0][0].returns.shape
    smoothing = max(1, episodes // 50)
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    plots.learning_curves(
        {label_of[id(r)][0]: r.discounted_returns for r, _ in results}, ax=axes[0],
        title=f"Safe Option-Critic: discounted return ({trials} trials)", ylabel="discounted return",
        smoothing=smoothing,
    )  # fmt: skip
    plots.learning_curves(
        {label_of[id(r)][0]: r.abs_td_errors for r, _ in results}, ax=axes[1],
        title="Sum of absolute TD errors per episode", ylabel="sum of |TD error|", smoothing=smoothing,
    )  # fmt: skip
    save_figure(fig, out / "fig4_learning_curves.png")
    if model.grid_shape is None:
        return
    maps = [
        OptionMaps(
            *label_of[id(result)],
            rollouts.visits.sum(axis=0),
            trials,
            float(rollouts.frozen_visit_fraction.mean()),
            rollouts.trajectory_states[0],
            rollouts.trajectory_options[0],
            result.termination[0],
        )  # fmt: skip
        for result, rollouts in results
    ]
    draw_option_maps(out, model, maps)


@dataclasses.dataclass(frozen=True)
class OptionMaps:
    """What the map figures show of one point's options (tabular, or a deep agent's as tables)."""

    label: str  # "psi=0.01": in the titles
    slug: str  # "psi0p01": in the file names
    visits: np.ndarray  # [S]: test-phase visits, summed over the trials
    trials: int
    frozen_fraction: float  # the test-phase frozen-visit fraction, mean over the trials
    trajectory_states: np.ndarray  # [L]: trial 0's recorded trajectory, -1 after its end
    trajectory_options: np.ndarray  # [L]: the option active in each of its states
    termination: np.ndarray  # [S, W]: trial 0's beta(s, w)
    note: str = ""  # appended to the frozen fraction in the visit map's title


def draw_option_maps(out: Path, model: TabularModel, maps: list[OptionMaps]) -> None:
    """fig2_visitation.png (one heat map per point, one scale), fig5_trajectories.png (trial 0's trajectory per
    point coloured by option) and terminations_<slug>.png (each option's beta on the map, trial 0)."""
    import matplotlib.pyplot as plt

    from safevar.analysis import option_plots, plots

    n = len(maps)
    vmax = max(float(m.visits.max()) for m in maps)
    fig, axes = plt.subplots(1, n, figsize=(7.5 * n, 6), squeeze=False)
    for ax, m in zip(axes[0], maps, strict=True):
        plots.state_heatmap(
            model, m.visits, ax=ax, vmax=vmax, label=f"visits ({m.trials} trials)",
            title=f"Test-phase visits, {m.label}\nfrozen fraction {m.frozen_fraction:.3f}{m.note} (frozen outlined)",
        )  # fmt: skip
    save_figure(fig, out / "fig2_visitation.png")
    fig, axes = plt.subplots(1, n, figsize=(6 * n, 6), squeeze=False)
    for ax, m in zip(axes[0], maps, strict=True):
        option_plots.option_trajectory(
            model, m.trajectory_states, m.trajectory_options, ax=ax, title=f"Trajectory of trial 0, {m.label}"
        )
    save_figure(fig, out / "fig5_trajectories.png")
    for m in maps:
        W = m.termination.shape[1]
        fig, axes = plt.subplots(1, W, figsize=(5.5 * W, 5), squeeze=False)
        for w, ax in enumerate(axes[0]):
            option_plots.termination_map(
                model, m.termination, w, ax=ax, title=f"beta of option {w}, {m.label}"
            )
        fig.tight_layout()  # the colour bars' labels clear the next map's axis label
        save_figure(fig, out / f"terminations_{m.slug}.png")


def print_summary(summary: dict, out: Path, file=None) -> None:
    file = sys.stdout if file is None else file  # looked up per call: sys.stdout may have been replaced
    print(f"{summary['algorithm']} on {summary['env']} -> {out}", file=file)
    print(
        f"{'psi':>12} {'mean R':>8} {'std R':>7} {'mean G':>8} {'std G':>7} {'frozen':>7} {'exact G':>8} {'±':>6} "
        f"{'switches':>8}",
        file=file,
    )
    for r in summary["runs"]:
        psi = psi_text(r["psi"])
        print(
            f"{psi:>12} {r['mean_return_last100']:>8.2f} {r['across_trial_std_last100']:>7.2f} "
            f"{r['mean_discounted_return_last100']:>8.2f} {r['across_trial_std_discounted_last100']:>7.2f} "
            f"{r['frozen_visit_fraction']:>7.3f} {r['exact_start_return_mean']:>8.2f} "
            f"{r['exact_start_return_std']:>6.2f} {r['option_switches_per_episode']:>8.2f}",
            file=file,
        )
    print(
        "R: return, G: discounted return, last 100 episodes; std across trials; frozen: test-phase fraction of steps "
        "in frozen cells; exact: start-state discounted return of the final options (mean, std); switches: changes "
        "of the active option per episode",
        file=file,
    )
