"""Safe PPO's critics against the exact answer: trained with the agent's own update on a chain whose values and
return variances :mod:`safevar.exact` gives by linear solves, for both objectives, at the gammas and lambdas users run.

The chain is a one-row Four Rooms map walked by the fixed tabular policy "right" (slips send the agent astray,
two frozen cells pay Gaussian noise, a time limit truncates episodes), seen through one-hot observations, with a
Box action space whose action the env ignores: the Gaussian actor may learn what it likes, the policy the critics
evaluate stays frozen. So the process is a Markov reward process whose exact V(s) and the exact fixed point of the
variance critic, ``sigma(s) = E[delta^2 | s] + (gamma * variance_lambda)^2 E[sigma(S') | s]``
(:func:`safevar.exact.lambda_return_variance` on the one-action model), are known. Each tolerance is a few times
the measured error and well below the distance to the fixed point of a wrong target (computed in the test).
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")  # the deep extra; without it these tests are skipped, not broken

from safevar import exact  # noqa: E402 - after the importorskip
from safevar.deep.networks import ParameterBuffer  # noqa: E402
from safevar.deep.safe_ppo import Agent, Config, VarianceCritic, train  # noqa: E402
from safevar.envs.four_rooms import RIGHT, FourRoomsEnv  # noqa: E402
from safevar.envs.model import TabularModel  # noqa: E402

pytestmark = pytest.mark.deep

# Eight live cells, two of them frozen (noise std 2), the goal (reward 5) at the right end; with slip 0.3 the walk
# "right" takes 13.1 steps on average (exact), so the time limit of 12 truncates 48% of the episodes (the critics
# must bootstrap from the final observation there to reach the infinite-horizon values).
CHAIN = """
wwwwwwwwwww
wS  ff   Gw
wwwwwwwwwww
"""
CHAIN_KWARGS = {"layout": CHAIN, "slip": 0.3, "frozen_std": 2.0, "goal_reward": 5.0}
TIME_LIMIT = 12
CHAIN_ID = "safevar-test/ChainBox-v0"


class ChainBox(gym.Env):
    """The chain walked by the fixed policy "right", one-hot observations, a Box action that is ignored."""

    def __init__(self) -> None:
        self.inner = FourRoomsEnv(**CHAIN_KWARGS)
        self.n = self.inner.model.n_states
        self.observation_space = gym.spaces.Box(0.0, 1.0, (self.n,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def _obs(self, s: int) -> np.ndarray:
        out = np.zeros(self.n, np.float32)
        out[s] = 1.0
        return out

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        s, info = self.inner.reset(seed=seed)
        return self._obs(s), info

    def step(self, action):
        s, reward, terminated, truncated, info = self.inner.step(RIGHT)
        return self._obs(s), reward, terminated, truncated, info


if CHAIN_ID not in gym.registry:
    gym.register(CHAIN_ID, entry_point=ChainBox)

# 64 envs x 64 steps, 32 iterations of 4 epochs x 4 minibatches: about 5 s on one core. Observations and rewards
# are not normalised, so the critics live in the chain's own units and can be compared with the exact values.
CONFIG = Config(
    env=CHAIN_ID, total_steps=131_072, num_envs=64, num_steps=64, num_minibatches=4, update_epochs=4,
    max_episode_steps=TIME_LIMIT, learning_rate=3e-3, sigma_learning_rate=3e-3, norm_obs=False, norm_reward=False,
    tensorboard=False, seed=3,
)  # fmt: skip


def chain_process() -> TabularModel:
    """The chain under the policy "right" as a one-action model (rewards depend on the cells only)."""
    model = FourRoomsEnv(**CHAIN_KWARGS).model
    pick = slice(RIGHT, RIGHT + 1)
    return TabularModel(
        P=model.P[:, pick], reward_mean=model.reward_mean[:, pick], reward_var=model.reward_var[:, pick],
        terminal=model.terminal, start=model.start,
    )  # fmt: skip


def sigma_fixed_point(process: TabularModel, v: np.ndarray, gamma: float, discount_bar: float) -> np.ndarray:
    """``sigma = E[(R + gamma v(S') - v(S))^2 | s] + discount_bar E[sigma(S') | s]`` by a linear solve, for any
    ``v`` and discount (the right one and the wrong ones the test must tell apart)."""
    live = ~process.terminal
    P = process.P[:, 0] * live[None, :]
    P[~live] = 0.0
    delta = process.reward_mean[:, 0] + gamma * (v * live)[None, :] - v[:, None]
    local = np.einsum("st,st->s", process.P[:, 0], process.reward_var[:, 0] + delta**2) * live
    return np.linalg.solve(np.eye(process.n_states) - discount_bar * P, local) * live


def learned_critics(result, n_states: int) -> tuple[np.ndarray, np.ndarray]:
    """The trained value and variance critics on every state's one-hot observation."""
    generators = [torch.Generator().manual_seed(0)]
    agent, sigma = (
        Agent(generators, n_states, 1, CONFIG.hidden_size),
        VarianceCritic(generators, n_states, CONFIG.hidden_size),
    )
    for prefix, network in (("agent.", agent), ("sigma.", sigma)):
        state = {k[len(prefix) :]: t for k, t in result.parameters.items() if k.startswith(prefix)}
        ParameterBuffer(network).load_trial_state(0, state)
    with torch.no_grad():
        obs = torch.eye(n_states)[None]
        return agent.value(obs)[0].numpy().astype(float), sigma(obs)[0].numpy().astype(float)


def relative_rms(a: np.ndarray, b: np.ndarray) -> float:
    """``rms(a - b) / mean(|b|)``."""
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.mean(np.abs(b)))


@pytest.mark.parametrize(
    ("gamma", "variance_lambda"),
    [(0.99, 1.0), (0.95, 0.95)],
    ids=["defaults-gamma0.99-vlambda1", "gamma0.95-vlambda0.95"],
)
def test_value_and_variance_critics_reach_the_exact_fixed_points(gamma, variance_lambda):
    config = dataclasses.replace(CONFIG, gamma=gamma, variance_lambda=variance_lambda)  # GAE lambda 0.95
    process = chain_process()
    live = ~process.terminal
    ones = np.ones((process.n_states, 1))
    v = exact.evaluate(process, ones, gamma, visitation=False).v
    sigma = exact.lambda_return_variance(process, ones, gamma, variance_lambda)[:, 0]
    gamma_bar = (gamma * variance_lambda) ** 2
    np.testing.assert_allclose(sigma, sigma_fixed_point(process, v, gamma, gamma_bar), rtol=1e-9, atol=1e-12)
    value_learned, sigma_learned = (x[live] for x in learned_critics(train(config), process.n_states))
    # measured (seed 3): V within 2.2% of its largest value, sigma within 1.8% (vlambda 0.95) and 3.1% rms
    assert np.abs(value_learned - v[live]).max() < 0.06 * np.abs(v[live]).max(), (value_learned, v[live])
    assert relative_rms(sigma_learned, sigma[live]) < 0.12, (sigma_learned, sigma[live])
    assert np.abs(sigma_learned - sigma[live]).max() < 0.15 * sigma[live].max(), (sigma_learned, sigma[live])
    # the tolerance is one that wrong targets cannot meet: the variance critic regressed on the value returns,
    # or a discount of gamma (or gamma^2 where variance_lambda < 1) instead of gamma_bar
    assert relative_rms(v[live], sigma[live]) > 0.3
    wrong = {"gamma": gamma, "gamma^2": gamma**2} if variance_lambda < 1 else {}
    for name, discount in wrong.items():
        assert relative_rms(sigma_fixed_point(process, v, gamma, discount)[live], sigma[live]) > 0.3, name


def mvpi_process(process: TabularModel, mv_lambda: float) -> tuple[TabularModel, float]:
    """The chain with MVPI's augmented reward ``r - lam r^2 + 2 lam r y`` for the long-run ``y = E[R]`` per step.

    ``y``: the rollouts run on across episodes, so the mean reward of a rollout estimates the expected reward per
    step of the renewal process, ``E[episode reward] / E[episode length]`` over episodes cut at the time limit.
    For a Gaussian reward ``R ~ N(m, v)`` the augmented reward ``c R - lam R^2`` (``c = 1 + 2 lam y``) has mean
    ``c m - lam (m^2 + v)`` and variance ``c^2 v + lam^2 (4 m^2 v + 2 v^2) - 4 c lam m v``.
    """
    live = ~process.terminal
    P = process.P[:, 0] * live[None, :]
    P[~live] = 0.0
    reward = np.einsum("st,st->s", process.P[:, 0], process.reward_mean[:, 0]) * live
    at = process.start.copy()
    total_reward = total_steps = 0.0
    for _ in range(TIME_LIMIT):
        total_reward += at @ reward
        total_steps += at[live].sum()
        at = at @ P
    y = total_reward / total_steps
    m, var = process.reward_mean, process.reward_var
    c = 1.0 + 2.0 * mv_lambda * y
    augmented = dataclasses.replace(
        process,
        reward_mean=c * m - mv_lambda * (m**2 + var),
        reward_var=c**2 * var + mv_lambda**2 * (4 * m**2 * var + 2 * var**2) - 4 * c * mv_lambda * m * var,
    )
    return augmented, float(y)


def test_mvpi_critics_reach_the_exact_values_of_the_augmented_reward():
    mv_lambda = 0.1
    config = dataclasses.replace(CONFIG, gamma=0.95, objective="mvpi", mv_lambda=mv_lambda)
    process = chain_process()
    live = ~process.terminal
    ones = np.ones((process.n_states, 1))
    augmented, y = mvpi_process(process, mv_lambda)
    v = exact.evaluate(augmented, ones, config.gamma, visitation=False).v
    sigma = exact.lambda_return_variance(augmented, ones, config.gamma, 1.0)[:, 0]
    value_learned, sigma_learned = (x[live] for x in learned_critics(train(config), process.n_states))
    # measured (seed 3): V within 6% rms of its mean (5% of its largest value), sigma within 2% rms
    assert relative_rms(value_learned, v[live]) < 0.15, (value_learned, v[live])
    assert relative_rms(sigma_learned, sigma[live]) < 0.12, (sigma_learned, sigma[live])
    # MVPI's reward must reach the critics: the plain reward, or the risk term's sign flipped, is far out of reach
    # (y, each trial's own rollout mean, is checked exactly in test_mvpi.py)
    m, var = process.reward_mean, process.reward_var
    c = 1.0 + 2.0 * mv_lambda * y
    for name, wrong_mean in {"plain reward": m, "+lam r^2": c * m + mv_lambda * (m**2 + var)}.items():
        wrong = exact.evaluate(
            dataclasses.replace(process, reward_mean=wrong_mean), ones, 0.95, visitation=False
        )
        assert relative_rms(wrong.v[live], v[live]) > 0.5, name
