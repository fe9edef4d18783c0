"""``safevar train deep-safe-oc``: deep Safe Option-Critic trials for several psi, one job per (psi, batch of up to
20 trials) on the local pool of :mod:`safevar.sweep`, then the summary and figures. This module is also
the algorithm's description of itself to the registry (:data:`FAMILY`, :data:`ALGORITHM`): the deep family
(:mod:`safevar.runs.deep_family`) does the rest.

Layout of ``--out DIR`` (the deep family's, as Safe PPO's, plus the option-usage figure)::

    DIR/sweep.json                    the algorithm, the base config, the psi values and the number of trials
    DIR/psi-<psi>/trial-<k>/          one folder per (psi, trial); trial k uses seed + k for every psi
        config.json  metrics.csv  episodes.csv  checkpoint.pt  tensorboard/
    DIR/.jobs/                        each job's state: done.json once finished
    DIR/summary.json                  per psi: mean and across-trial std of the final score, final option usage
                                      (per trial, over the last 10% of training) and the count of live trials
    DIR/score.png  DIR/score_std.png  score vs steps with +-1 std bands; averaged across-trial std per psi
    DIR/option_usage.png              each option's share of the steps over training (mean over trials), per psi
    DIR/options.png                   per trial (one panel each, never averaged): each option's share of the
                                      steps and the mean option duration vs steps, one row per psi

Option liveness (:func:`final_option_usage`). A trial's final usage is each option's share of the steps over the
last 10% of its iterations (at least one) and its mean option duration then (steps per activation, pooled over
those iterations: the harmonic mean of the iterations' durations, as each has the same steps); a trial is *live*
when every option holds >= 10% of those steps and the duration is >= 5 steps. ``summary.json`` gives per psi
``final_option_usage_per_trial`` (``[trials][options]``), ``final_option_duration_per_trial``,
``final_option_divergence_per_trial`` (the mean of metrics.csv's ``option_action_divergence`` over the same
iterations) and ``live_trials`` (of ``trials``); a run whose jobs finished before these columns existed has none
of them. An average over trials hides a collapse (trials keep different options), hence per trial.

On a Four Rooms env (one-hot or pixels, :mod:`.deep_oc_four_rooms`) each trial's final options are also evaluated
exactly as tables on the tabular model and sampled on it, as the tabular Safe OC's (``summary.json``: per psi
``exact_start_return_mean``/``_std``, ``exact_frozen_visit_fraction``, the test-phase ``frozen_visit_fraction``,
each with ``*_per_trial``), and the tabular agent's map figures are drawn::

    DIR/fig2_visitation.png           test-phase visits per state, one heat map per psi (frozen fractions in the title)
    DIR/fig5_trajectories.png         trial 0's recorded trajectory per psi, coloured by option
    DIR/terminations_<psi>.png        beta(s, w) of each option on the map, trial 0 (psi0p5 for psi 0.5)

``--psi`` takes one value per run: a number (one psi for every option) or a comma-separated list with one value per
option (``--psi 0 0.1 0,0,0.1,0.1`` is three runs). The folder of a number is ``psi-<number>`` (``psi-0.1``, as
Safe PPO's), that of a list ``psi-<v1>_<v2>_...`` (``psi-0_0_0.1_0.1``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from safevar.config import number_or_per_option, psi_text
from safevar.io import save_figure
from safevar.runs import deep_family, deep_oc_four_rooms
from safevar.runs.algorithms import JobSpec, Point, ReportData
from safevar.runs.deep_family import DeepFamily
from safevar.runs.psi_runs import psi_folder, read_table

NAME = "deep-safe-oc"

Psi = float | tuple[float, ...]


def parse_psi(text: str) -> Psi:
    """``"0.1"`` -> 0.1; ``"0,0,0.1,0.1"`` -> (0.0, 0.0, 0.1, 0.1)."""
    return number_or_per_option(text, "psi")


LIVE_SHARE = 0.10  # a live trial: every option holds at least this share of the final steps ...
LIVE_DURATION = 5.0  # ... with a mean option duration of at least this many steps
FINAL_FRACTION = 0.10  # the final usage is that of the last 10% of the iterations


def job_arrays(
    job: JobSpec, config: Any, configs: list, paths: list[Path], length: int, checkpoints: bool = True
) -> dict[str, np.ndarray]:
    """Each trial's option usage, mean option duration and option-action divergence per iteration; on Four Rooms
    and with ``checkpoints``, the final options evaluated exactly and sampled
    (:func:`.deep_oc_four_rooms.checkpoint_arrays`)."""
    usage_names = [f"usage_option_{w}" for w in range(config.options)]
    later = ["mean_option_duration", "option_action_divergence"]
    columns = np.stack([load_columns(path, usage_names + later, optional=later)[:length] for path in paths])
    arrays = {
        "option_usage": columns[..., : config.options],  # [trials, iterations, options]
        "option_duration": columns[..., -2],  # [trials, iterations]
        "option_divergence": columns[..., -1],
    }
    rooms = deep_oc_four_rooms.four_rooms_env(config.env, config.max_episode_steps)
    if rooms is not None and checkpoints:
        arrays.update(deep_oc_four_rooms.checkpoint_arrays(paths, rooms, configs))
    return arrays


def load_columns(directory: Path, names: Sequence[str], optional: Collection[str] = ()) -> np.ndarray:
    """``[iterations, len(names)]``: the named columns of ``metrics.csv``, read once; a name in ``optional`` that
    the file lacks (a column added after the run) is NaN throughout, any other missing name raises ValueError."""
    header, metrics = read_table(directory / "metrics.csv")
    missing = np.full(len(metrics), np.nan)
    return np.stack(
        [missing if n in optional and n not in header else metrics[:, header.index(n)] for n in names], axis=1
    )


def final_option_usage(
    usage: np.ndarray,
    duration: np.ndarray,
    divergence: np.ndarray | None = None,
    fraction: float = FINAL_FRACTION,
) -> dict[str, Any]:
    """Per trial, over the last ``fraction`` of the iterations (at least one): each option's share of the steps
    ``[trials, W]`` (the mean of the iterations' shares), the mean option duration ``[trials]`` (the harmonic mean
    of the iterations' durations: steps over activations, pooled), the mean divergence, and which trials are live
    (every option >= :data:`LIVE_SHARE`, duration >= :data:`LIVE_DURATION`).

    ``usage [trials, iterations, W]``, ``duration [trials, iterations]``, ``divergence [trials, iterations]``."""
    iterations = usage.shape[1]
    window = max(1, math.ceil(fraction * iterations))
    share = usage[:, -window:].mean(1)
    with np.errstate(divide="ignore"):
        inverse = np.nan_to_num(1.0 / duration[:, -window:], nan=0.0)  # NaN: no activation in that iteration
    total = inverse.sum(1)
    pooled = np.where(total > 0, window / np.where(total > 0, total, 1.0), np.nan)
    live = (share >= LIVE_SHARE).all(1) & (pooled >= LIVE_DURATION)
    out = {"iterations": window, "share": share, "duration": pooled, "live": live}
    if divergence is not None:
        out["divergence"] = divergence[:, -window:].mean(1)
    return out


def write_outputs(
    out: Path, env: str, env_kwargs: dict, options: dict, points: list[Point], timing: bool
) -> dict:
    """score.png, score_std.png and option_usage.png (on Four Rooms also the map figures); returns the summary (per
    psi: the final score's mean and across-trial std, the across-trial std averaged over training, the option usage
    of the last iteration; on Four Rooms the exact and test figures, :func:`.deep_oc_four_rooms.summary_fields`)."""
    scalar = all(not isinstance(p.config.psi, tuple) for p in points) and all(
        set(p.values) <= {"psi"} for p in points
    )
    per_psi, curves, usages, lives = [], {}, {}, {}
    for point in points:
        steps, scores, entry = deep_family.score_entry(point)
        usage = np.concatenate([a["option_usage"][:, : scores.shape[1]] for a in point.arrays])
        key = point.config.psi if scalar else _label(point.values)
        curves[key], usages[_label(point.values)] = (steps, scores), (steps, usage)
        entry["final_option_usage"] = usage[:, -1].mean(0).tolist() if scores.shape[1] else []
        if scores.shape[1] and all("option_duration" in a for a in point.arrays):
            duration, divergence = (
                np.concatenate([a[name][:, : scores.shape[1]] for a in point.arrays])
                for name in ("option_duration", "option_divergence")
            )
            final = final_option_usage(usage, duration, divergence)
            entry["final_option_usage_per_trial"] = final["share"].tolist()
            entry["final_option_duration_per_trial"] = final["duration"].tolist()
            entry["final_option_divergence_per_trial"] = final["divergence"].tolist()
            entry["live_trials"] = int(final["live"].sum())
            lives[_label(point.values)] = (steps, usage, duration)
        entry.update({k: v for k, v in point.values.items() if k != "psi"})
        entry.update(deep_oc_four_rooms.summary_fields(point))
        entry.update(deep_family.budget_fields(point))
        per_psi.append(entry)
    summary = {
        "score": deep_family.SCORE_NOTE,
        "option_usage": "each option's share of the last iteration's steps, mean over trials",
        "psi": per_psi,
    }
    if lives:
        summary["option_liveness"] = (
            f"per trial over the last {FINAL_FRACTION:.0%} of the iterations: each option's share of the steps, the "
            f"mean option duration (steps per activation, pooled), the mean option_action_divergence; a trial is "
            f"live when every option holds >= {LIVE_SHARE:.0%} with duration >= {LIVE_DURATION:g} steps"
        )
    maps = all(deep_oc_four_rooms.has_maps(p.arrays[0]) for p in points)
    if maps:
        summary["exact"] = deep_oc_four_rooms.EXACT_NOTE
    out.mkdir(parents=True, exist_ok=True)
    save_figure(deep_family.score_axes(curves, env, agent="Deep Safe OC").figure, out / "score.png", dpi=100)
    labels = None if scalar else [_label(p.values) for p in points]
    save_figure(deep_family.std_axes(per_psi, env, labels=labels).figure, out / "score_std.png", dpi=100)
    save_figure(usage_figure(usages, env), out / "option_usage.png", dpi=100)
    if lives:
        save_figure(options_figure(lives, env), out / "options.png", dpi=100)
    if maps:
        deep_oc_four_rooms.draw(out, env, points)
    starts = [f"psi starts at {psi_text(p.config.psi)}" for p in points]
    deep_family.draw_budgets(
        out, points, starts if scalar else [_label(p.values) for p in points], "Deep Safe OC", env
    )
    return summary


def _label(values: dict[str, Any]) -> str:
    def text(v: Any) -> str:
        return psi_text(v) if isinstance(v, float | tuple | list) else str(v)

    return ", ".join(f"{k} = {text(v)}" for k, v in values.items())


def usage_axes(steps: np.ndarray, usage: np.ndarray, title: str = "", ax: Any = None) -> Any:
    """Each option's share of the steps vs steps (mean over trials, stacked), ``usage [trials, T, options]``."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.5))
    mean = usage.mean(axis=0)
    ax.stackplot(steps, mean.T, labels=[f"option {w}" for w in range(mean.shape[1])], alpha=0.85)
    ax.set_ylim(0, 1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"share of steps (mean of {usage.shape[0]} trials)")
    ax.set_title(title or "option usage")
    ax.legend(loc="upper left", fontsize="small", ncol=min(4, mean.shape[1]))
    return ax


def usage_figure(usages: dict[str, tuple[np.ndarray, np.ndarray]], env: str = "") -> Any:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(usages), figsize=(5.5 * len(usages), 3.8), squeeze=False)
    for ax, (label, (steps, usage)) in zip(axes[0], usages.items(), strict=True):
        usage_axes(steps, usage, f"Option usage{' on ' + env if env else ''}, {label}", ax)
    fig.tight_layout()
    return fig


def options_axes(
    steps: np.ndarray, usage: np.ndarray, duration: np.ndarray, title: str = "", ax: Any = None
) -> Any:
    """One trial: each option's share of the steps (stacked, left axis) and the mean option duration (black,
    right axis, log scale, dotted at the live threshold) vs steps; ``usage [T, options]``, ``duration [T]``."""
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    if ax is None:
        _, ax = plt.subplots(figsize=(3.2, 2.6))
    ax.stackplot(steps, usage.T, labels=[f"option {w}" for w in range(usage.shape[1])], alpha=0.8)
    ax.set_ylim(0, 1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("share of steps")
    ax.set_title(title, fontsize="small")
    right = ax.twinx()
    right.plot(steps, duration, color="black", lw=1.0, label="mean duration")
    right.axhline(LIVE_DURATION, color="black", ls=":", lw=0.8)
    right.set_yscale("log")
    finite = duration[np.isfinite(duration)]
    right.set_ylim(1.0, max(10.0, 1.5 * float(finite.max())) if finite.size else 10.0)
    right.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    right.set_ylabel("mean option duration (steps)")
    return ax


def options_figure(lives: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], env: str = "") -> Any:
    """options.png: one row per psi, one panel per trial (:func:`options_axes`)."""
    import matplotlib.pyplot as plt

    columns = max(usage.shape[0] for _, usage, _ in lives.values())
    fig, axes = plt.subplots(len(lives), columns, figsize=(3.4 * columns, 2.9 * len(lives)), squeeze=False)
    for row, (label, (steps, usage, duration)) in zip(axes, lives.items(), strict=True):
        for k, ax in enumerate(row):
            if k >= usage.shape[0]:
                ax.set_visible(False)
                continue
            options_axes(steps, usage[k], duration[k], f"{label}, trial {k}", ax)
    axes[0][0].legend(loc="upper left", fontsize="x-small")
    fig.suptitle(f"Option usage and duration per trial{' on ' + env if env else ''}", fontsize="medium")
    fig.tight_layout()
    return fig


def report_data(point: Point) -> ReportData:
    """As Safe PPO's: the score per iteration; final: each trial's final score; on Four Rooms also the test
    episodes' discounted returns (the risk table) and the frozen shares and exact std per trial."""
    data = deep_family.score_report(point)
    rollouts, per_trial = deep_oc_four_rooms.report_fields(point)
    if rollouts is None:
        return data
    return dataclasses.replace(data, rollouts=rollouts, per_trial=per_trial)


def print_summary(summary: dict[str, Any]) -> None:
    print(
        f"{'psi':>14} {'trials':>6} {'steps':>9} {'score mean':>11} {'std':>9} {'avg std':>9}  option usage"
    )
    for row in summary["psi"]:
        usage = " ".join(f"{u:.2f}" for u in row["final_option_usage"])
        print(
            f"{psi_text(row['psi']):>14} {row['trials']:>6d} {row['steps']:>9d} {row['final_score_mean']:>11.1f} "
            f"{row['final_score_std']:>9.1f} {row['averaged_across_trial_std']:>9.1f}  {usage}"
        )
    for row in summary["psi"]:
        one_option = len(row["final_option_usage"]) < 2  # nothing to keep alive
        if "live_trials" not in row or one_option:
            continue
        print(
            f"psi {psi_text(row['psi'])}: {row['live_trials']} of {row['trials']} trials keep every option >= "
            f"{LIVE_SHARE:.0%} of the final steps with durations >= {LIVE_DURATION:g}"
        )
        for k, (share, duration) in enumerate(
            zip(row["final_option_usage_per_trial"], row["final_option_duration_per_trial"], strict=True)
        ):
            text = " ".join(f"{u:.2f}" for u in share)
            print(f"  trial {k}: usage {text}, mean duration {duration:.1f}")
    for line in deep_oc_four_rooms.format_rows(summary):
        print(line)
    deep_family.print_budgets(summary)
    sys.stdout.flush()


FAMILY = DeepFamily(
    name=NAME,
    title="deep Safe OC",
    agent="safevar.deep.safe_oc",
    checkpoint_format="safevar.deep_safe_oc",  # safevar.deep.safe_oc.CHECKPOINT_FORMAT (not imported: no torch)
    write_outputs=write_outputs,
    report=report_data,
    print_summary=print_summary,
    job_arrays=job_arrays,
    parse_psi=parse_psi,
    psi_help="psi values, one run each: a number, or a comma-separated list with one value per option (default: 0)",
    distinct=psi_folder,
)
ALGORITHM = FAMILY.algorithm()
add_arguments, run = FAMILY.add_arguments, FAMILY.run  # the train command
read_run, check = FAMILY.read_run, FAMILY.check
