"""Safe PPO: advantages against an independent recursion, psi = 0 is PPO, determinism, checkpoints, the
CLI."""

from __future__ import annotations

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")  # the deep extra; without it these tests are skipped, not broken

from deep_helpers import tiny  # noqa: E402 - after the importorskip
from safevar.cli import main  # noqa: E402
from safevar.deep.safe_ppo import (  # noqa: E402
    CHECKPOINT_NAME,
    METRICS,
    Config,
    compute_advantages,
    evaluate,
    load_checkpoint,
    policy_from_checkpoint,
    train,
)

pytestmark = pytest.mark.deep

TINY = tiny(Config, env="Pendulum-v1", max_episode_steps=50)  # 2 envs x 64 steps, 4 iterations


# ------------------------------------------------------------------------------------------------- advantages
def reference_targets(
    rewards, terminated, truncated, values, final_values, sigmas, final_sigmas, gamma, lam, vlam, psi
):
    """Plain per-env backward recursions, written without the shared maths."""
    steps, envs = rewards.shape
    out = {k: np.zeros((steps, envs)) for k in ("adv_v", "adv_s", "delta")}
    gbar = (gamma * vlam) ** 2
    for n in range(envs):
        acc_v = acc_s = 0.0
        for t in reversed(range(steps)):
            if terminated[t, n]:
                next_v = next_s = 0.0
            elif truncated[t, n]:
                next_v, next_s = final_values[t, n], final_sigmas[t, n]
            else:
                next_v, next_s = values[t + 1, n], sigmas[t + 1, n]
            ended = terminated[t, n] or truncated[t, n]
            delta = rewards[t, n] + gamma * next_v - values[t, n]
            acc_v = delta + (0.0 if ended else gamma * lam * acc_v)
            delta_s = delta**2 + gbar * next_s - sigmas[t, n]
            acc_s = delta_s + (0.0 if ended else gbar * lam * acc_s)
            out["delta"][t, n], out["adv_v"][t, n], out["adv_s"][t, n] = delta, acc_v, acc_s
    out["adv"] = out["adv_v"] - psi * out["adv_s"]
    return out


def check_against_reference(rewards, terminated, truncated, values, final_values, sigmas, final_sigmas, psi):
    got = compute_advantages(
        rewards, terminated, truncated, values, final_values, sigmas, final_sigmas,
        gamma=0.99, gae_lambda=0.95, variance_lambda=1.0, psi=psi,
    )  # fmt: skip
    ref = reference_targets(
        rewards, terminated, truncated, values, final_values, sigmas, final_sigmas, 0.99, 0.95, 1.0, psi
    )
    np.testing.assert_allclose(got["deltas"], ref["delta"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got["value_advantages"], ref["adv_v"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got["sigma_advantages"], ref["adv_s"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got["advantages"], ref["adv"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got["value_targets"], ref["adv_v"] + values[:-1], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got["sigma_targets"], ref["adv_s"] + sigmas[:-1], rtol=1e-12, atol=1e-12)
    return got


def test_advantages_hand_worked_truncation_bootstraps_and_termination_does_not():
    # one env, two steps, gamma 0.99, lambda 0.95; step 0 is truncated with a final-observation value of 10
    rewards = np.array([[1.0], [2.0]])
    values = np.array([[0.5], [0.25], [4.0]])
    sigmas = np.array([[0.1], [0.2], [0.3]])
    truncated = np.array([[True], [False]])
    terminated = np.zeros((2, 1), bool)
    got = compute_advantages(
        rewards, terminated, truncated, values, np.array([[10.0], [0.0]]), sigmas, np.array([[1.0], [0.0]]),
        gamma=0.99, gae_lambda=0.95, variance_lambda=1.0, psi=0.5,
    )  # fmt: skip
    assert got["deltas"][0, 0] == pytest.approx(1.0 + 0.99 * 10.0 - 0.5)  # bootstrapped from the final obs
    assert got["value_advantages"][0, 0] == pytest.approx(10.4)  # no carry over the episode boundary
    assert got["sigma_advantages"][0, 0] == pytest.approx(10.4**2 + 0.99**2 * 1.0 - 0.1)
    # the same step terminated instead: no bootstrap at all
    got = compute_advantages(
        rewards, truncated, terminated, values, np.zeros((2, 1)), sigmas, np.zeros((2, 1)),
        gamma=0.99, gae_lambda=0.95, variance_lambda=1.0, psi=0.5,
    )  # fmt: skip
    assert got["deltas"][0, 0] == pytest.approx(0.5)
    assert got["sigma_advantages"][0, 0] == pytest.approx(0.25 - 0.1)
    assert got["advantages"][0, 0] == pytest.approx(0.5 - 0.5 * 0.15)


def test_advantages_on_a_real_rollout_with_terminations_and_truncations():
    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.make("InvertedPendulum-v5", max_episode_steps=12)] * 3,
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    rng = np.random.default_rng(0)
    obs, _ = envs.reset(seed=0)
    steps, n = 40, 3
    w_v, w_s = rng.normal(size=4), rng.normal(size=4)
    obs_all = np.zeros((steps + 1, n, 4))
    final = np.zeros((steps, n, 4))
    rewards, terminated, truncated = (
        np.zeros((steps, n)),
        np.zeros((steps, n), bool),
        np.zeros((steps, n), bool),
    )
    for t in range(steps):
        obs_all[t] = obs
        obs, rewards[t], terminated[t], truncated[t], info = envs.step(rng.uniform(-3, 3, (n, 1)))
        for i in np.flatnonzero(truncated[t]):
            final[t, i] = info["final_obs"][i]
    obs_all[steps] = obs
    envs.close()
    assert terminated.any() and truncated.any()  # the rollout really has both kinds of episode end
    values, sigmas = obs_all @ w_v, np.log1p(np.exp(obs_all @ w_s))
    got = check_against_reference(
        rewards, terminated, truncated, values, final @ w_v, sigmas, np.log1p(np.exp(final @ w_s)), psi=0.15
    )
    plain = compute_advantages(
        rewards, terminated, truncated, values, final @ w_v, sigmas, np.log1p(np.exp(final @ w_s)),
        gamma=0.99, gae_lambda=0.95, variance_lambda=1.0, psi=0.0,
    )  # fmt: skip
    assert np.array_equal(plain["advantages"], got["value_advantages"])  # psi = 0: exactly A_V
    assert not np.allclose(got["advantages"], got["value_advantages"])


# --------------------------------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"psi": -0.1}, "psi"),
        ({"gamma": 1.5}, "gamma"),
        ({"num_minibatches": 3}, "divisible"),
        ({"psi": 0.1, "variance_critic": False}, "variance critic"),
    ],
)
def test_config_rejects_bad_values_with_one_line(changes, message):
    with pytest.raises(ValueError, match=message) as info:
        dataclasses.replace(TINY, **changes)
    assert "\n" not in str(info.value)


def test_discrete_action_space_is_rejected():
    with pytest.raises(ValueError, match="Box"):
        train(dataclasses.replace(TINY, env="CartPole-v1"))


# -------------------------------------------------------------------------------------------------- training
@pytest.mark.parametrize("psi", [0.0, 0.15, 1.0])
def test_tiny_run_of_each_psi(psi):
    result = train(dataclasses.replace(TINY, psi=psi))
    assert len(result.metrics["global_step"]) == TINY.num_iterations
    assert result.metrics["global_step"][-1] == TINY.total_steps
    assert result.episode_returns.size == TINY.total_steps // 50  # every episode is cut at 50 steps
    for name in ("policy_loss", "value_loss", "variance_loss", "approx_kl", "explained_variance_sigma"):
        assert np.all(np.isfinite(result.metrics[name])), name
    assert all(torch.isfinite(p).all() for p in result.parameters.values())


def test_psi_zero_update_is_the_plain_ppo_update():
    plain = train(dataclasses.replace(TINY, variance_critic=False))
    with_sigma = train(TINY)  # psi = 0 with the variance critic trained beside it
    agent_keys = [k for k in plain.parameters if k.startswith("agent.")]
    assert agent_keys and not any(k.startswith("sigma.") for k in plain.parameters)
    for key in agent_keys:
        assert torch.equal(plain.parameters[key], with_sigma.parameters[key]), key
    assert np.array_equal(plain.metrics["policy_loss"], with_sigma.metrics["policy_loss"])
    assert np.array_equal(plain.episode_returns, with_sigma.episode_returns)
    penalised = train(dataclasses.replace(TINY, psi=1.0))
    assert not torch.equal(
        plain.parameters["agent.actor_mean.0.weight"], penalised.parameters["agent.actor_mean.0.weight"]
    )


def test_same_seed_same_result_and_other_seed_differs():
    config = dataclasses.replace(TINY, psi=0.15, total_steps=256)
    first, second = train(config), train(config)
    for key in first.parameters:
        assert torch.equal(first.parameters[key], second.parameters[key]), key
    assert np.array_equal(first.episode_returns, second.episode_returns)
    other = train(dataclasses.replace(config, seed=2))
    assert not np.array_equal(first.episode_returns, other.episode_returns)


def _same_rows(a: np.ndarray, b: np.ndarray) -> bool:
    keep = [i for i, name in enumerate(METRICS) if name != "steps_per_second"]
    return np.array_equal(a[:, keep], b[:, keep], equal_nan=True)


@pytest.mark.parametrize("env", ["Pendulum-v1", "InvertedPendulum-v5"])
def test_checkpoint_resume_evaluate_round_trip(tmp_path, env):
    # episodes of 40 steps do not line up with the 64-step rollouts, so the kill lands mid-episode
    config = dataclasses.replace(TINY, env=env, psi=0.15, max_episode_steps=40)
    whole = train(config, run_dir=tmp_path / "whole")
    train(config, run_dir=tmp_path / "killed", max_iterations=2)
    ckpt = load_checkpoint(tmp_path / "killed" / CHECKPOINT_NAME)
    assert ckpt["iteration"] == 2 and not ckpt["finished"]
    resumed = train(config, run_dir=tmp_path / "killed", resume=True)
    for key in whole.parameters:
        assert torch.equal(whole.parameters[key], resumed.parameters[key]), key
    assert np.array_equal(whole.episode_returns, resumed.episode_returns)
    rows = np.stack([resumed.metrics[name] for name in METRICS], axis=1)
    assert _same_rows(np.stack([whole.metrics[name] for name in METRICS], axis=1), rows)

    final = load_checkpoint(tmp_path / "killed" / CHECKPOINT_NAME)
    reference = load_checkpoint(tmp_path / "whole" / CHECKPOINT_NAME)
    assert final["finished"]
    for part in ("obs_rms", "return_rms"):  # the normalisation statistics travel with the checkpoint
        assert final[part]["count"] > config.total_steps / 2
        assert torch.equal(final[part]["mean"], reference[part]["mean"])
        assert torch.equal(final[part]["var"], reference[part]["var"])
    _, _, rms = policy_from_checkpoint(final)
    np.testing.assert_array_equal(rms.mean[0], final["obs_rms"]["mean"].numpy())
    returns = evaluate(final, episodes=5, num_envs=2)
    assert returns.shape == (5,) and np.all(np.isfinite(returns))
    np.testing.assert_array_equal(returns, evaluate(final, episodes=5, num_envs=2))  # seeded evaluation
    # evaluation really uses the saved statistics: other statistics give other returns
    shifted = {**final, "obs_rms": {**final["obs_rms"], "mean": final["obs_rms"]["mean"] + 1.0}}
    assert not np.array_equal(returns, evaluate(shifted, episodes=5, num_envs=2))


def test_resume_refuses_a_different_config(tmp_path):
    train(TINY, run_dir=tmp_path, max_iterations=1)
    with pytest.raises(ValueError, match="different config"):
        train(dataclasses.replace(TINY, psi=0.3), run_dir=tmp_path, resume=True)


@pytest.mark.slow
def test_return_improves_on_inverted_pendulum():
    config = Config(
        env="InvertedPendulum-v5", total_steps=40_960, num_envs=8, num_steps=256, tensorboard=False
    )
    result = train(config)
    first = result.episode_returns[:50].mean()
    last = result.episode_returns[-50:].mean()
    assert last > 5 * first and last > 100, (first, last)


# ------------------------------------------------------------------------------------------------------- CLI
SWEEP_FLAGS = [
    "--env", "Pendulum-v1", "--total-steps", "256", "--num-envs", "2", "--num-steps", "64",
    "--num-minibatches", "4", "--update-epochs", "1", "--max-episode-steps", "50", "--workers", "1",
]  # fmt: skip


def test_cli_sweep_evaluate_and_resume(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert (
        main(["train", "safe-ppo", "--psi", "0", "0.15", "--trials", "2", "--out", str(out), *SWEEP_FLAGS])
        == 0
    )
    for psi in ("0", "0.15"):
        for trial in (0, 1):
            folder = out / f"psi-{psi}" / f"trial-{trial}"
            assert json.loads((folder / "config.json").read_text())["seed"] == 1 + trial
            header = (folder / "metrics.csv").read_text().splitlines()[0].split(",")
            for column in (
                "global_step",
                "episodic_return",
                "approx_kl",
                "clip_fraction",
                "steps_per_second",
            ):
                assert column in header
            assert "explained_variance_value" in header and "explained_variance_sigma" in header
            assert any((folder / "tensorboard").glob("events.out.tfevents.*"))
            assert load_checkpoint(folder / CHECKPOINT_NAME)["obs_rms"]["count"] > 0
    summary = json.loads((out / "summary.json").read_text())
    assert [row["psi"] for row in summary["psi"]] == [0.0, 0.15]
    assert all(row["trials"] == 2 and np.isfinite(row["final_score_std"]) for row in summary["psi"])
    assert (out / "score.png").stat().st_size > 1000 and (out / "score_std.png").stat().st_size > 1000

    capsys.readouterr()
    assert main(["evaluate", str(out), "--episodes", "3"]) == 0
    table = capsys.readouterr().out
    assert "CVaR10%" in table and "psi-0.15/trial-1" in table
    record = json.loads((out / "evaluation.json").read_text())
    assert len(record["trials"]) == 4 and all(row["episodes"] == 3 for row in record["trials"])
    assert all(row["cvar_10"] <= row["mean"] for row in record["trials"])

    before = (out / "psi-0" / "trial-0" / "metrics.csv").read_text()
    assert main(["train", "safe-ppo", "--resume", "--out", str(out), "--workers", "1"]) == 0  # all finished
    assert (out / "psi-0" / "trial-0" / "metrics.csv").read_text() == before
    assert main(["train", "safe-ppo", "--psi", "0", "--out", str(out), *SWEEP_FLAGS]) == 2  # would overwrite


def _one_line_error(capsys, argv) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("safevar: error:"), err
    return err


class Foreign:  # an arbitrary object: weights_only loading must refuse it
    pass


def test_corrupt_or_foreign_checkpoint_is_a_one_line_error(tmp_path, capsys):
    trial = tmp_path / "trial"
    trial.mkdir()
    path = trial / CHECKPOINT_NAME
    path.write_bytes(b"this is not a checkpoint\x00\x01")
    assert "not a readable safevar checkpoint" in _one_line_error(capsys, ["evaluate", str(trial)])
    torch.save({"weights": torch.zeros(3)}, path)
    assert "not a safevar checkpoint" in _one_line_error(capsys, ["evaluate", str(trial)])
    torch.save({"format": "safevar.safe_ppo", "payload": Foreign()}, path)
    assert "not a readable safevar checkpoint" in _one_line_error(capsys, ["evaluate", str(trial)])
    torch.save({"format": "safevar.safe_ppo", "version": 1, "config": {"env": "Pendulum-v1"}}, path)
    assert "incomplete" in _one_line_error(capsys, ["evaluate", str(trial)])
    _one_line_error(capsys, ["evaluate", str(tmp_path / "missing")])
    _one_line_error(capsys, ["train", "safe-ppo", "--psi", "-1", "--out", str(tmp_path / "x"), *SWEEP_FLAGS])


def test_async_envs_give_the_sync_result_and_resume(tmp_path):
    config = dataclasses.replace(TINY, psi=0.15, total_steps=384, async_envs=True)
    sync = train(dataclasses.replace(config, async_envs=False))
    train(config, run_dir=tmp_path, max_iterations=1)
    resumed = train(config, run_dir=tmp_path, resume=True)
    for key in sync.parameters:
        assert torch.equal(sync.parameters[key], resumed.parameters[key]), key
    assert np.array_equal(sync.episode_returns, resumed.episode_returns)


def test_cli_rejects_a_discrete_env_before_writing_anything(tmp_path, capsys):
    out = tmp_path / "run"
    assert "Box" in _one_line_error(capsys, ["train", "safe-ppo", "--env", "CartPole-v1", "--out", str(out)])
    assert not out.exists()


def test_cli_rejects_zero_workers_before_writing_anything(tmp_path, capsys):
    out = tmp_path / "run"
    err = _one_line_error(capsys, ["train", "safe-ppo", "--out", str(out), *SWEEP_FLAGS, "--workers", "0"])
    assert "--workers must be >= 1" in err
    assert not out.exists()
