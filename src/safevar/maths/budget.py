"""The variance budget's pure maths, shared by the tabular and the deep agents: a running std of episode returns,
the multiplier's projected dual-ascent step, and the Wilson interval of the share of trials that meet a budget.

A budget ``B`` on the std of the return turns the penalty psi into a Lagrange multiplier of ``Std[G] <= B``. The
spread estimate is an exponentially weighted mean ``m1`` and second moment ``m2`` of the returns, with Sutton and
Barto's unbiased constant step (``rate / o_n``, ``o_n = 1 - (1 - rate)^n``, so no weight rests on the initial
zeros), and ``std_hat = sqrt(max(m2 - m1^2, 0))``; the step is ``psi <- clip(psi + lr_psi (std_hat / B - 1), 0,
psi_max)``, its error relative to B so that ``lr_psi`` does not depend on the reward scale. The tabular kernels
compile these two functions with numba (:mod:`safevar.tabular.budget`); the deep agents call them as they are
(:mod:`safevar.deep.budget`).
"""

from __future__ import annotations

import math
from typing import Any

# The moments' row: the running mean and second moment of the returns and o_n, their weight.
MEAN, SECOND, WEIGHT = 0, 1, 2
MOMENTS = 3
TOLERANCE = 1.05  # the "within 1.05 B" share of the tabular summaries
# the deep summaries' "within 1.1 B" share (100 test episodes a trial are a noisier estimate)
DEEP_TOLERANCE = 1.1


def budgets(config: Any) -> tuple[float, ...]:
    """The std budgets ``B_c`` of a deep agent's ``config`` (empty without a budget): one number, or one per
    option; ``std_budget`` unset or all 0 (or a config without the field) is no budget."""
    value = getattr(config, "std_budget", None)
    if value is None:
        return ()
    values = tuple(value) if isinstance(value, tuple | list) else (value,)
    return () if all(v == 0 for v in values) else tuple(float(v) for v in values)


def running_std(moments, ret, rate):
    """One episode's return ``ret`` into the running moments ``moments`` ``[3]`` (in place); returns the running
    std ``sqrt(max(m2 - m1^2, 0))``."""
    weight = moments[WEIGHT] + rate * (1.0 - moments[WEIGHT])
    step = rate / weight
    moments[WEIGHT] = weight
    moments[MEAN] += step * (ret - moments[MEAN])
    moments[SECOND] += step * (ret * ret - moments[SECOND])
    var = moments[SECOND] - moments[MEAN] * moments[MEAN]
    return math.sqrt(var) if var > 0.0 else 0.0


def dual_step(psi, std_hat, budget, lr_psi, psi_max):
    """The projected dual-ascent step ``clip(psi + lr_psi (std_hat / B - 1), 0, psi_max)``; ``psi`` itself when
    ``budget`` is 0 (no budget)."""
    if budget <= 0.0:
        return psi
    psi = psi + lr_psi * (std_hat / budget - 1.0)
    if psi < 0.0:
        return 0.0
    if psi > psi_max:
        return psi_max
    return psi


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval (95% by default) of a proportion ``successes / n``."""
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact ends where rounding would miss them
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high
