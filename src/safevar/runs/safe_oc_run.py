"""``safevar train safe-oc``: one batch of trials per psi, written to a run directory (as ``train safe-ac``). This
module is also Safe OC's description of itself to the registry (:data:`FAMILY`, :data:`ALGORITHM`): the tabular
family (:mod:`safevar.runs.tabular_family`) does the rest.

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
  of the MDP with every trial's final options as a point; :mod:`safevar.runs.frontier_report`).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np

from safevar.analysis.metrics import window_mean
from safevar.config import config_to_dict, number_or_per_option, psi_text
from safevar.envs.model import TabularModel
from safevar.io import save_figure
from safevar.runs.rundir import exact_summary, learning_summary, psi_label, psi_slug
from safevar.runs.tabular_family import TabularFamily
from safevar.tabular import budget, option_model, safe_oc
from safevar.tabular.budget import budget_summary
from safevar.tabular.rollouts import Rollouts, sample_option_rollouts

NAME = "safe-oc"
PAPER_PSIS = (0.0, 0.01)
RETURNS_ARRAYS = (  # returns.npz after psi and before the test phase's arrays
    "returns", "discounted_returns", "abs_td_errors", "option_switches", "episode_lengths", "frozen_steps", "theta",
    "nu", "kappa", "q_u", "q_omega", "sigma", "intra_policy", "termination", "option_policy",
)  # fmt: skip


def parse_psi(text: Any) -> float | tuple[float, ...]:
    """``"0.1"`` -> 0.1; ``"0,0,0.1,0.1"`` -> one value per option."""
    return number_or_per_option(text, "--psi")


def sample(model: TabularModel, result: safe_oc.Result, config: safe_oc.Config, episodes: int) -> Rollouts:
    """Test rollouts of every trial's final options (:func:`safevar.tabular.safe_oc.sample_rollouts`)."""
    return safe_oc.sample_rollouts(result, episodes)


def resample(
    model: TabularModel, arrays: dict, index: int, config: safe_oc.Config, episodes: int
) -> Rollouts:
    """The same rollouts drawn again from point ``index`` of a run directory's ``returns.npz``."""
    return sample_option_rollouts(
        model, arrays["intra_policy"][index], arrays["termination"][index], arrays["option_policy"][index],
        episodes, seed=config.seed, gamma=config.gamma, max_steps=config.max_steps,
    )  # fmt: skip


def returns_arrays(configs: list[safe_oc.Config], results: list) -> dict[str, np.ndarray]:
    """``returns.npz``: psi per option, the per-episode arrays and the final tables; then the test phase's visits
    and recorded trajectory of each trial."""
    stack = lambda name: np.stack([getattr(r, name) for r, _ in results])  # noqa: E731
    return {
        "psi": np.stack([c.psi_per_option for c in configs]),
        **{name: stack(name) for name in RETURNS_ARRAYS},
        "test_visits": np.stack([ro.visits for _, ro in results]),
        "test_trajectory_states": np.stack([ro.trajectory_states for _, ro in results]),
        "test_trajectory_options": np.stack([ro.trajectory_options for _, ro in results]),
    }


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
    exact = exact_summary(option_models, config.gamma)
    return {
        "psi": config_to_dict(config)["psi"],
        "trials": config.trials,
        "episodes": config.episodes,
        **learning_summary(result.returns, result.discounted_returns),
        "frozen_visit_fraction": float(rollouts.frozen_visit_fraction.mean()),
        **exact,
        "transitions": int(result.steps.sum()),
        "seconds": round(result.seconds, 4),
        "option_switches_per_episode": window_mean(result.option_switches),
        "test_option_switches_per_episode": float(rollouts.option_switches.mean()),
        "test_mean_discounted_return": float(rollouts.discounted_returns.mean()),
        "options": config.options,
        "policy_over_options": config.policy_over_options,
        "mean_episode_length_last100": window_mean(result.episode_lengths),
        # with a std budget: the share of trials that meet it, each trial's final psi (safevar.tabular.budget)
        **(
            option_budget_fields(result)
            if budget.per_option(config)
            else budget_summary(
                config,
                exact["exact_start_return_std_per_trial"],
                result.psi_final,
                result.return_std_trace[:, -1],
            )
        ),
        "mean_abs_td_last100": window_mean(result.abs_td_errors),
    }


def option_budget_fields(result: safe_oc.Result) -> dict:
    """The summary fields of a point with one budget per option: the exact initiations per episode, mean and std of
    the return after each option's initiations per trial (:func:`safevar.tabular.budget.exact_option_returns`),
    and the shares of trials that meet each option's budget by them (:func:`~safevar.tabular.budget.option_budget_summary`)."""
    config = result.config
    per_trial = [
        budget.exact_option_returns(result.model, pi, beta, mu, config.gamma)
        for pi, beta, mu in zip(result.intra_policy, result.termination, result.option_policy, strict=True)
    ]
    initiations, means, stds = (np.array([trial[i] for trial in per_trial]) for i in range(3))
    return {
        **budget.option_budget_summary(config, stds, result.psi_final, result.option_std_trace[:, -1]),
        "exact_option_initiations_per_trial": initiations.tolist(),
        "exact_option_return_mean_per_trial": means.tolist(),
        "exact_option_return_std_per_trial": stds.tolist(),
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


FAMILY = TabularFamily(
    name=NAME, title="Safe OC", agent=safe_oc, paper_psis=PAPER_PSIS, parse_psi=parse_psi, psi_type=None,
    psi_help="psi values, one batch each; a value is a number or one number per option joined by commas "
    "(default 0 0.01)", hooks=sys.modules[__name__],
)  # fmt: skip
ALGORITHM = FAMILY.algorithm()
add_arguments, run = FAMILY.add_arguments, FAMILY.run  # the train command
run_sweep, load_point, read_run = FAMILY.run_sweep, FAMILY.load_point, FAMILY.read_run
