"""The risk numbers users read, recomputed from their written definitions: ``safevar evaluate``'s mean, std and
CVaR(10%) from the stored returns, the report's bias-corrected bootstrap by hand and against scipy's BCa, the
running normalisers against numpy, and the curve helpers of :mod:`safevar.analysis.metrics`."""

from __future__ import annotations

import dataclasses
import json
import math
import statistics

import numpy as np
import pytest

from safevar.analysis import metrics, stats


# ------------------------------------------------------------------------------------- the bootstrap interval
def test_bias_corrected_interval_by_hand():
    # samples 1..100, point 30.5: 30 samples below, z0 = Phi^-1(0.3); the 95% ends are the percentiles
    # Phi(2 z0 -+ 1.96) of the samples (linear interpolation between order statistics)
    samples = np.arange(1.0, 101.0)
    normal = statistics.NormalDist()
    z0, z = normal.inv_cdf(0.30), normal.inv_cdf(0.975)
    q_low, q_high = normal.cdf(2 * z0 - z), normal.cdf(2 * z0 + z)
    low, high = stats._interval(samples, 0.95, 30.5)
    # percentile p of 1..100 with linear interpolation is 1 + 99 p
    assert low == pytest.approx(1 + 99 * q_low, rel=1e-12) and high == pytest.approx(
        1 + 99 * q_high, rel=1e-12
    )
    # by hand, from normal tables: z0 = -0.5244, Phi(-3.0088) = 0.001311, Phi(0.9112) = 0.8189
    assert (low, high) == pytest.approx((1 + 99 * 0.001311, 1 + 99 * 0.8189), abs=2e-3)
    # a sample equal to the point counts half: 40 below and one tie at 41 gives z0 = Phi^-1(0.405)
    low, high = stats._interval(samples, 0.9, 41.0)
    z0, z = normal.inv_cdf(0.405), normal.inv_cdf(0.95)
    assert low == pytest.approx(1 + 99 * normal.cdf(2 * z0 - z), rel=1e-12)
    assert high == pytest.approx(1 + 99 * normal.cdf(2 * z0 + z), rel=1e-12)
    # a point at the median is the plain percentile interval
    assert stats._interval(samples, 0.95, 50.5) == pytest.approx(tuple(np.percentile(samples, [2.5, 97.5])))


def test_bootstrap_of_a_mean_matches_scipys_bca_where_the_acceleration_is_nil():
    # Data symmetric about its mean: the jackknife acceleration of BCa is exactly 0, so BCa is the bias-corrected
    # percentile interval that stats.bootstrap computes; both are Monte Carlo, so they agree to resampling error.
    sps = pytest.importorskip("scipy.stats")
    x = np.array([-4.0, -2.5, -1.0, -0.5, 0.0, 0.5, 1.0, 2.5, 4.0, -3.0, 3.0, 0.2, -0.2]) + 10.0
    ours = stats.bootstrap(x, lambda s: s.mean(axis=(-2, -1)), reps=40_000, seed=1)
    options = {"method": "BCa", "n_resamples": 40_000, "confidence_level": 0.95}
    try:  # scipy >= 1.15 takes rng (and deprecates random_state); older releases only random_state
        theirs = sps.bootstrap((x,), np.mean, rng=np.random.default_rng(2), **options).confidence_interval
    except TypeError:
        theirs = sps.bootstrap(
            (x,), np.mean, random_state=np.random.default_rng(2), **options
        ).confidence_interval
    assert ours.value == pytest.approx(x.mean())
    width = theirs.high - theirs.low
    assert abs(ours.low - theirs.low) < 0.02 * width and abs(ours.high - theirs.high) < 0.02 * width
    # and it is not the plain percentile interval of a skewed statistic: the std's interval is recentred
    skewed = np.random.default_rng(0).lognormal(0.0, 1.0, 12)
    est = stats.std_interval(skewed, reps=20_000)
    n = skewed.size
    samples = stats._spread_stat(
        stats._resample(skewed[:, None], 20_000, np.random.default_rng(0))
    ) * math.sqrt(n / (n - 1))
    plain = np.percentile(samples, [2.5, 97.5])
    assert est.low != pytest.approx(plain[0], rel=1e-3)
    assert (est.low, est.high) == pytest.approx(stats._interval(samples, 0.95, est.value))


def test_bias_corrected_interval_at_its_edges():
    samples = np.arange(1.0, 101.0)
    normal = statistics.NormalDist()
    # a point below every sample: the fraction below is clamped to 1 / (n + 1), not 0 (z0 would be -inf)
    z0, z = normal.inv_cdf(1 / 101), normal.inv_cdf(0.975)
    low, high = stats._interval(samples, 0.95, 0.5)
    assert low == pytest.approx(1 + 99 * normal.cdf(2 * z0 - z), rel=1e-12)
    assert high == pytest.approx(1 + 99 * normal.cdf(2 * z0 + z), rel=1e-12)
    # above every sample: clamped to n / (n + 1)
    z0 = normal.inv_cdf(100 / 101)
    low, high = stats._interval(samples, 0.95, 200.0)
    assert low == pytest.approx(1 + 99 * normal.cdf(2 * z0 - z), rel=1e-12)
    assert high == pytest.approx(1 + 99 * normal.cdf(2 * z0 + z), rel=1e-12)
    # NaN samples are dropped: none left is no interval, one left is that one value
    assert all(math.isnan(v) for v in stats._interval(np.array([np.nan, np.nan]), 0.95, 1.0))
    assert stats._interval(np.array([np.nan, 3.0]), 0.95, 3.0) == (3.0, 3.0)


def test_intervals_are_seeded_by_default_and_a_ratio_over_few_trials_reaches_zero():
    x, y = np.array([1.0, 2.0, 4.0, 7.0, 3.0]), np.array([0.5, 0.1, 0.9])
    mean = stats.bootstrap(x, lambda s: s.mean(axis=(-2, -1)), reps=500)
    assert mean == stats.bootstrap(x, lambda s: s.mean(axis=(-2, -1)), reps=500, seed=0)
    assert stats.std_ratio(x, y, reps=500) == stats.std_ratio(x, y, reps=500, seed=0)
    curves = np.stack([x, x[::-1]], axis=1)
    assert stats.within_policy(curves, reps=500) == stats.within_policy(curves, reps=500, seed=0)
    # y has 3 trials: 3 of its 27 resamples repeat one trial (no spread), so the ratio's lower end is exactly 0
    ratio = stats.std_ratio(x, y, reps=4000)
    assert ratio.low == 0.0 and ratio.value == pytest.approx(np.std(y, ddof=1) / np.std(x, ddof=1))


def test_deviations_are_from_each_columns_median():
    x = np.array([[0.0, 10.0], [1.0, 12.0], [3.0, 20.0]])  # column medians 1 and 12
    np.testing.assert_allclose(stats.deviations(x), [(1 + 2) / 2, 0.0, (2 + 8) / 2])


def test_brown_forsythe_is_defined_for_small_genuine_spreads():
    # spreads of 1e-7 on returns near 1 are data, not rounding (the cut-off is 1000 machine epsilons, ~2e-13)
    sps = pytest.importorskip("scipy.stats")
    x = 1.0 + 1e-7 * np.array([0.0, 3.0, -2.0, 5.0, 1.0, -4.0])
    y = 1.0 + 1e-7 * np.array([0.5, -0.5, 0.2, -0.1, 0.0, 0.3])
    test = stats.brown_forsythe(x, y)
    ref = sps.levene(x, y, center="median")
    assert test.statistic == pytest.approx(ref.statistic, rel=1e-6) and test.p_two_sided == pytest.approx(
        ref.pvalue, rel=1e-6
    )


def test_within_policy_takes_two_episodes_and_a_single_trials_spread_is_nan():
    within = stats.within_policy(np.array([[1.0, 2.0], [3.0, 5.0]]), reps=10)
    assert within.std.value == pytest.approx((np.sqrt(0.5) + np.sqrt(2.0)) / 2)
    with pytest.raises(ValueError, match="episodes >= 2"):
        stats.within_policy(np.array([[1.0], [3.0]]), reps=10)
    from safevar.analysis.risk import std_across_trials

    one = std_across_trials([5.0])
    assert isinstance(one, float) and math.isnan(one)
    assert (
        std_across_trials(np.ones((1, 3))).shape == (3,)
        and np.isnan(std_across_trials(np.ones((1, 3)))).all()
    )


def test_explained_variance_by_hand():
    from safevar.maths import explained_variance

    # Var[target] = 14/9, Var[target - pred] = Var[0, 0, 1] = 2/9: 1 - 1/7
    assert explained_variance(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 4.0])) == pytest.approx(6 / 7)
    assert explained_variance(np.array([5.0, 1.0]), np.array([1.0, 5.0])) == pytest.approx(1 - 16 / 4)
    assert explained_variance(np.array([1.0, 2.0]), np.array([1.0, 2.0])) == 1.0
    assert math.isnan(explained_variance(np.array([1.0, 2.0]), np.array([3.0, 3.0])))  # a constant target


# -------------------------------------------------------------------------------------- the curve helpers
CURVES = np.array([[1.0, 2.0, 4.0, 8.0], [3.0, 2.0, 0.0, 0.0], [2.0, 5.0, 2.0, 1.0]])


def test_curve_helpers_by_hand():
    np.testing.assert_array_equal(metrics.last_window(CURVES, 2), CURVES[:, 2:])
    np.testing.assert_array_equal(metrics.last_window(CURVES, 10), CURVES)  # fewer episodes than the window
    with pytest.raises(ValueError, match="curves must be"):
        metrics.last_window(CURVES[0])
    assert metrics.window_mean(CURVES, 2) == pytest.approx((4 + 8 + 0 + 0 + 2 + 1) / 6)
    # the paper's band: population std across trials per episode, averaged over the window
    band = [np.sqrt(((np.array(col) - np.mean(col)) ** 2).mean()) for col in ([4, 0, 2], [8, 0, 1])]
    assert metrics.across_trial_std(CURVES, 2) == pytest.approx(np.mean(band))
    assert metrics.across_trial_std(CURVES[:1], 2) == 0.0
    mean, std = metrics.mean_and_band(CURVES)
    np.testing.assert_allclose(mean, [2.0, 3.0, 2.0, 3.0])
    np.testing.assert_allclose(std, [np.sqrt(2 / 3), np.sqrt(2.0), np.sqrt(8 / 3), np.sqrt(38 / 3)])


def test_smooth_is_a_trailing_mean_over_fewer_points_at_the_start():
    x = np.array([[1.0, 3.0, 5.0, 7.0, 0.0], [2.0, 2.0, 2.0, 8.0, 8.0]])
    np.testing.assert_allclose(metrics.smooth(x, 3), [[1, 2, 3, 5, 4], [2, 2, 2, 4, 6]])
    np.testing.assert_array_equal(metrics.smooth(x, 1), x)
    np.testing.assert_allclose(metrics.smooth(x[0], 10), np.cumsum(x[0]) / np.arange(1, 6))


# --------------------------------------------------------------------------------- the running normalisers
def test_running_mean_std_equals_numpy_over_uneven_batches():
    normalise = pytest.importorskip("safevar.deep.normalise")
    rng = np.random.default_rng(0)
    batches = [rng.normal([1.0, -3.0, 50.0], [0.1, 2.0, 30.0], (2, n, 3)) for n in (1, 7, 300, 2, 64)]
    batches = [b + np.array([0.0, 5.0])[:, None, None] for b in batches]  # the two trials differ
    data = np.concatenate(batches, axis=1)  # [K, N, 3]
    exact = normalise.RunningMeanStd(2, (3,), epsilon=0.0)
    prior = normalise.RunningMeanStd(2, (3,))  # the default: a pseudo-sample of weight 1e-4, mean 0, var 1
    for b in batches:
        exact.update(b)
        prior.update(b)
    np.testing.assert_allclose(exact.mean, data.mean(axis=1), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(exact.var, data.var(axis=1), rtol=1e-10)
    assert np.all(exact.count == data.shape[1])
    total = data.shape[1] + 1e-4
    mean = data.sum(axis=1) / total
    np.testing.assert_allclose(prior.mean, mean, rtol=1e-12)
    np.testing.assert_allclose(prior.var, (1e-4 * 1.0 + (data**2).sum(axis=1)) / total - mean**2, rtol=1e-9)
    x = data[:, :5]
    expected = np.clip((x - exact.mean[:, None]) / np.sqrt(exact.var[:, None] + 1e-8), -1.5, 1.5)
    np.testing.assert_allclose(exact.normalise(x, 1.5), expected.astype(np.float32), rtol=1e-6)


# ------------------------------------------------------------------------- safevar evaluate's risk numbers
def worst_tenth_mean(returns: np.ndarray) -> float:
    """CVaR(10%) as written: the mean of the worst 10% (here 20 returns: the two smallest)."""
    assert len(returns) == 20
    return float(np.sort(returns)[:2].mean())


def test_evaluate_records_mean_sample_std_and_cvar_of_its_stored_returns(tmp_path):
    pytest.importorskip("torch")
    from deep_helpers import tiny
    from safevar.deep import safe_ppo
    from safevar.runs import evaluate_run

    config = tiny(safe_ppo.Config, env="Pendulum-v1", max_episode_steps=50)
    run_dirs = [tmp_path / "run" / "psi-0" / f"trial-{s}" for s in (1, 2)]
    safe_ppo.train_batch([dataclasses.replace(config, seed=s) for s in (1, 2)], run_dirs=run_dirs)
    record = evaluate_run.evaluate_run(tmp_path / "run", episodes=20, seed=7)
    assert json.loads((tmp_path / "run" / evaluate_run.EVALUATION_FILE).read_text()) == record
    means, stds, tails = [], [], []
    for row, folder in zip(record["trials"], run_dirs, strict=True):
        returns = np.array(row["returns"])
        ckpt = safe_ppo.load_checkpoint(folder / safe_ppo.CHECKPOINT_NAME)
        np.testing.assert_array_equal(
            returns, safe_ppo.evaluate(ckpt, 20, seed=7)
        )  # the returns are the rollouts
        assert returns.std() > 0
        assert row["mean"] == pytest.approx(returns.sum() / 20, rel=1e-12)
        sample_std = math.sqrt(((returns - returns.mean()) ** 2).sum() / 19)  # ddof 1, as safevar report
        assert row["std"] == pytest.approx(sample_std, rel=1e-12)
        assert row["cvar_10"] == pytest.approx(worst_tenth_mean(returns), rel=1e-12)
        means.append(row["mean"])
        stds.append(row["std"])
        tails.append(row["cvar_10"])
    (group,) = record["per_psi"]
    assert group["trials"] == 2 and group["mean"] == pytest.approx(np.mean(means))
    assert group["std_across_trials"] == pytest.approx(abs(means[0] - means[1]) / math.sqrt(2))
    assert group["mean_std"] == pytest.approx(np.mean(stds)) and group["mean_cvar_10"] == pytest.approx(
        np.mean(tails)
    )
    # the report's within-policy std of the same returns is the same number
    within = stats.within_policy(np.array([row["returns"] for row in record["trials"]]), reps=10)
    assert within.std.value == pytest.approx(np.mean(stds)) and within.cvar.value == pytest.approx(
        np.mean(tails)
    )
    assert math.isnan(evaluate_run.within_std(np.array([3.0])))  # one episode: no spread seen


def test_committed_evaluation_files_still_load_and_their_numbers_follow_from_their_returns():
    """Both layouts (``safevar evaluate``'s, with ``trials``, and fig3's one-trial file) and both std conventions
    (files written before the sample std hold the population std); a file too old to hold its returns keeps its
    numbers."""
    from pathlib import Path

    from safevar.analysis.risk import cvar

    files = sorted((Path(__file__).parents[1] / "benchmarks" / "results").rglob("evaluation.json"))
    if not files:
        pytest.skip("no committed evaluation files in this checkout")
    checked = 0
    for path in files:
        record = json.loads(path.read_text())
        for row in record.get("trials", [record]):
            assert all(math.isfinite(row[key]) for key in ("mean", "std", "cvar_10")), path
            if "returns" not in row:
                continue
            returns = np.array(row["returns"])
            assert row["mean"] == pytest.approx(returns.mean(), rel=1e-9), path
            assert row["std"] in (pytest.approx(returns.std(ddof=0)), pytest.approx(returns.std(ddof=1))), (
                path
            )
            assert row["cvar_10"] == pytest.approx(cvar(returns, 0.1), rel=1e-9), path
            checked += 1
    assert checked > 0
