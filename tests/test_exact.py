"""The exact evaluator against closed forms, Monte Carlo rollouts of the environment, and variance TD."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import safevar  # noqa: F401  (registers safevar/FourRooms-v0)
from safevar.envs import ENV_ID, FOUR_ROOMS_FROZEN, TabularModel, build_model
from safevar.exact import evaluate, greedy_policy, start_return, uniform_policy
from safevar.maths import gamma_bar, td_error, variance_td_target

# A small custom map: two frozen cells, one of them next to the goal.
SMALL = "\n".join(
    [
        "wwwwww",
        "w  fGw",
        "w f  w",
        "w    w",
        "wwwwww",
    ]
)
SMALL_FROM_CORNER = SMALL[: SMALL.index("w    w") + 1] + "S" + SMALL[SMALL.index("w    w") + 2 :]


def cell_state(model: TabularModel, row: int, col: int) -> int:
    return int(np.flatnonzero((model.cells[:, 0] == row) & (model.cells[:, 1] == col))[0])


# -- a fast Monte Carlo of the model, written here from the dense arrays -------------------------------------


def successor_lists(model: TabularModel):
    """Padded successor lists built straight from ``model.P`` (independent of ``model.sparse()``)."""
    S, A, _ = model.P.shape
    width = int((model.P > 0).sum(axis=2).max())
    nxt = np.zeros((S, A, width), dtype=np.int64)
    cum = np.full((S, A, width), np.inf)
    mean = np.zeros((S, A, width))
    std = np.zeros((S, A, width))
    for s in range(S):
        for a in range(A):
            succ = np.flatnonzero(model.P[s, a] > 0)
            nxt[s, a, : len(succ)] = succ
            cum[s, a, : len(succ)] = np.cumsum(model.P[s, a, succ])
            cum[s, a, len(succ) - 1] = np.inf  # the last successor closes the row
            mean[s, a, : len(succ)] = model.reward_mean[s, a, succ]
            std[s, a, : len(succ)] = np.sqrt(model.reward_var[s, a, succ])
    return nxt, cum, mean, std


def rollout_returns(model, policy, gamma, starts, rng, *, horizon_tol=1e-3, max_steps=100_000):
    """Discounted returns of episodes that begin in ``starts`` (one per entry), run in lock step."""
    nxt, cum, mean, std = successor_lists(model)
    policy_cum = np.cumsum(policy, axis=1)
    policy_cum[:, -1] = np.inf
    bound = np.abs(model.reward_mean).max() + 10 * np.sqrt(model.reward_var.max())
    s = np.array(starts, dtype=np.int64)
    returns = np.zeros(len(s))
    discount = 1.0
    alive = ~model.terminal[s]
    for _ in range(max_steps):
        idx = np.flatnonzero(alive)
        if len(idx) == 0 or discount * bound / max(1 - gamma, 1e-12) < horizon_tol:
            break
        si = s[idx]
        a = (rng.random(len(idx))[:, None] >= policy_cum[si]).sum(axis=1)
        k = (rng.random(len(idx))[:, None] >= cum[si, a]).sum(axis=1)
        reward = mean[si, a, k] + std[si, a, k] * rng.standard_normal(len(idx))
        returns[idx] += discount * reward
        s[idx] = nxt[si, a, k]
        alive[idx] = ~model.terminal[s[idx]]
        discount *= gamma
    else:
        raise AssertionError("episodes did not end")
    return returns


def assert_mean_var_agree(returns, mean, var, what, n_se=4.0):
    n = len(returns)
    mc_mean = returns.mean()
    centred = (returns - mc_mean) ** 2
    mc_var = centred.mean() * n / (n - 1)
    se_mean = np.sqrt(mc_var / n)
    se_var = centred.std() / np.sqrt(n)
    assert abs(mc_mean - mean) < n_se * se_mean + 1e-9, f"{what}: mean MC {mc_mean:.4f} vs exact {mean:.4f}"
    assert abs(mc_var - var) < n_se * se_var + 1e-9, f"{what}: var MC {mc_var:.4f} vs exact {var:.4f}"


# -- closed forms --------------------------------------------------------------------------------------------


def chain_model(p_stop: float = 1.0) -> TabularModel:
    """s0 -(a0: N(1, 4))-> s1 -(N(2, 9))-> T; a1 in s0 stays put with prob 1 - p_stop, else ends paying 5."""
    P = np.zeros((3, 2, 3))
    P[0, 0, 1] = 1.0
    P[0, 1, 2] = p_stop
    P[0, 1, 0] = 1 - p_stop
    P[1, :, 2] = 1.0
    P[2, :, 2] = 1.0
    mean = np.zeros((3, 2, 3))
    var = np.zeros((3, 2, 3))
    mean[0, 0, 1], var[0, 0, 1] = 1.0, 4.0
    mean[1, :, 2], var[1, :, 2] = 2.0, 9.0
    mean[0, 1, 2] = 5.0
    return TabularModel(P, mean, var, np.array([False, False, True]), np.array([1.0, 0.0, 0.0]))


@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9, 1.0])
def test_noisy_two_step_chain(gamma):
    model = chain_model()
    policy = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    ev = evaluate(model, policy, gamma)
    np.testing.assert_allclose(ev.v, [1 + 2 * gamma, 2, 0], atol=1e-12)
    np.testing.assert_allclose(ev.var_v, [4 + 9 * gamma**2, 9, 0], atol=1e-12)
    np.testing.assert_allclose(ev.q, [[1 + 2 * gamma, 5], [2, 2], [0, 0]], atol=1e-12)
    np.testing.assert_allclose(ev.var_q, [[4 + 9 * gamma**2, 0], [9, 9], [0, 0]], atol=1e-12)
    np.testing.assert_allclose(ev.visitation, np.array([1, gamma, 0]) / (1 + gamma), atol=1e-12)
    assert ev.gamma == gamma
    sr = start_return(model, policy, gamma)
    assert sr.mean == pytest.approx(1 + 2 * gamma) and sr.var == pytest.approx(4 + 9 * gamma**2)
    assert sr.std == pytest.approx(np.sqrt(4 + 9 * gamma**2))


@pytest.mark.parametrize("gamma", [0.5, 0.9, 1.0])
@pytest.mark.parametrize("p", [0.3, 1.0])
def test_geometric_wait(gamma, p):
    """Waiting: each step the episode ends (paying 5) with probability p, so G = 5 gamma^K, K ~ Geometric(p).

    E[gamma^K] = p / (1 - gamma (1 - p)) and E[gamma^2K] = p / (1 - gamma^2 (1 - p)).
    """
    model = chain_model(p_stop=p)
    policy = np.array([[0.0, 1.0], [1.0, 0.0], [1.0, 0.0]])
    ev = evaluate(model, policy, gamma)
    first = 5 * p / (1 - gamma * (1 - p))
    second = 25 * p / (1 - gamma**2 * (1 - p))
    assert ev.v[0] == pytest.approx(first)
    assert ev.var_v[0] == pytest.approx(second - first**2)
    assert ev.q[0, 1] == pytest.approx(first)
    # Taking a0 once, then waiting: q = 1 + 2 gamma is not what the policy does, but q must still be exact.
    assert ev.q[0, 0] == pytest.approx(1 + 2 * gamma)
    assert ev.var_q[0, 0] == pytest.approx(4 + 9 * gamma**2)


def test_mixed_policy_variance_includes_the_spread_of_q():
    """pi(a0|s0) = pi(a1|s0) = 1/2 with p_stop = 1: G is N(1 + 2g, 4 + 9g^2) or exactly 5, with equal odds."""
    gamma = 0.8
    model = chain_model()
    policy = np.array([[0.5, 0.5], [1.0, 0.0], [1.0, 0.0]])
    ev = evaluate(model, policy, gamma)
    m0, v0 = 1 + 2 * gamma, 4 + 9 * gamma**2
    mean = 0.5 * m0 + 0.5 * 5
    second = 0.5 * (v0 + m0**2) + 0.5 * 25
    assert ev.v[0] == pytest.approx(mean)
    assert ev.var_v[0] == pytest.approx(second - mean**2)


def test_start_return_is_the_law_of_total_variance():
    model = build_model(SMALL)
    policy = uniform_policy(model)
    ev = evaluate(model, policy, 0.9)
    sr = start_return(model, policy, 0.9)
    # A mixture over start states: mean of means, mean of variances plus variance of means.
    mean = float(np.sum(model.start * ev.v))
    var = float(np.sum(model.start * ev.var_v) + np.sum(model.start * (ev.v - mean) ** 2))
    assert sr.mean == pytest.approx(mean, rel=1e-12)
    assert sr.var == pytest.approx(var, rel=1e-10)
    assert sr.var > np.sum(model.start * ev.var_v)  # the spread of v across starts adds to it
    returns = rollout_returns(
        model,
        policy,
        0.9,
        np.random.default_rng(5).choice(len(model.start), 40_000, p=model.start),
        np.random.default_rng(6),
    )
    assert_mean_var_agree(returns, sr.mean, sr.var, "start return")


def test_bellman_equations_hold_on_the_default_map():
    model = build_model()
    policy = np.random.default_rng(0).dirichlet(np.ones(4), size=model.n_states)
    gamma = 0.97
    ev = evaluate(model, policy, gamma)
    live = ~model.terminal
    np.testing.assert_allclose(ev.v, np.sum(policy * ev.q, axis=1), atol=1e-9)
    nxt_v = np.einsum("sat,t->sa", model.P, ev.v * live)
    np.testing.assert_allclose(ev.q[live], (model.expected_reward() + gamma * nxt_v)[live], atol=1e-9)
    assert np.all(ev.v[~live] == 0) and np.all(ev.var_v[~live] == 0)
    assert np.all(ev.var_q >= 0)
    assert ev.visitation.sum() == pytest.approx(1.0)
    assert ev.visitation[62] == 0.0
    # Visitation: d = start^T (I - gamma P_pi)^-1, normalised, against a truncated power series.
    P_pi = np.einsum("sa,sat->st", policy, model.P * live[None, None, :])
    P_pi[~live] = 0
    occupancy, term = np.zeros(model.n_states), model.start.copy()
    for _ in range(2000):
        occupancy += term
        term = gamma * term @ P_pi
    np.testing.assert_allclose(ev.visitation, occupancy / occupancy.sum(), atol=1e-9)


def test_greedy_and_uniform_policies():
    q = np.array([[1.0, 3.0, 3.0], [0.0, -1.0, -2.0]])
    np.testing.assert_array_equal(greedy_policy(q), [[0, 1, 0], [1, 0, 0]])
    model = build_model(SMALL)
    pi = uniform_policy(model)
    assert pi.shape == (model.n_states, 4) and np.all(pi == 0.25)


def test_a_good_policy_beats_the_uniform_one_and_gamma_one_gives_the_goal_reward():
    model = build_model(SMALL, slip=0.0)
    ev = evaluate(model, uniform_policy(model), 1.0)
    # gamma = 1: every terminating episode's return is 50 plus zero-mean frozen noise.
    np.testing.assert_allclose(ev.v[~model.terminal], 50.0, atol=1e-8)
    improved = greedy_policy(evaluate(model, uniform_policy(model), 0.9).q)
    assert np.all(evaluate(model, improved, 0.9).v >= evaluate(model, uniform_policy(model), 0.9).v - 1e-9)


# -- Monte Carlo ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("slip_mode", ["action", "neighbour"])
def test_default_map_against_monte_carlo(slip_mode):
    model = build_model(slip_mode=slip_mode)
    policy = uniform_policy(model)
    gamma = 0.95
    ev = evaluate(model, policy, gamma)
    rng = np.random.default_rng(2024)
    # Above and below the goal, the frozen top hallway, a frozen cell of the diamond, the bottom hallway.
    cells = [(6, 9), (8, 9), (3, 6), (3, 4), (10, 6)]
    states = [cell_state(model, *c) for c in cells]
    n = 6_000
    returns = rollout_returns(model, policy, gamma, np.repeat(states, n), rng).reshape(len(states), n)
    for cell, s, g in zip(cells, states, returns, strict=True):
        assert_mean_var_agree(g, ev.v[s], ev.var_v[s], f"{slip_mode} {cell}")


@pytest.mark.parametrize("slip_mode", ["action", "neighbour"])
def test_small_map_against_monte_carlo(slip_mode):
    model = build_model(SMALL, slip=0.3, slip_mode=slip_mode)
    gamma = 0.9
    rng = np.random.default_rng(11)
    for policy in (uniform_policy(model), rng.dirichlet(np.ones(4), size=model.n_states)):
        ev = evaluate(model, policy, gamma)
        n = 5_000
        starts = np.repeat(np.arange(model.n_states), n)
        returns = rollout_returns(model, policy, gamma, starts, rng).reshape(model.n_states, n)
        for s in np.flatnonzero(~model.terminal):
            assert_mean_var_agree(returns[s], ev.v[s], ev.var_v[s], f"{slip_mode} state {s}")
        # q and var_q: one first action fixed, then the policy.
        s = cell_state(model, 2, 2)  # frozen
        for a in range(4):
            first = np.zeros_like(policy)
            first[:] = policy
            probe = model.P[s, a]
            k = rng.choice(model.n_states, size=n, p=probe)
            noise = model.reward_mean[s, a, k] + np.sqrt(model.reward_var[s, a, k]) * rng.standard_normal(n)
            tail = rollout_returns(model, policy, gamma, k, rng)
            assert_mean_var_agree(noise + gamma * tail, ev.q[s, a], ev.var_q[s, a], f"{slip_mode} q(s, {a})")


def gym_returns(env, policy, gamma, episodes, seed, *, cutoff=1e-6):
    """Discounted returns through the real ``step()``, stopping an episode once gamma^t * 100 < cutoff."""
    rng = np.random.default_rng(seed)
    policy_cum = np.cumsum(policy, axis=1).tolist()
    out = np.empty(episodes)
    starts = np.empty(episodes, dtype=np.int64)

    def draws():
        while True:
            yield from rng.random(4096).tolist()

    uniforms = draws()
    s, _ = env.reset(seed=seed)
    for e in range(episodes):
        if e:
            s, _ = env.reset()
        starts[e] = s
        g, discount = 0.0, 1.0
        while True:
            u, row = next(uniforms), policy_cum[s]
            a = next((b for b in range(3) if u < row[b]), 3)
            s, r, terminated, truncated, _ = env.step(a)
            g += discount * r
            discount *= gamma
            if terminated or truncated or discount * 100 < cutoff:
                break
        out[e] = g
    return out, starts


@pytest.mark.parametrize("slip_mode", ["action", "neighbour"])
def test_small_map_through_gymnasium_make(slip_mode):
    env = gym.make(ENV_ID, layout=SMALL_FROM_CORNER, slip=0.3, slip_mode=slip_mode)
    model = env.unwrapped.model
    start = cell_state(model, 3, 1)
    assert model.start[start] == 1.0
    gamma = 0.9
    policy = uniform_policy(model)
    returns, starts = gym_returns(env, policy, gamma, 2_500, seed=17)
    assert np.all(starts == start)
    ev = evaluate(model, policy, gamma)
    assert_mean_var_agree(returns, ev.v[start], ev.var_v[start], f"gym {slip_mode}")


def test_default_map_start_return_through_gymnasium_make():
    env = gym.make(ENV_ID)
    model = env.unwrapped.model
    gamma = 0.8
    policy = uniform_policy(model)
    returns, starts = gym_returns(env, policy, gamma, 1_000, seed=3, cutoff=1e-4)
    sr = start_return(model, policy, gamma)
    assert_mean_var_agree(returns, sr.mean, sr.var, "gym default start return")
    assert len(np.unique(starts)) > 95


def test_time_limit_truncates_rollouts_at_500_steps():
    """gamma = 1: the exact value of every state is 50, but an episode cut at 500 steps reaches the goal only
    with probability P(T <= 500), computed here from the model; truncated episodes have exactly 500 steps."""
    model = build_model()
    policy = uniform_policy(model)
    ev = evaluate(model, policy, 1.0)
    np.testing.assert_allclose(ev.v[~model.terminal], 50.0, rtol=1e-8)
    occupancy = model.start.copy()
    P_pi = np.einsum("sa,sat->st", policy, model.P)  # the goal row is absorbing
    for _ in range(500):
        occupancy = occupancy @ P_pi
    p_goal = occupancy[62]
    env = gym.make(ENV_ID)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    episodes, reached = 300, 0
    for _ in range(episodes):
        env.reset()
        for length in range(1, 10_000):  # noqa: B007 (read after the loop)
            _, _, terminated, truncated, _ = env.step(int(rng.integers(4)))
            if terminated or truncated:
                break
        assert terminated or truncated
        assert not truncated or length == 500  # (an episode may also enter the goal on step 500)
        reached += terminated
    se = np.sqrt(p_goal * (1 - p_goal) / episodes)
    assert abs(reached / episodes - p_goal) < 4 * se, (reached / episodes, p_goal)


# -- the direct-variance TD target converges to the exact var_q ----------------------------------------------


@pytest.mark.parametrize("slip_mode", ["action", "neighbour"])
def test_variance_td_with_the_true_q_converges_to_var_q(slip_mode):
    model = build_model(SMALL, slip=0.3, slip_mode=slip_mode)
    gamma, lam = 0.9, 1.0
    rng = np.random.default_rng(99)
    policy = rng.dirichlet(np.ones(4) * 2, size=model.n_states)
    ev = evaluate(model, policy, gamma)
    live = ~model.terminal
    pairs_s, pairs_a = np.nonzero(np.broadcast_to(live[:, None], (model.n_states, 4)))
    nxt, cum, mean, std = successor_lists(model)
    policy_cum = np.cumsum(policy, axis=1)
    policy_cum[:, -1] = np.inf
    discount_bar = gamma_bar(gamma, lam)
    assert discount_bar == pytest.approx(gamma**2)
    sigma = np.zeros((model.n_states, 4))
    batch = 16  # sampled transitions per pair and sweep, each a separate TD update averaged into one step
    sweeps = 3000
    averaged = np.zeros_like(sigma)  # Polyak-Ruppert average of the later iterates
    for sweep in range(1, sweeps + 1):
        s = np.repeat(pairs_s, batch)
        a = np.repeat(pairs_a, batch)
        k = (rng.random(len(s))[:, None] >= cum[s, a]).sum(axis=1)
        s2 = nxt[s, a, k]
        r = mean[s, a, k] + std[s, a, k] * rng.standard_normal(len(s))
        a2 = (rng.random(len(s))[:, None] >= policy_cum[s2]).sum(axis=1)
        ends = model.terminal[s2]
        delta = td_error(r, gamma * ~ends, ev.q[s2, a2], ev.q[s, a])
        target = variance_td_target(delta, discount_bar * ~ends, sigma[s2, a2])
        step = 1.0 / sweep**0.6
        sigma[pairs_s, pairs_a] += step * (target.reshape(-1, batch).mean(axis=1) - sigma[pairs_s, pairs_a])
        if sweep > sweeps // 3:
            averaged += sigma
    sigma = averaged / (sweeps - sweeps // 3)
    rel = np.abs(sigma[live] - ev.var_q[live]) / ev.var_q[live]
    assert rel.max() < 0.05, rel.max()
    # The tolerance is tight enough to tell a wrong discount apart (var_q under gamma^2 is far away).
    assert (
        np.abs(sigma[live] - ev.var_q[live]).max()
        < 0.1 * np.abs(evaluate(model, policy, gamma**2).var_q[live] - ev.var_q[live]).max()
    )


# -- errors --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gamma", [-0.1, 1.01, float("nan")])
def test_gamma_outside_unit_interval(gamma):
    model = build_model(SMALL)
    with pytest.raises(ValueError, match=r"gamma must be in \[0, 1\]"):
        evaluate(model, uniform_policy(model), gamma)


@pytest.mark.parametrize(
    ("policy", "pattern"),
    [
        (np.full((3, 4), 0.25), r"policy must be \[S, A\]"),
        (np.full((12, 3), 1 / 3), r"policy must be \[S, A\]"),
        (np.full((12, 4), 0.3), "probability distributions"),
        (np.tile([1.5, -0.5, 0.0, 0.0], (12, 1)), "probability distributions"),
    ],
)
def test_bad_policy(policy, pattern):
    model = build_model(SMALL)
    assert model.n_states == 12
    with pytest.raises(ValueError, match=pattern):
        evaluate(model, policy, 0.9)


def test_gamma_one_with_a_policy_that_never_terminates():
    model = build_model(slip=0.0)
    always_up = np.zeros((model.n_states, 4))
    always_up[:, 0] = 1.0  # the agents in the top row push into the wall forever
    with pytest.raises(ValueError, match="infinite.*never|keep going forever"):
        evaluate(model, always_up, 1.0)
    with pytest.raises(ValueError, match="keep going forever"):
        start_return(model, always_up, 1.0)
    # With gamma < 1 the same policy is fine.
    ev = evaluate(model, always_up, 0.99)
    assert np.all(np.isfinite(ev.var_v))


def test_gamma_one_with_a_policy_that_loops_between_two_cells():
    model = build_model(SMALL, slip=0.0)
    policy = uniform_policy(model).copy()
    left, right = cell_state(model, 3, 1), cell_state(model, 3, 2)
    policy[left] = [0, 0, 0, 1]
    policy[right] = [0, 0, 1, 0]
    with pytest.raises(ValueError, match="keep going forever"):
        evaluate(model, policy, 1.0)


def test_frozen_default_layout_is_the_one_evaluated():
    # Guards the Monte Carlo tests above: they run on the paper's map, with its frozen noise.
    model = build_model(FOUR_ROOMS_FROZEN)
    ev = evaluate(model, uniform_policy(model), 0.95)
    noiseless = evaluate(build_model(frozen_std=0.0), uniform_policy(model), 0.95)
    assert ev.var_v[25] > noiseless.var_v[25] + 100
    np.testing.assert_allclose(ev.v, noiseless.v, atol=1e-9)


def test_gamma_one_non_termination_is_caught_despite_round_off():
    """Two states that hand the agent back and forth forever; the terminal state is never reached.

    With probabilities like 1/3 the matrix ``I - P_pi`` is singular only up to round-off, so a check for an
    exact zero pivot or for non-finite results does not see it.
    """
    P = np.zeros((3, 1, 3))
    P[0, 0, :2] = [1 / 3, 1 - 1 / 3]
    P[1, 0, :2] = [0.2, 1 - 0.2]
    P[2, 0, 2] = 1.0
    rewards = np.ones((3, 1, 3))
    model = TabularModel(
        P, rewards, np.zeros((3, 1, 3)), np.array([False, False, True]), np.array([1.0, 0, 0])
    )
    with pytest.raises(ValueError, match="keep going forever"):
        evaluate(model, np.ones((3, 1)), 1.0)


@pytest.mark.parametrize(
    "action", [0, 3]
)  # up, left: neither ever reaches the goal in the bottom-right corner
def test_gamma_one_non_termination_on_slippery_cliff_walking(action):
    from safevar.envs import make_model

    model = make_model("CliffWalkingSlippery-v1")
    policy = np.zeros((model.n_states, 4))
    policy[:, action] = 1.0
    with pytest.raises(ValueError, match="keep going forever"):
        evaluate(model, policy, 1.0)
