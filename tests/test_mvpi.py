"""MVPI as an objective of Safe PPO, injected action noise, and Safe PPO on FrozenPointMass end to end."""

from __future__ import annotations

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest

from safevar.maths import mvpi_reward

torch = pytest.importorskip("torch")

from deep_helpers import tiny  # noqa: E402 - after the importorskip
from safevar.cli import main  # noqa: E402
from safevar.deep import safe_ppo  # noqa: E402
from safevar.deep.safe_ppo import Config, train, train_batch  # noqa: E402
from safevar.deep.wrappers import ActionNoise, with_action_noise  # noqa: E402

pytestmark = pytest.mark.deep

POINT_MASS = "safevar/FrozenPointMass-v0"
TINY = tiny(Config, env=POINT_MASS)


# ------------------------------------------------------------------------------------------------------ maths
def test_mvpi_reward_hand_worked_and_its_objective_identity():
    r = np.array([1.0, -2.0, 3.0])
    y = r.mean()  # 2/3
    got = mvpi_reward(r, y, 0.5)  # r - 0.5 r^2 + r * 2/3
    np.testing.assert_allclose(got, [1 - 0.5 + 2 / 3, -2 - 2 - 4 / 3, 3 - 4.5 + 2], rtol=1e-15)
    # with y the mean reward: mean(r_hat) - lam y^2 = mean(r) - lam var(r), MVPI's objective
    rng = np.random.default_rng(0)
    r = rng.normal(1.0, 2.0, 1000)
    for lam in (0.1, 1.0, 2.0):
        assert mvpi_reward(r, r.mean(), lam).mean() - lam * r.mean() ** 2 == pytest.approx(
            r.mean() - lam * r.var(), rel=1e-12
        )
    assert mvpi_reward(r, 5.0, 0.0) is not r and np.array_equal(mvpi_reward(r, 5.0, 0.0), r)


def test_mvpi_reward_takes_one_y_per_trial():
    r = np.arange(12.0).reshape(2, 3, 2)  # [T, K, E]
    y = r.mean(axis=(0, 2), keepdims=True)  # [1, K, 1]
    got = mvpi_reward(r, y, 0.25)
    for k in range(3):
        np.testing.assert_allclose(got[:, k], mvpi_reward(r[:, k], r[:, k].mean(), 0.25), rtol=1e-15)


# ----------------------------------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"objective": "cvar"}, "objective must be one of variance-critic, mvpi"),
        ({"objective": "mvpi", "mv_lambda": -1.0}, "mv_lambda must be a finite number >= 0"),
        ({"mv_lambda": 0.5}, "mv_lambda is the risk weight of objective mvpi"),
        ({"objective": "mvpi", "mv_lambda": 0.5, "psi": 0.1}, "objective mvpi takes psi = 0"),
        ({"action_noise": -0.1}, "action_noise must be a finite number >= 0"),
        ({"action_noise": float("nan")}, "action_noise must be a finite number >= 0"),
    ],
)
def test_config_rejects_bad_mvpi_and_noise_values(changes, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(TINY, **changes)


# ------------------------------------------------------------------------------------------------ the rollout
def _first_rollout(config: Config, seeds: tuple[int, ...]) -> dict:
    configs = [dataclasses.replace(config, seed=s) for s in seeds]
    group = safe_ppo._Group(configs, None, None, config.num_iterations)
    try:
        return group.rollout()
    finally:
        group.close()


def test_mvpi_rollout_rewards_are_the_augmented_scaled_rewards_with_each_trials_own_mean():
    # Before any update the policy and every random stream are those of the default objective, so the same
    # rollout's rewards, augmented with each trial's own rollout mean, must come out.
    plain = dataclasses.replace(TINY, norm_reward=False, reward_scale=0.1)
    mvpi = dataclasses.replace(plain, objective="mvpi", mv_lambda=0.3)
    base = _first_rollout(plain, (1, 2))["rewards"]  # [K, T, E], scaled by 0.1
    got = _first_rollout(mvpi, (1, 2))["rewards"]
    assert base.std() > 0 and not np.allclose(base[0].mean(), base[1].mean())
    for k in range(2):
        np.testing.assert_array_equal(got[k], mvpi_reward(base[k], base[k].mean(), 0.3))
    # and with return normalisation the augmented reward is what gets normalised
    normed = _first_rollout(dataclasses.replace(mvpi, norm_reward=True), (1, 2))["rewards"]
    assert not np.array_equal(normed, got) and np.all(np.sign(normed) == np.sign(got))


def test_mvpi_trials_of_a_batch_equal_the_same_trials_alone():
    config = dataclasses.replace(TINY, objective="mvpi", mv_lambda=0.5, action_noise=0.1)
    configs = [dataclasses.replace(config, seed=s) for s in (1, 2)]
    batch = train_batch(configs)
    for c, trial in zip(configs, batch, strict=True):
        alone = train(c)
        for key in alone.parameters:
            assert torch.equal(trial.parameters[key], alone.parameters[key]), key
        assert np.array_equal(trial.episode_returns, alone.episode_returns)
    assert not np.array_equal(batch[0].episode_returns, batch[1].episode_returns)
    default = train(dataclasses.replace(configs[0], objective="variance-critic", mv_lambda=0.0))
    assert not torch.equal(
        default.parameters["agent.actor_logstd"], batch[0].parameters["agent.actor_logstd"]
    )


# ------------------------------------------------------------------------------------------------ action noise
def test_action_noise_is_gaussian_seeded_by_the_env_and_zero_leaves_the_id():
    assert with_action_noise("Pendulum-v1", 0.0) == "Pendulum-v1"
    env = gym.make(with_action_noise("Pendulum-v1", 0.1))
    wrapper = env
    while not isinstance(wrapper, ActionNoise):
        wrapper = wrapper.env
    env.reset(seed=3)
    first = np.array([wrapper.action(np.zeros(1, np.float32)) for _ in range(20_000)]).ravel()
    assert abs(first.mean()) < 0.005 and first.std() == pytest.approx(0.1, rel=0.03)
    env.reset(seed=3)
    again = np.array([wrapper.action(np.zeros(1, np.float32)) for _ in range(20_000)]).ravel()
    np.testing.assert_array_equal(first, again)
    env.reset(seed=4)
    assert not np.array_equal(first[:10], np.ravel([wrapper.action(np.zeros(1)) for _ in range(10)]))
    assert np.all(np.abs(wrapper.action(np.full(1, 2.0, np.float32))) <= 2.0)  # clipped to the box
    with pytest.raises(ValueError, match="needs a Box action space; CartPole-v1 has Discrete"):
        gym.make(with_action_noise("CartPole-v1", 0.1))
    with pytest.raises(ValueError, match="cannot make environment 'NoSuchEnv-v0'"):
        with_action_noise("NoSuchEnv-v0", 0.1)


def test_action_noise_changes_the_run_and_keeps_resume_exact(tmp_path):
    noisy = dataclasses.replace(TINY, action_noise=0.1, total_steps=768)
    whole = train(noisy)
    assert not np.array_equal(
        whole.episode_returns, train(dataclasses.replace(noisy, action_noise=0.0)).episode_returns
    )
    # FrozenPointMass keeps its whole state (and so the noise's generator) in its snapshot: resume is exact
    train(noisy, run_dir=tmp_path / "run", max_iterations=2)
    resumed = train(noisy, run_dir=tmp_path / "run", resume=True)
    for key in whole.parameters:
        assert torch.equal(whole.parameters[key], resumed.parameters[key]), key
    assert np.array_equal(whole.episode_returns, resumed.episode_returns)


# ------------------------------------------------------------------------------------------------ end to end
CLI_FLAGS = [
    "--env", POINT_MASS, "--total-steps", "256", "--num-envs", "2", "--num-steps", "64",
    "--num-minibatches", "2", "--update-epochs", "1", "--tensorboard", "false", "--workers", "1",
]  # fmt: skip


def test_cli_trains_mvpi_and_safe_ppo_on_frozen_point_mass_and_evaluates(tmp_path, capsys):
    out = tmp_path / "mvpi"
    argv = ["train", "safe-ppo", "--objective", "mvpi", "--mv-lambda", "0.1", "--action-noise", "0.1"]
    assert main([*argv, "--trials", "2", "--out", str(out), *CLI_FLAGS]) == 0
    config = json.loads((out / "psi-0" / "trial-1" / "config.json").read_text())
    assert (config["objective"], config["mv_lambda"], config["action_noise"], config["seed"]) == (
        "mvpi",
        0.1,
        0.1,
        2,
    )
    row = json.loads((out / "summary.json").read_text())["psi"][0]
    assert row["trials"] == 2 and row["test_episodes"] == 100
    assert 0.0 <= row["frozen_visit_fraction"] <= 1.0 and len(row["frozen_visit_fraction_trials"]) == 2
    assert row["test_return_cvar_10"] <= row["test_return_mean"]
    assert (out / "visitation.png").stat().st_size > 5000
    capsys.readouterr()
    assert main(["evaluate", str(out), "--episodes", "4"]) == 0
    assert "psi-0/trial-1" in capsys.readouterr().out
    from safevar.report import _run_section

    # the report keeps the run's own test rollouts, not evaluate's 4 episodes
    ((_, data),) = _run_section(out).points
    assert data.rollouts.shape == (2, 100)

    safe = tmp_path / "safe"
    assert main(["train", "safe-ppo", "--psi", "0", "0.5", "--out", str(safe), *CLI_FLAGS]) == 0
    rows = json.loads((safe / "summary.json").read_text())["psi"]
    assert [r["psi"] for r in rows] == [0.0, 0.5] and all("frozen_visit_fraction" in r for r in rows)
    assert (safe / "visitation.png").is_file()
    # a bad combination is one line and exit status 2, before anything is written
    capsys.readouterr()
    bad = tmp_path / "bad"
    assert (
        main(["train", "safe-ppo", "--objective", "mvpi", "--psi", "0.1", "--out", str(bad), *CLI_FLAGS]) == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "objective mvpi takes psi = 0" in err and not bad.exists()


def test_a_map_of_ones_own_trains_through_a_module_prefixed_id(tmp_path, monkeypatch):
    (tmp_path / "my_frozen_map.py").write_text(
        "import gymnasium as gym\n"
        "gym.register(id='MyFrozenBridge-v0', entry_point='safevar.envs.frozen_point_mass:FrozenPointMassEnv',\n"
        "             kwargs={'layout': 'bridge'}, max_episode_steps=30)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "bridge"
    flags = [f if f != POINT_MASS else "my_frozen_map:MyFrozenBridge-v0" for f in CLI_FLAGS]
    assert main(["train", "safe-ppo", "--action-noise", "0.1", "--out", str(out), *flags]) == 0
    result = next((out / ".jobs").rglob("result.npz"))
    assert np.load(result)["test_visits"].shape == (1, 7 * 4, 13 * 4)  # the bridge map, 4 bins per cell
    assert (out / "visitation.png").is_file()


def test_a_sweep_keeps_test_returns_of_any_env_when_asked_and_reports_their_risk(tmp_path, capsys):
    """test_episodes on a non-FrozenPointMass env: each trial's final policy's evaluate() returns, exactly, in the
    job's arrays and summary, no frozen share, and the report's risk table; a negative value is refused."""
    pytest.importorskip("rliable")  # safevar report needs the stats extra
    from safevar import sweep
    from safevar.sweep.jobs import load_result

    text = """
name = "risk"
[[experiment]]
name = "ppo"
algorithm = "safe-ppo"
env = "Pendulum-v1"
trials = 2
test_episodes = {episodes}
[experiment.config]
total_steps = 256
num_envs = 2
num_steps = 64
num_minibatches = 4
update_epochs = 1
max_episode_steps = 50
action_noise = 0.1
tensorboard = false
[experiment.grid]
psi = [0.0, 0.2]
"""
    with pytest.raises(ValueError, match="test_episodes must be >= 0"):
        sweep.parse(text.format(episodes=-1))
    path = tmp_path / "risk.toml"
    path.write_text(text.format(episodes=3), encoding="utf-8")
    out = tmp_path / "swept"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    (experiment,) = sweep.parse(text.format(episodes=3)).experiments
    jobs = sweep.plan(experiment, out)
    arrays = load_result(jobs[1][1])
    assert arrays["test_returns"].shape == (2, 3) and "test_frozen_fraction" not in arrays
    trial = jobs[1][0].workdir + "/trial-1"
    again = safe_ppo.evaluate(safe_ppo.load_checkpoint(f"{trial}/{safe_ppo.CHECKPOINT_NAME}"), 3)
    np.testing.assert_array_equal(arrays["test_returns"][1], again)
    row = json.loads((out / "ppo" / "summary.json").read_text())["psi"][1]
    assert row["test_episodes"] == 3 and "frozen_visit_fraction" not in row
    assert row["test_return_mean"] == pytest.approx(arrays["test_returns"].mean())
    capsys.readouterr()
    assert main(["report", str(out), "--reps", "100", "--mv-lambda", "0.5"]) == 0
    assert (
        "Risk and return of the final policies (3 test episodes per trial" in (out / "report.md").read_text()
    )
