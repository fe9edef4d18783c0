"""The power of the spread tests (safevar.analysis.stats): against the F test's closed form on normal data, against
the tests themselves run on the same simulated experiments, and against a brute-force simulation."""

import json
import math

import numpy as np
import pytest

from safevar import report
from safevar.analysis import stats
from safevar.paper import fig3
from test_fig3 import results_tree

NORMAL = stats.pooled_residuals(np.random.default_rng(11).normal(size=100_000))


def bimodal(rng: np.random.Generator, n: int, fast: float) -> np.ndarray:
    """HalfCheetah-like final scores: a slow mode near 1,700 and a fast one near 4,000 (share ``fast``)."""
    return np.where(rng.random(n) < fast, rng.normal(4000, 400, n), rng.normal(1700, 150, n))


@pytest.mark.parametrize(("n_baseline", "n_treated"), [(20, 20), (12, 25)])
def test_the_simulated_f_test_has_the_closed_form_power_on_normal_data(n_baseline, n_treated):
    simulations = 4000
    for ratio in (0.5, 0.69, 0.85):
        exact = stats.f_test_power(ratio, n_baseline, n_treated)
        simulated = stats.spread_power(
            ratio, NORMAL, n_baseline, n_treated, "f_test", simulations=simulations
        )
        assert simulated == pytest.approx(exact, abs=4 * math.sqrt(exact * (1 - exact) / simulations) + 0.005)
    detectable = stats.f_test_detectable_ratio(n_baseline, n_treated)
    assert stats.f_test_power(detectable, n_baseline, n_treated) == pytest.approx(stats.POWER, abs=1e-9)
    assert stats.detectable_ratio(NORMAL, n_baseline, n_treated, "f_test", simulations=simulations) == (
        pytest.approx(detectable, abs=0.015)
    )


def test_the_f_tests_closed_form_gives_the_issues_figures():
    # with no cut the test rejects at its level; the paper's ratio 0.69 has about even odds with 20 per arm
    assert stats.f_test_power(1.0, 20, 20) == pytest.approx(stats.ALPHA, abs=1e-12)
    assert stats.f_test_power(0.69, 20, 20) == pytest.approx(0.47, abs=0.01)
    # a 25% cut needs 77 trials per arm
    assert stats.f_test_detectable_ratio(77, 77) >= 0.75 > stats.f_test_detectable_ratio(76, 76)
    assert stats.trials_needed(0.75, NORMAL, "f_test", simulations=4000) == pytest.approx(77, abs=3)


def test_the_thresholds_are_the_verdicts_of_the_tests_themselves():
    rng = np.random.default_rng(4)
    pool = stats.pooled_residuals(bimodal(rng, 20, 0.3), bimodal(rng, 20, 0.5))
    n_baseline, n_treated, simulations, reps = 7, 5, 60, 200
    base, treated, seeds = stats.simulated_experiments(pool, n_baseline, n_treated, simulations, seed=3)
    by_test = {
        test: stats.detection_thresholds(pool, n_baseline, n_treated, test, simulations=simulations, reps=reps, seed=3)
        for test in ("brown_forsythe", "bootstrap")
    }  # fmt: skip
    checked = 0
    for ratio in (0.3, 0.5, 0.7, 0.9):
        for i in range(simulations):
            x, y = base[i], ratio * treated[i]
            verdicts = {
                "brown_forsythe": stats.brown_forsythe(x, y).p_less < stats.ALPHA,
                "bootstrap": stats.std_ratio(x, y, reps=reps, seed=int(seeds[i])).high < 1,
            }
            for test, thresholds in by_test.items():
                if abs(thresholds[i] - ratio) > 1e-9:  # a verdict at the threshold itself is rounding's
                    assert verdicts[test] == (thresholds[i] > ratio), (test, ratio, i)
                    checked += 1
    assert checked > 400
    # both tests find something at 0.3 and miss something at 0.9 in these experiments: the check is not empty
    for thresholds in by_test.values():
        assert (thresholds > 0.3).any() and (thresholds <= 0.9).any()


def test_the_power_agrees_with_a_brute_force_simulation_of_the_whole_procedure():
    rng = np.random.default_rng(8)
    x, y = bimodal(rng, 10, 0.3), bimodal(rng, 10, 0.6) + 3000  # apart: each arm is centred on its own mean
    ratio, n_baseline, n_treated = 0.45, 10, 8
    pool = stats.pooled_residuals(x, y)
    fast = stats.spread_power(ratio, pool, n_baseline, n_treated, simulations=4000)
    # brute force, written out: centre each arm, pool, draw two arms, scale one, run the test
    residuals = np.concatenate([x - x.mean(), y - y.mean()])
    own = np.random.default_rng(99)
    runs = 3000
    rejected = 0
    for _ in range(runs):
        a = own.choice(residuals, n_baseline)
        b = ratio * own.choice(residuals, n_treated)
        rejected += stats.brown_forsythe(a, b).p_less < 0.05
    brute = rejected / runs
    assert 0.2 < brute < 0.9  # a case where power is neither nil nor certain
    assert fast == pytest.approx(brute, abs=4 * math.sqrt(brute * (1 - brute) * (1 / runs + 1 / 4000)))


def test_the_detectable_ratio_is_where_the_power_crosses_its_target():
    rng = np.random.default_rng(2)
    pool = stats.pooled_residuals(bimodal(rng, 20, 0.3), bimodal(rng, 20, 0.45))
    for test in ("brown_forsythe", "bootstrap"):
        ratio = stats.detectable_ratio(pool, 20, 20, test, simulations=500, reps=200)
        assert 0.2 < ratio < 0.9
        power = [
            stats.spread_power(r, pool, 20, 20, test, simulations=500, reps=200)
            for r in (ratio - 1e-9, ratio)
        ]
        assert power[0] >= stats.POWER > power[1]


def test_the_issues_figures_for_the_brown_forsythe_test_on_normal_data():
    # one-sided at alpha 0.05 a 25% cut needs about 89 trials per arm, and the normal theory agrees
    assert stats.detectable_ratio(NORMAL, 89, 89, simulations=4000) == pytest.approx(0.75, abs=0.015)
    assert stats.normal_detectable_ratio(89, 89) == pytest.approx(0.75, abs=0.01)
    # the issue's "~115" is the two-sided test at 0.05 (one-sided 0.025)
    assert stats.detectable_ratio(NORMAL, 115, 115, alpha=0.025, simulations=4000) == pytest.approx(
        0.75, abs=0.015
    )
    # at equal spreads the one-sided test says "lower" at its level
    assert stats.spread_power(1.0, NORMAL, 20, 20, simulations=4000) == pytest.approx(stats.ALPHA, abs=0.012)
    # with 20 per arm: power at the paper's ratio 0.69 below the F test's (0.47), as the test is less efficient
    assert stats.spread_power(0.69, NORMAL, 20, 20, simulations=4000) == pytest.approx(0.39, abs=0.03)
    for n in (10, 20, 40):
        simulated = stats.detectable_ratio(NORMAL, n, n, simulations=4000)
        assert stats.normal_detectable_ratio(n, n) == pytest.approx(simulated, abs=0.02)
        # the F test is the most powerful on normal data
        assert simulated < stats.f_test_detectable_ratio(n, n)
    for n in (20, 40):  # the large-sample theory of the interval is off by 0.03 at 10 trials per arm
        boot = stats.detectable_ratio(NORMAL, n, n, "bootstrap", simulations=1000)
        assert stats.normal_detectable_ratio(n, n, "bootstrap") == pytest.approx(boot, abs=0.02)


def test_detectable_ratios_are_seeded_and_do_not_depend_on_location_or_scale():
    rng = np.random.default_rng(6)
    x, y = bimodal(rng, 12, 0.3), bimodal(rng, 12, 0.5)
    first = stats.detectable_ratios(x, y, simulations=300, reps=200)
    assert stats.detectable_ratios(x, y, simulations=300, reps=200) == first
    moved = stats.detectable_ratios(10 * x - 5000, 10 * y + 300, simulations=300, reps=200)
    assert moved.brown_forsythe == pytest.approx(first.brown_forsythe, rel=1e-9)
    assert moved.bootstrap == pytest.approx(first.bootstrap, rel=1e-6)
    pool = stats.pooled_residuals(x, y)
    for test in ("brown_forsythe", "bootstrap"):  # the false alarms: what the test says at equal spreads
        alarms = stats.spread_power(1.0, pool, 12, 12, test, simulations=300, reps=200)
        assert getattr(first, f"{test}_false_alarms") == alarms
    other = stats.detectable_ratios(x, y, simulations=300, reps=200, seed=1)
    assert other.brown_forsythe != first.brown_forsythe and other.bootstrap != first.bootstrap
    assert first.sentence().startswith(
        f"with 12 trials per psi this test detects a std ratio of {first.brown_forsythe:.2f} or lower with 80% power"
    )


def test_with_two_trials_per_arm_nothing_is_detectable_and_the_sentence_says_so():
    found = stats.detectable_ratios([1.0, 3.0], [2.0, 2.5], simulations=200, reps=100)
    assert found.brown_forsythe == 0
    assert "cannot detect a lower spread with 80% power" in found.sentence()


def test_fig3_summary_and_printout_carry_the_power_beside_each_spread_test(tmp_path, capsys):
    rng = np.random.default_rng(0)
    finals = {0.0: bimodal(rng, 20, 0.3), 0.15: bimodal(rng, 20, 0.45)}
    summary = fig3.analyse(
        results_tree(tmp_path / "results" / "halfcheetah", finals), tmp_path / "out", reps=300
    )
    found = summary["psi"][1]["spread_test"]["detectable_std_ratio"]
    expected = stats.detectable_ratios(finals[0.0], finals[0.15])
    # the scores come back from the CSV files, rounded in their last digits
    assert found["brown_forsythe"] == pytest.approx(expected.brown_forsythe, rel=1e-9)
    assert found["bootstrap_interval"] == pytest.approx(expected.bootstrap, rel=1e-6)
    assert found["trials"] == {"baseline": 20, "psi": 20} and found["power"] == 0.8 and found["alpha"] == 0.05
    assert found["sentence"].startswith("with 20 trials per psi this test detects a std ratio of ")
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["psi"][1]["spread_test"] == json.loads(
        json.dumps(summary["psi"][1]["spread_test"])
    )
    fig3.print_summary({"halfcheetah": summary})
    assert f"psi 0.15 against psi 0: {found['sentence']}" in capsys.readouterr().out


def test_the_reports_comparison_sentence_carries_the_power(tmp_path):
    rng = np.random.default_rng(1)
    x, y = bimodal(rng, 10, 0.3), bimodal(rng, 10, 0.5)

    class Data:  # the fields of ReportData that comparison reads
        def __init__(self, final):
            self.final, self.spread = final, final[:, None]

    sentence, numbers = report.comparison(Data(x), Data(y), "psi = 0.1", reps=200)
    expected = stats.detectable_ratios(x[:, None], y[:, None])
    assert numbers["detectable"] == expected
    assert (
        f"With 10 trials per psi this test detects a std ratio of {expected.brown_forsythe:.2f} or lower"
        in sentence
    )
