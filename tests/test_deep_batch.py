"""Batched deep core: trial k of a batch equals the same trial alone, bit for bit; a batch resumes exactly;
per-trial Adam and clipping against torch's; the paper preset."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from deep_helpers import assert_same_run, tiny  # noqa: E402 - after the importorskip
from safevar.deep.networks import (  # noqa: E402
    BatchedAdam,
    BatchedLinear,
    ParameterBuffer,
    clip_grad_norm_per_trial,
)
from safevar.deep.safe_ppo import (  # noqa: E402
    CHECKPOINT_NAME,
    Config,
    load_checkpoint,
    preset,
    train,
    train_batch,
)

pytestmark = pytest.mark.deep

TINY = tiny(Config, env="Pendulum-v1")


@pytest.mark.parametrize("env", ["Pendulum-v1", "InvertedPendulum-v5"])
def test_trial_of_a_batch_equals_the_same_trial_alone(env):
    # InvertedPendulum terminates early, Pendulum is cut by the time limit: both bootstrap paths are exercised
    base = dataclasses.replace(TINY, env=env)
    configs = [dataclasses.replace(base, psi=psi, seed=seed) for psi in (0.0, 0.15, 1.0) for seed in (1, 2)]
    batch = train_batch(configs)
    for config, trial in zip(configs, batch, strict=True):
        assert trial.config == config
        assert_same_run(trial, train(config))
    for a, b in zip(batch, train_batch(configs, groups=4), strict=True):  # other groups: the same numbers
        assert_same_run(a, b)
    # and the trials really differ from each other (a batch that copied one trial would pass the loop above
    # only if every trial were that trial)
    assert not np.array_equal(batch[0].episode_returns, batch[1].episode_returns)
    assert not torch.equal(
        batch[0].parameters["agent.actor_logstd"], batch[2].parameters["agent.actor_logstd"]
    )


def test_target_kl_stops_each_trial_on_its_own():
    base = dataclasses.replace(TINY, update_epochs=6, target_kl=0.004, learning_rate=3e-3)
    configs = [dataclasses.replace(base, psi=psi, seed=3) for psi in (0.0, 1.0)] + [base]
    batch = train_batch(configs)
    for config, trial in zip(configs, batch, strict=True):
        assert_same_run(trial, train(config))
    stopped = [trial.metrics["approx_kl"] > base.target_kl for trial in batch]
    assert any(s.any() for s in stopped) and not all(s.all() for s in stopped)  # some trials stopped early


def test_batch_rejects_configs_that_differ_beyond_psi_and_seed(tmp_path):
    with pytest.raises(ValueError, match="num_envs"):
        train_batch([TINY, dataclasses.replace(TINY, num_envs=4, num_minibatches=4)])
    with pytest.raises(ValueError, match="own run_dir"):
        train_batch([TINY, dataclasses.replace(TINY, seed=2)], run_dirs=[tmp_path, tmp_path])


def test_killed_batch_resumes_to_the_same_numbers(tmp_path):
    configs = [
        dataclasses.replace(TINY, psi=psi, seed=seed) for psi, seed in ((0.0, 1), (0.15, 1), (0.15, 2))
    ]
    whole = train_batch(configs)
    dirs = [tmp_path / f"trial-{k}" for k in range(len(configs))]
    train_batch(configs, run_dirs=dirs, max_iterations=2, groups=2)  # pipelined, killed
    assert all(load_checkpoint(d / CHECKPOINT_NAME)["iteration"] == 2 for d in dirs)
    resumed = train_batch(configs, run_dirs=dirs, resume=True, groups=2)
    for a, b in zip(whole, resumed, strict=True):
        assert_same_run(a, b)
    for d in dirs:  # every trial folder is a complete single-trial run folder
        assert load_checkpoint(d / CHECKPOINT_NAME)["finished"]
        assert (
            (d / "metrics.csv").is_file() and (d / "episodes.csv").is_file() and (d / "config.json").is_file()
        )
    # and one trial of the batch resumes on its own too
    train(configs[1], run_dir=tmp_path / "alone", max_iterations=1)
    shutil.copy(dirs[1] / "config.json", tmp_path / "alone" / "config.json")
    alone = train(configs[1], run_dir=tmp_path / "alone", resume=True)
    assert_same_run(alone, whole[1])


def test_a_kill_between_two_trials_writes_is_caught_up(tmp_path):
    configs = [dataclasses.replace(TINY, psi=0.15, seed=seed) for seed in (1, 2, 3)]
    whole = train_batch(configs)
    dirs = [tmp_path / f"trial-{k}" for k in range(3)]
    train_batch(configs, run_dirs=dirs, max_iterations=1)
    stale = (dirs[1] / CHECKPOINT_NAME).read_bytes()
    train_batch(configs, run_dirs=dirs, resume=True, max_iterations=2)  # all at iteration 3 now
    (dirs[1] / CHECKPOINT_NAME).write_bytes(stale)  # as if killed after writing trials 0 and 2 only
    assert [load_checkpoint(d / CHECKPOINT_NAME)["iteration"] for d in dirs] == [3, 1, 3]
    resumed = train_batch(configs, run_dirs=dirs, resume=True)
    for a, b in zip(whole, resumed, strict=True):
        assert_same_run(a, b)


# ------------------------------------------------------------------------------------------ the building blocks
def test_batched_adam_matches_torch_adam_per_trial():
    gen = torch.Generator().manual_seed(0)
    layer = BatchedLinear(3, 8, 16)  # 8 * 16 + 16 = 144 values per trial, padded to 192
    with torch.no_grad():
        layer.weight.normal_(generator=gen)
    buffer = ParameterBuffer(layer)
    assert buffer.data.shape == (3, 192) and torch.equal(buffer.data[:, 144:], torch.zeros(3, 48))
    singles = [torch.nn.Parameter(buffer.data[k, :144].clone()) for k in range(3)]
    torch_adams = [torch.optim.Adam([p], lr=1e-2, eps=1e-5, foreach=False) for p in singles]
    ours = BatchedAdam([buffer], eps=1e-5)
    for _ in range(5):
        grad = torch.randn(3, 192, generator=gen)
        grad[:, 144:] = 0.0
        ours.step([grad], [1e-2])
        for k, (p, opt) in enumerate(zip(singles, torch_adams, strict=True)):
            p.grad = grad[k, :144].clone()
            opt.step()
    for k, p in enumerate(singles):
        torch.testing.assert_close(buffer.data[k, :144], p.detach(), rtol=1e-6, atol=1e-7)
    assert torch.equal(buffer.data[:, 144:], torch.zeros(3, 48))  # the padding never moves
    # the parameters are views of the buffer: the module sees every step
    assert torch.equal(layer.weight.detach().reshape(3, -1), buffer.data[:, :128])
    # an inactive trial keeps its parameters, moments and step counter
    before = buffer.data.clone()
    ours.step([torch.ones(3, 192)], [1e-2], active=np.array([True, False, True]))
    assert torch.equal(buffer.data[1], before[1]) and not torch.equal(buffer.data[0], before[0])
    assert list(ours.steps) == [6, 5, 6]


def test_gradient_clipping_is_per_trial():
    grad = torch.tensor([[3.0, 4.0], [0.3, 0.4]])
    norms = clip_grad_norm_per_trial(grad, max_norm=1.0)
    torch.testing.assert_close(norms, torch.tensor([5.0, 0.5]))
    torch.testing.assert_close(grad, torch.tensor([[0.6, 0.8], [0.3, 0.4]]), rtol=1e-5, atol=1e-6)


def test_trial_state_uses_the_single_network_layout():
    layer = BatchedLinear(2, 3, 5)
    with torch.no_grad():
        layer.weight.copy_(torch.arange(30.0).reshape(2, 3, 5))
    buffer = ParameterBuffer(layer)
    state = buffer.trial_state(1)
    assert state["weight"].shape == (5, 3) and state["bias"].shape == (5,)
    assert torch.equal(state["weight"], torch.arange(15.0, 30.0).reshape(3, 5).T)
    x = torch.randn(1, 4, 3)
    reference = torch.nn.functional.linear(x[0], state["weight"], state["bias"])
    torch.testing.assert_close(layer(x.expand(2, 4, 3).contiguous())[1], reference)
    buffer.load_trial_state(0, state)
    assert torch.equal(buffer.data[0], buffer.data[1])


def test_paper_preset_is_the_authors_convention():
    config = preset("paper", env="Pendulum-v1")
    assert (config.reward_scale, config.norm_reward, config.hidden_size, config.update_epochs) == (
        0.01,
        False,
        256,
        5,
    )
    assert (config.num_envs, config.num_steps, config.gamma, config.gae_lambda) == (8, 2048, 0.99, 0.95)
    assert preset("default") == Config()
    with pytest.raises(ValueError, match="unknown Safe PPO preset"):
        preset("nope")
    with pytest.raises(ValueError, match="reward_scale"):
        Config(reward_scale=0.0)


def test_reward_scale_scales_what_the_critics_see():
    base = dataclasses.replace(TINY, norm_reward=False, psi=0.15, total_steps=128)
    one, small = train(base), train(dataclasses.replace(base, reward_scale=0.01))
    # one rollout: the same actions, so the same raw returns (episodes record raw rewards) ...
    assert one.episode_returns.size == 2 and np.array_equal(one.episode_returns, small.episode_returns)
    # ... but the value loss, in squared reward units, is about 1e4 times smaller
    ratio = one.metrics["value_loss"][0] / small.metrics["value_loss"][0]
    assert ratio > 1e3, ratio


def test_version_1_checkpoints_evaluate_but_do_not_resume(tmp_path):
    # version 1 (before batching) stored the same tensor names and nn.Linear shapes
    from safevar.deep.safe_ppo import evaluate

    config = dataclasses.replace(TINY, total_steps=128)
    train(config, run_dir=tmp_path)
    ckpt = load_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert ckpt["agent"]["critic.0.weight"].shape == (config.hidden_size, 3)  # [out, in], as nn.Linear
    old = {**ckpt, "version": 1}
    torch.save(old, tmp_path / CHECKPOINT_NAME)
    np.testing.assert_array_equal(
        evaluate(old, episodes=2, num_envs=2), evaluate(ckpt, episodes=2, num_envs=2)
    )
    with pytest.raises(ValueError, match="older safevar"):
        train(config, run_dir=tmp_path, resume=True)
