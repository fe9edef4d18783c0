"""Bias of the learned variance critic against its exact target, with and without eligibility traces.

Run: ``.venv/bin/python benchmarks/critic_bias.py``. Policy evaluation (``lr_theta = 0``: the uniform policy) with
the paper's step sizes (``lr_critic`` 0.05, ``lr_sigma`` 0.02, gamma 0.99), on the paper's map and on a small map.
The target of the direct critic is :func:`safevar.exact.lambda_return_variance` (``Var[G^lambda]``; ``Var[G]`` at
lambda = 1). The table gives, for each setting, the sum of the learned sigma over the live pairs (mean over
trials) divided by the sum of the exact target, minus 1, and the same for |Q - q| relative to the mean |q|.
Not a test: a measurement, printed as a table.
"""

from __future__ import annotations

import argparse

import numpy as np

import safevar  # noqa: F401
from safevar import exact
from safevar.envs import build_model, make_model
from safevar.tabular import safe_ac

SMALL_MAP = "\n".join(["wwwwww", "w  f w", "w ff w", "w   Gw", "wwwwww"])
SETTINGS = ((False, 1.0), (False, 0.6), (True, 0.6), (True, 1.0))  # (traces, lambda)


def bias(model, config: safe_ac.Config) -> tuple[float, float]:
    result = safe_ac.train(config, model)
    policy = exact.uniform_policy(model)
    target = exact.lambda_return_variance(model, policy, config.gamma, config.lam)
    q = exact.evaluate(model, policy, config.gamma, visitation=False).q
    live = ~model.terminal
    sigma_bias = result.sigma.mean(axis=0)[live].sum() / target[live].sum() - 1.0
    q_error = np.abs(result.q.mean(axis=0)[live] - q[live]).mean() / np.abs(q[live]).mean()
    return float(sigma_bias), float(q_error)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--episodes", type=int, default=2000)
    args = parser.parse_args()
    maps = {
        "paper (104 states)": make_model("safevar/FourRooms-v0"),
        "small (12 states)": build_model(SMALL_MAP),
    }
    print(f"{'map':>20} {'traces':>6} {'lambda':>6} {'sigma bias':>10} {'Q error':>8}")
    for name, model in maps.items():
        for traces, lam in SETTINGS:
            config = safe_ac.Config(
                lam=lam, traces=traces, lr_theta=0.0, trials=args.trials, episodes=args.episodes, seed=1
            )
            sigma_bias, q_error = bias(model, config)
            print(f"{name:>20} {traces!s:>6} {lam:>6g} {sigma_bias:>+10.1%} {q_error:>8.1%}")


if __name__ == "__main__":
    main()
