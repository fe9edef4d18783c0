"""``safevar train safe-ac``: one batch of trials per psi, written to a run directory. This module is also Safe AC's
description of itself to the registry (:data:`FAMILY`, :data:`ALGORITHM`): the tabular family
(:mod:`safevar.runs.tabular_family`) does the rest.

Files in ``DIR/`` (the tabular family's):
- ``config.json``: the algorithm, its config (``psi`` as the list of values run), the environment and its kwargs.
- ``returns.npz``: ``psi [P]``, ``returns``, ``discounted_returns``, ``episode_lengths``, ``frozen_steps``
  ``[P, trials, episodes]``, the final tables ``q``, ``sigma``, ``policy`` ``[P, trials, S, A]`` and
  ``test_visits [P, trials, S]``.
- ``summary.json``: ``{"runs": [...]}``, one entry per psi (fields in :func:`summarise`).
- ``learning_curves.png`` (Fig. 1a), ``policy_<psi>.png`` for psi = 0 and the largest psi (Fig. 1b, 1c),
  ``visitation_<psi>.png`` for every psi.
- ``frontier.png``: the exact risk frontier with every trial's final policy as a point, per psi
  (:mod:`safevar.runs.frontier_report`, which also adds ``frontier_distance`` to each summary entry).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from safevar.analysis.metrics import window_mean
from safevar.envs.model import TabularModel
from safevar.io import save_figure
from safevar.runs.rundir import exact_summary, learning_summary, psi_label, psi_slug
from safevar.runs.tabular_family import TabularFamily
from safevar.tabular import safe_ac
from safevar.tabular.budget import budget_summary
from safevar.tabular.rollouts import Rollouts, sample_rollouts

NAME = "safe-ac"
PAPER_PSIS = (0.0, 0.05, 0.1)


def sample(model: TabularModel, result: safe_ac.Result, config: safe_ac.Config, episodes: int) -> Rollouts:
    """Test rollouts of every trial's final policy, with the config's seed."""
    return sample_rollouts(model, result.policy, episodes, seed=config.seed, gamma=config.gamma,
                           max_steps=config.max_steps)  # fmt: skip


def resample(
    model: TabularModel, arrays: dict, index: int, config: safe_ac.Config, episodes: int
) -> Rollouts:
    """The same rollouts drawn again from point ``index`` of a run directory's ``returns.npz``."""
    return sample_rollouts(model, arrays["policy"][index], episodes, seed=config.seed, gamma=config.gamma,
                           max_steps=config.max_steps)  # fmt: skip


def returns_arrays(configs: list[safe_ac.Config], results: list) -> dict[str, np.ndarray]:
    """``returns.npz``: psi, the per-episode arrays, the final tables and the test phase's visits."""
    stack = lambda name: np.stack([getattr(r, name) for r, _ in results])  # noqa: E731
    names = ("returns", "discounted_returns", "episode_lengths", "frozen_steps", "q", "sigma", "policy")
    return {
        "psi": np.array([c.psi for c in configs]),
        **{name: stack(name) for name in names},
        "test_visits": np.stack([ro.visits for _, ro in results]),
    }


def summarise(result: safe_ac.Result, rollouts) -> dict:
    """One summary.json entry: the paper's statistics over the last 100 episodes, the test-phase frozen fraction,
    and the exact mean and std of the start-state return of each trial's final policy, averaged over trials."""
    config, model = result.config, result.model
    exact = exact_summary(((model, policy) for policy in result.policy), config.gamma)
    return {
        "psi": config.psi,
        "trials": config.trials,
        "episodes": config.episodes,
        **learning_summary(result.returns, result.discounted_returns),
        "frozen_visit_fraction": float(rollouts.frozen_visit_fraction.mean()),
        **exact,
        "transitions": int(result.steps.sum()),
        "seconds": round(result.seconds, 4),
        "lr_critic": config.critic_lr,
        "variance": config.variance,
        "traces": config.traces,
        "mean_episode_length_last100": window_mean(result.episode_lengths),
        # with a std budget: the share of trials that meet it, each trial's final psi (safevar.tabular.budget)
        **budget_summary(
            config,
            exact["exact_start_return_std_per_trial"],
            result.psi_trace[:, -1],
            result.return_std_trace[:, -1],
        ),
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


FAMILY = TabularFamily(
    name=NAME, title="Safe AC", agent=safe_ac, paper_psis=PAPER_PSIS, parse_psi=float, psi_type=float,
    psi_help="psi values, one batch each (default 0 0.05 0.1)", hooks=sys.modules[__name__],
)  # fmt: skip
ALGORITHM = FAMILY.algorithm()
add_arguments, run = FAMILY.add_arguments, FAMILY.run  # the train command
run_sweep, load_point, read_run = FAMILY.run_sweep, FAMILY.load_point, FAMILY.read_run
