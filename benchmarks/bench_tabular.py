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
import numpy as np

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
    parser.add_argument(
        "--repeats", type=int, default=5, help="fast-kernel repeats (median, min and max reported)"
    )
    args = parser.parse_args()
    safe_ac.train(safe_ac.Config(trials=2, episodes=2))  # compile (or load the cache) outside the timing
    safe_ac.train(safe_ac.Config(trials=2, episodes=2, variance="indirect"))
    rows = []
    for variance in ("direct", "indirect"):
        for traces in (True, False):
            for psi in (0.0, 0.1):
                config = safe_ac.Config(psi=psi, variance=variance, traces=traces)
                fast = [measure(config) for _ in range(args.repeats)]
                steps = fast[0][0]  # the same in every repeat: same config and seed
                fast_rates = sorted(n / s for n, s in fast)
                ref_config = dataclasses.replace(config, trials=2, episodes=args.reference_episodes)
                ref_steps, ref_seconds = measure(ref_config, reference=True)
                rows.append((variance, traces, psi, steps, fast_rates, ref_steps / ref_seconds))
    print(f"numba {numba.__version__}, {numba.config.NUMBA_NUM_THREADS} threads")
    print(f"fast kernel: median (min-max) of {args.repeats} runs of the whole batch; reference: one run")
    print(f"{'variance':>9} {'traces':>6} {'psi':>4} {'transitions':>12} {'fast M/s':>9} {'min-max':>11} "
          f"{'ref k/s':>8} {'ratio':>7}")  # fmt: skip
    for variance, traces, psi, steps, fast_rates, ref_rate in rows:
        median = float(np.median(fast_rates))
        print(
            f"{variance:>9} {traces!s:>6} {psi:>4g} {steps:>12,d} {median / 1e6:>9.2f} "
            f"{fast_rates[0] / 1e6:>5.1f}-{fast_rates[-1] / 1e6:<5.1f} {ref_rate / 1e3:>8.1f} {median / ref_rate:>7.0f}"
        )


if __name__ == "__main__":
    main()
