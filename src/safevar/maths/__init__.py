"""Pure maths shared by every agent: arrays in, arrays out, no state.

Conventions (after rlax): a step's inputs carry the suffix of the step they come from; termination is folded into
``discounts`` (``gamma * (1 - terminated)``); ``values`` is one step longer than ``rewards`` for a single trajectory.
"""

from safevar.maths.diagnostics import explained_variance
from safevar.maths.mean_variance import mvpi_reward
from safevar.maths.returns import (
    discounted_returns,
    gae,
    gamma_bar,
    lambda_returns,
    td_error,
    variance_gae,
    variance_td_target,
)

__all__ = [
    "discounted_returns",
    "explained_variance",
    "gae",
    "gamma_bar",
    "lambda_returns",
    "mvpi_reward",
    "td_error",
    "variance_gae",
    "variance_td_target",
]
