"""The shared maths against hand-worked values and slow reference loops written here in plain Python."""

from __future__ import annotations

import numpy as np
import pytest

from safevar.maths import (
    discounted_returns,
    gae,
    gamma_bar,
    lambda_returns,
    td_error,
    variance_gae,
    variance_td_target,
)

# One trajectory of T = 3 used by the hand-worked cases.
REWARDS = [1.0, 2.0, 3.0]
VALUES = [0.5, 1.0, 1.5, 2.0]
GAMMA, LAM = 0.9, 0.5


# -- slow references -----------------------------------------------------------------------------------------


def reference_gae(rewards, discounts, values, lam, ends=None, next_values=None):
    """A_t = sum_k prod_{j<k} (discount lam (1 - end))_{t+j} delta_{t+k}, forward sums over python lists."""
    T = len(rewards)
    ends = ends or [False] * T
    deltas = []
    for t in range(T):
        nxt = next_values[t] if (ends[t] and next_values is not None) else values[t + 1]
        deltas.append(rewards[t] + discounts[t] * nxt - values[t])
    out = []
    for t in range(T):
        total, weight = 0.0, 1.0
        for k in range(t, T):
            total += weight * deltas[k]
            weight *= discounts[k] * lam * (0.0 if ends[k] else 1.0)
        out.append(total)
    return out


def reference_returns(rewards, discounts, bootstrap, ends=None, next_values=None):
    """G_t = sum_k prod_{j<k} discount_{t+j} r_{t+k}, stopping at an episode end (bootstrapped there)."""
    T = len(rewards)
    ends = ends or [False] * T
    out = []
    for t in range(T):
        total, weight = 0.0, 1.0
        for k in range(t, T):
            total += weight * rewards[k]
            weight *= discounts[k]
            if ends[k]:
                total += weight * (next_values[k] if next_values is not None else 0.0)
                break
        else:
            total += weight * bootstrap
        out.append(total)
    return out


def random_batch(seed, T=40, batch=(2, 3)):
    rng = np.random.default_rng(seed)
    shape = (T, *batch)
    rewards = rng.normal(size=shape)
    terminated = rng.random(shape) < 0.1
    truncated = ~terminated & (rng.random(shape) < 0.1)
    discounts = 0.97 * ~terminated
    values = rng.normal(size=(T + 1, *batch))
    next_values = rng.normal(size=shape)
    return rewards, discounts, values, terminated | truncated, next_values


def columns(*arrays):
    """Iterate over the trailing batch index, yielding python lists per array."""
    batch = arrays[0].shape[1:]
    for idx in np.ndindex(*batch):
        yield idx, [a[(slice(None), *idx)].tolist() for a in arrays]


# -- gamma_bar, td_error, variance_td_target -----------------------------------------------------------------


def test_gamma_bar():
    assert gamma_bar(0.99, 0.6) == pytest.approx(0.352836, abs=1e-12)
    assert gamma_bar(0.99, 1.0) == pytest.approx(0.9801, abs=1e-12)
    assert gamma_bar(0.5, 0.0) == 0.0
    assert isinstance(gamma_bar(0.9, 0.9), float)


def test_td_error():
    # r + discount * v_t - v_tm1; a terminal step (discount 0) does not bootstrap.
    got = td_error([1.0, -2.0, 0.5], [0.9, 0.0, 0.9], [10.0, 10.0, 2.0], [3.0, 1.0, 0.0])
    np.testing.assert_allclose(got, [1 + 9 - 3, -2 - 1, 0.5 + 1.8], atol=1e-12)
    assert td_error(1, 0.5, 2, 1).shape == ()
    # Broadcasts over trailing batch axes.
    got = td_error(np.ones((2, 3)), 0.5, np.full((2, 3), 4.0), np.zeros((2, 3)))
    np.testing.assert_allclose(got, np.full((2, 3), 3.0))


def test_variance_td_target():
    got = variance_td_target([2.0, -3.0, 0.5], [0.81, 0.81, 0.0], [10.0, 1.0, 100.0])
    np.testing.assert_allclose(got, [4 + 8.1, 9 + 0.81, 0.25], atol=1e-12)
    assert np.all(variance_td_target(-np.arange(4.0), 0.0, 0.0) >= 0)


# -- GAE -----------------------------------------------------------------------------------------------------


def test_gae_hand_worked():
    # deltas: 1 + .9*1 - .5 = 1.4; 2 + .9*1.5 - 1 = 2.35; 3 + .9*2 - 1.5 = 3.3; carry gamma*lam = 0.45
    got = gae(REWARDS, GAMMA, VALUES, LAM)
    np.testing.assert_allclose(got, [1.4 + 0.45 * 3.835, 2.35 + 0.45 * 3.3, 3.3], atol=1e-12)
    np.testing.assert_allclose(got, [3.12575, 3.835, 3.3], atol=1e-12)


def test_gae_termination_mid_rollout():
    # Terminated at t = 1: delta_1 = 2 - 1 (no bootstrap) and nothing flows back across it; values[2] starts a
    # new episode.
    discounts = [GAMMA, 0.0, GAMMA]
    expected = [1.4 + 0.45 * 1.0, 1.0, 3.3]
    np.testing.assert_allclose(gae(REWARDS, discounts, VALUES, LAM), expected, atol=1e-12)
    got = gae(REWARDS, discounts, VALUES, LAM, ends=[False, True, False])
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_gae_truncation_mid_rollout_bootstraps_from_the_final_observation():
    # Truncated at t = 1: the final observation is worth 4, the next entry of values belongs to a new episode.
    ends = [False, True, False]
    next_values = [123.0, 4.0, -7.0]  # only the entry where ends is True may be used
    got = gae(REWARDS, GAMMA, VALUES, LAM, ends=ends, next_values=next_values)
    delta_1 = 2 + 0.9 * 4 - 1  # 4.6
    np.testing.assert_allclose(got, [1.4 + 0.45 * delta_1, delta_1, 3.3], atol=1e-12)
    np.testing.assert_allclose(got, [3.47, 4.6, 3.3], atol=1e-12)


def test_gae_lambda_extremes():
    # lambda = 0: one-step TD errors; lambda = 1: Monte Carlo return minus the value.
    np.testing.assert_allclose(gae(REWARDS, GAMMA, VALUES, 0.0), [1.4, 2.35, 3.3], atol=1e-12)
    mc = [1 + 0.9 * 2 + 0.81 * 3 + 0.729 * 2, 2 + 0.9 * 3 + 0.81 * 2, 3 + 0.9 * 2]
    np.testing.assert_allclose(gae(REWARDS, GAMMA, VALUES, 1.0), np.array(mc) - VALUES[:3], atol=1e-12)


def test_gae_trailing_batch_dims_and_the_three_cases_side_by_side():
    rewards = np.array([REWARDS] * 3).T  # [T, 3]
    discounts = np.array([[GAMMA] * 3, [GAMMA, 0.0, GAMMA], [GAMMA] * 3])
    values = np.array([VALUES] * 3).T
    ends = np.array([[False] * 3, [False, True, True], [False] * 3])
    next_values = np.array([[0.0] * 3, [0.0, 99.0, 4.0], [0.0] * 3])
    got = gae(rewards, discounts, values, LAM, ends=ends, next_values=next_values)
    expected = np.array([[3.12575, 3.835, 3.3], [1.85, 1.0, 3.3], [3.47, 4.6, 3.3]]).T
    np.testing.assert_allclose(got, expected, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("lam", [0.0, 0.6, 0.95, 1.0])
def test_gae_matches_the_slow_reference(seed, lam):
    rewards, discounts, values, ends, next_values = random_batch(seed)
    assert ends.any() and (ends & (discounts > 0)).any()  # both terminations and truncations inside
    got = gae(rewards, discounts, values, lam, ends=ends, next_values=next_values)
    assert got.shape == rewards.shape
    for idx, (r, d, v, e, nv) in columns(rewards, discounts, values, ends, next_values):
        np.testing.assert_allclose(got[(slice(None), *idx)], reference_gae(r, d, v, lam, e, nv), atol=1e-10)
    # And without ends: only termination (discount 0) cuts the sums.
    got = gae(rewards, discounts, values, lam)
    for idx, (r, d, v) in columns(rewards, discounts, values):
        np.testing.assert_allclose(got[(slice(None), *idx)], reference_gae(r, d, v, lam), atol=1e-10)


def test_gae_does_not_modify_its_inputs():
    rewards, discounts, values, ends, next_values = random_batch(5)
    copies = [a.copy() for a in (rewards, discounts, values, ends, next_values)]
    gae(rewards, discounts, values, 0.9, ends=ends, next_values=next_values)
    for a, b in zip((rewards, discounts, values, ends, next_values), copies, strict=True):
        np.testing.assert_array_equal(a, b)


def test_gae_errors():
    with pytest.raises(ValueError, match="one step longer"):
        gae(REWARDS, GAMMA, VALUES[:3], LAM)
    with pytest.raises(ValueError, match="next_values needs ends"):
        gae(REWARDS, GAMMA, VALUES, LAM, next_values=[0.0, 0.0, 0.0])


# -- lambda-returns, variance-GAE, discounted returns --------------------------------------------------------


def test_lambda_returns():
    np.testing.assert_allclose(
        lambda_returns(REWARDS, GAMMA, VALUES, LAM), [3.12575 + 0.5, 3.835 + 1.0, 3.3 + 1.5], atol=1e-12
    )
    got = lambda_returns(REWARDS, GAMMA, VALUES, LAM, ends=[False, True, False], next_values=[0.0, 4.0, 0.0])
    np.testing.assert_allclose(got, [3.97, 5.6, 4.8], atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_lambda_one_returns_are_the_bootstrapped_discounted_returns(seed):
    rewards, discounts, values, ends, next_values = random_batch(seed)
    got = lambda_returns(rewards, discounts, values, 1.0, ends=ends, next_values=next_values)
    expected = discounted_returns(rewards, discounts, values[-1], ends=ends, next_values=next_values)
    np.testing.assert_allclose(got, expected, atol=1e-10)


def test_variance_gae_hand_worked():
    # Variance critic: reward delta^2 = [1, 4, 0.25], discount gamma_bar = 0.81, carry 0.81 * 0.5 = 0.405.
    deltas, sigmas = [1.0, -2.0, 0.5], [1.0, 2.0, 3.0, 4.0]
    d = [1 + 0.81 * 2 - 1, 4 + 0.81 * 3 - 2, 0.25 + 0.81 * 4 - 3]  # 1.62, 4.43, 0.49
    a2 = d[2]
    a1 = d[1] + 0.405 * a2
    a0 = d[0] + 0.405 * a1
    got = variance_gae(deltas, 0.81, sigmas, 0.5)
    np.testing.assert_allclose(got, [a0, a1, a2], atol=1e-12)
    np.testing.assert_allclose(got, [3.49452225, 4.62845, 0.49], atol=1e-12)
    # Truncated at t = 1 with the variance of the final observation 10.
    got = variance_gae(deltas, 0.81, sigmas, 0.5, ends=[False, True, False], next_sigmas=[0.0, 10.0, 0.0])
    d1 = 4 + 8.1 - 2
    np.testing.assert_allclose(got, [1.62 + 0.405 * d1, d1, 0.49], atol=1e-12)


@pytest.mark.parametrize("seed", [3, 4])
def test_variance_gae_matches_the_slow_reference(seed):
    deltas, discounts, sigmas, ends, next_sigmas = random_batch(seed)
    discounts_bar = discounts**2
    sigmas, next_sigmas = np.abs(sigmas), np.abs(next_sigmas)
    got = variance_gae(deltas, discounts_bar, sigmas, 0.8, ends=ends, next_sigmas=next_sigmas)
    for idx, (dl, db, sg, e, ns) in columns(deltas, discounts_bar, sigmas, ends, next_sigmas):
        squared = [x * x for x in dl]
        np.testing.assert_allclose(
            got[(slice(None), *idx)], reference_gae(squared, db, sg, 0.8, e, ns), atol=1e-10
        )


def test_discounted_returns_hand_worked():
    np.testing.assert_allclose(discounted_returns(REWARDS, GAMMA), [1 + 1.8 + 2.43, 2 + 2.7, 3], atol=1e-12)
    np.testing.assert_allclose(discounted_returns(REWARDS, GAMMA, 10.0), [12.52, 12.8, 12.0], atol=1e-12)
    # Terminated at t = 1 (discount 0): the bootstrap never reaches t <= 1.
    np.testing.assert_allclose(
        discounted_returns(REWARDS, [GAMMA, 0.0, GAMMA], 10.0), [2.8, 2.0, 12.0], atol=1e-12
    )
    # Truncated at t = 1: restart there from the final observation's value 4 (or 0 when none is given).
    ends = [False, True, False]
    got = discounted_returns(REWARDS, GAMMA, 10.0, ends=ends, next_values=[0.0, 4.0, 0.0])
    np.testing.assert_allclose(got, [6.04, 5.6, 12.0], atol=1e-12)
    np.testing.assert_allclose(
        discounted_returns(REWARDS, GAMMA, 10.0, ends=ends), [2.8, 2.0, 12.0], atol=1e-12
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_discounted_returns_match_the_slow_reference(seed):
    rewards, discounts, values, ends, next_values = random_batch(seed)
    bootstrap = values[-1]
    got = discounted_returns(rewards, discounts, bootstrap, ends=ends, next_values=next_values)
    for idx, (r, d, e, nv) in columns(rewards, discounts, ends, next_values):
        expected = reference_returns(r, d, float(bootstrap[idx]), e, nv)
        np.testing.assert_allclose(got[(slice(None), *idx)], expected, atol=1e-10)
    got = discounted_returns(rewards, discounts, bootstrap)
    for idx, (r, d) in columns(rewards, discounts):
        np.testing.assert_allclose(
            got[(slice(None), *idx)], reference_returns(r, d, float(bootstrap[idx])), atol=1e-10
        )
