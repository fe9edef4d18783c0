"""A variance budget for the deep agents: the user says how much spread of the return is acceptable, and each trial
of a batch learns its own psi until its spread meets it.

With ``std_budget = B`` the penalty psi of Safe PPO (and of the deep Safe OC) stops being a constant and becomes a
Lagrange multiplier of the constraint ``Std[G] <= B``, where ``G`` is the **raw, undiscounted episode return**: the
figure ``safevar evaluate`` reports and the test episodes' within-policy std measures, whatever ``reward_scale`` or the
return normalisation do to the rewards the critics see. Each trial keeps its own multiplier, starting at the config's
psi, and moves it once per iteration, after the PPO update (tens to hundreds of actor and critic steps per multiplier
step: the slower timescale of Prashanth and Ghavamzadeh's two-timescale condition), by the projected dual ascent of
:func:`safevar.maths.budget.dual_step`::

    psi <- clip(psi + lr_psi * min(std_hat / B - 1, 1), 0, psi_max)

The excess is counted up to 100% (:data:`MAX_EXCESS`), so that psi rises by at most ``lr_psi`` an iteration, as
fast as it can fall: an untrained policy's spread is many times any useful budget (on FrozenPointMass 5-10 B in the
first iterations), and without the bound the multiplier reached a cap of 1 within 17-20 iterations in 9 of 10
trials at B = 4, before the agent had learned to reach the goal, and 7 of them never did
(``benchmarks/RESULTS.md``, "A std budget for Safe PPO").

The spread estimate ``std_hat`` is the running std of the trial's own raw episode returns
(:func:`safevar.maths.budget.running_std`: exponentially weighted moments, a window of about ``1 / spread_rate``
episodes, without weight on the initial zeros), fed with every episode that ended in the iteration; an iteration in
which no episode ended leaves psi where it was. It is in the units of B by construction. The variance critic is not
used for it: sigma estimates the variance of the *discounted* return of *normalised* rewards (with
``variance_lambda`` < 1, of the lambda-return), which does not map back to the raw undiscounted return without a
model of the normaliser and the episode length. What the training episodes' std includes that the final policy's
test std does not is the drift of the policy across the window (a learning agent's returns rise): a window of ~20
episodes keeps that small once the scores level off.

A trial whose multiplier reaches ``psi_max`` is flagged (``psi_capped`` in its metrics; ``psi_at_cap_trials`` in the
summary): the budget may be out of its reach. For the deep agents no exact frontier tells in advance which budgets
are feasible.

:class:`Multipliers` holds every trial's multipliers and moments; an agent calls :meth:`Multipliers.step` with each
trial's finished returns per constraint after its update, reads :attr:`Multipliers.psi` for the next iteration, and
saves and loads it with the trial's checkpoint. With ``C`` constraints over ``W`` psi columns (Safe PPO: 1 and 1; the
deep Safe OC: one budget for every option, ``C = 1``, or one per option, ``C = W``) a single constraint moves every
column by its own projected step from the same estimate (as the tabular Safe OC does), and one per column moves each
column by its own.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from safevar.config import check
from safevar.maths import budget as budget_maths

METRICS = (
    "psi",
    "return_std",
    "psi_capped",
)  # the columns a budgeted trial adds to metrics.csv (one constraint)
MAX_EXCESS = (
    1.0  # the relative excess std_hat / B - 1 that a step counts at most: psi rises <= lr_psi an iteration
)


budgets = budget_maths.budgets  # the config's B_c: one number, or one per option (empty without a budget)


def budgeted(config: Any) -> bool:
    """Whether ``config`` has a std budget (rather than a fixed psi)."""
    return bool(budgets(config))


def check_config(config: Any, columns: int = 1) -> None:
    """The budget fields' checks, one-line errors: ``std_budget`` one number or ``columns`` of them, each > 0 (0 or
    unset: no budget), ``lr_psi`` >= 0, ``psi_max`` > 0 and not below the start psi, ``spread_rate`` in (0, 1], and a
    variance critic to penalise with."""
    value = config.std_budget
    if value is None:
        pass
    else:
        values = tuple(value) if isinstance(value, tuple | list) else (value,)
        check(
            len(values) in (1, columns),
            f"std_budget must be one number or one value per option ({columns}), got {len(values)} values"
            if columns > 1
            else f"std_budget must be one number, got {len(values)} values",
        )
        check(
            all(math.isfinite(v) and v >= 0 for v in values),
            f"std_budget must be a number >= 0 (0: no budget), got {_text(value)}",
        )
        check(
            all(v > 0 for v in values) or all(v == 0 for v in values),
            f"std_budget must be > 0 for every option (or 0 for none), got {_text(value)}",
        )
    check(math.isfinite(config.lr_psi) and config.lr_psi >= 0, f"lr_psi must be >= 0, got {config.lr_psi}")
    check(math.isfinite(config.psi_max) and config.psi_max > 0, f"psi_max must be > 0, got {config.psi_max}")
    check(
        math.isfinite(config.spread_rate) and 0 < config.spread_rate <= 1,
        f"spread_rate must be in (0, 1], got {config.spread_rate}",
    )
    if budgeted(config):
        check(config.variance_critic, "std_budget needs the variance critic (variance_critic=true)")
        start = np.max(np.atleast_1d(np.asarray(config.psi, dtype=float)))
        check(
            start <= config.psi_max,
            f"psi (the multiplier's start, {start:g}) must be <= psi_max ({config.psi_max:g})",
        )


def _text(value: Any) -> str:
    return ",".join(f"{v:g}" for v in value) if isinstance(value, tuple | list) else f"{value:g}"


def metric_names(constraints: int) -> tuple[str, ...]:
    """The metrics.csv columns of ``constraints`` constraints: :data:`METRICS` for one, per option otherwise."""
    if constraints == 1:
        return METRICS
    return tuple(f"{name}_option_{c}" for name in METRICS for c in range(constraints))


class Multipliers:
    """The multipliers of K trials: ``psi [K, W]`` (what the agent penalises with), running moments ``[K, C, 3]``,
    the latest spread estimate ``std [K, C]`` (NaN until an episode has ended) and whether each constraint's
    multiplier has reached ``psi_max`` at any iteration, ``capped [K, C]``."""

    def __init__(self, configs: Sequence[Any], psi: np.ndarray) -> None:
        config = configs[0]
        self.budget = np.asarray(budgets(config), float)  # [C]
        self.psi = np.array(psi, dtype=float)  # [K, W]
        self.lr, self.psi_max, self.rate = config.lr_psi, config.psi_max, config.spread_rate
        k, c = self.psi.shape[0], self.budget.size
        check(c in (1, self.psi.shape[1]), f"{c} budgets for {self.psi.shape[1]} psi columns")
        self.moments = np.zeros((k, c, budget_maths.MOMENTS))
        self.std = np.full((k, c), np.nan)
        self.capped = np.zeros((k, c), bool)

    @property
    def constraints(self) -> int:
        return self.budget.size

    def columns(self, c: int) -> range | list[int]:
        """The psi columns constraint ``c`` moves."""
        return range(self.psi.shape[1]) if self.constraints == 1 else [c]

    def step(self, k: int, returns: Sequence[Sequence[float]]) -> None:
        """Trial k's multiplier step: ``returns[c]`` are the returns that ended in this iteration for constraint
        ``c``, fed in order into its running moments; each constraint with at least one moves its columns once."""
        for c, rets in enumerate(returns):
            if not len(rets):
                continue
            for ret in rets:
                std = budget_maths.running_std(self.moments[k, c], float(ret), self.rate)
            self.std[k, c] = std
            bounded = min(std, (1.0 + MAX_EXCESS) * self.budget[c])  # the excess counted up to MAX_EXCESS
            for w in self.columns(c):
                self.psi[k, w] = budget_maths.dual_step(
                    self.psi[k, w], bounded, self.budget[c], self.lr, self.psi_max
                )
                self.capped[k, c] |= self.psi[k, w] >= self.psi_max

    def row(self, k: int) -> dict[str, float]:
        """Trial k's metrics (:func:`metric_names`): each constraint's psi (its first column), estimate and flag."""
        first = [self.columns(c)[0] for c in range(self.constraints)]
        values = {
            "psi": [self.psi[k, w] for w in first],
            "return_std": list(self.std[k]),
            "psi_capped": [float(flag) for flag in self.capped[k]],
        }
        names = metric_names(self.constraints)
        flat = [float(v) for name in METRICS for v in values[name]]
        return dict(zip(names, flat, strict=True))

    def save(self, k: int) -> dict[str, torch.Tensor]:
        """Trial k's multiplier state, for its checkpoint."""
        return {
            "psi": torch.from_numpy(self.psi[k].copy()),
            "moments": torch.from_numpy(self.moments[k].copy()),
            "std": torch.from_numpy(self.std[k].copy()),
            "capped": torch.from_numpy(self.capped[k].copy()),
        }

    def load(self, k: int, state: dict[str, torch.Tensor]) -> None:
        self.psi[k] = state["psi"].numpy()
        self.moments[k] = state["moments"].numpy()
        self.std[k] = state["std"].numpy()
        self.capped[k] = state["capped"].numpy()


def step_all(multipliers: Multipliers, returns: Sequence[Sequence[Sequence[float]]]) -> dict[str, np.ndarray]:
    """Every trial's multiplier step (``returns[k][c]``: trial k's returns for constraint c that ended in this
    iteration) and the metrics of the iteration, ``{name: [K]}``."""
    rows = []
    for k, trial_returns in enumerate(returns):
        multipliers.step(k, trial_returns)
        rows.append(multipliers.row(k))
    return {name: np.array([row[name] for row in rows]) for name in rows[0]}


def warn_capped(state: Any, k: int, row: dict[str, float], where: str) -> None:
    """Log (logger ``safevar``, once per trial) when trial k's multiplier has reached psi_max."""
    flags = [name for name in row if name.startswith("psi_capped") and row[name]]
    warned = getattr(state, "_capped_warned", None)
    if warned is None:
        warned = state._capped_warned = set()
    if flags and k not in warned:
        warned.add(k)
        config = state.configs[k]
        logging.getLogger("safevar").warning(
            "%s: the multiplier reached psi_max = %g at step %d (std budget %s): the budget may be out of reach "
            "(raise psi_max, or the budget)",
            where, config.psi_max, state.global_step, _text(config.std_budget),
        )  # fmt: skip


class Initiations:
    """The returns that follow each option's initiations, for one budget per option (the deep Safe OC's).

    An initiation is a draw of mu: at an episode start, or where the running option's termination fired (a re-draw
    of the same option counts: the option starts afresh there, and its spread from that state on is what its budget
    constrains). For every env it keeps the episode's initiations in progress as ``(option, return accrued before
    the initiation's step)``; when the episode ends with raw return ``R``, each gives one sample ``R - accrued``, the
    raw undiscounted return from the initiation's step to the end of the episode. A truncated episode gives its
    samples as a finished one does (the std budget's G is the episode's return as it ended)."""

    def __init__(self, trials: int, envs: int, options: int) -> None:
        self.options = options
        self.open: list[list[list[tuple[int, float]]]] = [[[] for _ in range(envs)] for _ in range(trials)]

    def initiate(self, where: np.ndarray, options: np.ndarray, accrued: np.ndarray) -> None:
        """Record the initiations of one step: ``where [K, E]`` mu was drawn, ``options [K, E]`` what it drew,
        ``accrued [K, E]`` the raw return of each env's episode before this step's reward."""
        for k, i in zip(*np.nonzero(where), strict=True):
            self.open[k][i].append((int(options[k, i]), float(accrued[k, i])))

    def end(self, done: np.ndarray, returns: np.ndarray, into: list[list[list[float]]]) -> None:
        """The episodes that ended at this step (``done [K, E]``, their raw returns ``returns [K, E]``): each
        initiation's sample goes to ``into[k][option]``, and the env's record starts empty."""
        for k, i in zip(*np.nonzero(done), strict=True):
            for option, accrued in self.open[k][i]:
                into[k][option].append(float(returns[k, i]) - accrued)
            self.open[k][i] = []

    def fresh(self) -> list[list[list[float]]]:
        """Empty per-trial, per-option sample lists for one iteration."""
        return [[[] for _ in range(self.options)] for _ in self.open]

    def save(self, k: int) -> torch.Tensor:
        """Trial k's initiations in progress as rows ``(env, option, accrued)``, float64."""
        rows = [(i, w, a) for i, env in enumerate(self.open[k]) for w, a in env]
        return torch.tensor(rows, dtype=torch.float64).reshape(-1, 3)

    def load(self, k: int, rows: torch.Tensor) -> None:
        self.open[k] = [[] for _ in self.open[k]]
        for i, w, a in rows.tolist():
            self.open[k][int(i)].append((int(w), float(a)))
