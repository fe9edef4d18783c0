"""Risk metrics against hand-worked values."""

import math

import numpy as np
import pytest

from safevar.analysis.risk import cvar, std_across_trials


def test_cvar_is_the_mean_of_the_worst_tenth():
    returns = np.arange(1.0, 101.0)  # 1 .. 100: the worst 10 are 1 .. 10
    assert cvar(returns, 0.1) == pytest.approx(5.5)
    assert cvar(np.random.default_rng(0).permutation(returns), 0.1) == pytest.approx(5.5)


def test_cvar_hand_worked_small_samples():
    assert cvar([5.0, 1.0, 3.0, 2.0, 4.0], 0.4) == pytest.approx(1.5)  # worst two: 1, 2
    # 10 returns, alpha 0.25: 2.5 returns in the tail -> (1 + 2 + 0.5 * 3) / 2.5 = 1.8
    assert cvar(np.arange(1.0, 11.0), 0.25) == pytest.approx(1.8)
    # fewer returns than 1 / alpha: the single worst return carries the whole tail
    assert cvar([7.0, -3.0, 2.0], 0.1) == pytest.approx(-3.0)
    assert cvar([-1.0, 4.0, 9.0], 1.0) == pytest.approx(4.0)  # alpha 1 is the mean


def test_cvar_is_the_lower_tail_and_rejects_bad_input():
    returns = [0.0, 10.0, 100.0, 1000.0]
    assert cvar(returns, 0.25) == 0.0
    for bad in ([], [1.0, float("nan")]):
        with pytest.raises(ValueError):
            cvar(bad)
    for alpha in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError):
            cvar(returns, alpha)


def test_std_across_trials_is_the_sample_std():
    assert std_across_trials([1.0, 3.0]) == pytest.approx(math.sqrt(2.0))
    curves = np.array([[0.0, 1.0, 2.0], [2.0, 1.0, 6.0]])  # (trials, steps)
    np.testing.assert_allclose(std_across_trials(curves), [math.sqrt(2.0), 0.0, math.sqrt(8.0)])
    assert std_across_trials([1.0, 3.0], ddof=0) == pytest.approx(1.0)
    assert math.isnan(std_across_trials([4.0]))
