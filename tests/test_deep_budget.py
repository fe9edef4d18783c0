"""The deep agents' std budget: the multiplier's maths against hand-worked values, Safe PPO's psi trace replayed from
its own episodes, the psi the update used, resume, the summary's share against the test episodes, bad input."""

from __future__ import annotations

import dataclasses
import math
import types

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from deep_helpers import assert_same_run, tiny  # noqa: E402 - after the importorskip
from safevar.deep import budget, safe_ppo  # noqa: E402
from safevar.deep.safe_ppo import CHECKPOINT_NAME, Config, load_checkpoint, train, train_batch  # noqa: E402
from safevar.maths import budget as budget_maths  # noqa: E402
from safevar.runs import deep_family  # noqa: E402
from safevar.runs.algorithms import Point  # noqa: E402

pytestmark = pytest.mark.deep

TINY = tiny(Config, env="Pendulum-v1", max_episode_steps=20)  # 20-step episodes: several end in every rollout
BUDGETED = dataclasses.replace(TINY, std_budget=5.0, lr_psi=0.05, psi=0.1)


# ------------------------------------------------------------------------------------------- the multiplier
def _stepped(returns, rate, budget_value, lr, psi_max, psi=0.0):
    """The running std and psi after feeding ``returns`` in order, worked out with the closed form of the
    unbiased constant-step moments: weights rate (1 - rate)^(n - i) / (1 - (1 - rate)^n)."""
    n = len(returns)
    weights = np.array([rate * (1 - rate) ** (n - 1 - i) for i in range(n)])
    weights /= 1 - (1 - rate) ** n
    mean = np.sum(weights * returns)
    std = math.sqrt(max(np.sum(weights * np.square(returns)) - mean**2, 0.0))
    return std, min(max(psi + lr * min(std / budget_value - 1, 1.0), 0.0), psi_max)


def test_one_step_of_a_trial_feeds_every_return_then_moves_psi_once():
    config = dataclasses.replace(BUDGETED, std_budget=4.0, lr_psi=0.1, spread_rate=0.3, psi_max=0.5)
    m = budget.Multipliers([config, config], np.array([[0.1], [0.2]]))
    m.step(0, [[10.0, 2.0, 7.0]])
    std, psi = _stepped(np.array([10.0, 2.0, 7.0]), 0.3, 4.0, 0.1, 0.5, psi=0.1)
    assert m.std[0, 0] == pytest.approx(std, rel=1e-12)
    assert m.psi[0, 0] == pytest.approx(psi, rel=1e-12)
    assert m.psi[1, 0] == 0.2 and np.isnan(m.std[1, 0])  # trial 1 untouched
    m.step(1, [[]])  # an iteration with no finished episode leaves psi where it was
    assert m.psi[1, 0] == 0.2 and np.isnan(m.std[1, 0])
    for _ in range(40):  # far above the budget: the multiplier stops at psi_max and is flagged
        m.step(0, [[0.0, 100.0]])
    assert m.psi[0, 0] == 0.5 and m.capped[0, 0]
    assert m.row(0) == {"psi": 0.5, "return_std": m.std[0, 0], "psi_capped": 1.0}


def test_one_budget_moves_every_option_and_one_per_option_moves_its_own():
    config = dataclasses.replace(BUDGETED, std_budget=4.0, lr_psi=0.1)
    shared = budget.Multipliers([config], np.array([[0.1, 0.3]]))
    shared.step(0, [[0.0, 20.0]])  # std 10 with rate 0.05: above B, both columns rise by the same step
    assert shared.std[0, 0] > 8.0  # more than twice B: the step counts an excess of 100%, no more
    rise = 0.1
    assert shared.psi[0] == pytest.approx([0.1 + rise, 0.3 + rise])
    per_option = types.SimpleNamespace(std_budget=(4.0, 40.0), lr_psi=0.1, psi_max=1.0, spread_rate=0.05)
    per = budget.Multipliers(
        [per_option], np.array([[0.1, 0.3]])
    )  # one budget per option (the deep Safe OC's)
    per.step(0, [[0.0, 20.0], [0.0, 20.0]])
    assert per.psi[0, 0] > 0.1 and per.psi[0, 1] < 0.3  # option 0 over its budget, option 1 under
    assert list(per.row(0)) == list(budget.metric_names(2))


# ---------------------------------------------------------------------------------------------- Safe PPO
def _iteration_returns(result):
    """The raw returns of the episodes that ended in each iteration, from the run's own episode records."""
    steps = result.metrics["global_step"]
    starts = np.concatenate([[0], steps[:-1]])
    return [
        result.episode_returns[(result.episode_steps > a) & (result.episode_steps <= b)]
        for a, b in zip(starts, steps, strict=True)
    ]


def test_psi_trace_is_the_dual_ascent_on_the_trials_own_episode_returns_and_the_update_uses_it(monkeypatch):
    used = []
    original = safe_ppo.compute_advantages

    def recording(*args, **kwargs):
        used.append(np.array(kwargs["psi"], dtype=float).copy())
        return original(*args, **kwargs)

    monkeypatch.setattr(safe_ppo, "compute_advantages", recording)
    configs = [BUDGETED, dataclasses.replace(BUDGETED, seed=2, psi=0.0)]
    results = train_batch(configs)
    for k, (config, result) in enumerate(zip(configs, results, strict=True)):
        m = budget.Multipliers([config], np.array([[config.psi]]))
        expected_psi, expected_std = [], []
        for returns in _iteration_returns(result):
            m.step(0, [list(returns)])
            expected_psi.append(m.psi[0, 0])
            expected_std.append(m.std[0, 0])
        assert np.array_equal(result.metrics["psi"], expected_psi)
        assert np.array_equal(result.metrics["return_std"], expected_std, equal_nan=True)
        # iteration 1 penalises with the start psi, iteration i + 1 with the psi after iteration i's step
        assert [u[k, 0] for u in used] == [config.psi, *expected_psi[:-1]]
    assert results[0].metrics["psi"][-1] != BUDGETED.psi  # it moved


def test_without_a_budget_the_metrics_and_numbers_are_those_of_a_fixed_psi():
    fixed = train(dataclasses.replace(TINY, psi=0.1))
    assert tuple(fixed.metrics) == safe_ppo.METRICS
    frozen = train(dataclasses.replace(BUDGETED, lr_psi=0.0))  # a budget whose multiplier cannot move
    assert tuple(frozen.metrics) == safe_ppo.METRICS + budget.METRICS
    assert np.all(frozen.metrics["psi"] == 0.1)
    for name in safe_ppo.METRICS:
        if name != "steps_per_second":
            assert np.array_equal(fixed.metrics[name], frozen.metrics[name], equal_nan=True), name


def test_a_killed_budgeted_batch_resumes_to_the_same_numbers(tmp_path):
    configs = [BUDGETED, dataclasses.replace(BUDGETED, seed=2)]
    whole = train_batch(configs)
    dirs = [tmp_path / f"trial-{k}" for k in range(2)]
    train_batch(configs, run_dirs=dirs, max_iterations=2)
    assert "budget" in load_checkpoint(dirs[0] / CHECKPOINT_NAME)
    for a, b in zip(whole, train_batch(configs, run_dirs=dirs, resume=True), strict=True):
        assert_same_run(a, b)


# ---------------------------------------------------------------------------------------------- summary
def _point(stds_of_tests, budget_value=5.0, capped=(False, True, False)):
    rng = np.random.default_rng(0)
    tests = np.stack([s * (z := rng.standard_normal(100)) / z.std(ddof=1) for s in stds_of_tests])
    config = dataclasses.replace(BUDGETED, std_budget=budget_value)
    arrays = {
        "steps": np.array([1.0, 2.0]), "score": np.zeros((3, 2)), "final_score": np.zeros(3),
        "test_returns": tests, "psi_trace": np.array([[[0.1], [0.2]], [[0.1], [1.0]], [[0.1], [0.3]]]),
        "return_std_trace": np.full((3, 2, 1), 4.0), "psi_capped": np.array(capped),
    }  # fmt: skip
    return Point(0, config, {"psi": 0.1}, [arrays])


def test_summary_share_counts_the_trials_whose_test_episodes_meet_the_budget():
    fields = deep_family.budget_fields(_point([4.0, 5.4, 6.0]))
    assert fields["budget_measured_std_per_trial"] == pytest.approx([4.0, 5.4, 6.0])
    assert fields["budget_met_share"] == pytest.approx(1 / 3)  # 4.0 <= 5
    assert fields["budget_within_10pct_share"] == pytest.approx(2 / 3)  # 5.4 <= 5.5, 6.0 is not
    assert fields["budget_met_interval"] == pytest.approx(budget_maths.wilson_interval(1, 3))
    assert fields["psi_final_per_trial"] == [0.2, 1.0, 0.3] and fields["psi_at_cap_trials"] == 1
    assert deep_family.budget_fields(Point(0, TINY, {"psi": 0.1}, [{}])) == {}


# ------------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"std_budget": -1.0}, "std_budget must be a number >= 0"),
        ({"std_budget": float("nan")}, "std_budget must be a number >= 0"),
        ({"std_budget": 5.0, "lr_psi": -0.1}, "lr_psi must be >= 0"),
        ({"std_budget": 5.0, "psi_max": 0.0}, "psi_max must be > 0"),
        ({"std_budget": 5.0, "spread_rate": 0.0}, "spread_rate must be in"),
        ({"std_budget": 5.0, "psi": 2.0}, "must be <= psi_max"),
        ({"std_budget": 5.0, "psi": 0.0, "variance_critic": False}, "needs the variance critic"),
        ({"std_budget": 5.0, "psi": 0.0, "objective": "mvpi", "mv_lambda": 0.5}, "objective mvpi"),
    ],
)
def test_bad_budget_settings_are_one_line_errors(changes, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(TINY, **changes)


def test_command_line_refuses_a_negative_budget_with_one_line(tmp_path, capsys):
    from safevar import cli

    rc = cli.main(
        ["train", "safe-ppo", "--env", "Pendulum-v1", "--std-budget", "-3", "--out", str(tmp_path / "run")]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "std_budget must be a number >= 0" in err
    assert not (tmp_path / "run").exists()


def test_report_table_gives_the_share_meeting_the_budget_with_its_interval():
    from safevar import report

    point = _point([4.0, 5.4, 6.0])
    lines = report.budget_table([(point, deep_family.score_report(point))])
    low, high = budget_maths.wilson_interval(1, 3)
    row = lines[4]
    assert (
        f"| 33% [{low:.0%}, {high:.0%}] |" in row and "| 67% [" in row and "| 1 | std of the 100 test" in row
    )
    unbudgeted = dataclasses.replace(deep_family.score_report(point), budget=None)
    assert report.budget_table([(point, unbudgeted)]) == []


def test_initiations_give_the_raw_return_from_each_initiation_to_the_end_of_its_episode():
    # one trial, two envs, two options; rewards per step: env 0 gets 1, 2, 3 (ends), env 1 gets 5, 5 (runs on)
    tracker = budget.Initiations(1, 2, 2)
    into = tracker.fresh()
    accrued = np.zeros((1, 2))
    steps = [  # (mu drawn where, options drawn, rewards, done)
        ([[True, True]], [[0, 1]], [[1.0, 5.0]], [[False, False]]),
        ([[True, False]], [[1, 1]], [[2.0, 5.0]], [[False, False]]),  # env 0 switches to option 1
        ([[True, False]], [[1, 0]], [[3.0, 5.0]], [[True, False]]),  # env 0 re-draws option 1, then ends
    ]
    for where, options, rewards, done in steps:
        tracker.initiate(np.array(where), np.array(options), accrued)
        accrued += np.array(rewards)
        tracker.end(np.array(done), accrued, into)
        accrued[np.array(done)] = 0.0
    assert into == [[[6.0], [5.0, 3.0]]]  # option 0 from step 1: 1+2+3; option 1 from steps 2 and 3: 2+3, 3
    saved = tracker.save(0)
    assert saved.tolist() == [[1.0, 1.0, 0.0]]  # env 1's option 1, initiated with nothing accrued, still open
    other = budget.Initiations(1, 2, 2)
    other.load(0, saved)
    assert other.open == tracker.open


# --------------------------------------------------------------------------------------------- deep Safe OC
def _oc_config(**changes):
    from safevar.deep import safe_oc

    return tiny(safe_oc.Config, **{"env": "Pendulum-v1", "options": 2, "max_episode_steps": 20, **changes})


def test_deep_oc_one_budget_is_the_dual_ascent_on_its_episode_returns_for_every_option():
    from safevar.deep import safe_oc

    config = _oc_config(psi=(0.1, 0.3), std_budget=5.0, lr_psi=0.05)
    result = safe_oc.train(config)
    m = budget.Multipliers([config], np.array([[0.1, 0.3]]))
    expected = []
    for returns in _iteration_returns(result):
        m.step(0, [list(returns)])
        expected.append(m.psi[0].copy())
    assert np.array_equal(
        result.metrics["psi"], [e[0] for e in expected]
    )  # option 0's column is the one logged
    assert expected[-1][1] - expected[-1][0] == pytest.approx(
        0.2
    )  # both moved by the same steps (none clipped)


def test_deep_oc_budget_per_option_samples_the_returns_after_initiations(monkeypatch):
    from safevar.deep import safe_oc

    # terminations all but frozen (beta 1e-4, not learned): one initiation per episode, at its start, so the
    # samples of every iteration are exactly its finished episodes' returns, split by the option drawn
    config = _oc_config(std_budget=(5.0, 50.0), initial_beta=1e-4, termination_learning_rate=0.0)
    seen = []
    original = budget.step_all

    def recording(multipliers, returns):
        seen.append([[list(r) for r in trial] for trial in returns])
        return original(multipliers, returns)

    monkeypatch.setattr(budget, "step_all", recording)
    result = safe_oc.train(config)
    for samples, finished in zip(seen, _iteration_returns(result), strict=True):
        assert sorted(samples[0][0] + samples[0][1]) == pytest.approx(sorted(finished), abs=1e-9)
    assert all(len(s[0][0]) for s in seen[1:]) and all(len(s[0][1]) for s in seen[1:])  # both options drawn
    assert list(result.metrics)[-6:] == list(budget.metric_names(2))


def test_deep_oc_budget_per_option_resumes_to_the_same_numbers(tmp_path):
    from safevar.deep import safe_oc

    configs = [_oc_config(std_budget=(5.0, 50.0), lr_psi=0.05, max_episode_steps=50, seed=s) for s in (1, 2)]
    whole = safe_oc.train_batch(configs)
    dirs = [tmp_path / f"trial-{k}" for k in range(2)]
    safe_oc.train_batch(configs, run_dirs=dirs, max_iterations=2)  # killed mid-episode (50-step episodes)
    assert safe_oc.load_checkpoint(dirs[0] / safe_oc.CHECKPOINT_NAME)["initiations"].shape[0] > 0
    for a, b in zip(whole, safe_oc.train_batch(configs, run_dirs=dirs, resume=True), strict=True):
        assert_same_run(a, b)


def test_deep_oc_refuses_a_wrong_number_of_budgets():
    with pytest.raises(ValueError, match="one value per option"):
        _oc_config(std_budget=(1.0, 2.0, 3.0))


def test_deep_oc_every_draw_of_mu_is_an_initiation_whose_sample_comes_at_its_episode_end(
    monkeypatch, tmp_path
):
    from safevar.deep import safe_oc

    config = _oc_config(std_budget=(5.0, 50.0))  # live terminations (beta 0.5): many initiations an episode
    counts = []
    original = budget.step_all

    def counting(multipliers, returns):
        counts.append(sum(len(r) for r in returns[0]))
        return original(multipliers, returns)

    monkeypatch.setattr(budget, "step_all", counting)
    result = safe_oc.train(config, run_dir=tmp_path / "run")
    rows = config.num_envs * config.num_steps
    draws = int(np.round(rows / result.metrics["mean_option_duration"]).sum())  # activations: starts + fired
    still_open = safe_oc.load_checkpoint(tmp_path / "run" / safe_oc.CHECKPOINT_NAME)["initiations"].shape[0]
    assert sum(counts) + still_open == draws
    assert sum(counts) > 2 * len(result.episode_returns)  # more than the episode starts alone
