"""Where the options end on Four Rooms, per trial: the share of their expected terminations and of their expected
arrivals in the cells within one step of a hallway (exact, from the trial's final options as tables:
:func:`safevar.runs.deep_oc_four_rooms.hallway_figures`, the deep runs' own).

Options that end near hallways (the Option-Critic picture) end there more than they pass there: "ends" above
"passes". Reads a tabular Safe OC run folder (``safevar train safe-oc``: the tables in ``returns.npz``) or a deep
Safe OC run on Four Rooms (``safevar train deep-safe-oc --env safevar/FourRoomsOneHot-v0``: the figures in
``summary.json``), and prints one markdown row per trial and a line per psi.

    PYTHONPATH=src .venv/bin/python benchmarks/option_terminations.py RUN [RUN ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from safevar.config import psi_text
from safevar.envs import ENV_ID
from safevar.envs.four_rooms import FOUR_ROOMS_FROZEN, resolve_layout
from safevar.runs.deep_oc_four_rooms import hallway_figures
from safevar.runs.rundir import model_for, read_tabular_run


def tabular_rows(run: Path) -> list[tuple[str, int, float, float]]:
    """``(psi, trial, ends, passes)`` of a tabular Safe OC run, on the run's own map, slip and rewards (its
    ``config.json``), one row per trial of each psi."""
    found = read_tabular_run(run, "safe-oc")
    if found is None:
        raise ValueError(f"{run}: not a tabular Safe OC run (config.json of safe-oc and returns.npz)")
    record, configs, _, arrays = found
    if record["env"] != ENV_ID:
        raise ValueError(f"{run}: hallways are defined on {ENV_ID}, this run is on {record['env']}")
    model = model_for(record["env"], record["env_kwargs"])
    layout = resolve_layout(record["env_kwargs"].get("layout", FOUR_ROOMS_FROZEN))
    rows = []
    for i, config in enumerate(configs):
        for k in range(arrays["termination"].shape[1]):
            tables = {name: arrays[name][i, k] for name in ("intra_policy", "termination", "option_policy")}
            shares = hallway_figures(model, layout, tables)
            rows.append(
                (
                    psi_text(config["psi"]),
                    k,
                    shares["hallway_termination_share_pooled"],
                    shares["hallway_arrival_share_pooled"],
                )
            )
    return rows


def deep_rows(run: Path) -> list[tuple[str, int, float, float]]:
    """The same rows from a deep Safe OC run's summary.json."""
    rows = []
    for point in json.loads((run / "summary.json").read_text())["psi"]:
        if "hallway_termination_share_pooled_per_trial" not in point:
            continue
        ends = point["hallway_termination_share_pooled_per_trial"]
        passes = point["hallway_arrival_share_pooled_per_trial"]
        rows += [(psi_text(point["psi"]), k, e, p) for k, (e, p) in enumerate(zip(ends, passes, strict=True))]
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    args = parser.parse_args()
    print("| run | psi | trial | ends near hallways | passes near hallways | ends / passes |")
    print("|---|---|---|---|---|---|")
    summaries = []
    for run in args.runs:
        if not (run / "returns.npz").is_file() and not (run / "summary.json").is_file():
            parser.error(f"{run}: neither a tabular Safe OC run (returns.npz) nor a deep run (summary.json)")
        try:
            rows = tabular_rows(run) if (run / "returns.npz").exists() else deep_rows(run)
        except ValueError as error:
            parser.error(str(error))
        if not rows:
            parser.error(f"{run}: no hallway figures (not a Four Rooms run, or written before them)")
        for psi, k, ends, passes in rows:
            print(f"| {run.name} | {psi} | {k} | {ends:.3f} | {passes:.3f} | {ends / passes:.2f} |")
        for psi in dict.fromkeys(r[0] for r in rows):
            ratios = [r[2] / r[3] for r in rows if r[0] == psi]
            above = sum(ratio > 1 for ratio in ratios)
            summaries.append(
                f"{run.name}, psi {psi}: ends / passes {np.mean(ratios):.2f} (mean of {len(ratios)} trials; "
                f"{above} above 1)"
            )
    print("\n".join(["", *summaries]))


if __name__ == "__main__":
    main()
