"""Where the options end on Four Rooms, per trial: the share of their expected terminations and of their expected
arrivals in the cells within one step of a hallway (exact, from the trial's final options as tables:
:func:`safevar.runs.deep_oc_four_rooms.hallway_figures`, the deep runs' own), and the termination map itself: each
option's mean beta there against its mean beta elsewhere.

Options that end near hallways (the Option-Critic picture) end there more than they pass there: "ends" above
"passes", and a beta ratio above 1. Reads a tabular Safe OC run folder (``safevar train safe-oc``: the tables in
``returns.npz``, on the run's own map, slip and rewards) or a deep Safe OC run on Four Rooms (``safevar train
deep-safe-oc --env safevar/FourRoomsOneHot-v0``: the figures in ``summary.json``; the beta ratio in runs written
since 2026-12-25), and prints one markdown row per trial and lines per psi.

    PYTHONPATH=src .venv/bin/python benchmarks/option_terminations.py RUN [RUN ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from safevar.config import psi_text
from safevar.envs import ENV_ID
from safevar.envs.four_rooms import FOUR_ROOMS_FROZEN, resolve_layout
from safevar.envs.model import TabularModel
from safevar.runs.deep_oc_four_rooms import hallway_figures
from safevar.runs.rundir import model_for, read_tabular_run


class Row(NamedTuple):
    psi: str
    trial: int
    ends: float  # share of the expected terminations near hallways, pooled over the options
    passes: float  # share of the expected arrivals there
    # per option: mean beta near hallways / mean beta elsewhere (None: not recorded)
    beta_ratio: list[float] | None


def read_four_rooms_run(run: Path) -> tuple[list[dict], dict[str, np.ndarray], TabularModel, str]:
    """A tabular Safe OC run on Four Rooms: its per-psi configs, its arrays (``returns.npz``), the model of its own
    map, slip and rewards (its ``config.json``) and its map; a ValueError for another run or env."""
    found = read_tabular_run(run, "safe-oc")
    if found is None:
        raise ValueError(f"{run}: not a tabular Safe OC run (config.json of safe-oc and returns.npz)")
    record, configs, _, arrays = found
    if record["env"] != ENV_ID:
        raise ValueError(f"{run}: hallways are defined on {ENV_ID}, this run is on {record['env']}")
    model = model_for(record["env"], record["env_kwargs"])
    return configs, arrays, model, resolve_layout(record["env_kwargs"].get("layout", FOUR_ROOMS_FROZEN))


def tabular_rows(run: Path) -> tuple[list[Row], dict[str, float]]:
    """The rows of a tabular Safe OC run, on the run's own map, slip and rewards (its ``config.json``), one per trial
    of each psi; and per psi the steps between changes of the active option over each trial's last 100 episodes."""
    configs, arrays, model, layout = read_four_rooms_run(run)
    rows, durations = [], {}
    for i, config in enumerate(configs):
        lengths = arrays["episode_lengths"][i, :, -100:]
        switches = arrays["option_switches"][i, :, -100:].sum()
        durations[psi_text(config["psi"])] = lengths.sum() / (switches + lengths.size)
        for k in range(arrays["termination"].shape[1]):
            tables = {name: arrays[name][i, k] for name in ("intra_policy", "termination", "option_policy")}
            shares = hallway_figures(model, layout, tables)
            rows.append(
                Row(
                    psi_text(config["psi"]),
                    k,
                    shares["hallway_termination_share_pooled"],
                    shares["hallway_arrival_share_pooled"],
                    shares["hallway_beta_ratio"].tolist(),
                )
            )
    return rows, durations


def deep_rows(run: Path) -> list[Row]:
    """The same rows from a deep Safe OC run's summary.json."""
    rows = []
    for point in json.loads((run / "summary.json").read_text())["psi"]:
        if "hallway_termination_share_pooled_per_trial" not in point:
            continue
        ends = point["hallway_termination_share_pooled_per_trial"]
        passes = point["hallway_arrival_share_pooled_per_trial"]
        betas = point.get("hallway_beta_ratio_per_trial", [None] * len(ends))
        for k, (e, p, b) in enumerate(zip(ends, passes, betas, strict=True)):
            rows.append(Row(psi_text(point["psi"]), k, e, p, b))
    return rows


def psi_lines(name: str, rows: list[Row], durations: dict[str, float]) -> list[str]:
    """One line per psi: the mean of ends / passes over the trials, and (where recorded) the beta ratio over the
    trials' options and the steps between option changes."""
    lines = []
    for psi in dict.fromkeys(r.psi for r in rows):
        point = [r for r in rows if r.psi == psi]
        ratios = [r.ends / r.passes for r in point]
        line = (
            f"{name}, psi {psi}: ends / passes {np.mean(ratios):.2f} (mean of {len(ratios)} trials; "
            f"{sum(ratio > 1 for ratio in ratios)} above 1)"
        )
        if all(r.beta_ratio is not None for r in point):
            betas = np.array([r.beta_ratio for r in point])  # trials, options
            line += (
                f"; beta near hallways / elsewhere {betas.mean():.2f} (mean of {betas.size} trial-options, "
                f"{int((betas > 1).sum())} above 1; {int((betas.mean(axis=1) > 1).sum())} of {len(point)} trials "
                "above 1 on their options' mean)"
            )
        if psi in durations:
            line += f"; {durations[psi]:.1f} steps between changes of the active option (last 100 episodes)"
        lines.append(line)
    return lines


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
            rows, durations = tabular_rows(run) if (run / "returns.npz").exists() else (deep_rows(run), {})
        except ValueError as error:
            parser.error(str(error))
        if not rows:
            parser.error(f"{run}: no hallway figures (not a Four Rooms run, or written before them)")
        for r in rows:
            print(
                f"| {run.name} | {r.psi} | {r.trial} | {r.ends:.3f} | {r.passes:.3f} | {r.ends / r.passes:.2f} |"
            )
        summaries += psi_lines(run.name, rows, durations)
    print("\n".join(["", *summaries]))


if __name__ == "__main__":
    main()
