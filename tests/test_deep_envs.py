"""Environments for the deep agents: the MinAtar games, the ALE pipeline of make_env, Four Rooms' observation modes;
the Gymnasium contract, seeded determinism, and snapshots that resume the same episodes exactly."""

from __future__ import annotations

import importlib.util
import io

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safevar  # noqa: F401  (registers the safevar ids)
from safevar import exact
from safevar.envs import (
    ENV_ID,
    MINATAR_IDS,
    OBS_MODES,
    observations_of_states,
    state_of_observation,
)

# MinAtar, ale-py and torch come with the deep extra: those tests are marked and skipped without them.
NO_MINATAR = importlib.util.find_spec("minatar") is None

CHANNELS = {"breakout": 4, "asterix": 4, "freeway": 7, "seaquest": 10, "space_invaders": 6}
ACTIONS = {
    "breakout": ("n", "l", "r"),
    "asterix": ("n", "l", "u", "r", "d"),
    "freeway": ("n", "u", "d"),
    "seaquest": ("n", "l", "u", "r", "d", "f"),
    "space_invaders": ("n", "l", "r", "f"),
}


def rollout(env, actions, reset_seed=None):
    """Observations, rewards and flags of ``actions`` from the env's current state (resetting at episode ends)."""
    out = []
    if reset_seed is not None:
        obs, _ = env.reset(seed=reset_seed)
        out.append(np.array(obs))
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(int(a))
        out.append((np.array(obs), float(reward), terminated, truncated))
        if terminated or truncated:
            obs, _ = env.reset()
            out.append(np.array(obs))
    return out


def same(a, b) -> bool:
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        if isinstance(x, tuple) != isinstance(y, tuple):
            return False
        if isinstance(x, tuple):
            if not (np.array_equal(x[0], y[0]) and x[1:] == y[1:]):
                return False
        elif not np.array_equal(x, y):
            return False
    return True


def through_checkpoint(snapshot):
    """A snapshot as a resumed run reads it: torch.save, then torch.load(weights_only=True)."""
    torch = pytest.importorskip("torch")
    buffer = io.BytesIO()
    torch.save(snapshot, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


# -- MinAtar --------------------------------------------------------------------------------------------------


@pytest.mark.deep
@pytest.mark.skipif(NO_MINATAR, reason="needs minatar (the deep extra)")
@pytest.mark.parametrize("env_id", sorted(MINATAR_IDS))
def test_minatar_passes_check_env_and_has_the_documented_spaces(env_id):
    game = MINATAR_IDS[env_id]
    env = gym.make(env_id)  # with Gymnasium's passive checker (warnings are errors here)
    check_env(env.unwrapped)
    assert env.spec.max_episode_steps == 10_000
    assert env.observation_space == gym.spaces.Box(0.0, 1.0, (CHANNELS[game], 10, 10), np.float32)
    assert env.action_space == gym.spaces.Discrete(len(ACTIONS[game]))
    assert env.unwrapped.action_names == ACTIONS[game]
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (CHANNELS[game], 10, 10)
    assert set(np.unique(obs)) <= {0.0, 1.0}
    env.close()


@pytest.mark.deep
@pytest.mark.skipif(NO_MINATAR, reason="needs minatar (the deep extra)")
def test_minatar_renders_rgb_and_refuses_bad_arguments():
    env = gym.make("safevar/MinAtar-Seaquest-v1", render_mode="rgb_array")
    env.reset(seed=0)
    image = env.render()
    assert image.shape == (160, 160, 3) and image.dtype == np.uint8 and image.any()
    with pytest.raises(ValueError, match="sticky_action_prob must be in"):
        gym.make("safevar/MinAtar-Breakout-v1", sticky_action_prob=1.5)
    with pytest.raises(ValueError, match="unknown MinAtar game 'pong'"):
        gym.make("safevar/MinAtar-Breakout-v1", game="pong")
    with pytest.raises(ValueError, match="action must be in 0..2"):
        gym.make("safevar/MinAtar-Breakout-v1").unwrapped.step(3)


@pytest.mark.deep
@pytest.mark.skipif(NO_MINATAR, reason="needs minatar (the deep extra)")
@pytest.mark.parametrize("game", ["breakout", "seaquest"])
def test_minatar_is_minatars_own_game_with_sticky_actions_channels_first(game):
    # The same random stream drives MinAtar's raw Environment (sticky 0.1, ramping) and ours: identical frames.
    from minatar import Environment

    env = gym.make({game_: env_id for env_id, game_ in MINATAR_IDS.items()}[game])
    obs, _ = env.reset(seed=5)
    raw = Environment(game)  # MinAtar's defaults: sticky_action_prob 0.1, difficulty ramping
    raw.seed(int(np.random.default_rng(5).integers(2**32 - 1)))  # what reset(seed=5) seeds it with
    raw.reset()
    assert np.array_equal(obs, raw.state().transpose(2, 0, 1))
    actions = np.random.default_rng(1).integers(env.action_space.n, size=300)
    minimal = raw.minimal_action_set()
    for a in actions:
        obs, reward, terminated, _, _ = env.step(int(a))
        raw_reward, raw_terminal = raw.act(minimal[a])
        assert np.array_equal(obs, raw.state().transpose(2, 0, 1))
        assert (reward, terminated) == (raw_reward, raw_terminal)
        if terminated:
            break


@pytest.mark.deep
@pytest.mark.skipif(NO_MINATAR, reason="needs minatar (the deep extra)")
@pytest.mark.parametrize("env_id", sorted(MINATAR_IDS))
def test_minatar_seeded_runs_are_deterministic(env_id):
    actions = np.random.default_rng(0).integers(gym.make(env_id).action_space.n, size=400)
    first = rollout(gym.make(env_id), actions, reset_seed=3)
    again = rollout(gym.make(env_id), actions, reset_seed=3)
    other = rollout(gym.make(env_id), actions, reset_seed=4)
    assert same(first, again)
    assert not same(first, other)


@pytest.mark.deep
@pytest.mark.skipif(NO_MINATAR, reason="needs minatar (the deep extra)")
def test_minatar_time_limit_is_a_truncation():
    env = gym.make("safevar/MinAtar-Freeway-v1", max_episode_steps=30)  # Freeway runs 2,500 frames on its own
    env.reset(seed=0)
    flags = [env.step(0)[2:4] for _ in range(30)]
    assert flags[-1] == (False, True)
    assert all(f == (False, False) for f in flags[:-1])


@pytest.mark.deep
@pytest.mark.skipif(NO_MINATAR, reason="needs minatar (the deep extra)")
@pytest.mark.parametrize("env_id", sorted(MINATAR_IDS))
def test_minatar_snapshot_resumes_the_same_episodes_exactly(env_id):
    pytest.importorskip("torch")
    from safevar.deep.envs import make_env

    rng = np.random.default_rng(2)
    n = gym.make(env_id).action_space.n
    env = make_env(env_id)
    rollout(env, rng.integers(n, size=250), reset_seed=7)  # mid-game, past at least one reset in most games
    snap = through_checkpoint(env.get_snapshot())
    assert snap["kind"] == "env_state"
    future = rng.integers(n, size=600)
    expected = rollout(env, future)
    resumed = make_env(env_id)
    resumed.reset(seed=123)  # another game in progress, then overwritten
    assert resumed.set_snapshot(snap) is True
    assert same(rollout(resumed, future), expected)


@pytest.mark.deep
@pytest.mark.skipif(NO_MINATAR, reason="needs minatar (the deep extra)")
def test_minatar_snapshot_restores_the_time_limit_counter():
    pytest.importorskip("torch")
    from safevar.deep.envs import make_env

    env = make_env("safevar/MinAtar-Freeway-v1", max_episode_steps=50)
    env.reset(seed=0)
    for _ in range(40):
        env.step(1)
    snap = through_checkpoint(env.get_snapshot())
    resumed = make_env("safevar/MinAtar-Freeway-v1", max_episode_steps=50)
    resumed.reset(seed=1)
    resumed.set_snapshot(snap)
    flags = [resumed.step(1)[3] for _ in range(10)]
    assert flags == [False] * 9 + [True]


@pytest.mark.deep
@pytest.mark.skipif(NO_MINATAR, reason="needs minatar (the deep extra)")
def test_minatar_state_of_another_game_is_refused():
    a = gym.make("safevar/MinAtar-Breakout-v1").unwrapped
    b = gym.make("safevar/MinAtar-Asterix-v1").unwrapped
    a.reset(seed=0)
    b.reset(seed=0)
    with pytest.raises(ValueError, match="breakout"):
        b.set_env_state(a.get_env_state())


@pytest.mark.deep
@pytest.mark.skipif(NO_MINATAR, reason="needs minatar (the deep extra)")
def test_vector_env_takes_discrete_actions_only_when_asked():
    pytest.importorskip("torch")
    from safevar.deep.envs import make_vector_env

    with pytest.raises(ValueError, match="Discrete action space; Safe PPO needs Box"):
        make_vector_env("safevar/MinAtar-Breakout-v1", 2)
    envs = make_vector_env("safevar/MinAtar-Breakout-v1", 2, discrete_actions=True, agent="Safe OC")
    obs, _ = envs.reset(seed=[0, 1])
    assert obs.shape == (2, 4, 10, 10)
    envs.close()


@pytest.mark.deep
@pytest.mark.skipif(NO_MINATAR, reason="needs minatar (the deep extra)")
@pytest.mark.parametrize("env_id", ["safevar/MinAtar-Asterix-v1", "ALE/Pong-v5"])
def test_vector_env_snapshots_resume_every_sub_env(env_id):
    pytest.importorskip("torch")
    if env_id.startswith("ALE/"):
        pytest.importorskip("ale_py")
        pytest.importorskip("cv2")
    from safevar.deep.envs import get_snapshots, make_vector_env, set_snapshots

    def steps(envs, actions):
        out = []
        for a in actions:
            obs, reward, terminated, truncated, _ = envs.step(a)
            out.append((obs.copy(), reward.copy(), terminated.copy(), truncated.copy()))
        return out

    envs = make_vector_env(env_id, 2, discrete_actions=True, agent="Safe OC")
    envs.reset(seed=[4, 5])
    n = envs.single_action_space.n
    rng = np.random.default_rng(0)
    steps(envs, rng.integers(n, size=(60, 2)))
    snaps = through_checkpoint(get_snapshots(envs))
    future = rng.integers(n, size=(120, 2))
    expected = steps(envs, future)
    resumed = make_vector_env(env_id, 2, discrete_actions=True, agent="Safe OC")
    resumed.reset(seed=[0, 1])
    assert set_snapshots(resumed, snaps) == [True, True]
    for a, b in zip(steps(resumed, future), expected, strict=True):
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    envs.close()
    resumed.close()


# -- ALE ------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ale_env():
    pytest.importorskip("torch")
    pytest.importorskip("ale_py")
    pytest.importorskip("cv2")
    from safevar.deep.envs import make_env

    env = make_env("ALE/Breakout-v5")
    yield env
    env.close()


@pytest.mark.deep
def test_ale_pipeline_has_the_standard_shapes_and_frame_skip(ale_env):
    assert ale_env.observation_space == gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    assert ale_env.action_space == gym.spaces.Discrete(4)
    assert ale_env.unwrapped._frameskip == 1  # the frame skip happens once, in AtariPreprocessing
    # v5's sticky actions, on every emulator frame, by a wrapper whose state a snapshot holds
    assert ale_env.unwrapped.spec.kwargs["repeat_action_probability"] == 0.0
    assert ale_env.get_wrapper_attr("repeat_action_probability") == 0.25
    prep = ale_env.get_wrapper_attr("frame_skip")
    assert prep == 4
    obs, _ = ale_env.reset(seed=0)
    assert obs.dtype == np.uint8 and obs.shape == (4, 84, 84)
    assert all(np.array_equal(obs[0], obs[i]) for i in range(4))  # a reset fills the stack with its frame
    ale = ale_env.unwrapped.ale
    frame = ale.getEpisodeFrameNumber()
    previous = obs
    for _ in range(20):
        obs, _, terminated, truncated, _ = ale_env.step(1)  # FIRE launches the ball: the frames change
        assert not (terminated or truncated)
        assert np.array_equal(obs[:3], previous[1:])  # the stack shifts by one agent step
        previous = obs
    assert ale.getEpisodeFrameNumber() - frame == 80  # 4 emulator frames per agent step
    assert not np.array_equal(obs[0], obs[3])


@pytest.mark.deep
def test_ale_seeded_runs_are_deterministic_and_snapshots_resume_exactly(ale_env):
    from safevar.deep.envs import make_env

    rng = np.random.default_rng(0)
    actions = rng.integers(4, size=150)
    first = rollout(ale_env, actions, reset_seed=3)
    again = rollout(make_env("ALE/Breakout-v5"), actions, reset_seed=3)
    assert same(first, again)
    snap = through_checkpoint(ale_env.get_snapshot())
    assert snap["kind"] == "ale"
    future = rng.integers(4, size=400)  # long enough to lose all lives and start a new episode
    expected = rollout(ale_env, future)
    assert sum(isinstance(x, np.ndarray) for x in expected) >= 1, "the check should cross an episode end"
    resumed = make_env("ALE/Breakout-v5")
    resumed.reset(seed=99)
    assert resumed.set_snapshot(snap) is True
    assert same(rollout(resumed, future), expected)


@pytest.mark.deep
def test_ale_snapshot_is_exact_whatever_the_sticky_action(ale_env):
    # The emulator's own cloned state leaves out the action its sticky rule repeats: with the emulator's sticky
    # actions (and no StickyAction wrapper), seeds 0 and 2 here diverged after the restore (measured, 16 cases
    # of seeds 0-3 and 60-63 steps: these two failed).
    from safevar.deep.envs import make_env

    resumed = make_env("ALE/Breakout-v5")
    resumed.reset(seed=9)
    for seed in range(4):
        rng = np.random.default_rng(62)
        rollout(ale_env, rng.integers(4, size=62), reset_seed=seed)
        snap = ale_env.get_snapshot()
        future = rng.integers(4, size=40)
        expected = rollout(ale_env, future)
        resumed.set_snapshot(snap)
        assert same(rollout(resumed, future), expected), seed
    resumed.close()


@pytest.mark.deep
def test_ale_time_limit_counts_agent_steps():
    pytest.importorskip("torch")
    pytest.importorskip("ale_py")
    pytest.importorskip("cv2")
    from safevar.deep.envs import make_env

    env = make_env("ALE/Pong-v5", max_episode_steps=10)
    env.reset(seed=0)
    flags = [env.step(0)[3] for _ in range(10)]
    assert flags == [False] * 9 + [True]


@pytest.mark.deep
def test_make_env_leaves_other_ids_alone():
    pytest.importorskip("torch")
    from safevar.deep.envs import make_env

    env = make_env("Pendulum-v1", max_episode_steps=7)
    assert env.observation_space.shape == (3,)
    assert env.spec.max_episode_steps == 7
    wrapper, names = env.env, []
    while isinstance(wrapper, gym.Wrapper):
        names.append(type(wrapper).__name__)
        wrapper = wrapper.env
    assert "AtariPreprocessing" not in names and "FrameStackObservation" not in names


# -- Four Rooms observation modes -----------------------------------------------------------------------------


@pytest.mark.parametrize("obs_mode", OBS_MODES)
def test_four_rooms_modes_pass_check_env(obs_mode):
    env = gym.make(ENV_ID, obs_mode=obs_mode)
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


def test_four_rooms_mode_spaces():
    n = 104
    assert gym.make(ENV_ID).observation_space == gym.spaces.Discrete(n)  # the default is unchanged
    assert gym.make(ENV_ID, obs_mode="onehot").observation_space == gym.spaces.Box(0, 1, (n,), np.float32)
    pixels = gym.make(ENV_ID, obs_mode="pixels").observation_space
    assert pixels == gym.spaces.Box(0, 1, (3, 13, 13), np.float32)
    with pytest.raises(ValueError, match="obs_mode must be one of index, onehot, pixels"):
        gym.make(ENV_ID, obs_mode="rgb")


@pytest.mark.parametrize("obs_mode", OBS_MODES)
def test_four_rooms_every_state_round_trips(obs_mode):
    env = gym.make(ENV_ID, obs_mode=obs_mode).unwrapped
    model = env.model
    observations = observations_of_states(model, obs_mode)
    assert len(observations) == model.n_states
    flat = observations.reshape(model.n_states, -1)
    assert len(np.unique(flat, axis=0)) == model.n_states  # one observation per state, all different
    for s in range(model.n_states):
        assert env.observation_space.contains(env.observation(s))
        assert np.array_equal(env.observation(s), observations[s])
        assert state_of_observation(model, observations[s], obs_mode) == s
        assert env.state_of(env.observation(s)) == s


def test_four_rooms_pixels_draw_walls_agent_and_goal():
    env = gym.make(ENV_ID, obs_mode="pixels").unwrapped
    model = env.model
    image = env.observation(25)  # the top hallway
    assert np.array_equal(image[0], model.walls.astype(np.float32))
    assert image[1].sum() == 1 and image[1][tuple(model.cells[25])] == 1
    assert image[2].sum() == 1 and image[2][tuple(model.cells[62])] == 1  # the goal, state 62


def test_four_rooms_non_observations_are_refused():
    model = gym.make(ENV_ID).unwrapped.model
    pixels = observations_of_states(model, "pixels", np.array([10]))[0]
    two_agents = pixels.copy()
    two_agents[1][tuple(model.cells[11])] = 1.0
    on_a_wall = pixels.copy()
    on_a_wall[1] = 0.0
    on_a_wall[1, 0, 0] = 1.0
    for bad in (two_agents, on_a_wall, pixels[:, :5]):
        with pytest.raises(ValueError, match="not the pixels observation"):
            state_of_observation(model, bad, "pixels")
    with pytest.raises(ValueError, match="not the onehot observation"):
        state_of_observation(model, np.full(model.n_states, 1.0, np.float32), "onehot")
    with pytest.raises(ValueError, match="outside 0..103"):
        state_of_observation(model, 104, "index")


def test_four_rooms_modes_follow_the_same_states_for_the_same_seed():
    actions = np.random.default_rng(0).integers(4, size=300)
    runs = {}
    for obs_mode in OBS_MODES:
        env = gym.make(ENV_ID, obs_mode=obs_mode)
        obs, _ = env.reset(seed=11)
        states, rewards = [env.unwrapped.state_of(obs)], []
        for a in actions:
            obs, reward, terminated, truncated, _ = env.step(int(a))
            states.append(env.unwrapped.state_of(obs))
            rewards.append(reward)
            assert states[-1] == env.unwrapped.s
            if terminated or truncated:
                obs, _ = env.reset()
                states.append(env.unwrapped.state_of(obs))
        runs[obs_mode] = (states, rewards)
    assert runs["onehot"] == runs["index"] and runs["pixels"] == runs["index"]


@pytest.mark.deep
def test_four_rooms_pixels_vector_env_and_snapshots():
    pytest.importorskip("torch")
    from safevar.deep.envs import get_snapshots, make_vector_env, set_snapshots

    def steps(envs, actions):
        return [tuple(np.copy(x) for x in envs.step(a)[:4]) for a in actions]

    kwargs = {"obs_mode": "pixels"}
    options = {"discrete_actions": True, "agent": "Safe OC", "env_kwargs": kwargs, "max_episode_steps": 70}
    envs = make_vector_env(ENV_ID, 3, **options)
    assert envs.single_observation_space.shape == (3, 13, 13)
    envs.reset(seed=[0, 1, 2])
    rng = np.random.default_rng(0)
    steps(envs, rng.integers(4, size=(30, 3)))
    snaps = through_checkpoint(get_snapshots(envs))
    assert {snap["kind"] for snap in snaps} == {"env_state"}
    future = rng.integers(4, size=(200, 3))  # past the 70-step limit: episodes end and restart
    expected = steps(envs, future)
    resumed = make_vector_env(ENV_ID, 3, **options)
    resumed.reset(seed=[7, 8, 9])
    assert set_snapshots(resumed, snaps) == [True, True, True]
    for a, b in zip(steps(resumed, future), expected, strict=True):
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert any(e[3].any() for e in expected), "the check should cross an episode end"


def test_a_policy_on_pixels_is_evaluated_exactly():
    # A policy computed from the images, a linear softmax over the flattened pixels whose weights on the agent
    # channel prefer the optimal action of each cell, is a tabular policy through observations_of_states, and
    # safevar.exact gives its return; Monte Carlo on the pixel env, acting on the images alone, agrees.
    gamma = 0.99
    env = gym.make(ENV_ID, obs_mode="pixels")
    model = env.unwrapped.model
    reward = (model.P * model.reward_mean).sum(axis=2)
    v = np.zeros(model.n_states)
    for _ in range(1000):  # value iteration for the optimal action of each cell
        q = reward + gamma * model.P @ np.where(model.terminal, 0.0, v)
        v = q.max(axis=1)
    weights = np.zeros((3, *model.grid_shape, 4))
    rows, cols = model.cells.T
    weights[1, rows, cols, q.argmax(axis=1)] = 4.0
    weights = weights.reshape(-1, 4)
    images = observations_of_states(model, "pixels").reshape(model.n_states, -1)
    logits = images @ weights
    policy = np.exp(logits - logits.max(1, keepdims=True))
    policy /= policy.sum(1, keepdims=True)
    start = exact.start_return(model, policy, gamma)
    assert start.mean > 40  # a policy that reaches the goal: the check below can tell a wrong mapping
    rng = np.random.default_rng(1)
    returns = []
    for episode in range(300):
        obs, _ = env.reset(seed=episode)
        g, discount, done = 0.0, 1.0, False
        while not done:
            logit = obs.reshape(-1) @ weights
            p = np.exp(logit - logit.max())
            obs, r, terminated, truncated, _ = env.step(int(rng.choice(4, p=p / p.sum())))
            g += discount * r
            discount *= gamma
            done = terminated or truncated
        returns.append(g)
    stderr = np.std(returns) / np.sqrt(len(returns))
    assert abs(np.mean(returns) - start.mean) < 4 * stderr
