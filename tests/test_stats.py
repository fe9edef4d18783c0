"""safevar.analysis.stats against exact values and the reference implementations."""

import math

import numpy as np
import pytest

from safevar.analysis import stats
from safevar.analysis.metrics import across_trial_std
from safevar.analysis.risk import cvar

sps = pytest.importorskip("scipy.stats")  # the stats extra (brown_forsythe uses scipy too)

RNG = np.random.default_rng(3)
A = RNG.normal(0.0, 2.0, size=40)
B = RNG.normal(0.5, 1.0, size=35)


def test_brown_forsythe_is_levenes_test_with_medians():
    test = stats.brown_forsythe(A, B)
    ref = sps.levene(A, B, center="median")
    assert test.statistic == pytest.approx(ref.statistic, rel=1e-12)
    assert test.p_two_sided == pytest.approx(ref.pvalue, rel=1e-10)
    assert test.p_less == pytest.approx(ref.pvalue / 2, rel=1e-10)  # B spreads less: the one-sided half
    assert stats.brown_forsythe(B, A).p_less == pytest.approx(1 - ref.pvalue / 2, rel=1e-10)


def test_brown_forsythe_is_undefined_with_two_trials_per_group_even_after_rounding():
    # |0.1 - 0.4| and |0.7 - 0.4| differ in their last bits: a pooled variance of ~1e-32, once read as F = 3e30
    assert stats.deviations([0.1, 0.7])[0] != stats.deviations([0.1, 0.7])[1]
    for x, y in [([0.1, 0.7], [0.3, 1.1]), ([1.0, 3.0], [2.0, 2.5]), ([2406.3, 1790.1], [2809.5, 1251.7])]:
        test = stats.brown_forsythe(x, y)
        assert math.isnan(test.statistic) and math.isnan(test.p_two_sided) and math.isnan(test.p_less)
    assert not math.isnan(stats.brown_forsythe([0.1, 0.7, 0.2], [0.3, 1.1, 0.5]).p_less)


def test_brown_forsythe_on_curves_uses_one_deviation_per_trial():
    x = np.array([[0.0, 2.0], [2.0, 4.0], [4.0, 0.0]])  # medians per column 2, 2
    np.testing.assert_allclose(stats.deviations(x), [1.0, 1.0, 2.0])


def test_std_interval_is_the_sample_std_and_seeded():
    est = stats.std_interval(A, reps=500)
    assert est.value == pytest.approx(np.std(A, ddof=1))
    assert est.low < est.value < est.high
    assert stats.std_interval(A, reps=500) == est
    assert stats.std_interval(A, reps=500, seed=1) != est


def test_spread_of_curves_is_the_mean_of_the_column_stds_and_relates_to_the_papers_band():
    curves = RNG.normal(size=(8, 30))
    assert stats.spread(curves) == pytest.approx(np.std(curves, axis=0, ddof=1).mean())
    # the summary's population std (ddof 0) is the same statistic times sqrt((n - 1) / n)
    assert across_trial_std(curves) == pytest.approx(stats.spread(curves) * math.sqrt(7 / 8))


def test_std_ratio_point_and_interval():
    est = stats.std_ratio(A, B, reps=500)
    assert est.value == pytest.approx(np.std(B, ddof=1) / np.std(A, ddof=1))
    assert est.low < est.value < est.high < 1


def test_std_ratio_with_three_trials_has_an_unbounded_upper_end():
    # 1 in 9 resamples of 3 trials repeats one trial (std 0), far more than the 2.5% above the upper percentile,
    # so the ratio's upper end is infinite. 0.1 is a value whose three copies have a mean a bit above 0.1 (their
    # std ~1e-17): before spreads below rounding counted as 0 the end read ~1e15 for such a trial.
    assert np.mean([0.1, 0.1, 0.1]) != 0.1
    est = stats.std_ratio([0.1, 0.4, 0.8], [1.0, 2.0, 4.0], reps=2000)
    assert est.value == pytest.approx(np.std([1.0, 2.0, 4.0], ddof=1) / np.std([0.1, 0.4, 0.8], ddof=1))
    assert est.high == np.inf and 0 <= est.low < est.value
    assert est.text(2).endswith(", inf]")
    # with many trials no resample lacks spread and the interval is the plain bootstrap one, finite
    assert np.isfinite(stats.std_ratio(A, B, reps=500).high)
    # the interpolated percentiles are numpy's where every sample is finite, and infinite where they reach inf
    finite = RNG.normal(size=101)
    assert np.array_equal(stats._percentiles(finite, [2.5, 50, 97.5]), np.percentile(finite, [2.5, 50, 97.5]))
    assert list(stats._percentiles(np.array([1.0, 2.0, 3.0, np.inf]), [50, 60, 90])) == [
        2.5,
        pytest.approx(2.8),
        np.inf,
    ]


def test_rliable_interval_estimates():
    pytest.importorskip("rliable")  # the stats extra
    est = stats.interval_estimates({"a": A, "b": B}, reps=300)
    assert est["a"]["mean"].value == pytest.approx(A.mean())
    assert est["b"]["iqm"].value == pytest.approx(sps.trim_mean(B, 0.25))
    assert est["a"]["mean"].low < A.mean() < est["a"]["mean"].high
    assert stats.interval_estimates({"a": A, "b": B}, reps=300) == est  # seeded


def test_probability_of_improvement_hand_worked():
    pytest.importorskip("rliable")  # the stats extra
    assert stats.probability_of_improvement([0.0, 1.0], [2.0, 3.0], reps=200).value == 1.0
    assert stats.probability_of_improvement([2.0, 3.0], [0.0, 1.0], reps=200).value == 0.0
    # y = [1, 2] against x = [1, 0]: pairs (1>1 tie .5, 1>0 1, 2>1 1, 2>0 1) -> 3.5 / 4
    assert stats.probability_of_improvement([1.0, 0.0], [1.0, 2.0], reps=200).value == pytest.approx(0.875)


def test_performance_profile_is_the_fraction_above_tau():
    profiles = stats.performance_profiles({"x": [1.0, 2.0, 3.0, 4.0]}, [0.0, 2.0, 4.0], reps=200)
    profile, low, high = profiles["x"]
    np.testing.assert_allclose(profile, [1.0, 0.5, 0.0])
    assert np.all(low <= profile) and np.all(profile <= high)


def test_within_policy_std_and_cvar():
    returns = RNG.normal(size=(6, 50))
    risk = stats.within_policy(returns, 0.1, reps=300)
    assert risk.std.value == pytest.approx(returns.std(axis=1, ddof=1).mean())
    assert risk.cvar.value == pytest.approx(np.mean([cvar(r, 0.1) for r in returns]))
    with pytest.raises(ValueError):
        stats.within_policy(returns[:, :1])


def test_one_trial_is_an_error_not_a_number():
    with pytest.raises(ValueError, match="at least 2 trials"):
        stats.std_interval([1.0])


def test_the_std_interval_is_recentred_on_the_estimate_and_covers_the_truth():
    # Fig. 1-like spreads: the std across 50 trials of each of 100 episodes, averaged over the episodes. Resampled
    # trials repeat, so every resampled std is smaller: the plain percentile interval ended just above the
    # estimate (18.70 in [16.39, 18.85] on a real run). The bias-corrected one must hold the estimate well inside.
    rng = np.random.default_rng(5)
    curves = rng.normal(0.0, 16.0, size=(50, 100))
    est = stats.std_interval(curves, reps=1000)
    low_gap, high_gap = est.value - est.low, est.high - est.value
    assert 0.5 < high_gap / low_gap < 2.0, est
    # coverage of the true std for single columns of 20 trials (nominal 95%), over independent data sets
    covered = 0
    for k in range(200):
        sample = np.random.default_rng(100 + k).normal(0.0, 3.0, size=20)
        interval = stats.std_interval(sample, reps=400, seed=k)
        covered += interval.low <= 3.0 <= interval.high
    assert covered >= 170, covered  # >= 85%; the percentile bootstrap of a std under-covers at n = 20


def test_risk_return_figures_are_the_per_trial_closed_forms_averaged():
    """Trial i's test returns are mu_i +- s_i (half each): mean mu_i, std s_i * sqrt(n/(n-1)), CVaR(10%) mu_i - s_i."""
    mus, ss, n = np.array([10.0, 20.0, 30.0, 40.0]), np.array([1.0, 2.0, 5.0, 3.0]), 20
    signs = np.tile([1.0, -1.0], n // 2)
    returns = mus[:, None] + ss[:, None] * signs[None, :]
    std = ss * np.sqrt(n / (n - 1))
    rr = stats.risk_return(returns, mv_lambda=0.5, alpha=0.1, reps=500)
    assert rr.mean.value == pytest.approx(mus.mean())
    assert rr.within_std.value == pytest.approx(std.mean())
    assert rr.cvar.value == pytest.approx((mus - ss).mean())
    assert rr.sharpe.value == pytest.approx((mus / std).mean())
    assert rr.mean_variance.value == pytest.approx((mus - 0.5 * std**2).mean())
    assert rr.across_std.value == pytest.approx(np.std(mus, ddof=1))
    for est in (rr.mean, rr.within_std, rr.cvar, rr.sharpe, rr.mean_variance, rr.across_std):
        assert est.low <= est.value <= est.high and est.low < est.high
    assert stats.risk_return(returns).mean_variance is None


def test_risk_return_refuses_bad_input():
    with pytest.raises(ValueError, match="trials >= 2"):
        stats.risk_return(np.zeros((1, 10)))
    with pytest.raises(ValueError, match="mv_lambda"):
        stats.risk_return(np.ones((3, 10)), mv_lambda=-1.0)
    constant = stats.risk_return(np.ones((3, 10)) * np.arange(3)[:, None])
    assert np.isnan(constant.sharpe.value)  # no spread within a policy: no Sharpe ratio


def test_an_interval_of_undefined_values_is_nan_not_an_error():
    """Trials too short to finish an episode have NaN scores: the report then shows no interval, it does not
    fail inside numpy."""
    nan = np.full(3, np.nan)
    for estimate in (stats.std_interval(nan, reps=50), stats.std_ratio(np.arange(3.0), nan, reps=50)):
        assert np.isnan(estimate.value) and np.isnan(estimate.low) and np.isnan(estimate.high)
    good = stats.std_interval(np.arange(5.0), reps=50)  # defined values keep a finite interval
    assert np.isfinite(good.low) and good.low <= good.value <= good.high


def test_equal_scores_get_equal_intervals_whatever_stands_beside_them():
    """One seed stream per group: identical runs (psi 0 at two lr_sigma values, say) no longer get slightly
    different intervals because the other group consumed part of a shared stream first."""
    pytest.importorskip("rliable")
    rng = np.random.default_rng(3)
    same = rng.normal(size=12)
    other = rng.normal(size=12)
    out = stats.interval_estimates({"a": same, "b": same.copy(), "c": other}, reps=200)
    assert out["a"] == out["b"]
    alone = stats.interval_estimates({"b": same.copy()}, reps=200)
    assert alone["b"] == out["b"]


def test_chance_mean_reaches_is_the_binomial_tail_for_two_point_scores():
    # Scores 0 or 1, a share p of ones: the mean of n draws reaches b iff the count of ones is >= ceil(n b),
    # a binomial tail, exactly.
    scores = np.array([0.0] * 7 + [1.0] * 3)  # p = 0.3
    n, bar, reps = 10, 0.3, 200_000
    exact = sum(math.comb(n, k) * 0.3**k * 0.7 ** (n - k) for k in range(3, n + 1))  # 0.6172
    got = stats.chance_mean_reaches(scores, bar, n, reps=reps, seed=1)
    assert abs(got - exact) < 4 * math.sqrt(exact * (1 - exact) / reps)
    # a bar between two counts: ceil(10 * 0.35) = 4 ones
    exact4 = sum(math.comb(n, k) * 0.3**k * 0.7 ** (n - k) for k in range(4, n + 1))  # 0.3504
    got4 = stats.chance_mean_reaches(scores, 0.35, n, reps=reps, seed=1)
    assert abs(got4 - exact4) < 4 * math.sqrt(exact4 * (1 - exact4) / reps)


def test_chance_mean_reaches_edges_and_seed():
    scores = [1600.0, 1700.0, 4000.0]
    assert stats.chance_mean_reaches(scores, 1600.0, 5) == 1.0  # every mean is >= the minimum
    assert stats.chance_mean_reaches(scores, 4000.01, 5) == 0.0
    assert stats.chance_mean_reaches(scores, 2200.0, 10, seed=3) == stats.chance_mean_reaches(
        scores, 2200.0, 10, seed=3
    )
    for bad in ([], [[1.0, 2.0]], [1.0, float("nan")]):
        with pytest.raises(ValueError):
            stats.chance_mean_reaches(bad, 0.0, 3)
    with pytest.raises(ValueError):
        stats.chance_mean_reaches(scores, 0.0, 0)
