"""Tabular Safe Option-Critic: kernel vs reference, critics vs exact values, learning, per-option psi, CLI errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from safevar import cli, exact
from safevar.envs import build_model
from safevar.tabular import option_model, safe_oc

TABLES = ("theta", "nu", "kappa", "q_u", "q_omega", "sigma", "q_u_weight", "q_omega_weight", "sigma_weight")
CURVES = (
    "returns",
    "discounted_returns",
    "abs_td_errors",
    "option_switches",
    "episode_lengths",
    "frozen_steps",
)

SMALL = "\n".join(["wwwwww", "w f Gw", "w  f w", "wwwwww"])


@pytest.mark.parametrize(
    "extra",
    [
        {},
        {"psi": (0.0, 0.05, 0.0, 0.1), "variance_td": "sampled", "deliberation_cost": 0.02},
        {"psi": 0.05, "critic_bias": "keep"},
        {"psi": 0.05, "critic_bias": "unbiased-values"},
        {"psi": 0.05, "critic_bias": "correct-variance", "variance_td": "sampled"},
        {"psi": 0.05, "critic_bias": "correct-variance", "policy_over_options": "softmax-q"},
        {"policy_over_options": "egreedy-q", "psi": 0.05, "baseline": False},
        {"policy_over_options": "softmax-q", "option_temperature": 0.1, "psi": 0.02},
    ],
)
def test_kernel_matches_reference_bit_for_bit(extra):
    config = safe_oc.Config(trials=2, episodes=4, seed=3, max_steps=200, **extra)
    fast = safe_oc.train(config, chunk_episodes=3)
    ref = safe_oc.train_reference(config)
    for name in TABLES + CURVES + ("steps",):
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    assert fast.steps.sum() > 0


def test_same_seed_same_arrays_and_rollouts():
    config = safe_oc.Config(trials=3, episodes=20, seed=5, psi=0.01)
    a, b = safe_oc.train(config), safe_oc.train(config, chunk_episodes=7)
    for name in TABLES + CURVES:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    ra, rb = safe_oc.sample_rollouts(a, 10), safe_oc.sample_rollouts(b, 10)
    np.testing.assert_array_equal(ra.option_visits, rb.option_visits)
    np.testing.assert_array_equal(ra.trajectory_states, rb.trajectory_states)
    assert ra.trajectory_states[0, 0] == 0  # the recorded trajectory starts in state 0 by default


def _exact_critics(model, pi, beta, mu, gamma, gamma_bar):
    """Q_U, Q_Omega, the fixed point of the variance critic with the critic's TD error, and Var[G | s, w, a]."""
    S, W, A = pi.shape
    ev = exact.evaluate(option_model.option_model(model, beta, mu), option_model.flat_policy(pi), gamma)
    q_u, q_omega = ev.q.reshape(S, W, A), ev.v.reshape(S, W)
    sigma = option_model.critic_variance(model, q_u, q_omega, pi, beta, mu, gamma, gamma_bar)
    return q_u, q_omega, sigma, ev.var_q.reshape(S, W, A)


@pytest.mark.parametrize("variance_td", ["critic", "sampled"])
def test_critics_approach_exact_values_of_fixed_options(variance_td):
    # Actor rates 0, psi 0: fixed uniform options terminating with probability 1/2; the chain over (s, w) is Markov.
    model = build_model(SMALL, 0.2, "action", 2.0, 10.0)
    config = safe_oc.Config(
        options=2, gamma=0.9, lr_critic=0.02, lr_sigma=0.02, lr_intra=0.0, lr_term=0.0, lr_kappa=0.0, trials=16,
        episodes=3000, seed=1, variance_td=variance_td,
    )  # fmt: skip
    result = safe_oc.train(config, model)
    np.testing.assert_array_equal(result.intra_policy[0], 0.25)
    q_u, q_omega, sigma_critic, var_q = _exact_critics(
        model,
        result.intra_policy[0],
        result.termination[0],
        result.option_policy[0],
        config.gamma,
        config.gamma_bar,
    )
    live = ~model.terminal
    np.testing.assert_allclose(result.q_omega.mean(0)[live], q_omega[live], atol=0.15)
    np.testing.assert_allclose(result.q_u.mean(0)[live], q_u[live], atol=0.2)
    truth = sigma_critic if variance_td == "critic" else var_q  # sampled TD error: the variance of the return
    scale = truth[live].max()
    assert np.abs(result.sigma.mean(0)[live] - truth[live]).max() < 0.08 * scale
    if variance_td == "sampled":
        assert (
            var_q[live] >= sigma_critic[live] - 1e-9
        ).all()  # the choice of options and actions adds variance


def _optimal_start_return(model, gamma):
    v = np.zeros(model.n_states)
    r = model.expected_reward()
    for _ in range(2000):
        v = np.where(model.terminal, 0.0, (r + gamma * np.einsum("sat,t->sa", model.P, v)).max(axis=1))
    return float(model.start @ v)


def test_psi0_original_option_critic_is_near_optimal():
    model = build_model(
        "\n".join(["wwwwwww", "w     w", "w     w", "w    Gw", "wwwwwww"]), 0.2, "action", 8.0, 50.0
    )
    config = safe_oc.Config(policy_over_options="egreedy-q", trials=10, episodes=300, seed=2)
    result = safe_oc.train(config, model)
    best = _optimal_start_return(model, config.gamma)
    exact_means = [
        exact.start_return(
            option_model.option_model(model, b, m), option_model.flat_policy(p), config.gamma
        ).mean
        for p, b, m in zip(result.intra_policy, result.termination, result.option_policy, strict=True)
    ]
    assert np.mean(exact_means) > 0.93 * best
    assert result.discounted_returns[:, -100:].mean() > 0.9 * best


@pytest.fixture(scope="module")
def four_rooms_runs():
    base = safe_oc.Config(trials=30, seed=0)  # the defaults: 2000 episodes
    runs = {}
    for psi in (0.0, 0.01, (0.0, 0.0, 0.1, 0.1)):
        result = safe_oc.train(dataclasses.replace(base, psi=psi))
        runs[psi] = (result, safe_oc.sample_rollouts(result))
    return runs


@pytest.mark.slow
def test_psi_positive_visits_frozen_less_at_comparable_return(four_rooms_runs):
    neutral, neutral_test = four_rooms_runs[0.0]
    safe, safe_test = four_rooms_runs[0.01]
    assert safe_test.frozen_visit_fraction.mean() < 0.3 * neutral_test.frozen_visit_fraction.mean()
    assert (
        safe.returns[:, -100:].mean() > 0.9 * neutral.returns[:, -100:].mean()
    )  # the goal is reached as often
    assert (
        safe.discounted_returns[:, -100:].mean() > 0.7 * neutral.discounted_returns[:, -100:].mean()
    )  # detour
    assert (
        safe.discounted_returns[:, -100:].std(0).mean() < neutral.discounted_returns[:, -100:].std(0).mean()
    )


@pytest.mark.slow
def test_safe_options_do_not_linger_anywhere(four_rooms_runs):
    # Lingering: the expected visits of an episode that enters a cell, exactly for the final options, against
    # psi = 0's, over every free cell. With constant critic steps (critic_bias="keep", temperature 0.1) this run gives
    # 5.47 below the goal (12.8 times psi = 0's test visits next to it): the first visits' delta ~ 50 is the critics'
    # initial zero. With unbiased steps at the former temperature 0.1, 2.39 in the top-left corner, which trapped 4 of
    # the 30 safe trials: their intra-option policies saturated before the values arrived. The plain ratio of visits
    # is no measure of lingering: the detour sends more episodes along the safe way (ideal deterministic policies give
    # 21 times the visits at the left doorway and 1.7 at (8, 8) next to the goal, benchmarks/safe_oc_detour.py).
    neutral, _ = four_rooms_runs[0.0]
    safe, safe_test = four_rooms_runs[0.01]
    model = safe.model
    gap = safe.discounted_returns[:, -100:].mean() - neutral.discounted_returns[:, -100:].mean()
    assert gap > -1.0
    free = ~model.frozen & ~model.terminal
    linger = []
    for result in (neutral, safe):
        per_trial = [safe_oc.cell_visits(model, *options) for options in
                     zip(result.intra_policy, result.termination, result.option_policy, strict=True)]  # fmt: skip
        visits, reach = sum(v for v, _ in per_trial), sum(r for _, r in per_trial)
        linger.append(visits[free] / reach[free])
    assert (linger[1] / linger[0]).max() < 1.5
    corner = np.flatnonzero((model.cells == (1, 1)).all(axis=1))[0]
    assert (safe_test.visits[:, corner] / 100 < 5).all()  # no trial trapped in the top-left corner


def test_cell_visits_match_sampled_visits_and_hitting_probabilities():
    model = build_model(SMALL, 0.2, "action", 2.0, 10.0)
    result = safe_oc.train(safe_oc.Config(options=2, trials=1, episodes=30, seed=4, psi=0.01), model)
    pi, beta, mu = result.intra_policy[0], result.termination[0], result.option_policy[0]
    visits, reach = safe_oc.cell_visits(model, pi, beta, mu)
    episodes = 20000
    sampled = safe_oc.sample_rollouts(result, episodes).visits[0] / episodes
    np.testing.assert_allclose(visits, sampled, rtol=0.05, atol=0.01)
    # reach against the hitting probabilities of each state's pairs: h = 1 on them, h = P h elsewhere, 0 at the goal
    aug = option_model.option_model(model, beta, mu)
    P = np.einsum("za,zay->zy", option_model.flat_policy(pi), aug.P)
    W = pi.shape[1]
    for s in np.flatnonzero(~model.terminal):
        target = np.zeros(P.shape[0], bool)
        target[s * W : (s + 1) * W] = True
        rest = ~target & ~aug.terminal
        h = np.ones(P.shape[0])
        h[aug.terminal] = 0.0
        h[rest] = np.linalg.solve(
            np.eye(rest.sum()) - P[np.ix_(rest, rest)], P[np.ix_(rest, target)].sum(axis=1)
        )
        assert reach[s] == pytest.approx(float(aug.start @ h), abs=1e-9)
    assert (visits[~model.terminal] >= reach[~model.terminal] - 1e-9).all()
    assert visits[model.terminal].sum() == 0 and reach[model.terminal].sum() == 0


def test_unbiased_step_forgets_the_initial_value():
    # x += (lr / o_n) (y - x) gives the recency-weighted average of the targets, whatever x started at.
    lr, targets = 0.25, [3.0, -1.0, 2.0, 5.0]
    for start in (0.0, 100.0):
        x, weight = start, 0.0
        for y in targets:
            step, weight = safe_oc.unbiased_step(lr, weight)
            x += step * (y - x)
        w = lr * (1 - lr) ** np.arange(len(targets))[::-1]
        assert x == pytest.approx(float(w @ targets / w.sum()))
        assert weight == pytest.approx(1 - (1 - lr) ** len(targets))
    assert safe_oc.unbiased_step(0.0, 0.0) == (0.0, 0.0)


def test_keep_is_constant_steps():
    config = safe_oc.Config(trials=2, episodes=5, seed=1, critic_bias="keep", psi=0.01)
    result = safe_oc.train(config)
    np.testing.assert_array_equal(
        result.q_u_weight, 0.0
    )  # no counts kept: the original Option-Critic's updates
    unbiased = safe_oc.train(dataclasses.replace(config, critic_bias="unbiased-steps"))
    assert unbiased.q_u_weight.max() > 0 and not np.array_equal(unbiased.q_u, result.q_u)


@pytest.mark.slow
def test_per_option_psi_changes_only_the_penalised_options(four_rooms_runs):
    _, neutral_test = four_rooms_runs[0.0]
    _, mixed_test = four_rooms_runs[(0.0, 0.0, 0.1, 0.1)]
    per_option = mixed_test.option_frozen_fraction.mean(axis=0)
    neutral = neutral_test.option_frozen_fraction.mean()
    assert per_option[2:].max() < 0.3 * per_option[:2].min()  # penalised options keep out of the frozen cells
    assert per_option[:2].min() > 0.5 * neutral  # the others still go there about as much as without psi


@pytest.mark.parametrize(
    "flags",
    [
        ["--psi", "-1"],
        ["--psi", "0,0.1"],
        ["--psi", "abc"],
        ["--psi", "inf"],
        ["--psi", "nan"],
        ["--psi", "0,0,inf,0"],
        ["--critic-bias", "none"],
        ["--options", "0"],
        ["--lr-intra", "-0.5"],
        ["--temperature", "0"],
        ["--policy-over-options", "greedy"],
        ["--variance-td", "mc"],
        ["--epsilon", "2"],
        ["--deliberation-cost", "-1"],
        ["--trials", "0"],
        ["--episodes", "0"],
        ["--test-episodes", "0"],
        ["--gamma", "1.5"],
    ],
)
def test_every_config_error_is_one_line(flags, tmp_path, capsys):
    rc = cli.main(["train", "safe-oc", *flags, "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("safevar: error:"), err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("psi", [float("inf"), float("nan"), (0.0, float("inf"), 0.0, 0.0)])
def test_psi_must_be_finite(psi):
    with pytest.raises(ValueError, match="psi must be finite"):
        safe_oc.Config(psi=psi)


def test_cli_writes_the_run_directory(tmp_path, capsys):
    import json

    out = tmp_path / "run"
    rc = cli.main(["train", "safe-oc", "--psi", "0", "0,0,0.02,0.02", "--trials", "2", "--episodes", "30",
                   "--test-episodes", "5", "--out", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    names = {p.name for p in out.iterdir()}
    assert {"config.json", "returns.npz", "summary.json", "fig2_visitation.png", "fig4_learning_curves.png",
            "fig5_trajectories.png", "terminations_psi0.png"} <= names  # fmt: skip
    runs = json.loads((out / "summary.json").read_text())["runs"]
    assert runs[1]["psi"] == [0, 0, 0.02, 0.02]
    for key in ("psi", "trials", "episodes", "mean_return_last100", "across_trial_std_last100",
                "mean_discounted_return_last100", "across_trial_std_discounted_last100", "frozen_visit_fraction",
                "exact_start_return_mean", "exact_start_return_std", "transitions", "seconds",
                "option_switches_per_episode"):  # fmt: skip
        assert key in runs[0]
    assert np.isfinite(runs[0]["exact_start_return_mean"])


@pytest.mark.slow
def test_option_critic_preset_ends_options_near_hallways_in_bacons_four_rooms():
    """Bacon et al. (2017)'s picture, in its original strength: on their domain (no reward noise, 1/3 of the moves to
    a random neighbour) their settings (``--preset option-critic``, scaled to the goal reward of 50) give every
    trial's options a higher mean beta within one step of a hallway than elsewhere (20 of 20 measured, ratio 1.05;
    their own code: 20 of 20, 1.035, benchmarks/RESULTS.md), and the doorway cells alone show no such rise."""
    from safevar.envs.four_rooms import FOUR_ROOMS_FROZEN, hallway_states
    from safevar.tabular.presets import PRESETS

    model = build_model(FOUR_ROOMS_FROZEN, 1 / 3, "neighbour", 0.0, 50.0)
    config = safe_oc.Config(**PRESETS["safe-oc"]["option-critic"], psi=0.0, trials=20, seed=1)
    beta = safe_oc.train(config, model).termination  # trials, states, options
    assert beta.min() >= 0.5 - 1e-12  # the advantage against the best option is <= 0: beta only rises
    ratios = {}
    for radius in (0, 1):
        near = np.isin(np.arange(beta.shape[1]), hallway_states(FOUR_ROOMS_FROZEN, radius=radius))
        ratios[radius] = (beta[:, near, :].mean(axis=1) / beta[:, ~near, :].mean(axis=1)).mean(axis=1)
    assert (ratios[1] > 1).sum() >= 18 and ratios[1].mean() > 1.03
    assert 0.98 < ratios[0].mean() < 1.02
