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
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from safevar import exact
from safevar.envs.model import TabularModel
from safevar.maths import budget as budget_maths

# The moments' row (MEAN, SECOND, WEIGHT) and the two steps, compiled for the kernels from safevar.maths.budget.
MEAN, SECOND, WEIGHT, MOMENTS = budget_maths.MEAN, budget_maths.SECOND, budget_maths.WEIGHT, budget_maths.MOMENTS
running_std = njit(cache=True)(budget_maths.running_std)
dual_step = njit(cache=True)(budget_maths.dual_step)
wilson_interval = budget_maths.wilson_interval
TOLERANCE = budget_maths.TOLERANCE


def check_config(config: Any) -> None:
    """The budget fields' own checks (``std_budget``, ``lr_psi``, ``psi_max``, ``spread_rate``), one-line errors."""
    budget = config.std_budget
    if budget is not None and not (math.isfinite(budget) and budget >= 0):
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
    """Whether ``config`` has a budget (``std_budget`` set and > 0) rather than a fixed psi."""
    return config.std_budget is not None and config.std_budget > 0


def kernel_budget(config: Any) -> float:
    """``B`` for the kernels, 0.0 without a budget (the multiplier then stays at psi)."""
    return float(config.std_budget) if budgeted(config) else 0.0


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
    """Refuse a budget below the smallest std of the map's exact frontier, with one line that names it."""
    if not budgeted(config):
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
