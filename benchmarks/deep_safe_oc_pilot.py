"""Pilot: deep Safe OC beside Safe PPO on one environment and budget, in one run (same machine, same load).

    PYTHONPATH=src python benchmarks/deep_safe_oc_pilot.py --env HalfCheetah-v5 --steps 100000 --trials 2

Each agent trains its trials of every psi as one batch (``train_batch``), one agent after the other. Prints the
final score (mean return of the last 100 training episodes; mean and sample std across trials) and the throughput
(environment steps summed over the batch's trials, per wall-clock second), and for deep Safe OC the option usage
and mean option duration of the last iteration. A pilot, not a result: the budget is far below the paper's 1M steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--steps", type=int, default=100_000, help="steps per trial")
    parser.add_argument("--trials", type=int, default=2, help="trials (seeds) per psi")
    parser.add_argument("--options", type=int, default=2)
    parser.add_argument("--psi", type=float, nargs="+", default=[0.0, 0.1])
    args = parser.parse_args()

    from safevar.deep import safe_oc, safe_ppo

    rows = []
    for name, module, extra in (
        ("safe-ppo", safe_ppo, {}),
        ("deep-safe-oc", safe_oc, {"options": args.options}),
    ):
        base = module.Config(env=args.env, total_steps=args.steps, tensorboard=False, **extra)
        configs = [
            dataclasses.replace(base, psi=p, seed=base.seed + k) for p in args.psi for k in range(args.trials)
        ]
        start = time.perf_counter()
        results = module.train_batch(configs)
        seconds = time.perf_counter() - start
        steps = sum(int(r.metrics["global_step"][-1]) for r in results)
        for p in args.psi:
            mine = [r for r in results if r.config.psi == p]
            scores = np.array([r.final_score for r in mine])
            usage = ""
            if name == "deep-safe-oc":
                shares = np.mean(
                    [[r.metrics[f"usage_option_{w}"][-1] for w in range(args.options)] for r in mine], 0
                )
                duration = np.mean([r.metrics["mean_option_duration"][-1] for r in mine])
                usage = f"usage {' '.join(f'{u:.2f}' for u in shares)}, duration {duration:.1f}"
            std = scores.std(ddof=1) if scores.size > 1 else float("nan")
            rows.append((name, p, len(mine), scores.mean(), std, steps / seconds, usage))
        print(f"{name}: {steps} steps in {seconds:.0f} s", flush=True)
    print(
        f"\n{'agent':<13} {'psi':>5} {'trials':>6} {'score':>9} {'std':>8} {'steps/s (batch)':>16}  options"
    )
    for name, p, n, mean, std, rate, usage in rows:
        print(f"{name:<13} {p:>5g} {n:>6d} {mean:>9.1f} {std:>8.1f} {rate:>16.0f}  {usage}")


if __name__ == "__main__":
    main()
