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
