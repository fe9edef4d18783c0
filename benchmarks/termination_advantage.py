"""What eq. 6 asks of the terminations on Four Rooms, per trial: the termination advantage of the trial's own final
options, exactly, near the hallways against elsewhere.

The termination gradient of option ``w`` at a state ``s`` it enters is ``-grad beta(s, w) A(s, w)`` with ``A(s, w)
= Q_Omega(s, w) - V(s)``: where ``A < 0`` the option is pushed to end. Summed over an episode the push on ``beta(s,
w)`` is ``arrivals(s, w) * (-A(s, w))``, so options end near hallways (the Option-Critic picture) only if ``-A`` is
larger there than elsewhere. This script computes, for each trial's final options as tables (a tabular run's
``returns.npz``, or a deep run's checkpoints through :func:`safevar.runs.deep_oc_four_rooms.options_of`),
on the run's own map, slip and rewards:

* ``Q_Omega`` exactly (:func:`safevar.tabular.option_model.option_model`, :func:`safevar.exact.evaluate`), and ``A``
  against two baselines: ``V = sum_w mu(w|s) Q_Omega(s, w)`` (the paper's eq. 7 policy over options, the deep
  agent's) and ``V = max_w Q_Omega(s, w)`` (the original Option-Critic's greedy one);
* the push ``-A`` averaged over each option's expected arrivals (:func:`safevar.tabular.option_model.termination_flow`)
  in the cells within one step of a hallway and in the other cells, in the env's reward units (the goal pays 50);
* how closely the terminations follow it: the arrival-weighted correlation of ``logit beta(s, w)`` with ``-A(s, w)``
  over the pairs the option enters;
* for deep runs, the same from the agent's own critic ``Q(s, w)`` (divided by ``reward_scale``), and the
  arrival-weighted correlation of its ``A`` with the exact one: how well the advantage the agent learns from tracks
  the advantage of the options it has.

It prints one markdown row per trial (pooled over its options) and a line per run and psi; ``--figure PNG`` draws,
per run and psi, the termination map relative to each option's own mean beta (the mean over the trials' options
of ``beta(s, w) / mean_s beta(s, w)``), the cells near hallways outlined: the Option-Critic picture is a ring of red
around the doorways.

    PYTHONPATH=src .venv/bin/python benchmarks/termination_advantage.py RUN [RUN ...] [--figure PNG]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from option_terminations import read_four_rooms_run  # this folder's: the same reading of a tabular run
from safevar.config import psi_text
from safevar.envs.four_rooms import hallway_states
from safevar.envs.model import TabularModel
from safevar.exact import evaluate
from safevar.runs.deep_oc_four_rooms import HALLWAY_RADIUS
from safevar.tabular.option_model import flat_policy, option_model, termination_flow


class Row(NamedTuple):
    psi: str
    trial: int
    push_mu: tuple[float, float]  # arrival-weighted mean of -A (mu baseline): near hallways, elsewhere
    push_max: tuple[float, float]  # the same with the max baseline
    push_learned: tuple[float, float] | None  # the agent's own critic, mu baseline (deep runs)
    correlation: float | None  # arrival-weighted correlation of the learned A with the exact A (deep runs)
    follows: float  # arrival-weighted correlation of logit beta with -A (mu baseline): do the terminations follow it
    relative_beta: (
        np.ndarray
    )  # [S]: the mean over the options of beta(s, w) / (option w's mean beta over the states)
    model: TabularModel  # the trial's own map (for --figure)
    near: np.ndarray  # the states within one step of a hallway


def exact_option_values(model: TabularModel, tables: dict[str, np.ndarray], gamma: float) -> np.ndarray:
    """``Q_Omega(s, w)`` ``[S, W]`` of fixed options, exactly: the value of being in ``s`` with ``w`` running,
    before its action (the state values of :func:`safevar.tabular.option_model.option_model`'s chain)."""
    pi, beta, mu = tables["intra_policy"], tables["termination"], tables["option_policy"]
    chain = option_model(model, beta, mu)
    return evaluate(chain, flat_policy(pi), gamma, visitation=False).v.reshape(beta.shape)


def advantages(q: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``A(s, w) = Q(s, w) - V(s)`` ``[S, W]`` against ``V = sum_w mu Q`` and against ``V = max_w Q``."""
    return q - (mu * q).sum(1, keepdims=True), q - q.max(1, keepdims=True)


def near_and_elsewhere(push: np.ndarray, weight: np.ndarray, near: np.ndarray) -> tuple[float, float]:
    """The ``weight``-weighted mean of ``push`` ``[S, W]`` over the states ``near`` and over the others."""
    mask = np.zeros(push.shape[0], dtype=bool)
    mask[near] = True
    mean = lambda m: float((push[m] * weight[m]).sum() / weight[m].sum())  # noqa: E731
    return mean(mask), mean(~mask)


def weighted_correlation(x: np.ndarray, y: np.ndarray, weight: np.ndarray) -> float:
    """The ``weight``-weighted Pearson correlation of ``x`` and ``y`` (any equal shapes)."""
    w = weight / weight.sum()
    dx, dy = x - (w * x).sum(), y - (w * y).sum()
    return float((w * dx * dy).sum() / np.sqrt((w * dx**2).sum() * (w * dy**2).sum()))


def trial_row(
    psi: str,
    trial: int,
    model: TabularModel,
    near: np.ndarray,
    tables: dict[str, np.ndarray],
    gamma: float,
    learned_q: np.ndarray | None = None,
) -> Row:
    """One trial's row from its options as tables (``intra_policy``, ``termination``, ``option_policy``)."""
    pi, beta, mu = tables["intra_policy"], tables["termination"], tables["option_policy"]
    q = exact_option_values(model, tables, gamma)
    arrivals, _ = termination_flow(model, pi, beta, mu)
    a_mu, a_max = advantages(q, mu)
    learned, corr = None, None
    if learned_q is not None:
        a_learned, _ = advantages(learned_q, mu)
        learned = near_and_elsewhere(-a_learned, arrivals, near)
        corr = weighted_correlation(a_learned, a_mu, arrivals)
    with np.errstate(divide="ignore"):
        logit = np.log(beta) - np.log1p(-beta)
    seen = arrivals > 0  # beta at a state its option never enters is whatever it was initialised to
    follows = weighted_correlation(logit[seen], -a_mu[seen], arrivals[seen])
    return Row(
        psi,
        trial,
        near_and_elsewhere(-a_mu, arrivals, near),
        near_and_elsewhere(-a_max, arrivals, near),
        learned,
        corr,
        follows,
        (beta / beta.mean(0)).mean(1),
        model,
        near,
    )


def tabular_rows(run: Path) -> list[Row]:
    """One row per trial of each psi of a tabular Safe OC run, on the run's own map, slip and rewards."""
    configs, arrays, model, layout = read_four_rooms_run(run)
    near = hallway_states(layout, HALLWAY_RADIUS)
    rows = []
    for i, config in enumerate(configs):
        for k in range(arrays["termination"].shape[1]):
            tables = {name: arrays[name][i, k] for name in ("intra_policy", "termination", "option_policy")}
            rows.append(trial_row(psi_text(config["psi"]), k, model, near, tables, float(config["gamma"])))
    return rows


def deep_rows(run: Path) -> list[Row]:
    from safevar.deep.safe_oc import load_checkpoint, policy_from_checkpoint
    from safevar.runs.deep_oc_four_rooms import four_rooms_env, options_of

    rows = []
    for point in json.loads((run / "summary.json").read_text())["psi"]:
        folder = run / f"psi-{psi_text(point['psi'])}"
        for trial in sorted(folder.glob("trial-*"), key=lambda p: int(p.name.split("-")[1])):
            config, nets, rms, _ = policy_from_checkpoint(load_checkpoint(trial / "checkpoint.pt"))
            env = four_rooms_env(config.env, config.max_episode_steps)
            if env is None:
                raise ValueError(
                    f"{run}: {config.env} is not a Four Rooms env the agent sees as one-hot or pixels"
                )
            # the deep Four Rooms evaluation's own tables
            tables = options_of(nets, env, rms, config.clip_obs)
            near = hallway_states(env.layout, HALLWAY_RADIUS)
            learned_q = tables["q"] / config.reward_scale
            psi = psi_text(point["psi"])
            rows.append(
                trial_row(
                    psi, int(trial.name.split("-")[1]), env.model, near, tables, config.gamma, learned_q
                )
            )
    return rows


def psi_lines(name: str, rows: list[Row]) -> list[str]:
    lines = []
    for psi in dict.fromkeys(r.psi for r in rows):
        point = [r for r in rows if r.psi == psi]
        line = f"{name}, psi {psi} ({len(point)} trials): -A near hallways minus elsewhere"
        for label, field in (
            ("mu baseline", "push_mu"),
            ("max baseline", "push_max"),
            ("learned", "push_learned"),
        ):
            pairs = [getattr(r, field) for r in point]
            if pairs[0] is None:
                continue
            diff = np.array([n - e for n, e in pairs])
            line += f"; {label} {diff.mean():+.2f} ({int((diff > 0).sum())} of {len(diff)} above 0)"
        if point[0].correlation is not None:
            line += f"; learned A vs exact A correlation {np.mean([r.correlation for r in point]):.2f}"
        line += f"; logit beta vs -A correlation {np.mean([r.follows for r in point]):.2f}"
        lines.append(line)
    return lines


def draw(panels: list[tuple[str, list[Row]]], path: Path) -> None:
    """One map per (run, psi): the mean relative beta of its trials, near-hallway cells outlined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from safevar.io import save_figure

    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.4), squeeze=False)
    maps = [np.mean([r.relative_beta for r in rows], axis=0) for _, rows in panels]
    spread = max(float(np.nanmax(np.abs(m - 1.0))) for m in maps)
    for ax, (title, rows), values in zip(axes[0], panels, maps, strict=True):
        model = rows[0].model
        grid = np.full(model.grid_shape, np.nan)
        grid[model.cells[:, 0], model.cells[:, 1]] = values
        cmap = plt.get_cmap("RdBu_r").with_extremes(bad="0.25")
        image = ax.imshow(grid, cmap=cmap, vmin=1 - spread, vmax=1 + spread, interpolation="nearest")
        for s in rows[0].near:
            i, j = model.cells[s]
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="black", lw=1.2))
        for s in np.flatnonzero(model.terminal):
            i, j = model.cells[s]
            ax.text(j, i, "G", ha="center", va="center", fontsize=10, weight="bold", color="darkgreen")
        mask = np.isin(np.arange(len(values)), rows[0].near)
        ratio = values[mask].mean() / values[~mask].mean()
        ax.set_title(f"{title}\n{len(rows)} trials; near hallways / elsewhere {ratio:.3f}", fontsize=9)
        ax.set_xlabel("column")
        ax.set_ylabel("row")
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04, label="beta / the option's mean beta")
    fig.suptitle("Where the options end: beta relative to each option's mean (black: cells near a hallway)")
    fig.tight_layout()
    save_figure(fig, path)


def cell(pair: tuple[float, float] | None) -> str:
    return "" if pair is None else f"{pair[0]:.2f} / {pair[1]:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--figure", type=Path, help="also draw the relative termination maps into this PNG")
    args = parser.parse_args()
    print(
        "| run | psi | trial | -A near / elsewhere, mu | max | learned critic, mu | learned vs exact A "
        "| logit beta vs -A |"
    )
    print("|---|---|---|---|---|---|---|---|")
    summaries, panels = [], []
    for run in args.runs:
        try:
            if (run / "returns.npz").is_file():
                rows = tabular_rows(run)
            elif (run / "summary.json").is_file():
                rows = deep_rows(run)
            else:
                parser.error(
                    f"{run}: neither a tabular Safe OC run (returns.npz) nor a deep run (summary.json)"
                )
        except (ValueError, OSError) as error:
            parser.error(str(error))
        for r in rows:
            corr = "" if r.correlation is None else f"{r.correlation:.2f}"
            print(
                f"| {run.name} | {r.psi} | {r.trial} | {cell(r.push_mu)} | {cell(r.push_max)} | "
                f"{cell(r.push_learned)} | {corr} | {r.follows:.2f} |"
            )
        summaries += psi_lines(run.name, rows)
        for psi in dict.fromkeys(r.psi for r in rows):
            panels.append((f"{run.name}, psi {psi}", [r for r in rows if r.psi == psi]))
    print("\n".join(["", *summaries]))
    if args.figure:
        draw(panels, args.figure)


if __name__ == "__main__":
    main()
