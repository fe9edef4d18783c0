"""How often a mean of n trials clears a score bar, for runs whose final scores are already on disk.

HalfCheetah-v5's final scores at 1M steps are bimodal (a slow gait at ~1,500-1,900, a fast one at ~3,300-4,900),
so whether a 10-trial mean clears a bar such as issue 25's 2,210 depends mostly on how many trials find the fast
gait. For each run's ``summary.json`` (any ``safevar`` summary with ``psi[*].final_scores``) this prints the trials,
the mean, the fast trials (score > ``--fast``) and :func:`safevar.analysis.stats.chance_mean_reaches`: the chance that
``--n`` new trials drawn from that run's own scores reach the bar.

    PYTHONPATH=src .venv/bin/python benchmarks/score_bar_chance.py --bar 2210 --n 10 \\
        benchmarks/figures/fig3/halfcheetah/summary.json benchmarks/results/deep_safe_oc/*/summary.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from safevar.analysis.stats import chance_mean_reaches


def rows(path: Path, bar: float, n: int, fast: float) -> list[str]:
    try:
        points = json.loads(path.read_text())["psi"]
        found = [(p["psi"], np.asarray(p["final_scores"], dtype=float)) for p in points]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise SystemExit(f"{path}: not a summary with psi[*].final_scores ({error})") from None
    run = "/".join(path.parts[-3:-1])
    out = []
    for psi, scores in found:
        try:
            chance = chance_mean_reaches(scores, bar, n)
        except ValueError as error:
            raise SystemExit(f"{path}: psi {psi}: {error}") from None
        out.append(
            f"| {run} | {psi:g} | {scores.size} | {scores.mean():,.0f} | {np.median(scores):,.0f} "
            f"| {int((scores > fast).sum())} | {chance:.2f} |"
        )
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("summaries", nargs="+", type=Path, help="summary.json files")
    parser.add_argument("--bar", type=float, default=2210.0, help="the score bar (default: 2210)")
    parser.add_argument(
        "--n", type=int, default=10, help="trials in the mean that must reach it (default: 10)"
    )
    parser.add_argument("--fast", type=float, default=3000.0, help="a score above this counts as fast")
    args = parser.parse_args()
    if args.n < 1:
        raise SystemExit(f"--n must be >= 1, got {args.n}")
    if not np.isfinite(args.bar):
        raise SystemExit(f"--bar must be a finite number, got {args.bar}")
    table = [line for path in args.summaries for line in rows(path, args.bar, args.n, args.fast)]
    print(
        f"| run | psi | trials | mean | median | trials > {args.fast:,.0f} | P(mean of {args.n} >= {args.bar:,.0f}) |"
    )
    print("|---|---|---|---|---|---|---|")
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
