"""``safevar report DIR [DIR ...]``: ``report.md`` and figures of finished sweeps, with honest statistics.

For every experiment of every sweep directory: per grid point the mean and IQM of the trials' final scores with
stratified bootstrap 95% intervals, the across-trial std with its interval, and the within-policy std and CVaR of
the test rollouts where the algorithm has them; then each point with psi > 0 against the point with psi = 0 and
the same other values: the ratio of the stds, a Brown-Forsythe test of 'psi lowers the spread' and the
probability of improvement. Figures (PNG, in ``OUT/report/``): interval estimates per point, learning curves with
bootstrap bands, performance profiles. The statistics are :mod:`safevar.analysis.stats`'s.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from safevar.analysis import stats
from safevar.experiments.algorithms import ReportData, get
from safevar.io import atomic_open, save_figure

ALPHA = 0.05


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="finished sweep directories")
    parser.add_argument("--out", type=Path, help="where report.md and report/ go (default: the first DIR)")
    parser.add_argument(
        "--reps", type=int, default=stats.REPS, help=f"bootstrap resamples (default {stats.REPS})"
    )


def load_experiments(out: Path) -> list[dict[str, Any]]:
    """Every experiment of a finished sweep directory with its points' report data."""
    from safevar.experiments import sweep

    if not (out / sweep.PLAN_FILE).is_file() or not (out / "sweep.toml").is_file():
        raise FileNotFoundError(f"{out} is not a sweep directory (no {sweep.PLAN_FILE} and sweep.toml)")
    parsed = sweep.parse((out / "sweep.toml").read_text(encoding="utf-8"), str(out / "sweep.toml"))
    found = []
    for experiment in parsed.experiments:
        jobs = sweep.plan(experiment, out)
        missing = [job.id for job, state in jobs if not (state / "done.json").is_file()]
        if missing:
            raise ValueError(
                f"{out}: {len(missing)} jobs have not finished (first: {missing[0]}); see safevar status"
            )
        algorithm = get(experiment.algorithm)
        points = sweep.collect(experiment, jobs)
        found.append({"dir": out, "experiment": experiment,
                      "points": [(p, algorithm.report(p)) for p in points]})  # fmt: skip
    return found


def label(values: dict[str, Any]) -> str:
    def text(v: Any) -> str:
        return f"{v:g}" if isinstance(v, float) else str(v)

    return ", ".join(f"{k} = {text(v)}" for k, v in values.items()) or "run"


def _baseline(points: list, values: dict[str, Any]) -> Any:
    """The point with psi = 0 and the same other grid values."""
    for point, data in points:
        others = {k: v for k, v in point.values.items() if k != "psi"}
        if others == {k: v for k, v in values.items() if k != "psi"} and _psi_zero(point.config.psi):
            return point, data
    return None


def _psi_zero(psi: Any) -> bool:
    return all(p == 0 for p in psi) if isinstance(psi, list | tuple) else psi == 0


def comparison(base: ReportData, safe: ReportData, name: str, reps: int) -> tuple[str, dict[str, Any]]:
    """One sentence (and its numbers) comparing a penalised point with its psi = 0 baseline."""
    s0 = stats.std_interval(base.spread, reps=reps)
    s1 = stats.std_interval(safe.spread, reps=reps)
    ratio = stats.std_ratio(base.spread, safe.spread, reps=reps)
    test = stats.brown_forsythe(base.spread, safe.spread)
    poi = stats.probability_of_improvement(base.final, safe.final, reps=reps)
    if test.p_less < ALPHA and ratio.high < 1:
        verb = "lowers the across-trial std"
    elif test.p_two_sided < ALPHA and ratio.low > 1:
        verb = "raises the across-trial std"
    else:
        verb = "changes the across-trial std, not significantly,"
    sentence = (
        f"{name} {verb} from {s0.text(1)} to {s1.text(1)} (ratio {ratio.text(2)}; "
        f"Brown-Forsythe test of a lower spread: {stats.describe_p(test.p_less)}, two-sided "
        f"{stats.describe_p(test.p_two_sided)}); the probability that a trial with it scores higher than one "
        f"without is {poi.text(2)}."
    )
    numbers = {"std_baseline": s0, "std": s1, "ratio": ratio, "test": test, "probability_of_improvement": poi}
    return sentence, numbers


def write_report(dirs: list[Path], out: Path, reps: int = stats.REPS) -> Path:
    """Write ``out/report.md`` and ``out/report/*.png``; return the path of report.md."""
    experiments = [e for d in dirs for e in load_experiments(d)]
    figures = out / "report"
    lines = ["# Report", "", f"Sweeps: {', '.join(str(d) for d in dirs)}. Intervals are 95% percentile bootstrap "
             f"intervals over trials ({reps} resamples, seeded); stds are sample stds (ddof = 1) across trials.", ""]  # fmt: skip
    for number, entry in enumerate(experiments):
        experiment, points = entry["experiment"], entry["points"]
        first = points[0][1]
        lines += [f"## {experiment.name}: {experiment.algorithm} on {experiment.env}", ""]
        lines += [f"Final score of a trial: its {first.y_label} at the end of training (tabular agents: the "
                  "mean over its last 100 episodes). The across-trial std is taken over the same values as the "
                  "summary's (tabular: each of the last 100 episodes, averaged; Safe PPO: the final score), "
                  "within-policy figures over each final policy's test rollouts.", ""]  # fmt: skip
        header = "| point | trials | mean | IQM | across-trial std | within-policy std | CVaR 10% |"
        lines += [header, "|" + "---|" * 7]
        estimates = stats.interval_estimates({label(p.values): d.final for p, d in points}, reps=reps)
        for point, data in points:
            name = label(point.values)
            std = stats.std_interval(data.spread, reps=reps)
            within = stats.within_policy(data.rollouts, reps=reps) if data.rollouts is not None else None
            cells = [name, str(data.final.size), estimates[name]["mean"].text(2), estimates[name]["iqm"].text(2),
                     std.text(2), within.std.text(2) if within else "n/a", within.cvar.text(2) if within else "n/a"]  # fmt: skip
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        sentences = []
        for point, data in points:
            if _psi_zero(point.config.psi):
                continue
            base = _baseline(points, point.values)
            if base is None:
                continue
            sentence, _ = comparison(base[1], data, label(point.values), reps)
            sentences.append(f"- {sentence}")
        if sentences:
            lines += ["Against psi = 0 with the same other values:", "", *sentences, ""]
        stem = f"{number:02d}-{experiment.name}"
        _draw(points, estimates, experiment, figures, stem, reps)
        lines += [f"![intervals](report/{stem}-intervals.png)", f"![curves](report/{stem}-curves.png)",
                  f"![profiles](report/{stem}-profiles.png)", ""]  # fmt: skip
    path = out / "report.md"
    with atomic_open(path, "w", encoding="utf-8") as handle:
        handle.write("\n".join(lines))
    return path


def _draw(points: list, estimates: dict, experiment: Any, figures: Path, stem: str, reps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safevar.analysis.metrics import smooth
    from safevar.analysis.plots import colour

    names = [label(p.values) for p, _ in points]
    fig, axes = plt.subplots(1, 3, figsize=(15, 0.5 * len(points) + 2.5), sharey=True)
    for ax, metric in zip(axes, ("mean", "iqm", "std"), strict=True):
        for i, ((_, data), name) in enumerate(zip(points, names, strict=True)):
            est = estimates[name][metric] if metric != "std" else stats.std_interval(data.spread, reps=reps)
            ax.errorbar([est.value], [i], xerr=[[est.value - est.low], [est.high - est.value]], fmt="o",
                        color=colour(i), capsize=4, label=name)  # fmt: skip
        ax.set_yticks(range(len(names)), names)
        ax.set_title(
            {"mean": "mean final score", "iqm": "IQM of the final score", "std": "across-trial std"}[metric]
        )
        ax.set_xlabel(points[0][1].y_label if metric != "std" else "std (ddof = 1)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("grid point")
    axes[-1].legend(fontsize="small", loc="best", title="95% bootstrap intervals")
    fig.suptitle(f"{experiment.name}: {experiment.algorithm} on {experiment.env}")
    save_figure(fig, figures / f"{stem}-intervals.png")

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, ((_, data), name) in enumerate(zip(points, names, strict=True)):
        width = max(1, data.curves.shape[1] // 100)
        curves = smooth(data.curves, width) if width > 1 else data.curves
        step = max(1, curves.shape[1] // 200)
        mean, low, high = stats.mean_band(curves[:, ::step], reps=min(reps, 500))
        x = data.x[::step]
        ax.plot(x, mean, color=colour(i), label=name)
        ax.fill_between(x, low, high, color=colour(i), alpha=0.2, linewidth=0)
    ax.set_title(f"{experiment.name}: mean across trials, 95% bootstrap band")
    ax.set_xlabel(points[0][1].x_label)
    ax.set_ylabel(points[0][1].y_label)
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    save_figure(fig, figures / f"{stem}-curves.png")

    finals = {name: data.final for (_, data), name in zip(points, names, strict=True)}
    everything = np.concatenate(list(finals.values()))
    taus = np.linspace(everything.min(), everything.max(), 101)
    profiles = stats.performance_profiles(finals, taus, reps=min(reps, 1000))
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, name in enumerate(names):
        profile, low, high = profiles[name]
        ax.plot(taus, profile, color=colour(i), label=name)
        ax.fill_between(taus, low, high, color=colour(i), alpha=0.15, linewidth=0)
    ax.set_title(f"{experiment.name}: performance profiles")
    ax.set_xlabel(f"final score tau ({points[0][1].y_label})")
    ax.set_ylabel("fraction of trials with score > tau")
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    save_figure(fig, figures / f"{stem}-profiles.png")


def run(args: argparse.Namespace) -> int:
    if args.reps < 100:
        raise ValueError(f"--reps must be >= 100, got {args.reps}")
    out = args.out if args.out is not None else args.dirs[0]
    path = write_report(list(args.dirs), out, reps=args.reps)
    print(f"wrote {path} and {out / 'report'}/")
    return 0
