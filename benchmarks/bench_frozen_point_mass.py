"""Steps per second of ``safevar/FrozenPointMass-v0``, raw and in the vector layout Safe PPO uses.

    .venv/bin/python benchmarks/bench_frozen_point_mass.py [--steps 100000] [--num-envs 8] [--repeats 3]

Three measurements, interleaved ``--repeats`` times so that a shared machine's drift hits all of them alike, each
with uniformly random actions (drawn before the clock starts) and the default map:

* **raw**: ``FrozenPointMassEnv.step`` on the unwrapped env (reset by hand when an episode ends);
* **make**: the env from ``gymnasium.make`` (time limit, order enforcing, the passive checker off as in Safe PPO);
* **vector**: a ``SyncVectorEnv`` of ``--num-envs`` copies with same-step autoreset and safevar's snapshot wrapper
  (``safevar.deep.envs.make_vector_env``), steps summed over its envs.

The table gives the median of the repeats and each rate's ratio to the raw one.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import safevar  # noqa: F401 - registers the environment
from safevar.envs import POINT_MASS_ENV_ID, FrozenPointMassEnv


def raw(steps: int) -> float:
    env = FrozenPointMassEnv()
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 2)).astype(np.float32)
    limit = 100
    t, start = 0, time.perf_counter()
    for a in actions:
        _, _, terminated, _, _ = env.step(a)
        t += 1
        if terminated or t == limit:
            env.reset()
            t = 0
    return steps / (time.perf_counter() - start)


def made(steps: int) -> float:
    env = gym.make(POINT_MASS_ENV_ID, disable_env_checker=True)
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 2)).astype(np.float32)
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def vector(steps: int, num_envs: int) -> float:
    from safevar.deep.envs import make_vector_env

    envs = make_vector_env(POINT_MASS_ENV_ID, num_envs)
    envs.reset(seed=0)
    n = max(1, steps // num_envs)
    actions = np.random.default_rng(0).uniform(-1, 1, (n, num_envs, 2)).astype(np.float32)
    start = time.perf_counter()
    for a in actions:
        envs.step(a)
    rate = n * num_envs / (time.perf_counter() - start)
    envs.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    rates: dict[str, list[float]] = {"raw": [], "make": [], f"vector x{args.num_envs}": []}
    for _ in range(args.repeats):
        rates["raw"].append(raw(args.steps))
        rates["make"].append(made(args.steps))
        rates[f"vector x{args.num_envs}"].append(vector(args.steps, args.num_envs))
    base = statistics.median(rates["raw"])
    print(f"{'layout':<12} {'steps/s':>10} {'vs raw':>7}   ({args.steps} steps, median of {args.repeats})")
    for name, values in rates.items():
        rate = statistics.median(values)
        print(f"{name:<12} {rate:>10,.0f} {rate / base:>7.2f}")


if __name__ == "__main__":
    main()
