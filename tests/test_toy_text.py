"""Gymnasium's toy_text environments as exact models, checked against their own tables and rollouts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import safevar  # noqa: F401  (registers safevar/FourRooms-v0)
from safevar.envs import ENV_ID, TabularModel, build_model, from_toy_text, make_model
from safevar.exact import evaluate, greedy_policy, start_return, uniform_policy

HOLES_AND_GOAL_4X4 = [5, 7, 11, 12, 15]


def table_of(env_id, **kwargs):
    env = gym.make(env_id, **kwargs)
    try:
        return env.unwrapped.P, env.unwrapped
    finally:
        env.close()


def reachable_states(table: dict, start: np.ndarray) -> set[int]:
    """States an episode can be in: reached from the start without passing through a termination."""
    seen = {int(s) for s in np.flatnonzero(start > 0)}
    frontier = list(seen)
    while frontier:
        s = frontier.pop()
        for entries in table[s].values():
            for prob, nxt, _, terminated in entries:
                if prob > 0 and not terminated and int(nxt) not in seen:
                    seen.add(int(nxt))
                    frontier.append(int(nxt))
    return seen


def assert_model_reproduces_the_table(model: TabularModel, table: dict) -> None:
    """Every live row equals the toy_text list it came from (duplicates summed); termination agrees where an
    episode can be."""
    S, A = model.n_states, model.n_actions
    reachable = reachable_states(table, model.start)
    expected = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            counts: dict[int, int] = {}
            for prob, nxt, _, _ in table[s][a]:
                expected[s, a, nxt] += prob
                counts[int(nxt)] = counts.get(int(nxt), 0) + (prob > 0)
            for prob, nxt, reward, terminated in table[s][a]:
                if prob > 0 and not model.terminal[s]:
                    if s in reachable:
                        assert model.terminal[nxt] == bool(terminated), (s, a, nxt)
                    if counts[int(nxt)] == 1:  # a single entry to nxt: its reward, no variance
                        assert abs(model.reward_mean[s, a, nxt] - reward) < 1e-12
                        assert abs(model.reward_var[s, a, nxt]) < 1e-9
    live = ~model.terminal
    np.testing.assert_allclose(model.P[live], expected[live], atol=1e-12)
    for s in reachable:  # every state that can end an episode is terminal in the model, and no other
        for entries in table[s].values():
            for prob, nxt, _, terminated in entries:
                if prob > 0:
                    assert model.terminal[nxt] == bool(terminated)


def assert_well_formed(model: TabularModel) -> None:
    np.testing.assert_allclose(model.P.sum(axis=2), 1.0, atol=1e-12)
    assert np.all(model.P >= 0)
    assert model.start.sum() == pytest.approx(1.0)
    for s in np.flatnonzero(model.terminal):  # absorbing, worth nothing
        assert np.all(model.P[s, :, s] == 1.0)
        assert np.all(model.reward_mean[s] == 0.0) and np.all(model.reward_var[s] == 0.0)


# -- FrozenLake ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("is_slippery", [True, False])
def test_frozen_lake(is_slippery):
    model = make_model("FrozenLake-v1", is_slippery=is_slippery)
    table, _ = table_of("FrozenLake-v1", is_slippery=is_slippery)
    assert model.P.shape == (16, 4, 16)
    assert model.name == "FrozenLake-v1"
    assert_well_formed(model)
    np.testing.assert_array_equal(np.flatnonzero(model.terminal), HOLES_AND_GOAL_4X4)
    np.testing.assert_array_equal(model.start, np.eye(16)[0])
    assert model.grid_shape == (4, 4)
    np.testing.assert_array_equal(model.cells[6], [1, 2])
    assert_model_reproduces_the_table(model, table)
    # Only entering the goal pays 1.
    paid = model.reward_mean * (model.P > 0)
    assert set(np.unique(paid[~model.terminal])) == {0.0, 1.0}
    assert np.all(np.argwhere(paid == 1.0)[:, 2] == 15)
    if is_slippery:
        # Left from the start: intended left (stays), or slips up (stays) or down, a third each.
        np.testing.assert_allclose(model.P[0, 0, [0, 4]], [2 / 3, 1 / 3], atol=1e-12)
        live = np.flatnonzero(~model.terminal)
        assert np.all((model.P[live] > 0).sum(axis=2) >= 2)
    else:
        assert set(np.unique(model.P)) == {0.0, 1.0}
        assert model.P[0, 2, 1] == 1.0 and model.P[0, 1, 4] == 1.0


def test_frozen_lake_success_rate_and_reward_schedule():
    model = make_model("FrozenLake-v1", success_rate=0.5, reward_schedule=(2, -1, -0.25))
    s = 9  # (2, 1); down goes to 13, the slips left/right go to 8 and 10
    np.testing.assert_allclose(model.P[s, 1, [13, 8, 10]], [0.5, 0.25, 0.25], atol=1e-12)
    assert model.reward_mean[14, 2, 15] == 2.0
    assert model.reward_mean[6, 2, 7] == -1.0  # into a hole
    assert model.reward_mean[0, 1, 4] == -0.25


def test_frozen_lake_shortest_path_exactly():
    model = make_model("FrozenLake-v1", is_slippery=False)
    down, right = 1, 2
    policy = np.zeros((16, 4))
    policy[:, down] = 1.0
    for s in (8, 13, 14):  # 0 -> 4 -> 8 -> 9 -> 13 -> 14 -> 15
        policy[s] = np.eye(4)[right]
    ev = evaluate(model, policy, 0.9)
    assert ev.v[0] == pytest.approx(0.9**5)
    assert ev.var_v[0] == pytest.approx(0.0, abs=1e-12)


def frozen_lake_returns(policy, gamma, episodes, seed):
    env = gym.make("FrozenLake-v1", is_slippery=True, max_episode_steps=100_000)
    rng = np.random.default_rng(seed)
    policy_cum = np.cumsum(policy, axis=1).tolist()
    uniforms = iter(rng.random(500_000).tolist())
    out = np.empty(episodes)
    env.reset(seed=seed)
    for e in range(episodes):
        s, _ = env.reset()
        g, discount = 0.0, 1.0
        while True:
            u, row = next(uniforms), policy_cum[s]
            s, r, terminated, truncated, _ = env.step(next((b for b in range(3) if u < row[b]), 3))
            g += discount * r
            discount *= gamma
            if terminated:
                break
            assert not truncated
        out[e] = g
    return out


@pytest.mark.parametrize("policy_kind", ["uniform", "improved"])
def test_frozen_lake_exact_against_monte_carlo(policy_kind):
    model = make_model("FrozenLake-v1", is_slippery=True)
    gamma = 0.95
    policy = uniform_policy(model)
    episodes = 12_000
    if policy_kind == "improved":  # a better policy reaches the goal often, so the check is sharp
        for _ in range(5):
            policy = greedy_policy(evaluate(model, policy, 0.99).q)
        episodes = 2_000
    exact = start_return(model, policy, gamma)
    returns = frozen_lake_returns(policy, gamma, episodes, seed=42)
    se_mean = returns.std() / np.sqrt(episodes)
    se_var = ((returns - returns.mean()) ** 2).std() / np.sqrt(episodes)
    assert abs(returns.mean() - exact.mean) < 4 * se_mean, (returns.mean(), exact.mean)
    assert abs(returns.var(ddof=1) - exact.var) < 4 * se_var, (returns.var(), exact.var)
    if policy_kind == "improved":
        assert exact.mean > 0.1  # the check is not on a vanishing signal


# -- CliffWalking and Taxi -----------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["CliffWalking-v1", "CliffWalkingSlippery-v1"])
def test_cliff_walking(env_id):
    assert env_id in gym.registry
    model = make_model(env_id)
    table, _ = table_of(env_id)
    assert model.P.shape == (48, 4, 48)
    assert_well_formed(model)
    np.testing.assert_array_equal(np.flatnonzero(model.terminal), [47])
    np.testing.assert_array_equal(model.start, np.eye(48)[36])
    assert model.grid_shape == (4, 12)
    assert_model_reproduces_the_table(model, table)
    if env_id == "CliffWalking-v1":
        up, right = 0, 1
        assert model.P[36, right, 36] == 1.0 and model.reward_mean[36, right, 36] == -100.0  # the cliff
        assert model.P[36, up, 24] == 1.0 and model.reward_mean[36, up, 24] == -1.0


def test_cliff_walking_safe_path_exactly():
    model = make_model("CliffWalking-v1")
    up, right, down = 0, 1, 2
    policy = np.zeros((48, 4))
    policy[:24, down] = 1.0  # rows 0 and 1 walk down to row 2
    policy[24:35, right] = 1.0  # row 2 walks right
    policy[35, down] = 1.0  # then down into the goal
    policy[36:, up] = 1.0
    ev = evaluate(model, policy, 1.0)
    assert ev.v[36] == pytest.approx(-13.0)  # up, 11 x right, down
    assert ev.var_v[36] == pytest.approx(0.0, abs=1e-9)
    assert start_return(model, policy, 1.0).mean == pytest.approx(-13.0)


def test_slippery_cliff_merges_rewards_into_moments():
    """Two toy_text entries to the same state with different rewards become one mean and one variance."""
    model = make_model("CliffWalkingSlippery-v1")
    table, _ = table_of("CliffWalkingSlippery-v1")
    for s in np.flatnonzero(~model.terminal):
        for a in range(4):
            for nxt in np.flatnonzero(model.P[s, a]):
                entries = [(p, r) for p, n, r, _ in table[s][a] if n == nxt and p > 0]
                p = sum(e[0] for e in entries)
                mean = sum(e[0] * e[1] for e in entries) / p
                var = sum(e[0] * (e[1] - mean) ** 2 for e in entries) / p
                assert model.reward_mean[s, a, nxt] == pytest.approx(mean)
                assert model.reward_var[s, a, nxt] == pytest.approx(var, abs=1e-9)
    assert model.reward_var.max() > 0  # the case actually occurs


def test_taxi():
    taxi_id = next(i for i in ("Taxi-v4", "Taxi-v3") if i in gym.registry)
    model = make_model(taxi_id)
    table, base = table_of(taxi_id)
    assert model.P.shape == (500, 6, 500)
    assert_well_formed(model)
    assert_model_reproduces_the_table(model, table)
    # Termination: the passenger has been dropped at its destination, the taxi standing there.
    terminal = np.flatnonzero(model.terminal)
    assert len(terminal) == 4
    for s in terminal:
        row, col, passenger, destination = base.decode(int(s))
        assert passenger == destination and (row, col) == base.locs[destination]
    start = base.initial_state_distrib / base.initial_state_distrib.sum()
    np.testing.assert_allclose(model.start, start)
    assert (model.start > 0).sum() == 300
    live = ~model.terminal
    assert set(np.unique(model.reward_mean[live][model.P[live] > 0])) == {-10.0, -1.0, 20.0}
    assert model.grid_shape is None and model.cells is None  # 500 states do not lie on the 5x5 map
    ev = evaluate(model, uniform_policy(model), 0.99)
    assert np.all(np.isfinite(ev.var_v)) and ev.v[~model.terminal].max() < 20


# -- what cannot be converted --------------------------------------------------------------------------------


class TinyEnv(gym.Env):
    """Discrete spaces and a hand-written toy_text table."""

    def __init__(self, table=None, start=(1.0, 0.0, 0.0)):
        self.observation_space = spaces.Discrete(3)
        self.action_space = spaces.Discrete(1)
        if table is not None:
            self.P = table
        if start is not None:
            self.initial_state_distrib = np.array(start)


def test_a_hand_written_table_with_duplicate_entries():
    table = {
        0: {0: [(0.25, 1, 0.0, False), (0.25, 1, 2.0, False), (0.5, 2, 3.0, True)]},
        1: {0: [(1.0, 2, -1.0, True), (0.0, 0, 99.0, False)]},  # a zero-probability entry is ignored
        2: {0: [(1.0, 2, 0.0, True)]},
    }
    model = from_toy_text(TinyEnv(table))
    assert model.name == "TinyEnv"
    np.testing.assert_allclose(model.P[0, 0], [0.0, 0.5, 0.5])
    assert model.reward_mean[0, 0, 1] == 1.0 and model.reward_var[0, 0, 1] == 1.0
    assert model.reward_mean[0, 0, 2] == 3.0 and model.reward_var[0, 0, 2] == 0.0
    np.testing.assert_array_equal(model.terminal, [False, False, True])
    assert model.P[1, 0, 0] == 0.0
    ev = evaluate(model, np.ones((3, 1)), 0.5)
    # v0 = 0.5 (1 + 0.5 v1) + 0.5 * 3 with v1 = -1; var0 = E[reward noise] + spread of the targets (var1 = 0).
    assert ev.v[0] == pytest.approx(0.5 * (1 - 0.5) + 1.5)
    spread = 0.5 * (1 - 0.5 - ev.v[0]) ** 2 + 0.5 * (3 - ev.v[0]) ** 2
    assert ev.var_v[0] == pytest.approx(0.5 * 1.0 + spread)


def test_continuous_observations_are_refused_with_the_reason():
    with pytest.raises(ValueError, match=r"CartPole-v1 needs discrete observations and actions"):
        make_model("CartPole-v1")


def test_no_table_is_refused():
    with pytest.raises(ValueError, match="no toy_text transition table P"):
        from_toy_text(TinyEnv(table=None))


def test_no_start_distribution_is_refused():
    table = {s: {0: [(1.0, 2, 0.0, True)]} for s in range(3)}
    with pytest.raises(ValueError, match="no initial_state_distrib"):
        from_toy_text(TinyEnv(table, start=None))


def test_termination_must_be_a_property_of_the_state():
    table = {
        0: {0: [(0.5, 2, 1.0, True), (0.5, 1, 0.0, False)]},
        1: {0: [(1.0, 2, 0.0, False)]},  # enters 2 without ending
        2: {0: [(1.0, 2, 0.0, True)]},
    }
    with pytest.raises(ValueError, match="state 2 is entered both with and without termination"):
        from_toy_text(TinyEnv(table))


def test_unknown_ids_and_model_passthrough():
    with pytest.raises(ValueError, match="unknown environment 'Nope-v0'"):
        make_model("Nope-v0")
    with pytest.raises(ValueError, match="unknown environment"):
        make_model("nowhere/FourRooms-v0")
    model = build_model()
    assert make_model(model) is model
    with pytest.raises(ValueError, match="keyword arguments"):
        make_model(model, slip=0.1)
    made = make_model(ENV_ID, slip=0.0, slip_mode="neighbour")
    np.testing.assert_array_equal(made.P, build_model(slip=0.0, slip_mode="neighbour").P)
    assert make_model("FrozenLake-v1", map_name="8x8").n_states == 64


def test_taxi_with_a_fickle_passenger_is_refused():
    """Its destination changes inside step(), outside the table P: a model built from P would be wrong."""
    with pytest.raises(ValueError, match="fickle_passenger"):
        make_model("Taxi-v4", fickle_passenger=True)
