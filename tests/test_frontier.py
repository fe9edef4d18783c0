"""The exact risk frontier against brute force over every deterministic policy of a tiny map, and on the paper's map."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from safevar.envs import build_model
from safevar.exact import frontier, frontier_distance, frontier_mean_at, start_return

# A frozen shortcut (S -> f -> G, two steps of N(0, 8^2) noise) and a safe detour (six steps round the wall).
TINY = "\n".join(["wwwww", "wSfGw", "w w w", "w   w", "wwwww"])
TINY_ALL_STARTS = TINY.replace("S", " ")


def brute_force(model, gamma):
    """Exact start mean and variance of every deterministic policy, by batched linear solves."""
    S, A = model.n_states, model.n_actions
    live = np.flatnonzero(~model.terminal)
    acts = np.zeros((A ** len(live), S), dtype=np.int64)
    acts[:, live] = np.array(list(itertools.product(range(A), repeat=len(live))))
    keep = (~model.terminal)[None, None, :]
    P = model.P * keep
    P[model.terminal] = 0.0
    r = np.einsum("sat,sat->sa", model.P, model.reward_mean)
    e2 = np.einsum("sat,sat->sa", model.P, model.reward_var + model.reward_mean**2)
    rv = model.P * model.reward_mean * keep
    r[model.terminal] = e2[model.terminal] = 0.0
    rv[model.terminal] = 0.0
    rows = np.arange(S)
    P_pi, eye = P[rows, acts], np.eye(S)
    v = np.linalg.solve(eye - gamma * P_pi, r[rows, acts][..., None])[..., 0]
    m = e2[rows, acts] + 2 * gamma * np.einsum("nst,nt->ns", rv[rows, acts], v)
    second = np.linalg.solve(eye - gamma**2 * P_pi, m[..., None])[..., 0]
    mean = v @ model.start
    return mean, second @ model.start - mean**2


@pytest.mark.parametrize("layout", [TINY, TINY_ALL_STARTS])
def test_tiny_map_against_every_deterministic_policy(layout):
    model, gamma = build_model(layout), 0.99
    mean, var = brute_force(model, gamma)
    std = np.sqrt(np.maximum(var, 0.0))
    front = frontier(model, gamma)
    # The high end is the best mean of all policies; the low end reaches the least std of any deterministic one.
    assert front.envelope_mean[-1] == pytest.approx(mean.max(), abs=1e-9)
    assert front.envelope_std[0] == pytest.approx(std.min(), abs=1e-9)
    # Every mean-variance weight found the global optimum of E[G] - k Var[G] over deterministic policies ...
    deterministic = np.array([f != "mixture" for f in front.family])
    for k in front.variance_weights:
        ours = np.max((front.mean - k * front.std**2)[deterministic])
        assert ours == pytest.approx(np.max(mean - k * var), abs=1e-9)
    # ... and no deterministic policy lies above the frontier.
    assert np.all(mean <= frontier_mean_at(front, std) + 1e-9)
    # The envelope is strictly increasing in both std and mean.
    assert np.all(np.diff(front.envelope_std) > 0) and np.all(np.diff(front.envelope_mean) > 0)


def test_every_frontier_point_is_the_exact_return_of_its_policy():
    model, gamma = build_model(TINY_ALL_STARTS), 0.99
    front = frontier(model, gamma, mixtures=3)
    assert set(front.family) == {"penalised", "mean-variance", "mixture"}
    for i in range(0, len(front.mean), 7):
        start = start_return(model, front.policies[i], gamma)
        assert front.mean[i] == pytest.approx(start.mean, abs=1e-9)
        assert front.std[i] == pytest.approx(start.std, abs=1e-9)


def test_mean_at_is_a_monotone_staircase_and_the_distance_its_gap():
    model, gamma = build_model(TINY_ALL_STARTS), 0.99
    front = frontier(model, gamma)
    grid = np.linspace(front.envelope_std[0], front.envelope_std[-1] + 1.0, 200)
    best = frontier_mean_at(front, grid)
    assert np.all(np.diff(best) >= 0)
    assert np.isnan(frontier_mean_at(front, front.envelope_std[0] - 1e-3))
    i = len(front.envelope) // 2
    s, m = front.envelope_std[i], front.envelope_mean[i]
    assert frontier_mean_at(front, s) == pytest.approx(m)
    assert frontier_distance(front, m - 2.0, s) == pytest.approx(2.0)
    assert frontier_mean_at(front, 1e6) == pytest.approx(front.envelope_mean[-1])


def test_bad_arguments():
    model = build_model(TINY)
    with pytest.raises(ValueError, match="gamma"):
        frontier(model, 1.0)
    with pytest.raises(ValueError, match=">= 0"):
        frontier(model, 0.9, penalties=[-1.0])


def test_paper_map_high_end_is_the_best_deterministic_policy():
    """psi = 0's target: the risk-neutral optimum, 45.39 +- 11.75 (the issue's 45.4 +- 11.7)."""
    model, gamma = build_model(), 0.99
    front = frontier(model, gamma)
    # Value iteration, written plainly, for the best mean start return.
    live = ~model.terminal
    P = model.P * live[None, None, :]
    r = model.expected_reward()
    v = np.zeros(model.n_states)
    for _ in range(4000):
        v = np.where(live, (r + gamma * P @ v).max(axis=1), 0.0)
    assert front.envelope_mean[-1] == pytest.approx(model.start @ v, abs=1e-6)
    assert front.envelope_mean[-1] == pytest.approx(45.39, abs=0.01)
    assert front.envelope_std[-1] == pytest.approx(11.75, abs=0.01)
    # Avoiding the frozen diamond costs little mean and much spread.
    assert frontier_mean_at(front, 6.0) == pytest.approx(44.28, abs=0.05)
    assert 44.9 < frontier_mean_at(front, 9.33) < 45.2


@pytest.mark.slow
def test_no_stochastic_policy_nearby_beats_the_frontier_on_the_paper_map():
    """Gradient ascent on E[G] - k Var[G] over softmax policies, from the frontier's best policy for k, gains < 0.01.

    The exact moments are differentiated through the two linear solves (PyTorch autograd).
    """
    torch = pytest.importorskip("torch")
    model, gamma, k = build_model(), 0.99, 0.01
    front = frontier(model, gamma)
    scores = front.mean - k * front.std**2
    i = int(np.argmax(scores))
    live = ~model.terminal
    as_tensor = lambda x: torch.tensor(np.asarray(x, dtype=float), dtype=torch.float64)  # noqa: E731
    P = model.P * live[None, None, :]
    P[~live] = 0.0
    r = np.einsum("sat,sat->sa", model.P, model.reward_mean)
    e2 = np.einsum("sat,sat->sa", model.P, model.reward_var + model.reward_mean**2)
    rv = model.P * model.reward_mean * live[None, None, :]
    r[~live] = e2[~live] = 0.0
    rv[~live] = 0.0
    P, r, e2, rv, start = map(as_tensor, (P, r, e2, rv, model.start))
    eye = torch.eye(model.n_states, dtype=torch.float64)
    logits = torch.log(as_tensor(front.policies[i]) * 0.98 + 0.005).requires_grad_(True)
    optimiser = torch.optim.Adam([logits], lr=0.1)

    def objective():
        pi = torch.softmax(logits, dim=-1)
        P_pi = torch.einsum("sa,sat->st", pi, P)
        v = torch.linalg.solve(eye - gamma * P_pi, (pi * r).sum(1))
        m = (pi * e2).sum(1) + 2 * gamma * torch.einsum("sa,sat,t->s", pi, rv, v)
        second = torch.linalg.solve(eye - gamma**2 * P_pi, m)
        mean = start @ v
        return mean - k * (start @ second - mean**2)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in range(150):
            loss = -objective()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    finally:
        torch.set_num_threads(threads)
    with torch.no_grad():
        assert float(objective()) < scores[i] + 0.01
