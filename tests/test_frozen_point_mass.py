"""safevar/FrozenPointMass-v0: Gymnasium's checker, determinism, walls, the frozen rewards, episode ends, errors."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safevar  # noqa: F401 - registers the environments
from safevar.envs import POINT_MASS_ENV_ID, FrozenPointMassEnv
from safevar.envs.four_rooms import LEDGE
from safevar.envs.frozen_point_mass import visit_counts


def test_passes_the_gymnasium_checker():
    env = gym.make(POINT_MASS_ENV_ID, render_mode="rgb_array")
    assert env.spec.max_episode_steps == 100
    check_env(env.unwrapped, skip_render_check=False)
    check_env(gym.make(POINT_MASS_ENV_ID, layout="bridge", dt=0.25).unwrapped)


def _rollout(seed: int, steps: int = 300, **kwargs) -> tuple[np.ndarray, np.ndarray, list]:
    env = gym.make(POINT_MASS_ENV_ID, **kwargs)
    actions = np.random.default_rng(123).uniform(-1, 1, (steps, 2)).astype(np.float32)
    obs, _ = env.reset(seed=seed)
    observations, rewards, ends = [obs], [], []
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        observations.append(obs)
        rewards.append(r)
        ends.append((term, trunc))
        if term or trunc:
            obs, _ = env.reset()
            observations.append(obs)
    return np.array(observations), np.array(rewards), ends


def test_same_seed_same_episodes_and_another_seed_differs():
    a, b, c = _rollout(5), _rollout(5), _rollout(6)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] == b[2]
    assert not np.array_equal(a[0][:50], c[0][:50])


def test_walls_are_never_entered_with_full_speed_noise():
    env = FrozenPointMassEnv(slip_std=1.5, dt=1.0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    rows, cols = env.grid_shape
    for _ in range(20_000):
        obs, _, term, _, _ = env.step(rng.uniform(-1, 1, 2))
        assert env.observation_space.contains(obs)
        x, y = env.state[:2]
        assert not env.walls[int(y), int(x)], (x, y)
        np.testing.assert_allclose(env.positions(obs), env.state[:2], atol=1e-5 * max(rows, cols))
        if term:
            env.reset()


def test_a_move_into_a_wall_stops_at_its_face_and_corners_are_not_cut():
    env = FrozenPointMassEnv(slip_std=0.0, dt=1.0)
    env.reset(seed=0)
    env.state = np.array([1.3, 1.5, 0.0, 0.0])  # cell (1, 1); column 0 is wall
    env.step(np.array([-1.0, 0.0]))
    assert env.state[0] == 1.0 and env.state[1] == 1.5 and env.state[2] == pytest.approx(-0.3)
    env.state = np.array([5.7, 1.5, 0.0, 0.0])  # cell (1, 5); (1, 6) is the wall between the top rooms
    env.step(np.array([1.0, 0.0]))
    assert 5.99 < env.state[0] < 6.0 and env.state[3] == 0.0
    # Cell (1, 1) touches free cell (2, 2) only at a corner between walls (1, 2) and (2, 1): no way through.
    env = FrozenPointMassEnv(layout="wwwww\nw wGw\nwwS w\nwwwww", slip_std=0.0, dt=0.5)
    env.reset(seed=0)
    env.state = np.array([1.9, 1.9, 0.0, 0.0])
    env.step(np.array([1.0, 1.0]))
    assert (int(env.state[1]), int(env.state[0])) == (1, 1)
    assert env.state[0] == pytest.approx(2.0) and env.state[1] == pytest.approx(2.0)


def test_frozen_reward_has_the_specified_mean_and_variance_and_is_zero_elsewhere():
    dt = 0.5
    env = FrozenPointMassEnv(slip_std=0.0, dt=dt, frozen_std=8.0)
    env.reset(seed=1)
    frozen_cell = np.argwhere(env.frozen_cells)[0]
    samples = []
    for _ in range(20_000):
        env.state = np.array([frozen_cell[1] + 0.5, frozen_cell[0] + 0.5, 0.0, 0.0])
        _, r, term, _, info = env.step(np.zeros(2))
        assert info["frozen"] and not term
        samples.append(r)
    samples = np.array(samples)
    # N(0, 8^2 dt): the standard errors of the mean and the variance are 0.028 and 0.32 with 20,000 draws.
    assert abs(samples.mean()) < 0.15
    assert samples.var() == pytest.approx(64 * dt, rel=0.05)
    for _ in range(2_000):
        env.state = np.array([1.5, 1.5, 0.0, 0.0])  # a free corner cell
        _, r, _, _, info = env.step(np.array([0.3, 0.3]))
        assert r == 0.0 and not info["frozen"]


def test_entering_the_goal_pays_the_goal_reward_and_terminates():
    env = FrozenPointMassEnv(slip_std=0.0, dt=0.5)
    env.reset(seed=0)
    i, j = env.goal_cell
    env.state = np.array([j - 0.2, i + 0.5, 0.0, 0.0])  # just west of the goal cell, heading east
    _, r, term, trunc, _ = env.step(np.array([1.0, 0.0]))
    assert (r, term, trunc) == (50.0, True, False)


def test_time_limit_is_a_truncation():
    env = gym.make(POINT_MASS_ENV_ID, layout=LEDGE, max_episode_steps=7)
    env.reset(seed=0)
    for t in range(7):
        _, _, term, trunc, _ = env.step(np.zeros(2, np.float32))
        assert not term
        assert trunc == (t == 6)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"layout": "wwww\nw Gw\nwww"}, "ragged"),
        ({"layout": "no-such-map"}, "unknown map"),
        ({"slip_std": -0.1}, "slip_std must be non-negative"),
        ({"frozen_std": -1.0}, "frozen_std must be non-negative"),
        ({"dt": 1.5}, "dt must be in"),
        ({"dt": float("nan")}, "dt must be a finite number"),
        ({"goal_reward": float("inf")}, "goal_reward must be a finite"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_arguments_name_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FrozenPointMassEnv(**kwargs)


def test_bad_actions_name_the_problem():
    env = FrozenPointMassEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="2 numbers"):
        env.step(np.zeros(3))


def test_render_draws_map_frozen_goal_agent_and_trajectory():
    env = FrozenPointMassEnv(render_mode="rgb_array", slip_std=0.0, dt=0.5)
    env.reset(seed=0)
    env.state = np.array([2.5, 9.5, 0.0, 0.0])
    env.trajectory = [(2.5, 9.5)]
    for _ in range(4):
        env.step(np.array([1.0, 0.0]))
    image = env.render()
    assert image.shape == (13 * 16, 13 * 16, 3) and image.dtype == np.uint8
    colours = {tuple(c) for c in image.reshape(-1, 3)}
    assert {(40, 40, 48), (150, 200, 245), (90, 190, 100), (220, 60, 50), (240, 150, 40)} <= colours
    assert tuple(image[int(9.5 * 16), int(3.0 * 16)]) == (240, 150, 40)  # on the path, behind the agent
    assert tuple(image[int(9.5 * 16), int(4.5 * 16)]) == (220, 60, 50)  # the agent at x = 4.5


def test_visit_counts_bins_positions_on_the_map():
    counts = visit_counts(np.array([[1.1, 1.1], [1.2, 1.2], [2.9, 1.0]]), (3, 4), bins_per_cell=2)
    assert counts.shape == (6, 8) and counts.sum() == 3
    assert counts[2, 2] == 2 and counts[2, 5] == 1


def test_visitation_heatmap_draws_on_the_given_axes():
    import matplotlib.pyplot as plt

    from safevar.analysis.point_mass_plots import (
        MapVisits,
        colour_limit,
        visitation_figure,
        visitation_heatmap,
    )

    env = FrozenPointMassEnv()
    positions = np.array([[1.5, 1.5]] * 30 + [[4.5, 3.5]] * 10)  # a free corner and a frozen cell
    visits = visit_counts(positions, env.grid_shape)
    cells = np.floor(positions).astype(int)
    frozen_share = env.frozen_cells[cells[:, 1], cells[:, 0]].mean()
    data = MapVisits(visits, env.walls, env.frozen_cells, env.goal_cell, "psi = 0", frozen_share, 2)
    assert data.bins_per_cell == 4 and frozen_share == 0.25
    _, ax = plt.subplots()
    assert visitation_heatmap(data, ax=ax) is ax
    assert ax.get_title() == "psi = 0: 25.0% of steps frozen"
    assert colour_limit([data]) == pytest.approx(0.25 + 0.99 * 0.5)  # 99th percentile of the bins 0.25, 0.75
    figure = visitation_figure([data, data], "two panels")
    assert len(figure.axes) == 4  # two maps and their colour bars
    assert len(visitation_figure([data] * 4, "four panels").axes) == 6 + 4  # 2 rows of 3, 4 colour bars
    plt.close("all")
