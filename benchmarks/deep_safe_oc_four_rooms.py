"""Pilot: deep Safe OC on the paper's Four Rooms seen as one-hot vectors or pixels, its options evaluated exactly.

    PYTHONPATH=src python benchmarks/deep_safe_oc_four_rooms.py --steps 120000 --trials 2 --psi 0 0.5
    PYTHONPATH=src python benchmarks/deep_safe_oc_four_rooms.py --obs pixels --steps 30000 --psi 0 0.5

The env is ``safevar/FourRoomsOneHot-v0`` (``--obs onehot``: one vector per tabular state, the mlp torso) or
``safevar/FourRoomsPixels-v0`` (``--obs pixels``: ``[3, 13, 13]`` images of walls, agent and goal; the torso
``auto`` picks, MinAtar's small CNN, on raw pixels); every observation is the image of one tabular state
(:func:`safevar.envs.four_rooms.observations_of_states`), so each
trial's final options are tables over the model's states (:func:`safevar.deep.safe_oc.tabular_options`): the exact
mean and std of the discounted return from the start distribution (:mod:`safevar.exact` on the option model) and the
exact frozen-visit fraction (expected steps in frozen cells over expected steps per episode, no time limit,
:func:`safevar.tabular.safe_oc.cell_visits`), as ``safevar train deep-safe-oc`` evaluates them on Four Rooms
(:mod:`safevar.runs.deep_oc_four_rooms`, whose functions this script calls). Rewards are scaled by
``--reward-scale`` (default 0.02: the goal pays 1) without return normalisation, so psi here is the tabular agent's
psi divided by the reward scale (0.5 here is the tabular default 0.01). A pilot, not a result.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import gymnasium as gym


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=120_000, help="steps per trial")
    parser.add_argument("--trials", type=int, default=2, help="trials (seeds) per psi")
    parser.add_argument("--options", type=int, default=4)
    parser.add_argument("--psi", type=float, nargs="+", default=[0.0, 0.5])
    parser.add_argument("--reward-scale", type=float, default=0.02)
    parser.add_argument("--obs", choices=("onehot", "pixels"), default="onehot", help="what the agent sees")
    parser.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = parser.parse_args()

    from safevar.deep import safe_oc
    from safevar.envs import OBS_MODE_IDS
    from safevar.envs.four_rooms import observation_space_of
    from safevar.io import write_json
    from safevar.runs.deep_oc_four_rooms import exact_figures, four_rooms_env, options_of

    base = safe_oc.Config(
        env=OBS_MODE_IDS[args.obs], options=args.options, total_steps=args.steps, num_envs=8, num_steps=128, num_minibatches=8,
        update_epochs=4, norm_obs=False, norm_reward=False, reward_scale=args.reward_scale, ent_coef=0.01,
        tensorboard=False,
    )  # fmt: skip
    configs = [
        dataclasses.replace(base, psi=p, seed=base.seed + k) for p in args.psi for k in range(args.trials)
    ]
    start = time.perf_counter()
    results = safe_oc.train_batch(configs)
    seconds = time.perf_counter() - start
    rooms = four_rooms_env(base.env)  # the env's tabular model and what the agent sees of each state
    obs_shape = observation_space_of(rooms.model, rooms.obs_mode).shape
    print(f"{len(configs)} trials x {args.steps} steps in {seconds:.0f} s: "
          f"{len(configs) * args.steps / seconds:.0f} steps/s summed over the batch")  # fmt: skip
    print(
        f"{'psi':>5} {'seed':>4} {'score':>7} {'ep len':>7} {'exact mean':>10} {'exact std':>9} {'frozen':>7}  usage"
    )
    rows = []
    for config, result in zip(configs, results, strict=True):
        nets = safe_oc.Networks(config, [0], obs_shape, gym.spaces.Discrete(4))
        nets.load_trial_state(0, {n: {k.split(".", 1)[1]: v for k, v in result.parameters.items()
                                      if k.startswith(n + ".")} for n in nets.names})  # fmt: skip
        ret = exact_figures(rooms.model, options_of(nets, rooms), config.gamma)  # no obs normalisation here
        usage = " ".join(f"{result.metrics[f'usage_option_{w}'][-1]:.2f}" for w in range(config.options))
        length = result.episode_lengths[-100:].mean()
        print(f"{config.psi:>5g} {config.seed:>4d} {result.final_score:>7.1f} {length:>7.1f} {ret['mean']:>10.2f} "
              f"{ret['std']:>9.2f} {ret['frozen_fraction']:>7.3f}  {usage}")  # fmt: skip
        rows.append({
            "psi": config.psi, "seed": config.seed, "score": result.final_score, "episode_length": float(length),
            "exact_mean": ret["mean"], "exact_std": ret["std"], "frozen_fraction": ret["frozen_fraction"],
            "usage": [float(result.metrics[f"usage_option_{w}"][-1]) for w in range(config.options)],
        })  # fmt: skip
    if args.json is not None:
        write_json(args.json, {
            "obs": args.obs, "env": base.env, "torso": safe_oc.torso_kind(base, obs_shape),
            "steps_per_trial": args.steps, "trials": args.trials, "seconds": seconds,
            "steps_per_second_summed": len(configs) * args.steps / seconds, "config": dataclasses.asdict(base),
            "trials_table": rows,
        })  # fmt: skip


if __name__ == "__main__":
    main()
