"""Deep Safe Option-Critic: the option maths against independent recursions and closed forms, one option is PPO,
the critics against the exact option model, batch = alone bit for bit, checkpoints and resume, the CLI."""

from __future__ import annotations

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")  # the deep extra; without it these tests are skipped, not broken

from deep_helpers import assert_same_run, tiny  # noqa: E402 - after the importorskip
from safevar import exact  # noqa: E402
from safevar.cli import main  # noqa: E402
from safevar.deep import safe_oc  # noqa: E402
from safevar.deep.safe_oc import (  # noqa: E402
    CHECKPOINT_NAME,
    Config,
    Minibatch,
    Networks,
    load_checkpoint,
    losses,
    option_advantages,
    option_targets,
    option_values,
    train,
    train_batch,
)
from safevar.envs.four_rooms import FourRoomsEnv  # noqa: E402
from safevar.tabular import option_model  # noqa: E402

pytestmark = pytest.mark.deep

TINY = tiny(Config, env="Pendulum-v1", options=2)


class OneHot(gym.ObservationWrapper):
    """A Discrete-observation env seen as one-hot vectors (the tabular state is the argmax)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.n = int(env.observation_space.n)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (self.n,), np.float32)

    def observation(self, observation):
        out = np.zeros(self.n, np.float32)
        out[int(observation)] = 1.0
        return out


# A corridor of 6 cells with one noisy (frozen) cell; the goal at the right end.
CORRIDOR = """
wwwwwwww
wS  f Gw
wwwwwwww
"""
CORRIDOR_KWARGS = {"layout": CORRIDOR, "slip": 0.2, "frozen_std": 2.0, "goal_reward": 5.0}
for _id, _make in (
    ("safevar-test/CorridorOneHot-v0", lambda: OneHot(FourRoomsEnv(**CORRIDOR_KWARGS))),
    ("safevar-test/FourRoomsOneHot-v0", lambda: OneHot(FourRoomsEnv())),
):
    if _id not in gym.registry:
        gym.register(_id, entry_point=_make, max_episode_steps=100)


# ----------------------------------------------------------------------------------------------- option maths
def reference_advantages(rewards, terminated, truncated, q, u, sigma, u_sigma, gamma, lam, vlam, psi):
    """Plain per-env backward recursions over the option chain, without the shared maths."""
    steps, envs = rewards.shape
    out = {k: np.zeros((steps, envs)) for k in ("adv_q", "adv_s", "delta")}
    gbar = (gamma * vlam) ** 2
    for n in range(envs):
        acc_q = acc_s = 0.0
        for t in reversed(range(steps)):
            next_u, next_s = (0.0, 0.0) if terminated[t, n] else (u[t, n], u_sigma[t, n])
            ended = terminated[t, n] or truncated[t, n]
            delta = rewards[t, n] + gamma * next_u - q[t, n]
            acc_q = delta + (0.0 if ended else gamma * lam * acc_q)
            delta_s = delta**2 + gbar * next_s - sigma[t, n]
            acc_s = delta_s + (0.0 if ended else gbar * lam * acc_s)
            out["delta"][t, n], out["adv_q"][t, n], out["adv_s"][t, n] = delta, acc_q, acc_s
    out["adv"] = out["adv_q"] - psi * out["adv_s"]
    return out


def test_option_advantages_match_an_independent_recursion():
    rng = np.random.default_rng(0)
    T, E = 40, 3
    rewards, q, u = rng.normal(size=(T, E)), rng.normal(size=(T, E)), rng.normal(size=(T, E))
    sigma, u_sigma = rng.uniform(0, 2, (T, E)), rng.uniform(0, 2, (T, E))
    terminated = rng.random((T, E)) < 0.1
    truncated = ~terminated & (rng.random((T, E)) < 0.1)
    psi = rng.choice([0.0, 0.5], size=(T, E))  # psi_{w_t} differs per step, as with per-option psi
    got = option_advantages(rewards, terminated, truncated, q, u, sigma, u_sigma,
                            gamma=0.97, gae_lambda=0.9, variance_lambda=0.8, psi=psi)  # fmt: skip
    ref = reference_advantages(rewards, terminated, truncated, q, u, sigma, u_sigma, 0.97, 0.9, 0.8, psi)
    for ours, theirs in (("deltas", "delta"), ("q_advantages", "adv_q"), ("sigma_advantages", "adv_s"),
                         ("advantages", "adv")):  # fmt: skip
        np.testing.assert_allclose(got[ours], ref[theirs], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got["q_targets"], ref["adv_q"] + q, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got["sigma_targets"], ref["adv_s"] + sigma, rtol=1e-12, atol=1e-12)
    assert np.array_equal(got["advantages"][psi == 0], got["q_advantages"][psi == 0])  # psi 0: A_Q exactly


def test_option_values_and_targets_by_hand():
    q, sigma = np.array([[1.0, 3.0]]), np.array([[4.0, 0.0]])
    beta, mu = np.array([[0.25, 0.5]]), np.array([[0.75, 0.25]])
    u, u_sigma, v, sigma_v = option_values(q, sigma, beta, mu, np.array([0]))
    assert v[0] == 0.75 * 1 + 0.25 * 3 and sigma_v[0] == 3.0
    assert u[0] == 0.75 * 1 + 0.25 * 1.5 and u_sigma[0] == 0.75 * 4 + 0.25 * 3
    out = option_targets(q, sigma, beta, mu, np.array([0]), np.array([True]), np.array([0.5, 0.1]), 0.2)
    # A_Q = 1 - 1.5, A_sigma = 4 - 3: A_Q - psi_0 A_sigma + xi
    assert out["termination"][0] == pytest.approx(-0.5 - 0.5 * 1.0 + 0.2)
    x = np.array([1 - 0.5 * 4, 3 - 0.1 * 0])
    np.testing.assert_allclose(out["option"][0], x - (mu[0] * x).sum())
    assert out["option_weight"][0] == 0.25
    start = option_targets(q, sigma, beta, mu, np.array([1]), np.array([False]), np.array([0.5, 0.1]), 0.2)
    assert start["termination"][0] == 0.0 and start["option_weight"][0] == 1.0  # an episode start


# ---------------------------------------------------------------------------------- the losses and gradients
def random_batch(
    nets: Networks, config: Config, space: gym.Space, rows: int = 32, seed: int = 0
) -> Minibatch:
    gen = torch.Generator().manual_seed(seed)
    W, obs_dim = config.options, 3
    obs = torch.randn(1, rows, obs_dim, generator=gen)
    if isinstance(space, gym.spaces.Box):
        actions = torch.randn(1, rows, space.shape[0], generator=gen)
    else:
        actions = torch.randint(0, space.n, (1, rows), generator=gen).float()
    options = torch.randint(0, W, (1, rows), generator=gen)
    previous = torch.randint(0, W, (1, rows), generator=gen)
    with torch.no_grad():
        heads = nets.agent.option_heads(nets.agent.torso(obs), nets.termination, obs)
        logp_old = nets.agent.log_prob(heads, options, actions) + 0.1 * torch.randn(1, rows, generator=gen)
    carried = torch.rand(1, rows, generator=gen) < 0.7
    return Minibatch(
        obs=obs, actions=actions, options=options, previous=previous, logp_old=logp_old,
        q_old=torch.randn(1, rows, generator=gen), advantages=torch.randn(1, rows, generator=gen),
        q_targets=torch.randn(1, rows, generator=gen), sigma_targets=torch.rand(1, rows, generator=gen),
        termination=torch.randn(1, rows, generator=gen) * carried,
        option=torch.randn(1, rows, W, generator=gen),
        option_weight=torch.where(carried, torch.rand(1, rows, generator=gen), 1.0), carried=carried,
        multi=torch.zeros(1, rows, 0),
    )  # fmt: skip


def gradients(nets: Networks, loss: torch.Tensor) -> list[torch.Tensor]:
    for buffer in nets.buffers:
        buffer.zero_grad()
    loss.sum().backward()
    return [buffer.grad() for buffer in nets.buffers]


def ppo_objective(nets: Networks, config: Config, mb: Minibatch) -> torch.Tensor:
    """CleanRL's PPO loss for a Gaussian policy and a value head, written from scratch on the same networks."""
    agent = nets.agent
    hidden = agent.torso(mb.obs)
    mean = agent.intra(hidden)  # one option: the W * A outputs are the A action means
    logstd = agent.actor_logstd[:, 0][:, None].expand_as(mean)
    dist = torch.distributions.Normal(mean, logstd.exp())
    ratio = (dist.log_prob(mb.actions).sum(-1) - mb.logp_old).exp()
    adv = (mb.advantages - mb.advantages.mean()) / (mb.advantages.std() + 1e-8)
    pg = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - config.clip_coef, 1 + config.clip_coef)).mean()
    value = agent.q_head(agent.critic_torso(mb.obs))[..., 0]
    clipped = mb.q_old + torch.clamp(value - mb.q_old, -config.clip_coef, config.clip_coef)
    v_loss = 0.5 * torch.max((value - mb.q_targets) ** 2, (clipped - mb.q_targets) ** 2).mean()
    return pg + config.vf_coef * v_loss - config.ent_coef * dist.entropy().sum(-1).mean()


def test_one_option_that_never_terminates_is_the_ppo_update():
    config = dataclasses.replace(TINY, options=1, psi=0.0, ent_coef=0.01, initial_beta=1e-6)
    space = gym.spaces.Box(-1.0, 1.0, (2,))
    nets = Networks(config, [3], (3,), space)
    rng = np.random.default_rng(1)
    # The option maths with one option: U = Q whatever beta is, the advantages are plain GAE on V = Q, and the
    # termination and option-policy targets vanish exactly.
    q, sigma = rng.normal(size=(20, 1, 1)), rng.uniform(0, 1, (20, 1, 1))
    beta, mu = rng.uniform(0, 1, (20, 1, 1)), np.ones((20, 1, 1))
    u, u_sigma, v, _ = option_values(q, sigma, beta, mu, np.zeros((20, 1), np.int64))
    assert np.array_equal(u, q[..., 0]) and np.array_equal(v, q[..., 0])
    targets = option_targets(q, sigma, beta, mu, np.zeros((20, 1), np.int64), np.ones((20, 1), bool),
                             np.zeros(1), 0.0)  # fmt: skip
    assert not targets["termination"].any() and not targets["option"].any()
    # The losses on a batch with those (zero) targets: the gradient of PPO's objective, and nothing else.
    mb = random_batch(nets, config, space)._replace(
        termination=torch.zeros(1, 32), option=torch.zeros(1, 32, 1)
    )
    ours = gradients(nets, losses(config, nets, mb)["total"] - losses(config, nets, mb)["variance_loss"])
    theirs = gradients(nets, ppo_objective(nets, config, mb))
    assert ours[0].abs().max() > 1e-3  # a real gradient
    torch.testing.assert_close(ours[0], theirs[0], rtol=1e-5, atol=1e-7)
    assert not ours[1].any()  # the terminations get no gradient
    # and the policy loss alone is the clipped surrogate PPO minimises
    out = losses(config, nets, mb)
    assert out["termination_loss"].item() == 0.0 and out["option_policy_loss"].item() == 0.0


@pytest.mark.parametrize("space", [gym.spaces.Box(-1.0, 1.0, (2,)), gym.spaces.Discrete(3)])
def test_termination_and_option_policy_gradients(space):
    """Closed forms (the tabular agent's eq. 6 and eq. 7 steps) and finite differences, in float64."""
    config = dataclasses.replace(TINY, options=3, norm_adv=False, option_ent_coef=0.0)
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        nets = Networks(config, [5], (3,), space)
        mb = random_batch(nets, config, space)
        mb = Minibatch(*(x.double() if x.is_floating_point() else x for x in mb))
        out = losses(config, nets, mb)
        with torch.no_grad():
            features = nets.agent.torso(mb.obs)
            beta = nets.termination(features)[0]  # [rows, W]
            mu = nets.agent.mu(features)[0].softmax(-1)
        rows = mb.obs.shape[1]
        # eq. 6: d/d(bias_w) of mean beta(s, w_prev) A = mean over the rows entered by w of beta (1 - beta) A
        grads = gradients(nets, out["termination_loss"])
        entered = torch.nn.functional.one_hot(mb.previous[0], 3).double()
        b_prev = (beta * entered).sum(-1)
        expected = ((b_prev * (1 - b_prev) * mb.termination[0])[:, None] * entered).sum(0) / rows
        torch.testing.assert_close(nets.termination.head.bias.grad[0, 0], expected)
        assert not grads[0].any()  # the terminations read detached features: the torso gets nothing
        # eq. 7: -d/d(kappa_b) of mean c sum_w mu(w) X_w = -mean c mu_b (X_b - sum_w mu_w X_w)
        out = losses(config, nets, mb)
        gradients(nets, out["option_policy_loss"])
        x = mb.option[0]
        expected = -(mb.option_weight[0][:, None] * mu * (x - (mu * x).sum(-1, keepdim=True))).sum(0) / rows
        torch.testing.assert_close(nets.agent.mu.bias.grad[0, 0], expected)
        # finite differences of both objectives in every parameter of their heads (and the torso for mu)
        for name, param in (("termination_loss", nets.termination.head.weight), ("option_policy_loss",
                            nets.agent.mu.weight), ("option_policy_loss", nets.agent.torso.body[0].weight)):  # fmt: skip
            gradients(nets, losses(config, nets, mb)[name])
            analytic = param.grad.clone()
            numeric = torch.zeros_like(param)
            for index in [(0, i, j) for i in range(3) for j in range(3)]:
                with torch.no_grad():
                    param[index] += 1e-6
                    up = losses(config, nets, mb)[name].item()
                    param[index] -= 2e-6
                    down = losses(config, nets, mb)[name].item()
                    param[index] += 1e-6
                numeric[index] = (up - down) / 2e-6
            mask = numeric != 0
            assert mask.any()
            torch.testing.assert_close(analytic[mask], numeric[mask], rtol=1e-5, atol=1e-8)
    finally:
        torch.set_default_dtype(default)


# ------------------------------------------------------------------------- critics against the exact model
def exact_option_critics(model, pi, beta, mu, gamma, gamma_bar):
    """Q(s, w) and the variance critic's fixed point (delta from the expected arrival value U), by linear solves."""
    S, W, _ = pi.shape
    aug = option_model.option_model(model, beta, mu)
    ev = exact.evaluate(aug, option_model.flat_policy(pi), gamma, visitation=False)
    q = ev.v.reshape(S, W)  # Q_Omega(s, w)
    live = ~model.terminal
    u = np.where(live[:, None], (1 - beta) * q + beta * (mu * q).sum(1, keepdims=True), 0.0)  # U(s', w)
    target = model.reward_mean[:, None] + gamma * u.T[None, :, None, :]  # [s, w, a, s']
    local = np.einsum(
        "sat,swat->swa", model.P, model.reward_var[:, None] + (target - q[:, :, None, None]) ** 2
    )
    local = (pi * local).sum(-1) * live[:, None]
    P = np.einsum("za,zay->zy", option_model.flat_policy(pi), aug.P) * np.repeat(live, W)[None, :]
    sigma = np.linalg.solve(np.eye(S * W) - gamma_bar * P, local.reshape(-1)).reshape(S, W)
    return q, sigma * live[:, None], ev.var_v.reshape(S, W)


def test_critics_approach_the_exact_values_of_fixed_options():
    # Options held as initialised (near-uniform policies, beta ~0.3); lambda 0.5 keeps the targets' noise low.
    config = Config(
        env="safevar-test/CorridorOneHot-v0", options=2, total_steps=32_768, num_envs=32, num_steps=64,
        num_minibatches=4, update_epochs=4, gamma=0.9, gae_lambda=0.5, learning_rate=2e-3, sigma_learning_rate=2e-3,
        learn_options=False, initial_beta=0.3, norm_obs=False, norm_reward=False, tensorboard=False, seed=3,
    )  # fmt: skip
    result = train(config)
    model = FourRoomsEnv(**CORRIDOR_KWARGS).model
    S = model.n_states
    nets = Networks(config, [0], (S,), gym.spaces.Discrete(4))
    nets.load_trial_state(0, {n: {k.split(".", 1)[1]: v for k, v in result.parameters.items()
                                  if k.startswith(n + ".")} for n in nets.names})  # fmt: skip
    tables = safe_oc.tabular_options(nets, np.eye(S))
    pi, beta, mu = tables["intra_policy"], tables["termination"], tables["option_policy"]
    assert abs(beta.mean() - 0.3) < 0.02  # the options stayed as initialised
    q, sigma, var_g = exact_option_critics(model, pi, beta, mu, config.gamma, config.gamma**2)
    live = ~model.terminal
    q_learned, sigma_learned = tables["q"][live], tables["sigma"][live]
    # measured: Q within 6% of its largest value (19% of its own at worst), sigma within 6% rms (9% at worst)
    assert np.abs(q_learned - q[live]).max() < 0.1 * np.abs(q[live]).max(), (q_learned, q[live])
    assert np.all(np.abs(q_learned - q[live]) < 0.3 * np.abs(q[live])), (q_learned, q[live])
    assert np.sqrt(((sigma_learned - sigma[live]) ** 2).mean()) < 0.1 * sigma[live].mean(), (
        sigma_learned,
        sigma[live],
    )
    assert np.all(np.abs(sigma_learned - sigma[live]) < 0.15 * sigma[live]), (sigma_learned, sigma[live])
    assert np.all(sigma <= var_g + 1e-9)  # the fixed point leaves out the option switches' spread: <= Var[G]


# ----------------------------------------------------------------------- batches, checkpoints and resume
@pytest.mark.parametrize("env", ["Pendulum-v1", "CartPole-v1"])
def test_trial_of_a_batch_equals_the_same_trial_alone(env):
    # CartPole: Discrete actions and terminations; Pendulum: Box actions cut by the time limit
    base = dataclasses.replace(TINY, env=env, total_steps=256)
    configs = [
        dataclasses.replace(base, psi=psi, seed=seed) for psi in (0.0, 0.5, (0.0, 1.0)) for seed in (1, 2)
    ]
    results = train_batch(configs)
    for config, trial in zip(configs, results, strict=True):
        assert trial.config == config
        assert_same_run(trial, train(config))
    assert not np.array_equal(results[0].episode_returns, results[1].episode_returns)
    assert not torch.equal(results[0].parameters["agent.mu.weight"], results[2].parameters["agent.mu.weight"])


def test_killed_batch_resumes_to_the_same_numbers_and_checkpoints_evaluate(tmp_path):
    configs = [
        dataclasses.replace(TINY, psi=psi, seed=seed) for psi, seed in ((0.0, 1), (0.3, 1), ((0.0, 0.3), 2))
    ]
    whole = train_batch(configs)
    dirs = [tmp_path / f"trial-{k}" for k in range(len(configs))]
    train_batch(configs, run_dirs=dirs, max_iterations=2)  # killed after its second checkpoint
    ckpt = load_checkpoint(dirs[0] / CHECKPOINT_NAME)
    assert ckpt["iteration"] == 2 and not ckpt["finished"] and ckpt["obs_rms"]["count"] > 0
    assert ckpt["option"].shape == (TINY.num_envs,) and ckpt["env_snapshots"][0]["kind"] == "state"
    resumed = train_batch(configs, run_dirs=dirs, resume=True)
    for a, b in zip(whole, resumed, strict=True):
        assert_same_run(a, b)
    for d in dirs:
        assert load_checkpoint(d / CHECKPOINT_NAME)["finished"]
        header = (d / "metrics.csv").read_text().splitlines()[0].split(",")
        for column in ("usage_option_1", "beta_option_0", "mean_option_duration", "option_policy_entropy"):
            assert column in header
    # the checkpoint holds the final networks, and its policy can be evaluated
    final = load_checkpoint(dirs[2] / CHECKPOINT_NAME)
    config, nets, rms, _ = safe_oc.policy_from_checkpoint(final)
    assert config == configs[2] and rms is not None
    for name, tensor in nets.trial_state(0)["agent"].items():
        assert torch.equal(tensor, whole[2].parameters[f"agent.{name}"]), name
    returns = safe_oc.evaluate(final, 4, num_envs=2)
    assert returns.shape == (4,) and np.all(np.isfinite(returns))
    assert np.array_equal(returns, safe_oc.evaluate(final, 4, num_envs=2))  # seeded
    # a corrupt checkpoint and a different config are one-line errors
    with pytest.raises(ValueError, match="different config"):
        train(dataclasses.replace(configs[0], learning_rate=1e-3), run_dir=dirs[0], resume=True)
    (dirs[1] / CHECKPOINT_NAME).write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable"):
        load_checkpoint(dirs[1] / CHECKPOINT_NAME)


def test_a_kill_between_two_trials_writes_is_caught_up(tmp_path):
    configs = [
        dataclasses.replace(TINY, env="CartPole-v1", psi=0.2, seed=seed, total_steps=384) for seed in (1, 2)
    ]
    whole = train_batch(configs)
    dirs = [tmp_path / f"trial-{k}" for k in range(2)]
    train_batch(configs, run_dirs=dirs, max_iterations=1)
    stale = (dirs[1] / CHECKPOINT_NAME).read_bytes()
    train_batch(configs, run_dirs=dirs, resume=True, max_iterations=1)  # both at iteration 2 now
    (dirs[1] / CHECKPOINT_NAME).write_bytes(stale)  # as if killed after writing trial 0 only
    assert [load_checkpoint(d / CHECKPOINT_NAME)["iteration"] for d in dirs] == [2, 1]
    for a, b in zip(whole, train_batch(configs, run_dirs=dirs, resume=True), strict=True):
        assert_same_run(a, b)


def test_box_action_mujoco_and_one_hot_four_rooms_smoke():
    mujoco = train(dataclasses.replace(TINY, env="InvertedPendulum-v5", psi=(0.0, 0.2), total_steps=384))
    assert mujoco.metrics["global_step"][-1] == 384 and mujoco.episode_returns.size > 0  # it terminates
    rooms = train(dataclasses.replace(TINY, env="safevar-test/FourRoomsOneHot-v0", options=4, psi=0.01,
                                      max_episode_steps=0, norm_obs=False))  # fmt: skip
    usage = np.stack([rooms.metrics[f"usage_option_{w}"] for w in range(4)], 1)
    np.testing.assert_allclose(usage.sum(1), 1.0)
    assert np.all(rooms.metrics["mean_option_duration"] >= 1.0)
    assert all(torch.isfinite(p).all() for p in rooms.parameters.values())


def test_option_state_resets_at_episode_starts():
    """An option is drawn at every episode start; otherwise it changes only where a termination fired."""
    config = dataclasses.replace(TINY, env="CartPole-v1", options=3, total_steps=128)
    group = safe_oc._Group([config], None, None, 1)
    try:
        rollout = group.rollout()
    finally:
        group.close()
    options, previous = rollout["options"][0], rollout["previous"][0]
    carried, fired = rollout["carried"][0], rollout["fired"][0]
    assert not carried[0].any()  # the first state of each env starts an episode
    ended = rollout["terminated"][0] | rollout["truncated"][0]
    assert np.array_equal(carried[1:], ~ended[:-1])  # after an end, the next state starts an episode
    kept = carried & ~fired
    assert np.array_equal(options[kept], previous[kept]) and np.array_equal(previous[1:], options[:-1])
    assert fired.any() and not fired[~carried].any()


def test_saturated_terminations_and_a_dominant_option_are_logged_once_per_trial(caplog):
    config = dataclasses.replace(TINY, total_steps=256, initial_beta=0.001, termination_learning_rate=0.0)
    with caplog.at_level("WARNING", logger="safevar"):
        result = train(config)
    saturated = [r for r in caplog.records if "terminations saturate" in r.getMessage()]
    assert len(saturated) == 1 and "iteration 1" in saturated[0].getMessage()  # once, not every iteration
    assert np.all(result.metrics["beta_option_0"] < 0.01)
    caplog.clear()
    with caplog.at_level("WARNING", logger="safevar"):
        train(dataclasses.replace(TINY, total_steps=256))  # beta 0.5, options shared evenly: nothing to say
    assert not caplog.records
    state = safe_oc._Trials([TINY], (3,), gym.spaces.Box(-1.0, 1.0, (1,)))
    with caplog.at_level("WARNING", logger="safevar"):
        for _ in range(2):
            safe_oc._warn(state, 0, {"usage_option_0": 0.03, "usage_option_1": 0.97}, 0.5)
    assert [r.getMessage().split(": ", 1)[1] for r in caplog.records] == ["option 1 takes 97% of the steps"]


def test_termination_on_the_observation_is_one_logit_per_one_hot_state():
    """termination_input="observation": beta reads the flattened observation through a linear head, so on a one-hot
    map beta(s, w) = sigmoid(weight[s, w] + bias[w]), whatever the torso's weights."""
    config = dataclasses.replace(TINY, termination_input="observation", options=3)
    space = gym.spaces.Discrete(4)
    nets = Networks(config, [1, 2], (6,), space)
    assert tuple(nets.termination.head.weight.shape) == (2, 6, 3)
    with torch.no_grad():
        nets.termination.head.weight.normal_(generator=torch.Generator().manual_seed(0))
        obs = torch.eye(6)[None].expand(2, 6, 6).contiguous()  # every trial, every state once
        beta = nets.evaluate(obs)[0].beta
        expected = torch.sigmoid(nets.termination.head.weight + nets.termination.head.bias)
        torch.testing.assert_close(beta, expected)
        for parameter in nets.agent.torso.parameters():
            parameter.add_(1.0)
        torch.testing.assert_close(nets.evaluate(obs)[0].beta, expected)
    default = Networks(TINY, [1, 2], (6,), space)  # the torso's features, as before
    assert default.termination.head.weight.shape[1] == default.agent.torso.features


@pytest.mark.parametrize("learn_bias", [False, True])
def test_a_fixed_termination_bias_leaves_the_states_never_stood_in_at_their_initial_beta(learn_bias):
    """learn_termination_bias=false with one logit per one-hot state: a state's termination moves on that state's
    own eq. 6 gradient only, so the goal (never a state the agent acts in) keeps its initial beta; a learned bias
    moves it with every other state's gradient."""
    config = dataclasses.replace(
        TINY, env="safevar-test/CorridorOneHot-v0", termination_input="observation", termination_optimizer="sgd",
        termination_learning_rate=5.0, learn_termination_bias=learn_bias, total_steps=1024,
    )  # fmt: skip
    nets = Networks(config, [config.seed], (6,), gym.spaces.Discrete(4))
    names = [name for name, _ in nets.termination.named_parameters()]
    assert names == (["head.weight", "head.bias"] if learn_bias else ["head.weight"])
    initial = nets.evaluate(torch.eye(6)[None])[0].beta[0].detach()
    params = train(config).parameters
    logits = params["termination.head.weight"].T  # [states, options]: a one-hot input picks one row
    logits = logits + (params["termination.head.bias"] if learn_bias else 0.0)
    final = torch.sigmoid(torch.as_tensor(logits))
    goal = int(np.flatnonzero(FourRoomsEnv(**CORRIDOR_KWARGS).model.terminal)[0])
    moved = (final - initial).abs().max(1).values
    assert moved[:goal].min() > 1e-3  # every state the agent stands in has moved
    if learn_bias:
        assert moved[goal] > 1e-3
    else:
        torch.testing.assert_close(final[goal], initial[goal], rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"psi": -0.1}, "psi must be finite numbers >= 0"),
        ({"psi": (0.0, -1.0)}, "psi must be finite numbers >= 0"),
        ({"psi": (0.0, 0.1, 0.2)}, "one value per option"),
        ({"options": 0}, "options must be >= 1"),
        ({"gamma": 1.5}, "gamma must be in"),
        ({"initial_beta": 1.0}, "initial_beta"),
        ({"torso": "resnet"}, "torso must be one of"),
        ({"num_minibatches": 5}, "divisible"),
        ({"psi": 0.1, "variance_critic": False}, "needs the variance critic"),
        ({"termination_learning_rate": -1.0}, "termination_learning_rate"),
        ({"termination_input": "pixels"}, "termination_input must be features or observation"),
    ],
)
def test_config_rejects_bad_values_with_one_line(changes, message):
    with pytest.raises(ValueError, match=message) as info:
        dataclasses.replace(TINY, **changes)
    assert "\n" not in str(info.value)


# ----------------------------------------------------------------------------------------------------- CLI
FLAGS = [
    "--env", "Pendulum-v1", "--options", "2", "--total-steps", "256", "--num-envs", "2", "--num-steps", "64",
    "--num-minibatches", "4", "--update-epochs", "1", "--max-episode-steps", "50", "--workers", "1",
]  # fmt: skip


def _one_line_error(capsys, argv) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("safevar"), err
    return err


def test_cli_train_evaluate_resume_and_report_layout(tmp_path, capsys):
    out = tmp_path / "run"
    assert (
        main(["train", "deep-safe-oc", "--psi", "0", "0,0.1", "--trials", "2", "--out", str(out), *FLAGS])
        == 0
    )
    for folder_name in ("psi-0", "psi-0_0.1"):
        for trial in (0, 1):
            folder = out / folder_name / f"trial-{trial}"
            assert json.loads((folder / "config.json").read_text())["seed"] == 1 + trial
            assert (folder / "metrics.csv").is_file() and (folder / "episodes.csv").is_file()
            assert any((folder / "tensorboard").glob("events.out.tfevents.*"))
            assert load_checkpoint(folder / CHECKPOINT_NAME)["finished"]
    summary = json.loads((out / "summary.json").read_text())
    assert [row["psi"] for row in summary["psi"]] == [0.0, [0.0, 0.1]]
    assert all(row["trials"] == 2 and len(row["final_option_usage"]) == 2 for row in summary["psi"])
    for figure in ("score.png", "score_std.png", "option_usage.png"):
        assert (out / figure).stat().st_size > 1000, figure

    capsys.readouterr()
    assert main(["evaluate", str(out), "--episodes", "2", "--quiet"]) == 0
    table = capsys.readouterr().out
    assert "psi-0_0.1/trial-1" in table and "0,0.1" in table
    record = json.loads((out / "evaluation.json").read_text())
    assert len(record["trials"]) == 4 and [row["psi"] for row in record["per_psi"]] == [0.0, [0.0, 0.1]]

    before = (out / "psi-0" / "trial-0" / "metrics.csv").read_text()
    assert (
        main(["train", "deep-safe-oc", "--resume", "--out", str(out), "--workers", "1"]) == 0
    )  # all finished
    assert (out / "psi-0" / "trial-0" / "metrics.csv").read_text() == before
    _one_line_error(
        capsys, ["train", "deep-safe-oc", "--psi", "0", "--out", str(out), *FLAGS]
    )  # would overwrite
    from safevar.report import _run_section

    section = _run_section(out)  # safevar report reads it with this algorithm (before Safe PPO's same layout)
    assert section is not None and section.algorithm == "deep-safe-oc" and len(section.points) == 2
    # ... with each trial's evaluation episodes from evaluation.json as the test rollouts (the risk table)
    returns = {row["trial"]: row["returns"] for row in record["trials"]}
    for (_, data), folder_name in zip(section.points, ("psi-0", "psi-0_0.1"), strict=True):
        np.testing.assert_array_equal(data.rollouts, [returns[f"{folder_name}/trial-{k}"] for k in (0, 1)])
    (out / "evaluation.json").rename(tmp_path / "moved.json")
    assert all(data.rollouts is None for _, data in _run_section(out).points)
    (out / "evaluation.json").write_text('{"trials": 3}')
    with pytest.raises(ValueError, match="not an evaluation file"):
        _run_section(out)


def test_cli_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "bad"
    assert "psi must be finite" in _one_line_error(
        capsys, ["train", "deep-safe-oc", "--psi", "-1", "--out", str(out), *FLAGS]
    )
    assert "one value per option" in _one_line_error(
        capsys, ["train", "deep-safe-oc", "--psi", "0,0,0.1", "--out", str(out), *FLAGS]
    )
    assert "options must be" in _one_line_error(
        capsys, ["train", "deep-safe-oc", "--out", str(out), *FLAGS, "--options", "0"]
    )
    assert "non-Box observation" in _one_line_error(
        capsys, ["train", "deep-safe-oc", "--out", str(out), *FLAGS, "--env", "safevar/FourRooms-v0"]
    )
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:  # argparse's own one-line error
        main(["train", "deep-safe-oc", "--psi", "a,b", "--out", str(out)])
    err = capsys.readouterr().err
    assert info.value.code == 2 and err.count("\n") == 1 and "comma-separated numbers" in err
    assert not out.exists()


# ------------------------------------------------------------------------------------------------ learning
@pytest.mark.slow
def test_cartpole_return_improves():
    config = Config(env="CartPole-v1", options=2, total_steps=20_480, num_envs=4, num_steps=128,
                    num_minibatches=4, update_epochs=4, learning_rate=1e-3, tensorboard=False, seed=3)  # fmt: skip
    result = train(config)
    first = result.episode_returns[:20].mean()
    assert result.final_score > 2 * first and result.final_score > 60, (first, result.final_score)
