"""Transitions per second of the tabular Safe Option-Critic: compiled kernel (all trials in parallel threads) vs the
plain-Python reference, measured side by side in one run on Four Rooms. Not a test.

    .venv/bin/python benchmarks/bench_safe_oc.py [--trials 100] [--episodes 500]
"""

from __future__ import annotations

import argparse

import numba

from safevar.tabular import safe_oc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--psi", type=float, default=0.01)
    parser.add_argument("--reference-episodes", type=int, default=5)
    args = parser.parse_args()
    safe_oc.train(safe_oc.Config(trials=2, episodes=2, psi=args.psi))  # compile (or load the cache) first
    fast = safe_oc.train(safe_oc.Config(trials=args.trials, episodes=args.episodes, psi=args.psi))
    ref = safe_oc.train_reference(safe_oc.Config(trials=1, episodes=args.reference_episodes, psi=args.psi))
    rows = [
        ("kernel", args.trials, args.episodes, int(fast.steps.sum()), fast.seconds),
        ("reference", 1, args.reference_episodes, int(ref.steps.sum()), ref.seconds),
    ]
    rate = {name: steps / seconds for name, _, _, steps, seconds in rows}
    print(f"Safe Option-Critic, Four Rooms, psi={args.psi:g}, {numba.get_num_threads()} threads")
    print(
        f"{'implementation':<15} {'trials':>6} {'episodes':>8} {'transitions':>12} {'seconds':>8} {'transitions/s':>14}"
    )
    for name, trials, episodes, steps, seconds in rows:
        print(f"{name:<15} {trials:>6} {episodes:>8} {steps:>12} {seconds:>8.3f} {rate[name]:>14,.0f}")
    print(
        f"ratio kernel / reference: {rate['kernel'] / rate['reference']:,.0f}x  (target: >= 4,000,000 transitions/s)"
    )


if __name__ == "__main__":
    main()
