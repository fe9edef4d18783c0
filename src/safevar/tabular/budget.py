"""A variance budget for the tabular agents: the user says how much spread is acceptable, each trial finds its psi.

With ``std_budget = B`` the penalty psi of Safe AC and Safe OC stops being a constant and becomes a Lagrange
multiplier of the constraint ``Std[G] <= B`` on the discounted return ``G`` from the start distribution (the figure
the exact evaluator, :func:`safevar.exact.start_return`, and ``summary.json`` call G). Each trial keeps its own
multiplier, starting at the config's psi, and moves it once per episode, after the episode (a slower timescale than
the actor's per-step updates, the two-timescale condition of Prashanth and Ghavamzadeh), by projected dual ascent:

    psi <- clip(psi + lr_psi * (std_hat / B - 1), 0, psi_max)

The constraint is ``std_hat <= B`` (the same set as ``Var_hat <= B^2``), its error relative to B so that ``lr_psi``
does not depend on the reward scale of the map; in std rather than variance units so that the early episodes of an
untrained policy (std about 25 on the paper's map, 2.8 times a budget of 9, 7.7 times in variance) do not drive the
multiplier to its cap before the actor has learned anything.

The spread estimate ``Var_hat`` is the running variance of the trial's own discounted episode returns: an
exponentially weighted mean ``m1`` and second moment ``m2`` of the returns with step ``spread_rate`` (a window of
about ``1 / spread_rate`` episodes), with Sutton and Barto's unbiased constant step (``rate / o_n``,
``o_n = 1 - (1 - rate)^n``) so that no weight rests on the initial zeros, and ``Var_hat = m2 - m1^2``. It is in the
units of B whatever the map, because the returns are: it includes the spread across start states, the slips, the
reward noise and the agent's own random choices, as the exact std does. The variance critic at the start states is
the other candidate; it is not used because Safe AC's sigma estimates the variance of the lambda-return (at the
default lambda 0.6 a few per cent of ``Var[G]``) and Safe OC's default critic TD error leaves out the agent's own
choices, so neither maps back to ``Var[G]`` without a model (``benchmarks/budget_frontier.py`` measures both against
the exact std of the final policies).

A budget below the smallest std of the map's exact frontier (:func:`safevar.exact.frontier`) cannot be met and is
refused before any training (:func:`check_feasible`).

One budget per option (Safe OC, ``std_budget = (B_0, ..., B_{W-1})``; ``--std-budget 8,8,20,20``). Option ``w``
has its own multiplier ``psi_w`` and its own constraint ``Std[G_w] <= B_w`` on the return that follows its
initiations: ``G_w`` is the discounted return from the step at which ``w`` was initiated to the end of the episode,
discounted from that step. ``w`` is initiated at a step when the policy over options picks it there: at the episode's
start, or after the running option terminated. Re-picking the option that just terminated counts as an initiation
(the policy over options chose it afresh; its return from there is that of any other choice of ``w`` at that state),
so the samples are exactly the returns after every choice of the policy over options. Each initiation gives one
sample (:func:`initiation_returns`: ``G_j = r_j + gamma G_{j+1}`` backward over the episode); after the episode, the
samples go into option ``w``'s running moments in step order (the same unbiased constant step ``spread_rate``), and
then every option initiated in that episode takes one dual step with its own std estimate and ``B_w``
(:func:`option_budget_step`); an option not initiated keeps its ``psi_w`` and its estimate. ``B_w = 0`` leaves
``psi_w`` fixed (no budget for that option). An initiation at the state where the time limit truncates the episode
has no step after it and gives no sample; the other samples of a truncated episode are truncated returns.

The exact counterpart (:func:`exact_option_returns`): on the chain over ``z = (s, w)`` of fixed options
(:func:`safevar.tabular.option_model.option_model`), the return after an initiation of ``w`` at ``s`` is the return
from ``z = (s, w)``, whose mean and variance :func:`safevar.exact.evaluate` gives; the initiations of ``w`` at ``s``
per episode are ``mu(w|s) (start(s) + sum_z' n(z') P(s | z') beta(s, w'))`` with ``n`` the expected (undiscounted)
visits of the live pairs; the pooled samples of ``w`` are the mixture over ``s`` with those weights. So the share of
trials that meet each option's budget at the end is exact, as for a single budget.

Infeasibility per option: nothing is refused. The map's smallest start-return std bounds nothing here: an option's
samples can be dominated by initiations close to the goal, whose returns spread little, and a mixture can have a
smaller variance than any of the start return's own components. No per-option budget is provably out of reach on a
map without solving for the options themselves, so the check stops at the values' validity (a count of one or
``W``, finite, >= 0) and the summary says at the end, exactly, which options met theirs.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from safevar import exact
from safevar.config import number_or_per_option
from safevar.envs.model import TabularModel
from safevar.maths import budget as budget_maths

# The moments' row (MEAN, SECOND, WEIGHT) and the two steps, compiled for the kernels from safevar.maths.budget.
MEAN, SECOND, WEIGHT, MOMENTS = (
    budget_maths.MEAN,
    budget_maths.SECOND,
    budget_maths.WEIGHT,
    budget_maths.MOMENTS,
)
running_std = njit(cache=True)(budget_maths.running_std)
dual_step = njit(cache=True)(budget_maths.dual_step)
wilson_interval = budget_maths.wilson_interval
TOLERANCE = budget_maths.TOLERANCE


def parse_budget(value: Any) -> float | tuple[float, ...] | None:
    """``std_budget`` as the configs hold it: None, one number, or one number per option as a tuple. Text from the
    command line (``"9"``, ``"8,8,20,20"``) and lists (TOML, JSON) are read; one value is one number."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        value = number_or_per_option(value, "std_budget")
    if isinstance(value, list | tuple):
        try:
            value = tuple(float(x) for x in value)
        except (TypeError, ValueError):
            raise ValueError(f"std_budget must be numbers, got {value}") from None
        if not value:
            raise ValueError("std_budget needs at least one value")
        return value[0] if len(value) == 1 else value
    return value


def check_config(config: Any) -> None:
    """The budget fields' own checks (``std_budget``, ``lr_psi``, ``psi_max``, ``spread_rate``), one-line errors."""
    budget = config.std_budget
    if isinstance(budget, tuple):
        options = getattr(config, "options", None)
        if options is None:
            raise ValueError(f"std_budget must be one number for this agent, got {len(budget)} values")
        if len(budget) != options:
            raise ValueError(
                f"std_budget must be one number or one value per option ({options}), got {len(budget)} values"
            )
        if not all(math.isfinite(b) for b in budget):
            raise ValueError(f"std_budget must be finite, got {budget}")
        if not all(b >= 0 for b in budget):
            raise ValueError(f"std_budget must be >= 0 (0: no budget for that option), got {budget}")
    elif budget is not None and not (
        isinstance(budget, int | float) and math.isfinite(budget) and budget >= 0
    ):
        raise ValueError(f"std_budget must be a number >= 0 (0: no budget), got {budget}")
    if not (math.isfinite(config.lr_psi) and config.lr_psi >= 0):
        raise ValueError(f"lr_psi must be >= 0, got {config.lr_psi}")
    if not (math.isfinite(config.psi_max) and config.psi_max > 0):
        raise ValueError(f"psi_max must be > 0, got {config.psi_max}")
    if not (math.isfinite(config.spread_rate) and 0.0 < config.spread_rate <= 1.0):
        raise ValueError(f"spread_rate must be in (0, 1], got {config.spread_rate}")
    if budgeted(config):
        start = np.max(np.atleast_1d(np.asarray(config.psi, dtype=float)))
        if start > config.psi_max:
            raise ValueError(
                f"psi (the multiplier's start, {start:g}) must be <= psi_max ({config.psi_max:g})"
            )


def budgeted(config: Any) -> bool:
    """Whether ``config`` has a budget (``std_budget`` set and > 0, or any option's > 0) rather than a fixed psi."""
    if per_option(config):
        return any(b > 0 for b in config.std_budget)
    return config.std_budget is not None and config.std_budget > 0


def per_option(config: Any) -> bool:
    """Whether ``config``'s budget is one value per option."""
    return isinstance(config.std_budget, tuple)


def kernel_budget(config: Any) -> float:
    """``B`` for the kernels, 0.0 without a single budget (the multipliers then stay at psi, or follow their own
    budgets :func:`option_budgets`)."""
    return float(config.std_budget) if budgeted(config) and not per_option(config) else 0.0


def option_budgets(config: Any, options: int) -> np.ndarray:
    """``B_w`` for the kernels ``[W]``: each option's budget, all 0.0 without per-option budgets."""
    if per_option(config):
        return np.array(config.std_budget, dtype=float)
    return np.zeros(options)


@njit(cache=True)
def moments_std(moments):
    """The running std of ``moments`` ``[3]`` as :func:`running_std` returns it; NaN before any sample."""
    if moments[WEIGHT] == 0.0:
        return np.nan
    var = moments[SECOND] - moments[MEAN] * moments[MEAN]
    return math.sqrt(var) if var > 0.0 else 0.0


@njit(cache=True)
def initiation_returns(rewards, length, gamma, out):
    """``out[j] = sum_{i >= j} gamma^(i - j) r_i`` for the ``length`` steps of an episode (``rewards[j]`` the reward
    of step ``j``), backward: ``out[j] = r_j + gamma out[j + 1]``. The entries at the steps where an option was
    initiated are its samples."""
    following = 0.0
    for j in range(length - 1, -1, -1):
        following = rewards[j] + gamma * following
        out[j] = following


@njit(cache=True)
def option_budget_step(option_moments, psi, initiated, returns, length, rate, budgets, lr_psi, psi_max):
    """One episode's per-option budget step (in place): the return after each initiation (``initiated[j]`` the
    option initiated at step ``j``, -1 for none; ``returns`` from :func:`initiation_returns`) into its option's
    running moments ``option_moments [W, 3]`` in step order, then one dual step of ``psi_w`` with its std estimate
    and ``budgets[w]`` for every option initiated in the episode (``B_w = 0``: ``psi_w`` fixed)."""
    W = psi.shape[0]
    for o in range(W):
        seen = False
        for j in range(length):
            if initiated[j] == o:
                running_std(option_moments[o], returns[j], rate)
                seen = True
        if seen:
            psi[o] = dual_step(psi[o], moments_std(option_moments[o]), budgets[o], lr_psi, psi_max)


_SMALLEST: dict[tuple[int, float], float] = {}


def smallest_std(model: TabularModel, gamma: float) -> float | None:
    """The smallest std of the start return on ``model``'s exact frontier (None where there is none: ``gamma = 1``
    or more than :data:`safevar.runs.frontier_report.MAX_STATES` states). The frontier is an achieved lower
    bound of the true one, so this is the smallest spread a policy is known to reach."""
    from safevar.runs.frontier_report import MAX_STATES

    if not gamma < 1.0 or model.n_states > MAX_STATES:
        return None
    key = (id(model), float(gamma))
    if key not in _SMALLEST:
        _SMALLEST[key] = float(exact.frontier(model, gamma).envelope_std[0])
    return _SMALLEST[key]


def check_feasible(config: Any, model: TabularModel) -> None:
    """Refuse a budget below the smallest std of the map's exact frontier, with one line that names it. Per-option
    budgets are not refused (no std of the map bounds the return after an initiation: the module docstring)."""
    if not budgeted(config) or per_option(config):
        return
    least = smallest_std(model, config.gamma)
    if least is not None and config.std_budget < least:
        raise ValueError(
            f"std_budget {config.std_budget:g} is below the smallest std any policy is known to reach on this map "
            f"({least:.2f}, the exact frontier at gamma {config.gamma:g}): no trial can meet it"
        )


def budget_summary(config: Any, exact_stds, psi_final, std_estimate_final) -> dict:
    """The budget's ``summary.json`` fields of one point (empty without a budget): the share of trials whose final
    policy's exact std meets B (and 1.05 B), with Wilson 95% intervals, and each trial's final multiplier and
    running std estimate. The frontier distance at B is added by :mod:`safevar.runs.frontier_report`."""
    if not budgeted(config):
        return {}
    budget = float(config.std_budget)
    stds = np.asarray(exact_stds, dtype=float)
    psi_final = np.asarray(psi_final, dtype=float)
    n = int(np.isfinite(stds).sum())
    met = int(np.sum(stds <= budget))
    within = int(np.sum(stds <= TOLERANCE * budget))
    at_cap = np.isclose(psi_final.reshape(psi_final.shape[0], -1), config.psi_max).any(axis=1)
    return {
        "std_budget": budget,
        "budget_met_share": met / n if n else float("nan"),
        "budget_met_interval": list(wilson_interval(met, n)),
        "budget_within_5pct_share": within / n if n else float("nan"),
        "budget_within_5pct_interval": list(wilson_interval(within, n)),
        "psi_final_per_trial": psi_final.tolist(),
        "psi_final_mean": float(psi_final.mean()),
        "psi_at_cap_trials": int(at_cap.sum()),
        "return_std_estimate_final_per_trial": np.asarray(std_estimate_final, dtype=float).tolist(),
    }


def exact_option_returns(model: TabularModel, intra_policy, termination, option_policy, gamma: float):
    """``(initiations [W], mean [W], std [W])`` of one trial's fixed options, exactly: the expected initiations of
    each option per episode (re-picks included, no time limit) and the mean and std of the return after them, pooled
    over the states where they happen (the module docstring). NaN where an option is never initiated or where the
    options need not end an episode (the expected visits are then infinite)."""
    from safevar.tabular import option_model

    S, W, _ = intra_policy.shape
    aug = option_model.option_model(model, termination, option_policy)
    flat = option_model.flat_policy(intra_policy)
    nan = np.full(W, np.nan)
    try:
        ev = exact.evaluate(aug, flat, gamma, visitation=False)
    except ValueError:
        return nan, nan.copy(), nan.copy()
    try:
        visits = option_model.pair_visits(aug, flat)
    except np.linalg.LinAlgError:
        return nan, nan.copy(), nan.copy()
    if not np.all(np.isfinite(visits)):
        return nan, nan.copy(), nan.copy()
    # arrivals[s]: the expected entries into s per episode whose running option then terminates there
    entries = np.einsum("za,zat->zt", flat, np.repeat(model.P, W, axis=0))  # z = s * W + w: P(s'|s, a) per z
    running = np.tile(np.arange(W), S)
    arrivals = (visits[:, None] * entries * termination.T[running]).sum(axis=0)
    choices = (model.start + arrivals) * ~model.terminal  # the states where the policy over options chooses
    initiations = choices[:, None] * option_policy  # [S, W]
    per_episode = initiations.sum(axis=0)
    value = ev.v.reshape(S, W)
    second = (ev.var_v + ev.v**2).reshape(S, W)
    with np.errstate(invalid="ignore", divide="ignore"):
        weights = initiations / per_episode
        mean = (weights * value).sum(axis=0)
        var = (weights * second).sum(axis=0) - mean**2
    std = np.sqrt(np.maximum(var, 0.0))
    never = ~(per_episode > 0)
    mean[never], std[never] = np.nan, np.nan
    return per_episode, mean, std


def option_budget_summary(config: Any, exact_option_stds, psi_final, option_std_final) -> dict:
    """The ``summary.json`` fields of a point with one budget per option: per option, the share of trials whose
    final options' exact std of the return after that option's initiations meets ``B_w`` (and 1.05 ``B_w``), with
    Wilson 95% intervals; ``budget_met_share`` (and ``budget_within_5pct_share``) the share of trials where every
    option with a budget meets it. Each trial's final ``psi_w`` and running estimates are kept. Options with
    ``B_w = 0`` have no budget: their shares are None."""
    budgets = np.array(config.std_budget, dtype=float)
    stds = np.asarray(exact_option_stds, dtype=float)  # [trials, W]
    psi_final = np.asarray(psi_final, dtype=float)
    has = budgets > 0
    known = np.isfinite(stds).all(axis=1)
    n = int(known.sum())

    def shares(tolerance: float):
        ok = stds <= tolerance * budgets  # NaN: not met
        per = [int(ok[known, w].sum()) if has[w] else None for w in range(budgets.size)]
        every = int(ok[known][:, has].all(axis=1).sum())
        return per, every

    met, met_all = shares(1.0)
    within, within_all = shares(TOLERANCE)
    share = lambda k: None if k is None else (k / n if n else float("nan"))  # noqa: E731
    interval = lambda k: None if k is None else list(wilson_interval(k, n))  # noqa: E731
    at_cap = np.isclose(psi_final[:, has], config.psi_max).any(axis=1)
    return {
        "std_budget": budgets.tolist(),
        "budget_met_share": share(met_all),
        "budget_met_interval": interval(met_all),
        "budget_within_5pct_share": share(within_all),
        "budget_within_5pct_interval": interval(within_all),
        "option_budget_met_share": [share(k) for k in met],
        "option_budget_met_interval": [interval(k) for k in met],
        "option_budget_within_5pct_share": [share(k) for k in within],
        "option_budget_within_5pct_interval": [interval(k) for k in within],
        "psi_final_per_trial": psi_final.tolist(),
        "psi_final_mean": float(psi_final.mean()),
        "psi_final_mean_per_option": psi_final.mean(axis=0).tolist(),
        "psi_at_cap_trials": int(at_cap.sum()),
        "option_std_estimate_final_per_trial": np.asarray(option_std_final, dtype=float).tolist(),
    }


def report_arrays(entry: dict, config: Any) -> dict[str, np.ndarray]:
    """A budgeted job's ``budget.*`` arrays, from its summary entry: the budgets ``[C]``, each trial's exact std of
    what they constrain ``[trials, C]`` (the start return, or the return after each option's initiations), its final
    psi ``[trials, W]`` and whether it reached psi_max ``[trials]``."""
    per_option = "exact_option_return_std_per_trial" in entry
    measured = np.asarray(
        entry["exact_option_return_std_per_trial"]
        if per_option
        else entry["exact_start_return_std_per_trial"],
        dtype=float,
    )
    budgets = np.atleast_1d(np.asarray(config.std_budget, dtype=float))
    psi = np.asarray(entry["psi_final_per_trial"], dtype=float).reshape(measured.shape[0], -1)
    return {
        "budget.budget": budgets,
        "budget.measured": measured.reshape(measured.shape[0], -1),
        "budget.psi_final": psi,
        "budget.capped": np.isclose(psi, config.psi_max).any(axis=1),
    }
