"""Steps per second of safevar's Safe PPO on HalfCheetah, optionally side by side with CleanRL's PPO.

    .venv/bin/python benchmarks/bench_ppo.py                       # ours only
    .venv/bin/python benchmarks/bench_ppo.py --cleanrl /tmp/cleanrl_ppo_continuous_action.py \\
        --cleanrl-python /tmp/cleanrl-venv/bin/python              # and CleanRL, in its own environment

Both rates are measured the way CleanRL prints its ``SPS``: environment steps divided by the wall-clock time
of the training loop (environment creation and imports excluded), the whole loop included (rollout and
update). CleanRL runs with its defaults (1 env x 2048 steps, 10 epochs of 32 minibatches, torch's default
thread count) on HalfCheetah-v4, which it needs (Gymnasium 0.29); ours runs HalfCheetah-v5, which has the
same dynamics and costs the same to step. Run it on an otherwise idle machine: the numbers are only
comparable within one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import subprocess
import sys
import time

import numpy as np


def ours(total_steps: int, **changes) -> tuple[float, str]:
    from safevar.deep.safe_ppo import Config, train

    config = dataclasses.replace(
        Config(env="HalfCheetah-v5", total_steps=total_steps, tensorboard=False), **changes
    )
    result = train(config)
    loop_seconds = np.sum(config.batch_size / result.metrics["steps_per_second"])
    label = f"{config.num_envs} env x {config.num_steps}, psi {config.psi:g}, {config.torch_threads} thread"
    return float(result.metrics["global_step"][-1] / loop_seconds), label


def cleanrl(script: str, python: str, total_steps: int) -> float:
    command = [
        python,
        script,
        "--env-id",
        "HalfCheetah-v4",
        "--total-timesteps",
        str(total_steps),
        "--no-cuda",
    ]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    output = subprocess.run(command, capture_output=True, text=True, env=env, cwd="/tmp", check=True).stdout
    rates = re.findall(r"SPS: (\d+)", output)
    if not rates:
        raise RuntimeError(f"no SPS line in CleanRL's output:\n{output[-2000:]}")
    return float(rates[-1])  # cumulative over the whole loop


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_960, help="environment steps per measurement")
    parser.add_argument("--cleanrl", help="path to CleanRL's ppo_continuous_action.py (not shipped here)")
    parser.add_argument("--cleanrl-python", default=sys.executable, help="the Python that has CleanRL's deps")
    args = parser.parse_args()

    ours(2048, num_envs=1, num_steps=2048, update_epochs=1)  # warm up: imports and first-call costs
    rows: list[tuple[str, str, float]] = []
    start = time.perf_counter()
    if args.cleanrl:
        rate = cleanrl(args.cleanrl, args.cleanrl_python, args.steps)
        rows.append(("CleanRL ppo_continuous_action", "defaults: 1 env x 2048, torch default", rate))
    for name, changes in [
        ("safevar Safe PPO (default)", {"psi": 0.15}),
        ("safevar Safe PPO (default)", {"psi": 0.0}),
        ("safevar Safe PPO, CleanRL layout", {"psi": 0.15, "num_envs": 1, "num_steps": 2048}),
    ]:
        rate, label = ours(args.steps, **changes)
        rows.append((name, label, rate))
    base = rows[0][2] if args.cleanrl else None
    elapsed = time.perf_counter() - start
    print(f"HalfCheetah, {args.steps} steps per measurement, {os.cpu_count()} cores, {elapsed:.0f} s")
    print(f"| {'implementation':<34} | {'layout':<38} | {'steps/s':>8} | {'vs CleanRL':>10} |")
    print(f"|{'-' * 36}|{'-' * 40}|{'-' * 10}|{'-' * 12}|")
    for name, label, rate in rows:
        ratio = f"{rate / base:.2f}x" if base else "-"
        print(f"| {name:<34} | {label:<38} | {rate:>8.0f} | {ratio:>10} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
