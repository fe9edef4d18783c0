"""Deep Safe Option-Critic, keeping options alive (issue 25): the option-action divergence against closed forms, the
deliberation cost charged as a reward, DAC's initialisation and combined-policy entropy, the raw option advantages,
and the per-trial liveness summary of the runner."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")  # the deep extra; without it these tests are skipped, not broken

from deep_helpers import assert_same_run, tiny  # noqa: E402 - after the importorskip
from safevar.deep import ppo, safe_oc  # noqa: E402
from safevar.deep.safe_oc import (  # noqa: E402
    Config,
    Minibatch,
    Networks,
    action_divergence,
    losses,
    multi_update_weights,
    switch_costs,
    termination_margins,
    train,
    train_batch,
    weighted_surrogate,
    weighted_value_loss,
)
from safevar.runs.deep_safe_oc_run import final_option_usage  # noqa: E402

pytestmark = pytest.mark.deep

TINY = tiny(Config, env="Pendulum-v1", options=2)
BOX = gym.spaces.Box(-1.0, 1.0, (2,))


# ------------------------------------------------------------------------------------------ the divergence
def test_gaussian_divergence_is_the_symmetric_kl_by_hand_and_by_torch():
    # one state, two options, one action dimension: N(0, 1) and N(1, 2^2)
    # KL(0 || 1) = log 2 + (1 + 1) / 8 - 1/2, KL(1 || 0) = -log 2 + (4 + 1) / 2 - 1/2: 1.75 together
    means = np.array([[[[0.0], [1.0]]]])  # [K, n, W, A]
    log_std = np.log(np.array([[[1.0], [2.0]]]))  # [K, W, A]
    np.testing.assert_allclose(action_divergence(means, log_std), [1.75], rtol=1e-12)
    # three options, three action dimensions, five states, two trials: the mean over states and the 3 pairs
    rng = np.random.default_rng(0)
    means, log_std = rng.normal(size=(2, 5, 3, 3)), 0.3 * rng.normal(size=(2, 3, 3))
    dist = torch.distributions
    expected = np.zeros(2)
    for k in range(2):
        for i, j in ((0, 1), (0, 2), (1, 2)):
            p = dist.Independent(
                dist.Normal(torch.tensor(means[k, :, i]), torch.tensor(np.exp(log_std[k, i]))), 1
            )
            q = dist.Independent(
                dist.Normal(torch.tensor(means[k, :, j]), torch.tensor(np.exp(log_std[k, j]))), 1
            )
            expected[k] += (dist.kl_divergence(p, q) + dist.kl_divergence(q, p)).mean().item() / 3
    np.testing.assert_allclose(action_divergence(means, log_std), expected, rtol=1e-10)


def test_discrete_divergence_is_the_total_variation():
    # [0.5, 0.5] against [0.9, 0.1]: 0.4; identical options: 0; one option: NaN (no pair)
    logits = np.log(np.array([[[[0.5, 0.5], [0.9, 0.1]], [[0.2, 0.8], [0.2, 0.8]]]]))  # [K=1, n=2, W=2, A=2]
    np.testing.assert_allclose(action_divergence(logits, None), [0.2], rtol=1e-12)  # (0.4 + 0) / 2
    assert np.isnan(action_divergence(logits[:, :, :1], None)).all()


def test_divergence_is_a_metrics_column(tmp_path):
    result = train(dataclasses.replace(TINY, total_steps=256))
    divergence = result.metrics["option_action_divergence"]
    assert divergence.shape == (2,) and np.all(np.isfinite(divergence)) and np.all(divergence > 0)


# ------------------------------------------------------------------------------------- the switch's cost
def test_switch_costs_charge_the_step_that_entered_the_fired_termination():
    # one env, T = 6: fired at s_2 and s_4; step 3 truncated; step 5 (the last) is not terminal
    fired = np.array([0, 0, 1, 0, 1, 0], bool)[:, None]
    beta_next = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])[:, None]
    terminated = np.zeros((6, 1), bool)
    truncated = np.array([0, 0, 0, 1, 0, 0], bool)[:, None]
    costs = switch_costs(fired, beta_next, terminated, truncated, 0.5)
    # r_1 pays for s_2's termination, r_3 (truncated) the expected cost at its final observation, r_5 (the last
    # step) the expected cost at s_6; r_4 nothing, although s_4 fired: that is r_3's
    np.testing.assert_allclose(costs[:, 0], [0.0, 0.5, 0.0, 0.5 * 0.4, 0.0, 0.5 * 0.6])
    terminated[5] = True  # a terminal step has no next state to terminate in
    assert switch_costs(fired, beta_next, terminated, truncated, 0.5)[5, 0] == 0.0


def _captured_rewards(monkeypatch, config):
    """Train ``config`` one iteration; return the rollout's rewards, fired terminations and the rewards that
    reached :func:`safe_oc.option_advantages`, all ``[T, E]`` of trial 0."""
    seen: dict[str, np.ndarray] = {}
    rollout, advantages = safe_oc._rollout, safe_oc.option_advantages

    def spy_rollout(part):
        out = rollout(part)
        seen["rewards"], seen["fired"] = out["rewards"][0].copy(), out["fired"][0].copy()
        return out

    def spy_advantages(rewards, *args, **kwargs):
        seen["charged"] = np.array(rewards)[:, 0]
        return advantages(rewards, *args, **kwargs)

    monkeypatch.setattr(safe_oc, "_rollout", spy_rollout)
    monkeypatch.setattr(safe_oc, "option_advantages", spy_advantages)
    train(
        dataclasses.replace(config, total_steps=128, max_episode_steps=200)
    )  # no episode ends in the rollout
    return seen["rewards"], seen["fired"], seen["charged"]


def test_deliberation_reward_is_charged_on_each_fired_termination(monkeypatch):
    eta = 0.3
    config = dataclasses.replace(TINY, deliberation_cost=eta, deliberation_reward=True)
    rewards, fired, charged = _captured_rewards(monkeypatch, config)
    assert fired[1:].any()
    np.testing.assert_array_equal(charged[:-1], rewards[:-1] - eta * fired[1:])
    expected_cost = rewards[-1] - charged[-1]  # eta beta(s_T, w_{T-1}), beta in (0, 1)
    assert np.all((expected_cost > 0) & (expected_cost < eta))


def test_the_margin_alone_charges_no_reward(monkeypatch):
    rewards, _, charged = _captured_rewards(monkeypatch, dataclasses.replace(TINY, deliberation_cost=0.3))
    np.testing.assert_array_equal(charged, rewards)


# ---------------------------------------------------------------------------------- DAC's initialisation
def test_option_head_scale_scales_mu_and_beta_heads_only():
    default = Networks(TINY, [3], (3,), BOX)
    dac = Networks(dataclasses.replace(TINY, option_head_scale=1e-3, initial_beta=0.3), [3], (3,), BOX)
    # the same orthogonal draws at a tenth of the default gain 0.01
    torch.testing.assert_close(dac.agent.mu.weight, 0.1 * default.agent.mu.weight)
    torch.testing.assert_close(dac.termination.head.weight, 0.1 * default.termination.head.weight)
    torch.testing.assert_close(
        dac.termination.head.bias, torch.full_like(dac.termination.head.bias, np.log(0.3 / 0.7))
    )
    assert torch.equal(dac.agent.mu.bias, torch.zeros_like(dac.agent.mu.bias))
    for name, param in default.agent.named_parameters():  # nothing else moves
        if not name.startswith("mu."):
            assert torch.equal(param, dict(dac.agent.named_parameters())[name]), name


def test_termination_floor_keeps_every_beta_above_it_and_changes_nothing_else():
    plain = Networks(TINY, [3], (3,), BOX)
    floored = Networks(dataclasses.replace(TINY, termination_floor=0.2), [3], (3,), BOX)
    features = plain.agent.torso(torch.randn(1, 50, 3, generator=torch.Generator().manual_seed(0)))
    with torch.no_grad():
        raw = torch.sigmoid(plain.termination.head(features))
        beta = floored.termination(features)
    torch.testing.assert_close(beta, 0.2 + 0.8 * raw)  # the same head, squeezed into [0.2, 1]
    assert float(beta.min()) >= 0.2
    assert torch.equal(plain.termination(features), raw)  # no floor: the sigmoid itself, bit for bit
    with pytest.raises(ValueError, match="termination_floor must be in"):
        dataclasses.replace(TINY, termination_floor=1.0)


# ---------------------------------------------------------------------------------------- option entropy
def _batch(nets: Networks, config: Config, rows: int = 16) -> Minibatch:
    gen = torch.Generator().manual_seed(1)
    obs = torch.randn(1, rows, 3, generator=gen)
    options = torch.randint(0, config.options, (1, rows), generator=gen)
    previous = torch.randint(0, config.options, (1, rows), generator=gen)
    carried = torch.arange(rows)[None] % 4 != 0  # every fourth row an episode start
    with torch.no_grad():
        heads = nets.agent.option_heads(nets.agent.torso(obs), nets.termination, obs)
        actions = heads.intra.gather(2, options[..., None, None].expand(1, rows, 1, 2)).squeeze(2)
        logp_old = nets.agent.log_prob(heads, options, actions)
    noise = lambda *shape: torch.randn(*shape, generator=gen)  # noqa: E731
    return Minibatch(
        obs=obs, actions=actions, options=options, previous=previous, logp_old=logp_old, q_old=noise(1, rows),
        advantages=noise(1, rows), q_targets=noise(1, rows), sigma_targets=noise(1, rows).abs(),
        termination=noise(1, rows) * carried, option=0.01 * noise(1, rows, config.options),
        option_weight=torch.where(carried, torch.rand(1, rows, generator=gen), 1.0), carried=carried,
        multi=torch.zeros(1, rows, 0),
    )  # fmt: skip


def test_combined_entropy_is_that_of_dacs_high_policy():
    config = dataclasses.replace(TINY, options=3, option_entropy="combined")
    nets = Networks(config, [2], (3,), BOX)
    with torch.no_grad():  # heads that are far from uniform, so that the two entropies differ
        nets.agent.mu.weight.mul_(300.0)
        nets.termination.head.weight.mul_(300.0)
    mb = _batch(nets, config)
    with torch.no_grad():
        features = nets.agent.torso(mb.obs)
        beta = nets.termination(features)[0]
        mu = nets.agent.mu(features)[0].softmax(-1)
        combined = mu.clone()
        for r in range(mb.obs.shape[1]):
            if mb.carried[0, r]:
                b = beta[r, mb.previous[0, r]]
                combined[r] = b * mu[r]
                combined[r, mb.previous[0, r]] += 1 - b
        expected = -(combined * combined.log()).sum(-1).mean()
        mu_alone = -(mu * mu.log()).sum(-1).mean()
    out = losses(config, nets, mb)["option_policy_entropy"][0]
    torch.testing.assert_close(out, expected)
    assert abs(expected - mu_alone) > 0.05
    torch.testing.assert_close(
        losses(dataclasses.replace(config, option_entropy="mu"), nets, mb)["option_policy_entropy"][0],
        mu_alone,
    )
    # its gradient reaches the terminations (DAC trains beta through the high policy's entropy)
    nets.termination.zero_grad()
    losses(config, nets, mb)["option_policy_entropy"].sum().backward()
    assert nets.termination.head.bias.grad.abs().sum() > 0


def test_raw_option_advantages_are_not_divided_by_their_std():
    config = dataclasses.replace(TINY, options=3, option_ent_coef=0.0)
    nets = Networks(config, [2], (3,), BOX)
    mb = _batch(nets, config)
    with torch.no_grad():
        mu = nets.agent.mu(nets.agent.torso(mb.obs)).softmax(-1)
        raw = -(mb.option_weight * (mu * mb.option).sum(-1)).mean()
        std = mb.option.flatten(1).std(1)[0]
    normalised = losses(config, nets, mb)["option_policy_loss"][0]
    unnormalised = losses(dataclasses.replace(config, norm_option_adv=False), nets, mb)["option_policy_loss"][
        0
    ]
    torch.testing.assert_close(unnormalised, raw)
    torch.testing.assert_close(normalised, raw / (std + 1e-8))


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"deliberation_reward": True}, "deliberation_reward=true charges deliberation_cost, which is 0"),
        ({"option_entropy": "high"}, "option_entropy must be one of mu, combined"),
        ({"option_head_scale": -1e-3}, "option_head_scale must be a finite number >= 0"),
        ({"option_multi_update": 1.5}, r"option_multi_update must be in \[0, 1\]"),
        ({"option_multi_update": float("nan")}, r"option_multi_update must be in \[0, 1\]"),
        ({"termination_target": 1.0}, r"termination_target must be in \[0, 1\)"),
        ({"termination_target": -0.1}, r"termination_target must be in \[0, 1\)"),
        ({"termination_target": float("nan")}, r"termination_target must be in \[0, 1\)"),
        ({"termination_target_gain": 0.0}, "termination_target_gain must be a finite number > 0"),
        (
            {"termination_target": 0.1, "termination_learning_rate": 0.0},
            "termination_target needs learned terminations",
        ),
    ],
)
def test_config_rejects_bad_liveness_values_with_one_line(changes, message):
    with pytest.raises(ValueError, match=message) as info:
        dataclasses.replace(TINY, **changes)
    assert "\n" not in str(info.value)


# ------------------------------------------------------------------------------------- the runner's summary
def test_final_option_usage_per_trial_and_live_count():
    iterations = 20  # the last 10%: two iterations
    usage = np.zeros((3, iterations, 2))
    usage[:, :, 0] = 0.5
    usage[0, -2:, 0] = [0.84, 0.94]  # trial 0: 0.89 / 0.11 at the end, live if long enough
    usage[1, -2:, 0] = [0.95, 0.97]  # trial 1: 0.96 / 0.04, collapsed
    usage[:, :, 1] = 1 - usage[:, :, 0]
    duration = np.full((3, iterations), 1.0)
    duration[:, -2:] = [[4.0, 8.0], [50.0, 50.0], [2.0, 8.0]]  # pooled: 2 / (1/4 + 1/8) = 5.33, 50, 3.2
    divergence = np.tile(np.arange(iterations, dtype=float), (3, 1))
    out = final_option_usage(usage, duration, divergence)
    assert out["iterations"] == 2
    np.testing.assert_allclose(out["share"], [[0.89, 0.11], [0.96, 0.04], [0.5, 0.5]])
    np.testing.assert_allclose(out["duration"], [16 / 3, 50.0, 3.2])
    np.testing.assert_allclose(out["divergence"], [18.5] * 3)
    # trial 0 live (0.11 and 5.33 steps); trial 1 has an option under 10%; trial 2 switches every 3.2 steps
    # (the arithmetic mean of its iterations, 5, would call it live)
    assert out["live"].tolist() == [True, False, False]


def test_a_checkpoint_from_before_the_divergence_column_resumes(tmp_path):
    """Runs in flight when option_action_divergence was added resume: its first rows are NaN, the rest the same."""
    from safevar.deep.checkpoint import save_checkpoint

    whole = train(TINY)
    run = tmp_path / "trial-0"
    train(TINY, run_dir=run, max_iterations=2)
    path = run / safe_oc.CHECKPOINT_NAME
    ckpt = safe_oc.load_checkpoint(path)
    ckpt["metrics"] = ckpt["metrics"][:, :-1]  # the layout written before the column
    save_checkpoint(path, ckpt)
    resumed = train(TINY, run_dir=run, resume=True)
    for name, values in whole.metrics.items():
        if name == "option_action_divergence":
            assert np.isnan(resumed.metrics[name][:2]).all()
            np.testing.assert_array_equal(resumed.metrics[name][2:], values[2:])
        elif name != "steps_per_second":
            np.testing.assert_array_equal(resumed.metrics[name], values, err_msg=name)


def test_cli_writes_per_trial_option_usage_and_the_options_figure(tmp_path, capsys):
    import json

    from safevar.cli import main

    out = tmp_path / "run"
    argv = [
        "train", "deep-safe-oc", "--env", "CartPole-v1", "--psi", "0", "0.1", "--trials", "2", "--out", str(out),
        "--options", "2", "--total-steps", "256", "--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2",
        "--update-epochs", "1", "--tensorboard", "false", "--workers", "1",
    ]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert (out / "options.png").stat().st_size > 0 and "option_liveness" in summary
    for row in summary["psi"]:
        usage = np.array(row["final_option_usage_per_trial"])
        assert usage.shape == (2, 2)
        np.testing.assert_allclose(usage.sum(1), 1.0)
        assert (
            len(row["final_option_duration_per_trial"]) == len(row["final_option_divergence_per_trial"]) == 2
        )
        assert 0 <= row["live_trials"] <= 2
        assert f"{row['live_trials']} of 2 trials keep every option" in printed


def test_one_option_prints_no_liveness_line(tmp_path, capsys):
    from safevar.cli import main

    argv = [
        "train", "deep-safe-oc", "--env", "CartPole-v1", "--psi", "0", "--trials", "2", "--out", str(tmp_path / "run"),
        "--options", "1", "--total-steps", "256", "--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2",
        "--update-epochs", "1", "--tensorboard", "false", "--workers", "1",
    ]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "option usage" in printed and "keep every option" not in printed


def test_an_option_with_exactly_95_percent_is_logged(caplog):
    state = safe_oc._Trials([TINY], (3,), gym.spaces.Box(-1.0, 1.0, (1,)))
    with caplog.at_level("WARNING", logger="safevar"):
        safe_oc._warn(state, 0, {"usage_option_0": 0.05, "usage_option_1": 0.95}, 0.5)
    assert [r.getMessage().split(": ", 1)[1] for r in caplog.records] == ["option 1 takes 95% of the steps"]


# ---------------------------------------------------------------------- multi-updates (MOC): every option learns
def test_multi_update_weights_by_hand():
    beta = np.array([[0.2, 0.6], [0.2, 0.6], [0.9, 0.1]])
    mu = np.array([[0.3, 0.7], [0.3, 0.7], [0.5, 0.5]])
    previous, carried, options = np.array([0, 1, 0]), np.array([True, True, False]), np.array([0, 1, 1])
    logp = np.log(np.array([[0.5, 0.25], [0.5, 0.25], [0.1, 0.4]]))
    weight, log_rho = multi_update_weights(beta, mu, previous, carried, options, logp, 1.0)
    # row 0: option 0 ran on (beta 0.2): p = (0.8 + 0.2 * 0.3, 0.2 * 0.7); row 1: option 1 ran on (beta 0.6):
    # p = (0.6 * 0.3, 0.4 + 0.6 * 0.7); row 2, an episode start: p = mu
    np.testing.assert_allclose(weight, [[0.86, 0.14], [0.18, 0.82], [0.5, 0.5]])
    # rho_w = pi_w(a) / pi_{w_t}(a), truncated at 1: row 0 (ran 0) 0.5; row 1 (ran 1) 2 -> 1; row 2 (ran 1) 0.25
    np.testing.assert_allclose(np.exp(log_rho), [[1.0, 0.5], [1.0, 1.0], [0.25, 1.0]])
    half, _ = multi_update_weights(beta, mu, previous, carried, options, logp, 0.5)
    np.testing.assert_allclose(half, 0.5 * np.eye(2)[options] + 0.5 * weight)
    np.testing.assert_array_equal(multi_update_weights(beta, mu, previous, carried, options, logp, 0.0)[0],
                                  np.eye(2)[options])  # fmt: skip


@pytest.mark.parametrize("clip_vloss", [True, False])
def test_weighted_losses_with_the_running_option_alone_are_ppos(clip_vloss):
    config = dataclasses.replace(TINY, options=3, clip_vloss=clip_vloss)
    gen = torch.Generator().manual_seed(4)
    log_ratio, new, old = (0.3 * torch.randn(2, 40, 3, generator=gen) for _ in range(3))
    adv, targets = torch.randn(2, 40, generator=gen), torch.randn(2, 40, generator=gen)
    options = torch.randint(0, 3, (2, 40), generator=gen)
    onehot = torch.nn.functional.one_hot(options, 3).float()
    pick = lambda x: x.gather(-1, options[..., None]).squeeze(-1)  # noqa: E731
    torch.testing.assert_close(
        weighted_surrogate(log_ratio, adv, onehot, config),
        ppo.clipped_surrogate(pick(log_ratio), adv, config),
    )
    torch.testing.assert_close(
        weighted_value_loss(new, old, targets, onehot, config),
        ppo.value_loss(pick(new), pick(old), targets, config),
    )
    # weights add: two options at half weight each is the mean of their two losses
    half = torch.full((2, 40, 3), 0.5) * torch.tensor([1.0, 1.0, 0.0])
    both = [ppo.clipped_surrogate(log_ratio[..., w], adv, config) for w in (0, 1)]
    torch.testing.assert_close(weighted_surrogate(log_ratio, adv, half, config), 0.5 * (both[0] + both[1]))


def _per_row_surrogate(log_ratio: torch.Tensor, adv: torch.Tensor, config: Config) -> torch.Tensor:
    """PPO's clipped surrogate of each row, ``[K, B]``, advantages normalised over the minibatch."""
    adv = (adv - adv.mean(1, keepdim=True)) / (adv.std(1, keepdim=True) + 1e-8)
    ratio = log_ratio.exp()
    eps = config.clip_coef
    return torch.max(-adv * ratio, -adv * ratio.clamp(1 - eps, 1 + eps))


def _multi(nets: Networks, mb: Minibatch, weight: torch.Tensor, log_rho: torch.Tensor) -> Minibatch:
    with torch.no_grad():
        features = nets.agent.torso(mb.obs)
        heads = nets.agent.option_heads(features, nets.termination, mb.obs)
        logp_all, q_all = nets.agent.log_prob_all(heads, mb.actions), nets.agent.q(mb.obs, features)
    return mb._replace(multi=torch.stack([weight, log_rho, logp_all, q_all], 2))


def test_multi_update_with_the_running_option_alone_gives_the_plain_losses():
    config = dataclasses.replace(TINY, options=3, psi=0.1)
    nets = Networks(config, [2], (3,), BOX)
    with torch.no_grad():  # a log-std that is not 0, so that its sign counts
        nets.agent.actor_logstd.copy_(0.3 * torch.randn(1, 3, 2, generator=torch.Generator().manual_seed(5)))
    mb = _batch(nets, config)
    mb = mb._replace(actions=mb.actions + 0.4)  # off the means, so that the log-std counts
    with torch.no_grad():  # log_prob_all's running column is log_prob
        heads = nets.agent.option_heads(nets.agent.torso(mb.obs), nets.termination, mb.obs)
        mb = mb._replace(logp_old=nets.agent.log_prob(heads, mb.options, mb.actions))
        torch.testing.assert_close(
            nets.agent.log_prob_all(heads, mb.actions).gather(-1, mb.options[..., None]).squeeze(-1),
            nets.agent.log_prob(heads, mb.options, mb.actions),
        )
    mb = mb._replace(q_old=nets.agent.q(mb.obs, nets.agent.torso(mb.obs)).detach().gather(
        -1, mb.options[..., None]).squeeze(-1), logp_old=mb.logp_old - 0.05)  # fmt: skip
    onehot = torch.nn.functional.one_hot(mb.options, 3).float()
    multi = _multi(nets, mb, onehot, torch.zeros_like(onehot))
    multi = multi._replace(multi=multi.multi.clone())
    multi.multi[:, :, 2] -= 0.05  # the same old log-probabilities as logp_old
    plain = losses(config, nets, mb)
    moc = losses(dataclasses.replace(config, option_multi_update=1.0), nets, multi)
    for name in ("policy_loss", "value_loss", "variance_loss", "termination_loss", "option_policy_loss"):
        torch.testing.assert_close(moc[name], plain[name], msg=name)


def test_an_option_that_never_ran_learns_only_with_multi_updates():
    config = dataclasses.replace(TINY, options=2)
    nets = Networks(config, [2], (3,), BOX)
    mb = _batch(nets, config)
    mb = mb._replace(options=torch.zeros_like(mb.options), previous=torch.zeros_like(mb.previous))
    with torch.no_grad():
        heads = nets.agent.option_heads(nets.agent.torso(mb.obs), nets.termination, mb.obs)
        mb = mb._replace(actions=heads.intra[:, :, 0] + 0.3, logp_old=torch.zeros(1, mb.obs.shape[1]))
        beta = heads.beta.numpy().astype(np.float64)[0]
        mu = heads.mu_logits.softmax(-1).numpy().astype(np.float64)[0]
        logp = nets.agent.log_prob_all(heads, mb.actions).numpy().astype(np.float64)[0]
    weight, log_rho = multi_update_weights(beta, mu, mb.previous.numpy()[0], mb.carried.numpy()[0],
                                           mb.options.numpy()[0], logp, 1.0)  # fmt: skip
    as32 = lambda x: torch.from_numpy(x[None]).float()  # noqa: E731
    mb = _multi(nets, mb, as32(weight), as32(log_rho))
    mb.multi[:, :, 2] = torch.zeros_like(mb.multi[:, :, 2])  # old log-probs 0, as logp_old above

    def option_1_gradients(m: float) -> tuple[float, float]:
        nets.agent.zero_grad()
        out = losses(dataclasses.replace(config, option_multi_update=m), nets, mb)
        (out["policy_loss"] + out["value_loss"]).sum().backward()
        intra = nets.agent.intra.weight.grad[0, :, 2:4]  # option 1: outputs 2-3 of the intra head
        return float(intra.abs().sum()), float(nets.agent.q_head.weight.grad[0, :, 1].abs().sum())

    # the loss is each option's clipped surrogate on r_w rho_w, weighted (here: the hand-made sum of two PPO losses)
    with torch.no_grad():
        heads = nets.agent.option_heads(nets.agent.torso(mb.obs), nets.termination, mb.obs)
        log_ratio = nets.agent.log_prob_all(heads, mb.actions) + mb.multi[:, :, 1]
        expected = sum(
            (mb.multi[:, :, 0, w] * _per_row_surrogate(log_ratio[..., w], mb.advantages, config)).mean(1)
            for w in (0, 1)
        )
        got = losses(dataclasses.replace(config, option_multi_update=1.0), nets, mb)["policy_loss"]
    torch.testing.assert_close(got, expected)
    assert option_1_gradients(0.0) == (0.0, 0.0)  # the running option alone: option 1 is starved
    policy, critic = option_1_gradients(1.0)
    assert policy > 0 and critic > 0


def test_multi_update_runs_and_repeats_bit_for_bit():
    config = dataclasses.replace(TINY, option_multi_update=1.0, psi=0.1)
    assert_same_run(train(config), train(config))


# --------------------------------------------------------------- plain gradient steps for the terminations
def test_sgd_buffers_step_lr_times_the_gradient_and_the_others_adams():
    from safevar.deep.networks import BatchedAdam

    nets = Networks(TINY, [1, 2], (3,), BOX)
    before = [b.data.clone() for b in nets.buffers]
    grads = [
        torch.randn(b.data.shape, generator=torch.Generator().manual_seed(i))
        for i, b in enumerate(nets.buffers)
    ]
    adam = BatchedAdam(nets.buffers, eps=1e-5)
    mixed_nets = Networks(TINY, [1, 2], (3,), BOX)
    mixed = BatchedAdam(mixed_nets.buffers, eps=1e-5, sgd=(1,))
    adam.step(grads, [1e-3, 0.5, 1e-3])
    mixed.step(grads, [1e-3, 0.5, 1e-3], np.array([True, False]))  # trial 1 inactive: nothing moves for it
    torch.testing.assert_close(mixed_nets.buffers[1].data[0], before[1][0] - 0.5 * grads[1][0])
    assert torch.equal(mixed_nets.buffers[1].data[1], before[1][1])
    assert not mixed.exp_avg[1].any() and not mixed.exp_avg_sq[1].any()
    torch.testing.assert_close(mixed_nets.buffers[0].data[0], nets.buffers[0].data[0])  # Adam's, as before
    assert torch.equal(mixed_nets.buffers[0].data[1], before[0][1])


def test_termination_optimizer_sgd_moves_only_the_termination_head_differently(tmp_path):
    adam = train(dataclasses.replace(TINY, termination_learning_rate=0.01))
    sgd = train(dataclasses.replace(TINY, termination_learning_rate=0.01, termination_optimizer="sgd"))
    assert not torch.equal(adam.parameters["termination.head.bias"], sgd.parameters["termination.head.bias"])
    with pytest.raises(ValueError, match="termination_optimizer must be one of adam, sgd"):
        dataclasses.replace(TINY, termination_optimizer="rmsprop")


def test_log_prob_all_of_a_discrete_space_is_log_prob_per_option():
    config = dataclasses.replace(TINY, options=3)
    nets = Networks(config, [4], (3,), gym.spaces.Discrete(5))
    gen = torch.Generator().manual_seed(6)
    obs = torch.randn(1, 12, 3, generator=gen)
    actions = torch.randint(0, 5, (1, 12), generator=gen).float()
    with torch.no_grad():
        heads = nets.agent.option_heads(nets.agent.torso(obs), nets.termination, obs)
        every = nets.agent.log_prob_all(heads, actions)
        for w in range(3):
            options = torch.full((1, 12), w)
            torch.testing.assert_close(every[..., w], nets.agent.log_prob(heads, options, actions))


# ------------------------------------------------------------------- a target termination rate per option
def test_termination_margins_by_hand():
    logit = lambda p: np.log(p / (1 - p))  # noqa: E731
    margins = np.array([[0.0, 0.2], [-0.1, 0.5]])
    beta = np.array([[0.5, 0.02], [np.nan, 0.1]])  # trial 1's option 0 entered no state: its margin stays
    out = termination_margins(margins, beta, target=0.1, gain=0.5)
    expected = [[0.5 * (0 - logit(0.1)), 0.5 * (logit(0.02) - logit(0.1))], [-0.1, 0.0]]
    np.testing.assert_allclose(out, expected, atol=1e-12)
    # ends too often: a positive margin (beta pushed down); too rarely: negative
    assert out[0, 0] > 0 > out[0, 1]
    assert np.isfinite(termination_margins(margins, np.array([[0.0, 1.0], [0.5, 0.5]]), 0.1, 1.0)).all()


def _captured_terminations(monkeypatch, config):
    """Train ``config`` two iterations; return the result and what the termination loss weighed at the second
    update, with the samples' entering options and whether they were carried (trial-major ``[K, T E]``)."""
    seen = []
    update = safe_oc._update

    def spy(config, state, lrs, data):
        seen.append((data.termination.numpy().copy(), data.previous.numpy(), data.carried.numpy()))
        return update(config, state, lrs, data)

    monkeypatch.setattr(safe_oc, "_update", spy)
    result = train(dataclasses.replace(config, total_steps=2 * config.num_steps * config.num_envs))
    return result, seen[1]


def test_termination_target_adds_each_options_margin_where_it_entered(monkeypatch):
    tau, gain = 0.05, 2.0
    plain, (base, previous, carried) = _captured_terminations(monkeypatch, TINY)
    target = dataclasses.replace(TINY, termination_target=tau, termination_target_gain=gain)
    result, (shifted, previous_t, carried_t) = _captured_terminations(monkeypatch, target)
    # the margins start at 0, so the first update and the second rollout are the plain run's
    np.testing.assert_array_equal(previous_t, previous)
    np.testing.assert_array_equal(carried_t, carried)
    beta = np.stack([plain.metrics[f"beta_option_{w}"][0] for w in range(2)])  # iteration 1, trial 0
    xi = gain * (np.log(beta / (1 - beta)) - np.log(tau / (1 - tau)))
    np.testing.assert_allclose(
        [result.metrics[f"termination_margin_option_{w}"][0] for w in range(2)], xi, rtol=1e-12
    )
    assert np.all(xi > 0)  # betas start at 0.5, above the target: both margins rise
    expected = base[0] + np.where(carried[0], xi[previous[0]], 0.0)
    np.testing.assert_allclose(shifted[0], expected, rtol=1e-6, atol=1e-6)
    assert carried[0].any() and (previous[0] == 0).any() and (previous[0] == 1).any()
    assert "termination_margin_option_0" not in plain.metrics  # other runs' columns stay as they were


def test_a_termination_target_moves_beta_towards_it():
    config = dataclasses.replace(
        TINY, termination_learning_rate=0.01, total_steps=1024, termination_target_gain=5.0
    )
    low = train(dataclasses.replace(config, termination_target=0.02))
    high = train(dataclasses.replace(config, termination_target=0.9))
    for w in range(2):  # measured: 0.21 / 0.26 against 0.57 / 0.56 (both start at 0.5)
        assert high.metrics[f"beta_option_{w}"][-1] > low.metrics[f"beta_option_{w}"][-1] + 0.2
        assert (
            high.metrics[f"termination_margin_option_{w}"][-1]
            < 0
            < low.metrics[f"termination_margin_option_{w}"][-1]
        )


def test_a_killed_run_with_a_termination_target_resumes_to_the_same_numbers(tmp_path):
    from safevar.deep.checkpoint import CHECKPOINT_NAME

    config = dataclasses.replace(TINY, termination_target=0.1, termination_target_gain=1.0, total_steps=384)
    configs = [config, dataclasses.replace(config, seed=2)]
    whole = train_batch(configs)
    dirs = [tmp_path / f"trial-{k}" for k in range(2)]
    train_batch(configs, run_dirs=dirs, max_iterations=2)
    assert "termination_margins" in safe_oc.load_checkpoint(dirs[0] / CHECKPOINT_NAME)
    for a, b in zip(whole, train_batch(configs, run_dirs=dirs, resume=True), strict=True):
        assert_same_run(a, b)
