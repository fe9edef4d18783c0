"""Where options end: the hallways of a Four Rooms map and the exact expected arrivals and terminations of fixed
options (``option_model.termination_flow``), against identities of the option model and a Monte Carlo count."""

from __future__ import annotations

import numpy as np
import pytest

from safevar.envs.four_rooms import build_model, hallway_states
from safevar.tabular.option_model import hallway_beta_ratio, hallway_shares, termination_flow
from safevar.tabular.safe_oc import cell_visits


def _options(S: int, W: int, seed: int, towards: int | None = None):
    rng = np.random.default_rng(seed)
    pi = rng.dirichlet(np.ones(4), size=(S, W))
    if towards is not None:  # lean every option towards one action, so that episodes end soon
        pi = 0.5 * pi + 0.5 * np.eye(4)[towards]
    return pi, rng.uniform(0.05, 0.95, (S, W)), rng.dirichlet(np.ones(W), size=S)


def test_the_paper_maps_hallways_are_its_four_doorways():
    assert hallway_states().tolist() == [25, 51, 62, 88]  # top (frozen diamond), west, east (the goal), south
    near = hallway_states(radius=1)
    assert set(hallway_states().tolist()) < set(near.tolist())
    assert (
        len(near) == 12
    )  # each doorway and the free cells next to it (two each; 25's neighbours are frozen)
    # the bridge map: the three bridge cells through the wall block and the three corridor cells under it
    assert len(hallway_states("bridge")) == 6


def test_arrivals_are_the_visits_but_the_start_and_beta_splits_them():
    model = build_model("four-rooms")
    pi, beta, mu = _options(model.n_states, 3, seed=0)
    arrivals, terminations = termination_flow(model, pi, beta, mu)
    visits, _ = cell_visits(model, pi, beta, mu)
    live = ~model.terminal
    np.testing.assert_allclose(arrivals.sum(1)[live], (visits - model.start)[live], rtol=1e-9, atol=1e-9)
    # every step but the last enters a live state: arrivals = expected steps - 1
    np.testing.assert_allclose(arrivals.sum(), visits.sum() - 1.0, rtol=1e-9)
    np.testing.assert_allclose(terminations, arrivals * beta)
    assert not arrivals[model.terminal].any()
    always = termination_flow(model, pi, np.ones_like(beta), mu)
    np.testing.assert_allclose(always[1], always[0])
    assert not termination_flow(model, pi, np.zeros_like(beta), mu)[1].any()


def test_termination_flow_matches_a_monte_carlo_count():
    model = build_model("ledge")
    S, W = model.n_states, 2
    pi, beta, mu = _options(S, W, seed=3, towards=3)  # right, to the goal
    arrivals, terminations = termination_flow(model, pi, beta, mu)
    rng = np.random.default_rng(7)
    count_a, count_t = np.zeros((S, W)), np.zeros((S, W))
    episodes = 4000
    draw = lambda p: min(int(np.searchsorted(p.cumsum(), rng.random(), side="right")), len(p) - 1)  # noqa: E731
    for _ in range(episodes):
        s = draw(model.start)
        w = draw(mu[s])
        while True:
            s = draw(model.P[s, draw(pi[s, w])])
            if model.terminal[s]:
                break
            count_a[s, w] += 1
            if rng.random() < beta[s, w]:
                count_t[s, w] += 1
                w = draw(mu[s])
    scale = max(arrivals.max(), 1.0)
    np.testing.assert_allclose(count_a / episodes, arrivals, atol=0.05 * scale)
    np.testing.assert_allclose(count_t / episodes, terminations, atol=0.05 * scale)
    assert arrivals.sum() > 5  # a non-trivial chain


def test_hallway_shares_by_hand():
    arrivals = np.array([[4.0, 0.0], [2.0, 1.0], [2.0, 3.0]])
    terminations = np.array([[1.0, 0.0], [1.0, 0.5], [0.0, 0.5]])
    shares = hallway_shares(arrivals, terminations, np.array([1]))
    np.testing.assert_allclose(shares["termination_share"], [0.5, 0.5])
    np.testing.assert_allclose(shares["arrival_share"], [0.25, 0.25])
    assert shares["termination_share_pooled"] == pytest.approx(1.5 / 3.0)
    assert shares["arrival_share_pooled"] == pytest.approx(3.0 / 12.0)
    never = hallway_shares(arrivals, np.zeros_like(terminations), np.array([1]))
    assert np.isnan(never["termination_share"]).all()


def test_beta_ratio_is_each_options_mean_beta_near_over_elsewhere():
    beta = np.array([[0.2, 0.5], [0.4, 0.5], [0.1, 0.9], [0.3, 0.1]])  # 4 states, 2 options
    got = hallway_beta_ratio(beta, np.array([0, 1]))
    np.testing.assert_allclose(got["beta_ratio"], [0.3 / 0.2, 0.5 / 0.5])
    assert got["beta_ratio_pooled"] == pytest.approx(0.4 / 0.35)
