"""benchmarks/termination_advantage.py: the exact option values against the options' own Bellman equation, the two
baselines' advantages, the arrival-weighted push near hallways and elsewhere, on a tabular run."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from safevar import cli
from safevar.envs.four_rooms import FOUR_ROOMS_FROZEN, FourRoomsEnv, hallway_states
from safevar.tabular.option_model import termination_flow

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import termination_advantage  # noqa: E402


def random_options(rng, states, options, actions):
    pi = rng.dirichlet(np.ones(actions), size=(states, options))
    beta = rng.uniform(0.05, 0.95, size=(states, options))
    mu = rng.dirichlet(np.ones(options), size=states)
    return {"intra_policy": pi, "termination": beta, "option_policy": mu}


def test_exact_option_values_solve_the_options_bellman_equation():
    """Q(s, w) = sum_a pi(a|s, w) [r(s, a) + gamma sum_s' P(s'|s, a) U(s', w)], with U(s', w) = (1 - beta(s', w))
    Q(s', w) + beta(s', w) sum_v mu(v|s') Q(s', v) and 0 past a terminal state: written out here, not through the
    option chain the script solves on."""
    model = FourRoomsEnv(slip=0.3).model
    tables = random_options(np.random.default_rng(0), model.n_states, 3, model.n_actions)
    gamma = 0.9
    q = termination_advantage.exact_option_values(model, tables, gamma)
    pi, beta, mu = tables["intra_policy"], tables["termination"], tables["option_policy"]
    v = (mu * q).sum(1)
    u = (1 - beta) * q + beta * v[:, None]
    u[model.terminal] = 0.0
    r = model.expected_reward()  # [S, A]
    bellman = np.einsum("swa,sa->sw", pi, r) + gamma * np.einsum("swa,sat,tw->sw", pi, model.P, u)
    live = ~model.terminal
    np.testing.assert_allclose(q[live], bellman[live], rtol=1e-9, atol=1e-9)
    assert np.all(q[model.terminal] == 0)


def test_the_two_baselines_and_the_push_near_hallways():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(5, 3))
    mu = rng.dirichlet(np.ones(3), size=5)
    a_mu, a_max = termination_advantage.advantages(q, mu)
    np.testing.assert_allclose((mu * a_mu).sum(1), 0.0, atol=1e-12)  # mu's own options average to zero
    assert np.all(a_max <= 0) and np.all(a_max.max(1) == 0)  # the greedy baseline: never above
    push, weight = rng.normal(size=(5, 3)), rng.uniform(size=(5, 3))
    near, elsewhere = termination_advantage.near_and_elsewhere(push, weight, np.array([1, 3]))
    assert near == pytest.approx((push[[1, 3]] * weight[[1, 3]]).sum() / weight[[1, 3]].sum())
    assert elsewhere == pytest.approx((push[[0, 2, 4]] * weight[[0, 2, 4]]).sum() / weight[[0, 2, 4]].sum())
    x, y = rng.normal(size=7), rng.normal(size=7)
    assert termination_advantage.weighted_correlation(x, y, np.ones(7)) == pytest.approx(
        np.corrcoef(x, y)[0, 1]
    )
    assert termination_advantage.weighted_correlation(x, 2 * x + 1, rng.uniform(size=7)) == pytest.approx(1.0)


def test_rows_of_a_tabular_run_are_its_trials_on_its_own_environment(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    flags = ["--options", "2", "--psi", "0", "--trials", "2", "--episodes", "20", "--slip", "0.3", "--quiet"]
    assert cli.main(["train", "safe-oc", *flags, "--out", str(out)]) == 0
    rows = termination_advantage.tabular_rows(out)
    assert [(r.psi, r.trial) for r in rows] == [("0", 0), ("0", 1)]
    arrays = np.load(out / "returns.npz")
    model = FourRoomsEnv(slip=0.3).model
    near = hallway_states(FOUR_ROOMS_FROZEN, 1)
    for k, row in enumerate(rows):
        tables = {n: arrays[n][0, k] for n in ("intra_policy", "termination", "option_policy")}
        q = termination_advantage.exact_option_values(model, tables, 0.99)
        arrivals, _ = termination_flow(
            model, tables["intra_policy"], tables["termination"], tables["option_policy"]
        )
        push = -(q - (tables["option_policy"] * q).sum(1, keepdims=True))
        mask = np.isin(np.arange(model.n_states), near)
        expected = tuple((push[m] * arrivals[m]).sum() / arrivals[m].sum() for m in (mask, ~mask))
        assert row.push_mu == pytest.approx(expected, rel=1e-12)
        beta, seen = tables["termination"], arrivals > 0
        logit = np.log(beta / (1 - beta))[seen]
        w = arrivals[seen] / arrivals[seen].sum()
        dx, dy = logit - (w * logit).sum(), push[seen] - (w * push[seen]).sum()
        assert row.follows == pytest.approx(
            (w * dx * dy).sum() / np.sqrt((w * dx**2).sum() * (w * dy**2).sum())
        )
        assert row.push_learned is None and row.correlation is None
        relative = (tables["termination"] / tables["termination"].mean(0)).mean(1)
        np.testing.assert_allclose(row.relative_beta, relative, rtol=1e-12)
    figure = tmp_path / "maps.png"
    monkeypatch.setattr(sys, "argv", ["termination_advantage.py", str(out), "--figure", str(figure)])
    capsys.readouterr()  # the training's own output
    termination_advantage.main()
    printed = capsys.readouterr().out
    assert printed.count("| run | psi |") == 1 and "run, psi 0 (2 trials)" in printed
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    monkeypatch.setattr(sys, "argv", ["termination_advantage.py", str(tmp_path / "nothing")])
    with pytest.raises(SystemExit) as exit_info:
        termination_advantage.main()
    assert exit_info.value.code == 2 and "neither a tabular Safe OC run" in capsys.readouterr().err
