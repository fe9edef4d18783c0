"""Deep Safe Option-Critic on images: the torso each env gets, MinAtar Breakout (batch = alone bit for bit, exact
resume), ALE Breakout (the Nature CNN, a tiny run), Four Rooms pixels (the learned options evaluated exactly on the
tabular model, checked against a simulation of the network acting on the env's own images)."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")  # the deep extra; without it these tests are skipped, not broken

from deep_helpers import assert_same_run  # noqa: E402 - after the importorskip
from safevar import exact  # noqa: E402
from safevar.cli import main  # noqa: E402
from safevar.deep import safe_oc  # noqa: E402
from safevar.deep.safe_oc import CHECKPOINT_NAME, Config, load_checkpoint, train, train_batch  # noqa: E402
from safevar.envs import OBS_MODE_IDS  # noqa: E402
from safevar.envs.four_rooms import FourRoomsEnv, observations_of_states, state_of_observation  # noqa: E402
from safevar.tabular import option_model  # noqa: E402

pytestmark = pytest.mark.deep

MINATAR = Config(
    env="safevar/MinAtar-Breakout-v1",
    options=2,
    total_steps=384,  # 3 iterations
    num_envs=2,
    num_steps=64,
    num_minibatches=2,
    update_epochs=2,
    checkpoint_every=1,
    tensorboard=False,
)


def nets_of(config: Config, result, obs_shape: tuple[int, ...], n_actions: int) -> safe_oc.Networks:
    nets = safe_oc.Networks(config, [0], obs_shape, gym.spaces.Discrete(n_actions))
    nets.load_trial_state(0, {n: {k.split(".", 1)[1]: v for k, v in result.parameters.items()
                                  if k.startswith(n + ".")} for n in nets.names})  # fmt: skip
    return nets


# --------------------------------------------------------------------------------------------- torso choice
@pytest.mark.parametrize(
    ("env", "shape", "kind", "normalised"),
    [
        ("HalfCheetah-v5", (17,), "mlp", True),
        ("safevar/FourRoomsOneHot-v0", (104,), "mlp", True),
        ("safevar/FourRoomsPixels-v0", (3, 13, 13), "minatar", False),
        ("safevar/MinAtar-Breakout-v1", (4, 10, 10), "minatar", False),
        ("ALE/Breakout-v5", (4, 84, 84), "nature", False),
    ],
)
def test_auto_torso_and_observation_normalisation_per_env(env, shape, kind, normalised):
    config = Config(env=env)
    assert config.torso == "auto" and config.norm_obs is None
    assert safe_oc.torso_kind(config, shape) == kind
    assert safe_oc.normalises_obs(config, shape) is normalised
    explicit = dataclasses.replace(config, torso="mlp", norm_obs=False)
    assert safe_oc.torso_kind(explicit, shape) == "mlp" and not safe_oc.normalises_obs(explicit, shape)


def test_four_rooms_observation_ids_preset_the_mode():
    for obs_mode, env_id in OBS_MODE_IDS.items():
        env = gym.make(env_id)
        base = gym.make("safevar/FourRooms-v0", obs_mode=obs_mode)
        assert env.spec.max_episode_steps == base.spec.max_episode_steps == 500
        assert env.observation_space == base.observation_space
        a, _ = env.reset(seed=3)
        b, _ = base.reset(seed=3)
        assert np.array_equal(a, b) and env.unwrapped.obs_mode == obs_mode


def test_nature_torso_refuses_running_observation_statistics(capsys):
    with pytest.raises(ValueError, match="norm_obs=true with the nature torso"):
        Config(env="ALE/Breakout-v5", norm_obs=True)
    with pytest.raises(ValueError, match="torso must be one of auto, mlp, minatar, nature"):
        Config(torso="resnet")
    assert (
        main(["train", "deep-safe-oc", "--env", "ALE/Pong-v5", "--norm-obs", "true", "--out", "unused"]) == 2
    )
    assert capsys.readouterr().err.count("\n") == 1


# ------------------------------------------------------------------------------------------------- MinAtar
def test_minatar_breakout_batch_equals_alone_and_resumes_exactly(tmp_path):
    pytest.importorskip("minatar")
    configs = [dataclasses.replace(MINATAR, psi=psi, seed=seed) for psi, seed in ((0.0, 1), (0.5, 2))]
    whole = train_batch(configs)
    for config, trial in zip(configs, whole, strict=True):
        assert_same_run(trial, train(config))
        assert trial.parameters["agent.torso.body.1.weight"].shape == (16, 4, 3, 3)  # the MinAtar conv
        assert trial.episode_returns.size > 0  # Breakout episodes end within a few hundred steps
    dirs = [tmp_path / f"trial-{k}" for k in range(2)]
    train_batch(configs, run_dirs=dirs, max_iterations=1)  # killed after its first checkpoint
    ckpt = load_checkpoint(dirs[0] / CHECKPOINT_NAME)
    assert ckpt["iteration"] == 1 and ckpt["obs_rms"] == {}  # raw images: no running statistics
    assert ckpt["env_snapshots"][0]["kind"] == "env_state"  # MinAtar's game state and random stream
    for a, b in zip(whole, train_batch(configs, run_dirs=dirs, resume=True), strict=True):
        assert_same_run(a, b)
    returns = safe_oc.evaluate(load_checkpoint(dirs[1] / CHECKPOINT_NAME), 2, num_envs=2)
    assert returns.shape == (2,) and np.all(returns >= 0)


# ----------------------------------------------------------------------------------------------------- ALE
def test_ale_breakout_tiny_run_with_the_nature_cnn(tmp_path):
    pytest.importorskip("ale_py")
    config = Config(
        env="ALE/Breakout-v5", options=2, total_steps=32, num_envs=2, num_steps=16, num_minibatches=1,
        update_epochs=1, tensorboard=False,
    )  # fmt: skip
    result = train(config, run_dir=tmp_path)
    assert result.parameters["agent.torso.body.2.weight"].shape == (32, 4, 8, 8)  # Scale, ChannelsLast, conv
    assert result.parameters["sigma.torso.body.9.weight"].shape == (512, 3136)  # the variance critic's CNN
    assert result.metrics["global_step"].tolist() == [32]
    assert all(torch.isfinite(p).all() for p in result.parameters.values())
    ckpt = load_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert ckpt["finished"] and ckpt["obs_rms"] == {} and ckpt["env_snapshots"][0]["kind"] == "ale"
    assert (
        ckpt["obs_raw"].shape == (2, 4, 84, 84) and float(ckpt["obs_raw"].max()) > 1
    )  # uint8 pixels, unscaled


# ------------------------------------------------------------------------------------- Four Rooms pixels
def simulate_discounted(nets, env_id: str, start: int, gamma: float, episodes: int, horizon: int, seed: int):
    """Discounted returns of ``episodes`` episodes from the cell ``start`` in which the network acts on the env's
    own pixel observations (an option drawn from mu at the start, terminated by beta and redrawn, actions from the
    running option), cut at ``horizon`` steps (``gamma^horizon`` of the goal reward is the largest bias)."""
    rng = np.random.default_rng(seed)
    envs = [gym.make(env_id) for _ in range(episodes)]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
        env.unwrapped.set_env_state({"s": start, "last_action": None})
    obs = np.stack([env.unwrapped.observation(start) for env in envs])
    live = np.ones(episodes, bool)
    option = np.zeros(episodes, np.int64)
    rows = np.arange(episodes)
    returns, discount = np.zeros(episodes), 1.0

    def draw(probs: np.ndarray) -> np.ndarray:  # one inverse-CDF draw per row
        return np.minimum((probs.cumsum(-1) < rng.random((len(probs), 1))).sum(-1), probs.shape[-1] - 1)

    for t in range(horizon):
        with torch.no_grad():
            heads, _, _ = nets.evaluate(torch.from_numpy(obs[None].astype(np.float32)))
        beta = heads.beta[0].double().numpy()
        mu = torch.softmax(heads.mu_logits[0].double(), -1).numpy()
        pi = torch.softmax(heads.intra[0].double(), -1).numpy()  # [n, W, A]
        switch = (t == 0) | (rng.random(episodes) < beta[rows, option])
        option = np.where(switch, draw(mu), option)
        action = draw(pi[rows, option])
        for i in np.flatnonzero(live):
            o, r, terminated, truncated, _ = envs[i].step(int(action[i]))
            assert not truncated
            returns[i] += discount * r
            obs[i] = o
            live[i] = not terminated
        discount *= gamma
        if not live.any():
            break
    return returns


def test_four_rooms_pixels_options_evaluated_exactly_match_a_simulation_on_the_images():
    env_id = OBS_MODE_IDS["pixels"]
    config = Config(
        env=env_id, options=2, total_steps=256, num_envs=4, num_steps=64, num_minibatches=2, update_epochs=2,
        norm_reward=False, reward_scale=0.02, psi=1.0, tensorboard=False, seed=4,
    )  # fmt: skip
    result = train(config)
    model = FourRoomsEnv().model
    images = observations_of_states(model, "pixels")
    nets = nets_of(config, result, images.shape[1:], 4)
    with torch.no_grad():  # sharpen the learned heads so that the policy depends strongly on the state
        for layer, factor in (
            (nets.agent.intra, 300.0),
            (nets.agent.mu, 100.0),
            (nets.termination.head, 30.0),
        ):
            layer.weight.mul_(factor)
    tables = safe_oc.tabular_options(nets, images)
    pi, beta, mu = tables["intra_policy"], tables["termination"], tables["option_policy"]
    assert pi.shape == (model.n_states, 2, 4) and beta.shape == mu.shape == (model.n_states, 2)
    # near-deterministic intra-option policies; terminations neither always nor never
    assert pi.max(-1).mean() > 0.9 and 0.05 < beta.mean() < 0.95
    assert np.all(tables["sigma"] >= 0)
    # the env's own images are the canonical ones of their states, and the tables read them as the env shows them
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    seen, states = [obs], [state_of_observation(model, obs, "pixels")]
    for a in np.random.default_rng(0).integers(0, 4, 40):
        obs, *_ = env.step(int(a))
        seen.append(obs)
        states.append(state_of_observation(model, obs, "pixels"))
    along = safe_oc.tabular_options(nets, np.stack(seen))
    np.testing.assert_allclose(along["intra_policy"], pi[states], rtol=1e-6, atol=1e-9)
    # exact values of these options from one cell against the network acting on the env's pixels from there
    gamma = 0.95
    ev = exact.evaluate(option_model.option_model(model, beta, mu), option_model.flat_policy(pi), gamma)
    v, second = ev.v.reshape(-1, 2), (ev.var_v + ev.v**2).reshape(-1, 2)
    v_start, var_start = (mu * v).sum(1), (mu * second).sum(1) - (mu * v).sum(1) ** 2  # option drawn from mu
    start = int(
        np.argmin(np.abs(v_start - 20.0) + 100 * model.terminal)
    )  # an uncertain outcome: policy-dependent
    sim = simulate_discounted(nets, env_id, start, gamma, episodes=200, horizon=120, seed=11)
    error = sim.std() / np.sqrt(sim.size)
    assert abs(sim.mean() - v_start[start]) < 4 * error + 0.2, (sim.mean(), v_start[start], error)
    assert abs(sim.std() - np.sqrt(var_start[start])) < 0.25 * np.sqrt(var_start[start])
