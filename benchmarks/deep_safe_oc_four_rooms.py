"""Pilot: deep Safe OC on the paper's Four Rooms seen as one-hot vectors, its learned options evaluated exactly.

    PYTHONPATH=src python benchmarks/deep_safe_oc_four_rooms.py --steps 120000 --trials 2 --psi 0 0.5

The env is ``safevar/FourRooms-v0`` wrapped here to one-hot observations (one vector per tabular state), so each
trial's final options are tables over the model's states (:func:`safevar.deep.safe_oc.tabular_options`): the exact
mean and std of the discounted return from the start distribution (:mod:`safevar.exact` on the option model) and the
exact frozen-visit fraction (expected steps in frozen cells over expected steps per episode, no time limit,
:func:`safevar.tabular.safe_oc.cell_visits`). Rewards are scaled by ``--reward-scale`` (default 0.02: the goal pays
1) without return normalisation, so psi here is the tabular agent's psi divided by the reward scale (0.5 here is the
tabular default 0.01). A pilot, not a result.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import gymnasium as gym
import numpy as np

ENV_ID = "safevar-bench/FourRoomsOneHot-v0"


class OneHot(gym.ObservationWrapper):
    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.n = int(env.observation_space.n)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (self.n,), np.float32)

    def observation(self, observation):
        out = np.zeros(self.n, np.float32)
        out[int(observation)] = 1.0
        return out


def make_one_hot_four_rooms() -> gym.Env:
    from safevar.envs.four_rooms import FourRoomsEnv

    return OneHot(FourRoomsEnv())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=120_000, help="steps per trial")
    parser.add_argument("--trials", type=int, default=2, help="trials (seeds) per psi")
    parser.add_argument("--options", type=int, default=4)
    parser.add_argument("--psi", type=float, nargs="+", default=[0.0, 0.5])
    parser.add_argument("--reward-scale", type=float, default=0.02)
    args = parser.parse_args()

    from safevar import exact
    from safevar.deep import safe_oc
    from safevar.envs.four_rooms import FourRoomsEnv
    from safevar.tabular import option_model
    from safevar.tabular.safe_oc import cell_visits

    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point=make_one_hot_four_rooms, max_episode_steps=500)
    base = safe_oc.Config(
        env=ENV_ID, options=args.options, total_steps=args.steps, num_envs=8, num_steps=128, num_minibatches=8,
        update_epochs=4, norm_obs=False, norm_reward=False, reward_scale=args.reward_scale, ent_coef=0.01,
        tensorboard=False,
    )  # fmt: skip
    configs = [
        dataclasses.replace(base, psi=p, seed=base.seed + k) for p in args.psi for k in range(args.trials)
    ]
    start = time.perf_counter()
    results = safe_oc.train_batch(configs)
    seconds = time.perf_counter() - start
    model = FourRoomsEnv().model
    S = model.n_states
    print(f"{len(configs)} trials x {args.steps} steps in {seconds:.0f} s: "
          f"{len(configs) * args.steps / seconds:.0f} steps/s summed over the batch")  # fmt: skip
    print(
        f"{'psi':>5} {'seed':>4} {'score':>7} {'ep len':>7} {'exact mean':>10} {'exact std':>9} {'frozen':>7}  usage"
    )
    for config, result in zip(configs, results, strict=True):
        nets = safe_oc.Networks(config, [0], (S,), gym.spaces.Discrete(4))
        nets.load_trial_state(0, {n: {k.split(".", 1)[1]: v for k, v in result.parameters.items()
                                      if k.startswith(n + ".")} for n in nets.names})  # fmt: skip
        t = safe_oc.tabular_options(nets, np.eye(S))
        pi, beta, mu = t["intra_policy"], t["termination"], t["option_policy"]
        aug = option_model.option_model(model, beta, mu)
        ret = exact.start_return(aug, option_model.flat_policy(pi), config.gamma)
        visits, _ = cell_visits(model, pi, beta, mu)
        frozen = visits[model.frozen].sum() / visits.sum()
        usage = " ".join(f"{result.metrics[f'usage_option_{w}'][-1]:.2f}" for w in range(config.options))
        length = result.episode_lengths[-100:].mean()
        print(f"{config.psi:>5g} {config.seed:>4d} {result.final_score:>7.1f} {length:>7.1f} {ret.mean:>10.2f} "
              f"{ret.std:>9.2f} {frozen:>7.3f}  {usage}")  # fmt: skip


if __name__ == "__main__":
    main()
