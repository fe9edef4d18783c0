"""Share of fast-gait trials (score > 3,000) per psi at 1M, 2M, 3M, 4M steps, from the exported metrics.csv."""

import csv
import sys
from pathlib import Path

import numpy as np

root = Path(sys.argv[1])
for psi_dir in sorted(root.glob("psi-*")):
    rows = []
    for trial in sorted(psi_dir.glob("trial-*"), key=lambda p: int(p.name.split("-")[1])):
        r = list(csv.DictReader(open(trial / "metrics.csv")))
        steps = np.array([float(x["global_step"]) for x in r])
        score = np.array([float(x["score"]) for x in r])
        rows.append([score[min(np.searchsorted(steps, m * 1_000_000), len(score) - 1)] for m in (1, 2, 3, 4)])
    a = np.array(rows)
    print(
        psi_dir.name,
        "trials",
        len(a),
        "| fast (>3000) at 1M/2M/3M/4M:",
        [int((a[:, j] > 3000).sum()) for j in range(4)],
        "| mean",
        [round(float(a[:, j].mean())) for j in range(4)],
        "| std",
        [round(float(a[:, j].std(ddof=1))) for j in range(4)],
    )
    print("   per trial at 4M:", [round(x) for x in a[:, 3]])
