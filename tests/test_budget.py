"""The std budget of the tabular agents: the multiplier's maths, kernel vs reference with a moving psi, no change
without a budget, infeasible budgets refused, the run directory's fields and figure, and the learning claim."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safevar import cli, exact
from safevar.envs import build_model
from safevar.envs.model import make_model
from safevar.tabular import budget, option_model, safe_ac, safe_oc
from safevar.tabular.presets import PRESETS

SMALL = "\n".join(["wwwwww", "w f Gw", "w  f w", "wwwwww"])


def test_running_std_is_the_recency_weighted_std_of_the_returns_without_the_initial_zeros():
    rng = np.random.default_rng(0)
    returns, rate = rng.normal(10.0, 3.0, size=40), 0.1
    moments = np.zeros(budget.MOMENTS)
    for n, ret in enumerate(returns, start=1):
        got = budget.running_std(moments, ret, rate)
        weights = rate * (1 - rate) ** np.arange(n - 1, -1, -1)
        weights /= weights.sum()  # o_n: no weight on the initial zeros
        mean = weights @ returns[:n]
        want = np.sqrt(max(weights @ returns[:n] ** 2 - mean**2, 0.0))
        assert got == pytest.approx(want, rel=1e-9, abs=1e-9)
    assert budget.running_std(np.zeros(budget.MOMENTS), 7.0, rate) == 0.0  # one return: no spread yet


def test_dual_step_rises_above_the_budget_falls_below_it_and_stays_in_bounds():
    assert budget.dual_step(0.05, 12.0, 10.0, 0.01, 0.1) == pytest.approx(0.05 + 0.01 * 0.2)
    assert budget.dual_step(0.05, 5.0, 10.0, 0.01, 0.1) == pytest.approx(0.05 - 0.01 * 0.5)
    assert budget.dual_step(0.0999, 40.0, 10.0, 0.01, 0.1) == 0.1  # projected on [0, psi_max]
    assert budget.dual_step(0.001, 0.0, 10.0, 0.01, 0.1) == 0.0
    assert budget.dual_step(0.05, 40.0, 0.0, 0.01, 0.1) == 0.05  # no budget: psi is fixed


def test_budget_summary_counts_the_trials_that_meet_b_and_1p05_b():
    config = safe_ac.Config(psi=0.0, std_budget=9.0)
    fields = budget.budget_summary(
        config, [8.0, 9.0, 9.3, 12.0], [0.1, 0.02, 0.0, 0.1], [8.1, 9.2, 9.0, 11.0]
    )
    assert fields["budget_met_share"] == 0.5 and fields["budget_within_5pct_share"] == 0.75
    assert fields["psi_at_cap_trials"] == 2 and fields["psi_final_mean"] == pytest.approx(0.055)
    low, high = fields["budget_met_interval"]
    assert low == pytest.approx(0.150, abs=1e-3) and high == pytest.approx(0.850, abs=1e-3)  # Wilson, n = 4
    assert budget.budget_summary(safe_ac.Config(psi=0.0), [8.0], [0.0], [8.0]) == {}


@pytest.mark.parametrize("variance", ["direct", "tamar"])
def test_safe_ac_kernel_matches_reference_with_a_moving_multiplier(variance):
    model = build_model(SMALL, slip_mode="neighbour")
    config = safe_ac.Config(
        psi=0.02, std_budget=2.0, lr_psi=0.01, psi_max=0.3, spread_rate=0.2, trials=3, episodes=40, max_steps=30,
        lr_theta=0.01, temperature=0.5, seed=4, variance=variance, tamar_threshold=1.0,
    )  # fmt: skip
    fast, ref = safe_ac.train(config, model, chunk_episodes=7), safe_ac.train_reference(config, model)
    for name in (
        "q",
        "sigma",
        "theta",
        "returns",
        "discounted_returns",
        "psi_trace",
        "return_std_trace",
        "steps",
    ):
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    assert len(np.unique(fast.psi_trace)) > 10  # psi moved, and differently per trial
    assert not np.array_equal(fast.psi_trace[0], fast.psi_trace[1])
    assert fast.psi_trace.min() >= 0.0 and fast.psi_trace.max() <= 0.3


def test_safe_oc_kernel_matches_reference_with_moving_multipliers():
    model = build_model(SMALL, slip_mode="neighbour")
    config = safe_oc.Config(
        psi=(0.0, 0.02, 0.0, 0.04), std_budget=4.0, lr_psi=0.002, psi_max=0.1, spread_rate=0.2, trials=2,
        episodes=30, max_steps=40, seed=3,
    )  # fmt: skip
    fast, ref = safe_oc.train(config, model, chunk_episodes=4), safe_oc.train_reference(config, model)
    for name in ("theta", "nu", "kappa", "q_u", "q_omega", "sigma", "returns", "discounted_returns", "psi_trace",
                 "return_std_trace", "psi_final", "steps"):  # fmt: skip
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    assert len(np.unique(fast.psi_trace)) > 10
    assert fast.psi_final.shape == (2, 4) and fast.psi_final.max() <= 0.1


@pytest.mark.parametrize("agent", [safe_ac, safe_oc])
def test_no_budget_keeps_psi_fixed_and_zero_means_none(agent):
    base = dict(psi=0.05, trials=2, episodes=30, seed=1)
    unset = agent.train(agent.Config(**base))
    zero = agent.train(agent.Config(**base, std_budget=0.0, lr_psi=0.5))
    for name in ("theta", "returns", "discounted_returns", "psi_trace", "return_std_trace"):
        np.testing.assert_array_equal(getattr(unset, name), getattr(zero, name), err_msg=name)
    np.testing.assert_array_equal(unset.psi_trace, np.full_like(unset.psi_trace, 0.05))
    # the running std is kept all the same: it ends near the std of the last episodes' returns
    assert unset.return_std_trace[:, -1].min() > 0


def test_a_budget_below_the_frontier_is_refused_with_its_minimum(tmp_path, capsys):
    minimum = exact.frontier(make_model("safevar/FourRooms-v0"), 0.99).envelope_std[0]
    for name in ("safe-ac", "safe-oc"):
        out = tmp_path / name
        rc = cli.main(["train", name, "--std-budget", "4", "--trials", "1", "--episodes", "1", "--out", str(out),
                       "--quiet"])  # fmt: skip
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
        assert "std_budget 4 is below" in err and f"({minimum:.2f}," in err
        assert not out.exists()
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(
        '[[experiment]]\nname = "b"\nalgorithm = "safe-oc"\n[experiment.config]\ntrials = 1\nepisodes = 1\n'
        "[experiment.grid]\nstd_budget = [0, 9, 4]\n",
        encoding="utf-8",
    )
    assert cli.main(["sweep", str(sweep_file), "--check"]) == 2
    assert "std_budget 4 is below" in capsys.readouterr().err


def test_train_with_a_budget_writes_the_share_the_traces_and_the_figure(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli.main(["train", "safe-ac", "--psi", "0", "--std-budget", "9", "--trials", "3", "--episodes", "40",
                   "--out", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    assert "std budget 9:" in capsys.readouterr().out
    run = json.loads((out / "summary.json").read_text())["runs"][0]
    stds = np.array(run["exact_start_return_std_per_trial"])
    assert run["std_budget"] == 9.0
    assert run["budget_met_share"] == pytest.approx(np.mean(stds <= 9.0))
    low, high = run["budget_met_interval"]
    assert 0.0 <= low <= run["budget_met_share"] <= high <= 1.0
    assert len(run["psi_final_per_trial"]) == 3 and isinstance(run["budget_frontier_gap"], float)
    with np.load(out / "returns.npz") as arrays:
        assert arrays["psi_trace"].shape == arrays["return_std_trace"].shape == (1, 3, 40)
        np.testing.assert_array_equal(arrays["std_budget"], [9.0])
        assert arrays["psi_trace"][0, :, -1].tolist() == run["psi_final_per_trial"]
    assert (out / "budget.png").stat().st_size > 0


def test_a_sweep_grid_over_budgets_checks(tmp_path, capsys):
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(
        '[[experiment]]\nname = "b"\nalgorithm = "safe-ac"\n[experiment.config]\ntrials = 1\nepisodes = 1\n'
        "[experiment.grid]\nstd_budget = [7, 9, 11]\n",
        encoding="utf-8",
    )
    assert cli.main(["sweep", str(sweep_file), "--check"]) == 0
    assert capsys.readouterr().out.count("std_budget") >= 3


@pytest.mark.slow
def test_safe_oc_budget_lands_on_the_frontier_at_its_std():
    """The issue's known answer on the paper's map, B = 9 (measured: 30 of 30 trials within 1.05 B, gap 0.70)."""
    model = make_model("safevar/FourRooms-v0")
    config = safe_oc.Config(trials=30, std_budget=9.0, seed=0, **PRESETS["safe-oc"]["frontier"])
    result = safe_oc.train(config, model)
    starts = [
        exact.start_return(option_model.option_model(model, beta, mu), option_model.flat_policy(pi), 0.99)
        for pi, beta, mu in zip(result.intra_policy, result.termination, result.option_policy, strict=True)
    ]
    means, stds = np.array([s.mean for s in starts]), np.array([s.std for s in starts])
    best = exact.frontier_mean_at(exact.frontier(model, 0.99), 9.0)
    assert np.mean(stds <= 1.05 * 9.0) >= 0.9
    assert np.mean(best - means) <= 1.0


# ---------------------------------------------------------------------------------------------------------------
# One budget per option (Safe OC)


def test_initiation_returns_and_the_per_option_step_on_a_hand_made_episode():
    # Four steps with rewards 1, 2, 3, 4 and gamma 0.5; option 0 initiated at the start, option 1 at steps 2 and 3
    # (a termination that re-picked it), option 2 at index 4: the state where the time limit cut the episode.
    rewards = np.array([1.0, 2.0, 3.0, 4.0, 99.0])
    following = np.full(5, np.nan)
    budget.initiation_returns(rewards, 4, 0.5, following)
    # By hand: G_3 = 4, G_2 = 3 + 0.5 * 4 = 5, G_1 = 2 + 0.5 * 5 = 4.5, G_0 = 1 + 0.5 * 4.5 = 3.25.
    np.testing.assert_array_equal(following[:4], [3.25, 4.5, 5.0, 4.0])
    assert np.isnan(following[4])
    initiated = np.array([0, -1, 1, 1, 2])
    moments, psi = np.zeros((3, budget.MOMENTS)), np.array([0.1, 0.1, 0.1])
    budget.option_budget_step(
        moments, psi, initiated, following, 4, 0.5, np.array([1.0, 2.0, 1.0]), 0.01, 1.0
    )
    # Option 0: one sample, 3.25 (the first step is 1). Option 1: 5 then 4 at rate 0.5, steps 1 and 0.5 / 0.75:
    # mean 5 - (2/3) 1 = 13/3, second moment 25 - (2/3) 9 = 19, variance 19 - 169/9 = 2/9.
    np.testing.assert_allclose(moments[0], [3.25, 3.25**2, 0.5], rtol=1e-15)
    np.testing.assert_allclose(moments[1], [13 / 3, 19.0, 0.75], rtol=1e-15)
    np.testing.assert_array_equal(moments[2], 0.0)  # no sample after the time limit
    assert budget.moments_std(moments[1]) == pytest.approx(np.sqrt(2) / 3)
    assert np.isnan(budget.moments_std(moments[2]))
    # psi_w += lr_psi (std_w / B_w - 1) for the initiated options only.
    assert psi[0] == pytest.approx(0.1 - 0.01)
    assert psi[1] == pytest.approx(0.1 + 0.01 * (np.sqrt(2) / 3 / 2.0 - 1.0))
    assert psi[2] == 0.1


def test_safe_oc_kernel_matches_reference_with_a_budget_per_option():
    model = build_model(SMALL, slip_mode="neighbour")
    config = safe_oc.Config(
        psi=(0.0, 0.02, 0.01, 0.04), std_budget=(2.0, 0.0, 4.0, 1.5), lr_psi=0.002, psi_max=0.1, spread_rate=0.2,
        trials=2, episodes=30, max_steps=15, seed=3,
    )  # fmt: skip
    fast, ref = safe_oc.train(config, model, chunk_episodes=4), safe_oc.train_reference(config, model)
    for name in ("theta", "nu", "kappa", "q_u", "q_omega", "sigma", "returns", "discounted_returns", "psi_trace",
                 "return_std_trace", "option_psi_trace", "option_std_trace", "psi_final", "steps"):  # fmt: skip
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    assert (fast.episode_lengths == 15).any()  # truncated episodes are in the comparison
    trace = fast.option_psi_trace
    assert trace.shape == (2, 30, 4)
    np.testing.assert_array_equal(trace[..., 1], 0.02)  # B_1 = 0: psi_1 fixed
    assert len(np.unique(trace[0, :, 0])) > 5 and not np.array_equal(trace[0, :, 0], trace[0, :, 2])
    np.testing.assert_array_equal(fast.psi_trace, trace.sum(axis=2) / 4)


def test_a_single_budget_gives_the_numbers_it_gave_before_budgets_per_option():
    """Literal values from the code before per-option budgets (commit 63ef761), and every spelling of one number."""
    model = build_model(SMALL, slip_mode="neighbour")
    base = dict(psi=(0.0, 0.02, 0.0, 0.04), lr_psi=0.0005, psi_max=0.1, spread_rate=0.2, trials=2, episodes=30,
                max_steps=40, seed=3)  # fmt: skip
    result = safe_oc.train(safe_oc.Config(std_budget=3.0, **base), model)
    before = [[0.043519974226976746, 0.06280941886238184, 0.043519974226976746, 0.08280941886238187],
              [0.07494858009800494, 0.09444858009800493, 0.07494858009800494, 0.1]]  # fmt: skip
    np.testing.assert_allclose(result.psi_final, before, rtol=1e-12)
    np.testing.assert_allclose(
        result.psi_trace[:, [9, 29]], [[0.025193234845473818, 0.058164696544679304],
                                       [0.04841614001563039, 0.08608643507350369]], rtol=1e-12,
    )  # fmt: skip
    np.testing.assert_allclose(
        result.return_std_trace[:, -1], [13.64963430149523, 21.721520254304764], rtol=1e-12
    )
    np.testing.assert_allclose(result.discounted_returns.sum(axis=1), [1163.628068059041, 1116.4157029425292],
                               rtol=1e-12)  # fmt: skip
    for spelling in ((3.0,), [3.0], "3"):
        again = safe_oc.train(safe_oc.Config(std_budget=spelling, **base), model)
        assert again.config.std_budget == 3.0
        for name in ("theta", "discounted_returns", "psi_trace", "return_std_trace", "psi_final"):
            np.testing.assert_array_equal(getattr(again, name), getattr(result, name), err_msg=name)


def test_exact_option_returns_of_options_that_never_end_are_their_start_returns():
    model = build_model(SMALL, slip_mode="neighbour")
    rng = np.random.default_rng(2)
    S, A = model.n_states, model.n_actions
    pi = rng.dirichlet(np.ones(A), size=(S, 2))
    never = np.zeros((S, 2))
    mu = np.full((S, 2), 0.5)
    initiations, mean, std = budget.exact_option_returns(model, pi, never, mu, 0.9)
    np.testing.assert_allclose(
        initiations, [0.5, 0.5]
    )  # one initiation an episode, at the start, mu's choice
    for w in range(2):
        alone = exact.start_return(model, pi[:, w], 0.9)
        assert mean[w] == pytest.approx(alone.mean) and std[w] == pytest.approx(alone.std)


def test_running_std_after_initiations_meets_the_exact_value_of_fixed_options():
    """Fixed options (no actor steps): each option's running std of the returns after its initiations ends near
    the exact std of that return, re-picks and mid-episode initiations included (on this corridor the start
    return's std alone is 3.4% above it: 27.51 against 26.61)."""
    model = build_model("\n".join(["wwwwwww", "wSff Gw", "wwwwwww"]), slip_mode="neighbour")
    config = safe_oc.Config(
        options=2, psi=0.0, lr_intra=0.0, lr_term=0.0, lr_kappa=0.0, nu_init=0.5, spread_rate=0.0002, trials=16,
        episodes=6000, max_steps=500, seed=0,
    )  # fmt: skip
    result = safe_oc.train(config, model)
    initiations, _, std = budget.exact_option_returns(
        model, result.intra_policy[0], result.termination[0], result.option_policy[0], config.gamma
    )
    assert initiations.min() > 4  # most samples are not at the start
    np.testing.assert_allclose(result.option_std_trace[:, -1].mean(axis=0), std, rtol=0.015)


@pytest.mark.parametrize(
    "value, message",
    [
        ("8,8,20", "std_budget must be one number or one value per option (4), got 3 values"),
        ("-1,8,8,8", "std_budget must be >= 0"),
        ("8,inf,8,8", "std_budget must be finite"),
        ("8,nan,8,8", "std_budget must be finite"),
        ("nan", "std_budget must be a number >= 0"),
        ("abc", "--std-budget"),
    ],
)
def test_a_wrong_budget_per_option_is_a_one_line_error_that_keeps_results(tmp_path, capsys, value, message):
    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text("{}", encoding="utf-8")  # a finished run's results
    try:
        rc = cli.main(["train", "safe-oc", f"--std-budget={value}", "--trials", "1", "--episodes", "1", "--out",
                       str(out), "--overwrite", "--quiet"])  # fmt: skip
    except SystemExit as stop:  # the flag's own parser (argparse) rejects text that is not numbers
        rc = stop.code
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert message in err
    assert (out / "summary.json").read_text(encoding="utf-8") == "{}"
    with pytest.raises(ValueError, match="one number for this agent"):
        safe_ac.Config(std_budget=(8.0, 8.0))


def test_budgets_per_option_below_the_frontier_are_not_refused(tmp_path, capsys):
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(
        '[[experiment]]\nname = "b"\nalgorithm = "safe-oc"\n[experiment.config]\ntrials = 1\nepisodes = 1\n'
        "[experiment.grid]\nstd_budget = [9, [1, 1, 1, 1], [8, 8, 20, 20]]\n",
        encoding="utf-8",
    )
    assert cli.main(["sweep", str(sweep_file), "--check"]) == 0, capsys.readouterr().err
    config = safe_oc.Config(std_budget=(1.0, 1.0, 1.0, 1.0))
    budget.check_feasible(config, make_model("safevar/FourRooms-v0"))  # no std of the map bounds them


def test_train_with_a_budget_per_option_writes_each_options_share_traces_and_figure(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli.main(["train", "safe-oc", "--psi", "0.01", "--std-budget", "8,8,20,0", "--lr-psi", "0.001",
                   "--trials", "3", "--episodes", "40", "--out", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    assert "std budget per option 8,8,20,0:" in capsys.readouterr().out
    run = json.loads((out / "summary.json").read_text())["runs"][0]
    stds = np.array(run["exact_option_return_std_per_trial"])
    assert run["std_budget"] == [8.0, 8.0, 20.0, 0.0] and stds.shape == (3, 4)
    assert run["option_budget_met_share"][:3] == pytest.approx(
        list(np.mean(stds[:, :3] <= [8, 8, 20], axis=0))
    )
    assert run["option_budget_met_share"][3] is None  # B_3 = 0: no budget
    assert run["budget_met_share"] == pytest.approx(np.mean((stds[:, :3] <= [8, 8, 20]).all(axis=1)))
    assert run["budget_frontier_gap"] is None
    with np.load(out / "returns.npz") as arrays:
        assert arrays["option_psi_trace"].shape == arrays["option_std_trace"].shape == (1, 3, 40, 4)
        np.testing.assert_array_equal(arrays["option_std_budget"], [[8.0, 8.0, 20.0, 0.0]])
        assert np.isnan(arrays["std_budget"]).all()
        assert arrays["option_psi_trace"][0, :, -1].tolist() == run["psi_final_per_trial"]
        np.testing.assert_array_equal(arrays["option_psi_trace"][0, :, :, 3], 0.01)
    assert (out / "budget.png").stat().st_size > 0


def test_the_shares_per_option_are_the_exact_evaluators_not_the_running_estimates():
    import dataclasses

    from safevar.runs import safe_oc_run

    config = safe_oc.Config(psi=0.01, std_budget=(30.0, 30.0, 30.0, 0.0), trials=2, episodes=20, seed=1)
    result = safe_oc.train(config)
    far = dataclasses.replace(result, option_std_trace=np.full_like(result.option_std_trace, 1000.0))
    fields = safe_oc_run.option_budget_fields(far)
    stds = np.array(fields["exact_option_return_std_per_trial"])
    assert stds.shape == (2, 4) and (stds < 30).all()  # untrained options on the paper's map: about 15-20
    for t in range(2):
        _, _, again = budget.exact_option_returns(
            result.model, result.intra_policy[t], result.termination[t], result.option_policy[t], config.gamma
        )
        np.testing.assert_array_equal(stds[t], again)
    assert fields["option_budget_met_share"] == [1.0, 1.0, 1.0, None] and fields["budget_met_share"] == 1.0
    assert fields["option_std_estimate_final_per_trial"] == [[1000.0] * 4] * 2


def test_report_gives_each_budgeted_points_exact_share_as_the_summary_does(tmp_path):
    from safevar import cli, report
    from safevar.io import read_json

    out = tmp_path / "run"
    argv = ["train", "safe-oc", "--preset", "frontier", "--std-budget", "22.5", "--trials", "6", "--episodes", "300",
            "--out", str(out), "--quiet"]  # fmt: skip
    assert cli.main(argv) == 0
    report.write_report([out], out)
    text = (out / "report.md").read_text()
    rows = [
        line for line in text.splitlines() if line.startswith("| psi") and "exact std of the final" in line
    ]
    entries = read_json(out / "summary.json")["runs"]
    assert len(rows) == len(entries) >= 1
    for row, entry in zip(rows, entries, strict=True):
        stds = np.asarray(entry["exact_start_return_std_per_trial"])
        assert f"| {np.mean(stds <= 22.5):.0%} [" in row  # the exact share, as summary.json counts it
        assert f"| {entry['budget_met_share']:.0%} [" in row
