"""What the deep agents' tests share: a tiny training budget and the bit-for-bit comparison of two runs."""

from __future__ import annotations

from typing import Any

import numpy as np

# 2 envs x 64 steps, 4 iterations of 4 minibatches x 2 epochs: a few seconds per run; a time limit of 40 steps,
# not a divisor of the 64-step rollouts, so that kills land mid-episode; a checkpoint every iteration.
TINY_RUN: dict[str, Any] = {
    "total_steps": 512,
    "num_envs": 2,
    "num_steps": 64,
    "num_minibatches": 4,
    "update_epochs": 2,
    "max_episode_steps": 40,
    "checkpoint_every": 1,
    "tensorboard": False,
}


def tiny(config_class: type, **changes: Any) -> Any:
    """``config_class`` with the tiny budget of :data:`TINY_RUN` and ``changes`` on top."""
    return config_class(**{**TINY_RUN, **changes})


def assert_same_run(a: Any, b: Any) -> None:
    """Every parameter, episode and metric (but the wall-clock rate) of two results equal bit for bit."""
    import torch

    assert a.parameters.keys() == b.parameters.keys()
    for key in a.parameters:
        assert torch.equal(a.parameters[key], b.parameters[key]), key
    assert np.array_equal(a.episode_returns, b.episode_returns)
    assert np.array_equal(a.episode_steps, b.episode_steps)
    assert a.metrics.keys() == b.metrics.keys()
    for name in a.metrics:
        if name != "steps_per_second":
            assert np.array_equal(a.metrics[name], b.metrics[name], equal_nan=True), name
