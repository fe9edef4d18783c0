"""Tabular Safe Actor-Critic: fast kernel vs reference, exact policy evaluation, the paper's effect, the CLI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import safevar  # noqa: F401  (registers the environment)
from safevar import exact
from safevar.cli import main
from safevar.envs import build_model
from safevar.tabular import safe_ac

SMALL_MAP = "\n".join(
    [
        "wwwwww",
        "w  f w",
        "w ff w",
        "w   Gw",
        "wwwwww",
    ]
)


def _assert_same(fast: safe_ac.Result, ref: safe_ac.Result) -> None:
    for name in (
        "q",
        "sigma",
        "theta",
        "returns",
        "discounted_returns",
        "episode_lengths",
        "frozen_steps",
        "steps",
    ):
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)


@pytest.mark.parametrize("variance", ["direct", "indirect", "tamar"])
@pytest.mark.parametrize("traces", [True, False])
def test_fast_kernel_matches_reference_step_for_step(variance, traces):
    config = safe_ac.Config(psi=0.1, trials=3, episodes=15, variance=variance, traces=traces, seed=3)
    _assert_same(safe_ac.train(config), safe_ac.train_reference(config))


@pytest.mark.parametrize("variance", ["direct", "tamar"])
def test_fast_matches_reference_on_a_custom_map_with_a_time_limit(variance):
    model = build_model(SMALL_MAP, slip_mode="neighbour")
    config = safe_ac.Config(
        psi=0.05, trials=2, episodes=30, max_steps=7, lr_theta=0.01, temperature=0.5, seed=11, variance=variance,
        tamar_threshold=5.0,
    )  # fmt: skip
    fast, ref = safe_ac.train(config, model), safe_ac.train_reference(config, model)
    _assert_same(fast, ref)
    assert fast.episode_lengths.max() == 7  # the time limit truncated some episodes
    if variance == "tamar":
        assert (fast.sigma > config.tamar_threshold).any()  # the thresholded penalty acted


def test_same_seed_same_numbers_and_chunking_changes_nothing():
    config = safe_ac.Config(psi=0.1, trials=4, episodes=60, seed=5)
    a = safe_ac.train(config, chunk_episodes=7)
    b = safe_ac.train(config, chunk_episodes=100)
    _assert_same(a, b)
    c = safe_ac.train(dataclasses.replace(config, seed=6))
    assert not np.array_equal(a.returns, c.returns)


def test_threshold_penalty_is_zero_below_the_threshold_and_quadratic_above():
    assert safe_ac.threshold_penalty(40.0, 50.0) == 0.0
    assert safe_ac.threshold_penalty(50.0, 50.0) == 0.0
    assert safe_ac.threshold_penalty(62.0, 50.0) == 144.0


def test_lr_theta_zero_keeps_the_uniform_policy():
    result = safe_ac.train(safe_ac.Config(trials=2, episodes=20, lr_theta=0.0))
    np.testing.assert_array_equal(result.policy, np.full_like(result.policy, 0.25))


@pytest.mark.parametrize("variance", ["direct", "indirect", "tamar"])
def test_policy_evaluation_approaches_the_exact_q_and_variance(variance):
    """lr_theta = 0, lambda = 1: Q -> exact q and sigma (M - Q^2, Monte Carlo V) -> exact var_q of the uniform policy."""
    model = build_model(SMALL_MAP)
    gamma = 0.9
    config = safe_ac.Config(
        gamma=gamma, lam=1.0, lr_theta=0.0, lr_critic=0.01, lr_sigma=0.01, traces=False,
        variance=variance, trials=16, episodes=6000, q_init=0.0, sigma_init=0.0, seed=1,
    )  # fmt: skip
    result = safe_ac.train(config, model)
    truth = exact.evaluate(model, exact.uniform_policy(model), gamma)
    live = ~model.terminal
    q_mean = result.q.mean(axis=0)[live]
    sigma_mean = result.sigma.mean(axis=0)[live]
    q_err = np.abs(q_mean - truth.q[live]) / np.abs(truth.q[live]).max()
    var_err = np.abs(sigma_mean - truth.var_q[live]) / truth.var_q[live].max()
    assert q_err.max() < 0.05, q_err.max()
    assert var_err.max() < 0.12, var_err.max()
    # and it is not trivially close: the initial tables were far from the truth
    assert np.abs(truth.var_q[live]).max() > 100


@pytest.mark.slow
def test_paper_setting_psi_reduces_spread_and_frozen_visits(tmp_path):
    """Fig. 1: psi = 0.1 against psi = 0 on the paper's setting, 50 trials x 2000 episodes, seeded."""
    out = tmp_path / "fig1"
    assert main(["train", "safe-ac", "--psi", "0", "0.1", "--out", str(out), "--quiet"]) == 0
    runs = {r["psi"]: r for r in json.loads((out / "summary.json").read_text())["runs"]}
    neutral, safe = runs[0.0], runs[0.1]
    assert safe["across_trial_std_discounted_last100"] < 0.8 * neutral["across_trial_std_discounted_last100"]
    assert safe["frozen_visit_fraction"] < 0.5 * neutral["frozen_visit_fraction"]
    assert safe["mean_discounted_return_last100"] > neutral["mean_discounted_return_last100"] - 3.0
    assert safe["exact_start_return_std"] < neutral["exact_start_return_std"]
    assert neutral["mean_discounted_return_last100"] > 38  # the agents learn the task (authors: ~42)


def test_train_command_writes_the_documented_directory(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(
        [
            "train",
            "safe-ac",
            "--psi",
            "0",
            "0.1",
            "--trials",
            "3",
            "--episodes",
            "40",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    names = {p.name for p in out.iterdir()}
    assert {"config.json", "returns.npz", "summary.json", "learning_curves.png"} <= names
    assert {"policy_psi0.png", "policy_psi0p1.png", "visitation_psi0.png", "visitation_psi0p1.png"} <= names
    summary = json.loads((out / "summary.json").read_text())
    fields = {
        "psi", "trials", "episodes", "mean_return_last100", "across_trial_std_last100",
        "mean_discounted_return_last100", "across_trial_std_discounted_last100", "frozen_visit_fraction",
        "exact_start_return_mean", "exact_start_return_std", "transitions", "seconds",
    }  # fmt: skip
    assert [r["psi"] for r in summary["runs"]] == [0.0, 0.1]
    for r in summary["runs"]:
        assert fields <= set(r)
        assert r["trials"] == 3 and r["episodes"] == 40
    data = np.load(out / "returns.npz")
    assert data["returns"].shape == (2, 3, 40)
    assert data["policy"].shape == (2, 3, 104, 4)
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["psi"] == [0.0, 0.1] and config["config"]["trials"] == 3
    assert "psi" in capsys.readouterr().out


def test_train_command_refuses_to_overwrite_results(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    rc = main(["train", "safe-ac", "--trials", "1", "--episodes", "2", "--out", str(out), "--quiet"])
    assert rc == 2
    assert "already holds results" in capsys.readouterr().err
    assert (out / "summary.json").read_text() == "{}"


def test_other_environments_through_the_model_conversion(tmp_path):
    out = tmp_path / "lake"
    rc = main(["train", "safe-ac", "--env", "FrozenLake-v1", "--psi", "0", "--trials", "2", "--episodes", "30",
               "--max-steps", "100", "--out", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    assert json.loads((out / "summary.json").read_text())["runs"][0]["trials"] == 2


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--psi", "-0.1"], "psi must be >= 0"),
        (["--psi", "inf"], "psi must be a finite number, got inf"),
        (["--psi", "0", "nan"], "psi must be a finite number, got nan"),
        (["--lr-sigma", "inf"], "lr_sigma must be a finite number"),
        (["--q-init=-inf"], "q_init must be a finite number"),
        (["--temperature", "0"], "temperature must be > 0"),
        (["--temperature", "-1"], "temperature must be > 0"),
        (["--gamma", "1.5"], "gamma must be in [0, 1]"),
        (["--lam", "-0.2"], "lam (lambda) must be in [0, 1]"),
        (["--trials", "0"], "trials must be >= 1"),
        (["--variance", "fancy"], "variance must be one of"),
        (["--variance", "tamar", "--tamar-threshold=-1"], "tamar_threshold must be >= 0"),
        (["--env", "Pendulum-v1"], "needs discrete observations and actions"),
        (["--env", "NoSuchEnv-v9"], "unknown environment"),
        (["--layout", "/nonexistent/map.txt"], "no such file"),
        (["--slip", "2"], "slip must be in [0, 1]"),
    ],
)
def test_bad_input_gives_one_line_and_exit_2(tmp_path, capsys, flags, message):
    out = tmp_path / "run"
    rc = main(["train", "safe-ac", "--trials", "1", "--episodes", "1", "--out", str(out), "--quiet", *flags])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()


def test_malformed_layout_file_names_row_and_column(tmp_path, capsys):
    layout = tmp_path / "map.txt"
    layout.write_text("wwwww\nw  Gw\nw x w\nwwwww\n")
    rc = main(["train", "safe-ac", "--layout", str(layout), "--trials", "1", "--episodes", "1",
               "--out", str(tmp_path / "run"), "--quiet"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "row 2, column 2" in err and err.count("\n") == 1


def test_custom_layout_file_runs(tmp_path):
    layout = tmp_path / "map.txt"
    layout.write_text(SMALL_MAP + "\n")
    out = tmp_path / "run"
    rc = main(["train", "safe-ac", "--layout", str(layout), "--trials", "2", "--episodes", "20",
               "--out", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    assert np.load(out / "returns.npz")["q"].shape == (3, 2, 12, 4)


def _monte_carlo_lambda_returns(model, policy, q, gamma, lam, per_pair, horizon, seed):
    """``per_pair`` samples of ``G^lambda`` from every live ``(s, a)``, by simulating the model (true q inside)."""
    rng = np.random.default_rng(seed)
    live_pairs = np.argwhere(~model.terminal[:, None] & np.ones(model.n_actions, bool))
    s = np.repeat(live_pairs[:, 0], per_pair)
    a = np.repeat(live_pairs[:, 1], per_pair)
    first = (s, a)
    n = len(s)
    cum_p, cum_pi = model.P.cumsum(axis=2), policy.cumsum(axis=1)
    alive = np.ones(n, bool)
    rewards, q_next = np.zeros((horizon, n)), np.zeros((horizon, n))
    for t in range(horizon):
        s2 = np.minimum((rng.random(n)[:, None] > cum_p[s, a]).sum(axis=1), model.n_states - 1)
        r = model.reward_mean[s, a, s2] + np.sqrt(model.reward_var[s, a, s2]) * rng.standard_normal(n)
        a2 = np.minimum((rng.random(n)[:, None] > cum_pi[s2]).sum(axis=1), model.n_actions - 1)
        rewards[t] = np.where(alive, r, 0.0)
        alive &= ~model.terminal[s2]
        q_next[t] = np.where(alive, q[s2, a2], 0.0)
        s, a = s2, a2
    g = q_next[-1]  # beyond the horizon, bootstrap with the true value: (gamma * lam)^horizon is negligible
    for t in range(horizon - 1, -1, -1):
        g = rewards[t] + gamma * ((1 - lam) * q_next[t] + lam * g)
    return first, g


def test_lambda_return_variance_matches_monte_carlo_and_var_q_at_lambda_1():
    model = build_model(SMALL_MAP)
    gamma, lam = 0.9, 0.6
    policy = exact.uniform_policy(model)
    truth = exact.evaluate(model, policy, gamma)
    np.testing.assert_allclose(
        exact.lambda_return_variance(model, policy, gamma, 1.0), truth.var_q, rtol=1e-9
    )
    with pytest.raises(ValueError, match=r"lam \(lambda\) must be in \[0, 1\]"):
        exact.lambda_return_variance(model, policy, gamma, 1.5)
    sigma = exact.lambda_return_variance(model, policy, gamma, lam)
    n = 3000
    (s, a), g = _monte_carlo_lambda_returns(model, policy, truth.q, gamma, lam, n, 80, seed=0)
    live = ~model.terminal
    squared = (g - truth.q[s, a]) ** 2  # the mean is the true q, so no degree of freedom is lost
    empirical, fourth = np.zeros_like(sigma), np.zeros_like(sigma)
    np.add.at(empirical, (s, a), squared / n)
    np.add.at(fourth, (s, a), squared**2 / n)
    standard_error = np.sqrt((fourth - empirical**2) / n)
    z = (empirical[live] - sigma[live]) / standard_error[live]
    assert np.abs(z).max() < 4.5, np.abs(z).max()  # 44 pairs; measured max 2.9 on two seeds
    assert abs(empirical[live].sum() / sigma[live].sum() - 1) < 0.02
    # and the lambda-return's variance is well below the return's: a test of Var[G] would have failed
    assert sigma[live].mean() < 0.7 * truth.var_q[live].mean()


def test_traced_critics_at_lambda_0p6_approach_the_variance_of_the_lambda_return():
    """The paper's critics (traces, lambda = 0.6), policy fixed: sigma -> Var[G^lambda], not Var[G]."""
    model = build_model(SMALL_MAP)
    gamma, lam = 0.9, 0.6
    config = safe_ac.Config(
        gamma=gamma, lam=lam, traces=True, lr_theta=0.0, lr_critic=0.02, lr_sigma=0.01, trials=16, episodes=4000,
        q_init=0.0, sigma_init=0.0, seed=1,
    )  # fmt: skip
    result = safe_ac.train(config, model)
    policy = exact.uniform_policy(model)
    truth = exact.evaluate(model, policy, gamma)
    target = exact.lambda_return_variance(model, policy, gamma, lam)
    live = ~model.terminal
    q_mean, sigma_mean = result.q.mean(axis=0)[live], result.sigma.mean(axis=0)[live]
    assert np.abs(q_mean - truth.q[live]).max() < 0.05 * np.abs(truth.q[live]).max()
    assert np.abs(sigma_mean - target[live]).max() < 0.08 * target[live].max()  # measured 0.036
    assert abs(sigma_mean.sum() / target[live].sum() - 1) < 0.06  # measured +2.7%
    assert sigma_mean.sum() < 0.5 * truth.var_q[live].sum()  # Var[G] is three times larger here


@pytest.mark.slow
def test_tamar_penalty_avoids_the_frozen_hallway_and_a_strong_one_avoids_the_goal():
    """The Tamar-style baseline on the paper's map: psi 1e-5 avoids the frozen cells; psi 1e-4 gives up the goal."""
    base = safe_ac.Config(trials=20, variance="tamar")

    def frozen_fraction(result):
        return result.frozen_steps[:, -100:].sum() / result.episode_lengths[:, -100:].sum()

    neutral = safe_ac.train(dataclasses.replace(base, psi=0.0))
    mild = safe_ac.train(dataclasses.replace(base, psi=1e-5))
    assert frozen_fraction(mild) < 0.5 * frozen_fraction(neutral)  # measured 0.043 against 0.307
    assert mild.discounted_returns[:, -100:].mean() > neutral.discounted_returns[:, -100:].mean() - 3.0
    # a return that never reaches the goal has almost no variance: a strong penalty prefers it
    strong = safe_ac.train(dataclasses.replace(base, psi=1e-4, trials=4, episodes=1000))
    assert strong.discounted_returns[:, -100:].mean() < 10.0  # measured 1.1 (20 trials x 2000 episodes)
