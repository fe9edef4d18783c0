"""Transitions per second of the tabular Safe Actor-Critic: the compiled batched kernel against the plain reference.

Run: ``.venv/bin/python benchmarks/bench_tabular.py`` (or ``make bench``). Both are measured in this one run, on the
same machine and settings, and the table gives their ratio. The fast kernel runs the whole Fig. 1 batch (50 trials x
2000 episodes per psi); the reference, which is pure Python, runs a shorter batch of the same config, and its
speed is measured in transitions per second all the same.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numba

import safevar  # noqa: F401
from safevar.tabular import safe_ac


def measure(config: safe_ac.Config, reference: bool = False) -> tuple[int, float]:
    started = time.perf_counter()
    result = (safe_ac.train_reference if reference else safe_ac.train)(config)
    return int(result.steps.sum()), time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--reference-episodes", type=int, default=30, help="episodes per trial of the reference run"
    )
    parser.add_argument("--repeats", type=int, default=3, help="fast-kernel repeats (the best is reported)")
    args = parser.parse_args()
    safe_ac.train(safe_ac.Config(trials=2, episodes=2))  # compile (or load the cache) outside the timing
    safe_ac.train(safe_ac.Config(trials=2, episodes=2, variance="indirect"))
    rows = []
    for variance in ("direct", "indirect"):
        for traces in (True, False):
            for psi in (0.0, 0.1):
                config = safe_ac.Config(psi=psi, variance=variance, traces=traces)
                fast = [measure(config) for _ in range(args.repeats)]
                steps, seconds = max(fast, key=lambda r: r[0] / r[1])
                ref_config = dataclasses.replace(config, trials=2, episodes=args.reference_episodes)
                ref_steps, ref_seconds = measure(ref_config, reference=True)
                rows.append((variance, traces, psi, steps, seconds, steps / seconds, ref_steps / ref_seconds))
    print(f"numba {numba.__version__}, {numba.config.NUMBA_NUM_THREADS} threads")
    print(f"{'variance':>9} {'traces':>6} {'psi':>4} {'transitions':>12} {'s':>6} {'fast M/s':>9} "
          f"{'ref k/s':>8} {'ratio':>7}")  # fmt: skip
    for variance, traces, psi, steps, seconds, fast_rate, ref_rate in rows:
        print(
            f"{variance:>9} {traces!s:>6} {psi:>4g} {steps:>12,d} {seconds:>6.2f} {fast_rate / 1e6:>9.2f} "
            f"{ref_rate / 1e3:>8.1f} {fast_rate / ref_rate:>7.0f}"
        )


if __name__ == "__main__":
    main()
