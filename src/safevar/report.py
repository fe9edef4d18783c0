"""``safevar report DIR [DIR ...]``: ``report.md`` and figures of finished runs, with honest statistics.

A ``DIR`` is a sweep directory (every experiment in it), a ``safevar train safe-ac|safe-oc|safe-ppo`` or
``safevar reproduce fig1|oc|fig3`` directory (read by the algorithm that wrote it, :attr:`Algorithm.read_run`), or a
``reproduce all`` directory (its ``fig1`` and ``oc``). For every experiment: per grid point the mean and IQM of the trials' final scores with
stratified bootstrap 95% intervals, the across-trial std with its interval, and the within-policy std and CVaR of
the test rollouts where the algorithm has them; then each point with psi > 0 against the point with psi = 0 and
the same other values: the ratio of the stds, a Brown-Forsythe test of 'psi lowers the spread', the
probability of improvement, and the power of the spread tests at the points' numbers of trials (the std ratio
they detect with 80% power, :func:`stats.detectable_ratios`). Where the final policies have test rollouts (Safe PPO on FrozenPointMass, the
evaluation episodes of ``safevar evaluate`` in a deep ``train`` directory's ``evaluation.json``), a risk
table per experiment (test mean, within-policy std, CVaR, across-trial std, Sharpe ratio, with ``--mv-lambda L``
the mean-variance objective J, and the algorithm's per-trial figures such as the frozen share), each with its
bootstrap interval, and ``tradeoff.png``, every experiment's (std, mean) points as a curve. Figures (PNG, in
``OUT/report/``): interval estimates per point, learning curves with bootstrap bands, performance profiles. The statistics are :mod:`safevar.analysis.stats`'s. A point with one trial
has its value but no interval, spread or test: those read "n/a (one trial)".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from safevar.analysis import stats
from safevar.analysis.risk import CVAR_ALPHA, cvar
from safevar.io import atomic_open, save_figure
from safevar.runs.algorithms import Point, ReportData, get, recorded_algorithm
from safevar.sweep.jobs import DONE

ALPHA = 0.05


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dirs", nargs="+", type=Path, metavar="DIR",
                        help="finished sweep, train or reproduce directories")  # fmt: skip
    parser.add_argument("--out", type=Path, help="where report.md and report/ go (default: the first DIR)")
    parser.add_argument(
        "--reps", type=int, default=stats.REPS, help=f"bootstrap resamples (default {stats.REPS})"
    )
    parser.add_argument(
        "--mv-lambda",
        type=float,
        help="also give J = mean - L * var of the test returns (raw return units) in the risk table",
    )


@dataclasses.dataclass(frozen=True)
class Section:
    """One experiment of a report: a sweep's experiment, or a train or reproduce run directory."""

    dir: Path
    name: str
    algorithm: str
    env: str
    points: list[tuple[Point, ReportData]]


def load_experiments(out: Path) -> list[Section]:
    """Every experiment in ``out`` with its points' report data: each experiment of a finished sweep, or the run
    of a ``safevar train`` directory, or the runs of a ``safevar reproduce all`` directory (its subfolders)."""
    from safevar import sweep

    if (out / sweep.PLAN_FILE).is_file() and (out / "sweep.toml").is_file():
        return _sweep_sections(out)
    run = _run_section(out)
    if run is not None:
        return [run]
    children = [s for child in _subdirs(out) if (s := _run_section(child)) is not None]
    if children:
        return children
    raise FileNotFoundError(
        f"{out} is not a sweep, train or reproduce directory (no {sweep.PLAN_FILE} and sweep.toml, "
        "config.json and returns.npz, or sweep.json)"
    )


def _subdirs(out: Path) -> list[Path]:
    return sorted(p for p in out.iterdir() if p.is_dir()) if out.is_dir() else []


def _sweep_sections(out: Path) -> list[Section]:
    from safevar import sweep

    parsed = sweep.parse((out / "sweep.toml").read_text(encoding="utf-8"), str(out / "sweep.toml"))
    found = []
    for experiment in parsed.experiments:
        jobs = sweep.plan(experiment, out)
        missing = [job.id for job, state in jobs if not (state / DONE).is_file()]
        if missing:
            raise ValueError(
                f"{out}: {len(missing)} jobs have not finished (first: {missing[0]}); see safevar status"
            )
        algorithm = get(experiment.algorithm)
        points = sweep.collect(experiment, jobs)
        found.append(Section(out, experiment.name, experiment.algorithm, experiment.env,
                             [(p, algorithm.report(p)) for p in points]))  # fmt: skip
    return found


def _run_section(out: Path) -> Section | None:
    """The run of a ``train`` or ``reproduce`` directory, read by the algorithm it records having written it
    (:func:`safevar.runs.algorithms.recorded_algorithm`); None if it records none."""
    name = recorded_algorithm(out)
    if name is None:
        return None
    algorithm = get(name)
    found = algorithm.read_run(out) if algorithm.read_run is not None else None
    if found is None:
        return None
    env, points = found
    return Section(out, out.resolve().name, name, env, [(p, algorithm.report(p)) for p in points])


def label(values: dict[str, Any]) -> str:
    def text(v: Any) -> str:
        return f"{v:g}" if isinstance(v, float) else str(v)

    return ", ".join(f"{k} = {text(v)}" for k, v in values.items()) or "run"


def _baseline(points: list, values: dict[str, Any], knobs: tuple[str, ...] = ("psi",)) -> Any:
    """The point with every risk knob at 0 (the algorithm's :attr:`Algorithm.risk_knobs`: psi, or MVPI's
    mv_lambda) and the same other grid values."""
    for point, data in points:
        others = {k: v for k, v in point.values.items() if k not in knobs}
        if others == {k: v for k, v in values.items() if k not in knobs} and _knobs_zero(point.config, knobs):
            return point, data
    return None


def _zero(value: Any) -> bool:
    return all(v == 0 for v in value) if isinstance(value, list | tuple) else value == 0


def _knobs_zero(config: Any, knobs: tuple[str, ...]) -> bool:
    """Whether every risk knob of ``config`` is 0 (a knob the config lacks counts as 0)."""
    return all(_zero(getattr(config, knob, 0)) for knob in knobs)


ONE_TRIAL = "n/a (one trial)"


def comparison(base: ReportData, safe: ReportData, name: str, reps: int) -> tuple[str, dict[str, Any]]:
    """One sentence (and its numbers) comparing a penalised point with its psi = 0 baseline."""
    if base.final.size < 2 or safe.final.size < 2:
        return f"{name} against psi = 0: {ONE_TRIAL}: no across-trial spread to compare.", {}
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
    detectable = stats.detectable_ratios(base.spread, safe.spread, alpha=ALPHA)
    if detectable is not None:  # what the test could have found: its power beside its verdict
        power = detectable.sentence()
        sentence += f" {power[0].upper()}{power[1:]}."
    numbers = {"std_baseline": s0, "std": s1, "ratio": ratio, "test": test, "probability_of_improvement": poi,
               "detectable": detectable}  # fmt: skip
    return sentence, numbers


def point_estimates(points: list[tuple[Point, ReportData]], reps: int) -> dict[str, dict[str, Any]]:
    """Per point label: ``mean``, ``iqm`` and ``std`` (across trials) as :class:`stats.Estimate`, and the
    within-policy figures (``within``, or None); a point with one trial has its mean and IQM with an empty
    interval (the value itself) and no std (None)."""
    several = {label(p.values): d.final for p, d in points if d.final.size >= 2}
    out = stats.interval_estimates(several, reps=reps) if several else {}
    for point, data in points:
        name = label(point.values)
        rollouts = data.rollouts
        if data.final.size >= 2:
            out[name]["std"] = stats.std_interval(data.spread, reps=reps)
            usable = rollouts is not None and rollouts.ndim == 2 and rollouts.shape[1] >= 2
            out[name]["within"] = stats.within_policy(rollouts, reps=reps) if usable else None
        else:
            value = float(data.final[0])
            out[name] = {"mean": stats.Estimate(value, value, value), "iqm": stats.Estimate(value, value, value),
                         "std": None, "within": None}  # fmt: skip
            if rollouts is not None and rollouts.ndim == 2 and rollouts.shape[1] >= 2:
                std = float(rollouts[0].std(ddof=stats.DDOF))
                tail = float(cvar(rollouts[0], CVAR_ALPHA))
                out[name]["within"] = stats.WithinPolicy(
                    stats.Estimate(std, std, std), stats.Estimate(tail, tail, tail), CVAR_ALPHA
                )
    return out


def _cell(estimate: stats.Estimate | None, trials: int, digits: int = 2) -> str:
    if estimate is None:
        return ONE_TRIAL if trials < 2 else "n/a"
    if trials < 2:
        return f"{estimate.value:.{digits}f} [{ONE_TRIAL}]"
    return estimate.text(digits)


def write_report(dirs: list[Path], out: Path, reps: int = stats.REPS, mv_lambda: float | None = None) -> Path:
    """Write ``out/report.md`` and ``out/report/*.png``; return the path of report.md."""
    sections = [e for d in dirs for e in load_experiments(d)]
    figures = out / "report"
    lines = ["# Report", "", f"Runs: {', '.join(str(d) for d in dirs)}. Intervals are 95% bias-corrected percentile bootstrap "
             f"intervals over trials ({reps} resamples, seeded); stds are sample stds (ddof = 1) across trials. "
             f"A point with one trial has no across-trial statistics: they read {ONE_TRIAL}.", ""]  # fmt: skip
    tradeoff: list[tuple[Section, dict[str, dict[str, Any]]]] = []
    for number, section in enumerate(sections):
        points = section.points
        first = points[0][1]
        lines += [f"## {section.name}: {section.algorithm} on {section.env}", ""]
        lines += [f"Final score of a trial: its {first.y_label} at the end of training (tabular agents: the "
                  "mean over its last 100 episodes). The across-trial std is taken over the same values as the "
                  "summary's (tabular: each of the last 100 episodes, averaged; Safe PPO: the final score), "
                  "within-policy figures over each final policy's test rollouts.", ""]  # fmt: skip
        header = "| point | trials | mean | IQM | across-trial std | within-policy std | CVaR 10% |"
        lines += [header, "|" + "---|" * 7]
        estimates = point_estimates(points, reps)
        for point, data in points:
            name, trials = label(point.values), data.final.size
            own = estimates[name]
            within = own["within"]
            cells = [name, str(trials), _cell(own["mean"], trials), _cell(own["iqm"], trials),
                     _cell(own["std"], trials), _cell(within.std if within else None, 2),
                     _cell(within.cvar if within else None, 2)]  # fmt: skip
            if within is not None and trials < 2:
                cells[5:] = [_cell(within.std, 1), _cell(within.cvar, 1)]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        sentences = []
        knobs = get(section.algorithm).risk_knobs
        for point, data in points:
            if _knobs_zero(point.config, knobs):
                continue
            base = _baseline(points, point.values, knobs)
            if base is None:
                continue
            sentence, _ = comparison(base[1], data, label(point.values), reps)
            sentences.append(f"- {sentence}")
        if sentences:
            turned = [k for k in knobs if any(not _zero(getattr(p.config, k, 0)) for p, _ in points)]
            lines += [f"Against {' and '.join(f'{k} = 0' for k in turned)} with the same other values:", "",
                      *sentences, ""]  # fmt: skip
        stem = f"{number:02d}-{section.name}"
        _draw(points, estimates, section, figures, stem, reps)
        lines += [f"![intervals](report/{stem}-intervals.png)", f"![curves](report/{stem}-curves.png)",
                  f"![profiles](report/{stem}-profiles.png)", ""]  # fmt: skip
        lines += budget_table(points)
        risks = risk_estimates(points, mv_lambda, reps)
        if risks:
            lines += risk_table(points, risks, mv_lambda)
            tradeoff.append((section, risks))
    if tradeoff:
        draw_tradeoff(tradeoff, figures / "tradeoff.png")
        lines += ["## Risk against return", "",
                  "Each point's final policies: mean test return against its within-policy std, 95% bootstrap "
                  "intervals over trials on both axes; one line per experiment.", "",
                  "![trade-off](report/tradeoff.png)", ""]  # fmt: skip
    path = out / "report.md"
    with atomic_open(path, "w", encoding="utf-8") as handle:
        handle.write("\n".join(lines))
    return path


def budget_table(points: list[tuple[Point, ReportData]]) -> list[str]:
    """The markdown lines of a section's std-budget table (none when no point had a budget): per budgeted point,
    the share of trials whose final policy meets B and tolerance x B, with Wilson 95% intervals, how that was
    measured, the final multipliers and the trials whose multiplier reached psi_max."""
    from safevar.maths.budget import wilson_interval

    rows = [(point, data.budget) for point, data in points if data.budget is not None]
    if not rows:
        return []
    lines = ["Std budgets (psi learned per trial as a Lagrange multiplier; a trial meets the budget when its final "
             "policy's std is at most B, for every option where there is one budget per option):", "",
             "| point | trials | budget B | meets B [95% interval] | within tolerance x B [95% interval] | final psi, "
             "mean (range) | trials at psi_max | measured by |", "|" + "---|" * 8]  # fmt: skip
    for point, b in rows:
        n = b.measured.shape[0]
        met = int(np.all(b.measured <= b.budget, axis=1).sum())
        within = int(np.all(b.measured <= b.tolerance * b.budget, axis=1).sum())
        low, high = wilson_interval(met, n)
        low_t, high_t = wilson_interval(within, n)
        budget_text = ",".join(f"{v:g}" for v in b.budget)
        cells = [label(point.values), str(n), budget_text, f"{met / n:.0%} [{low:.0%}, {high:.0%}]",
                 f"{within / n:.0%} [{low_t:.0%}, {high_t:.0%}] (x {b.tolerance:g})",
                 f"{b.psi_final.mean():.3g} ({b.psi_final.min():.3g}-{b.psi_final.max():.3g})",
                 str(int(b.capped.sum())), b.measure]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def risk_estimates(
    points: list[tuple[Point, ReportData]], mv_lambda: float | None, reps: int
) -> dict[str, dict[str, Any]]:
    """Per point label with test rollouts of at least 2 trials: ``risk`` (:class:`stats.RiskReturn`) and its
    per-trial figures' means with intervals (``per_trial``); empty when no point has them."""
    out = {}
    for point, data in points:
        rollouts = data.rollouts
        if rollouts is None or rollouts.ndim != 2 or rollouts.shape[0] < 2 or rollouts.shape[1] < 2:
            continue
        extra = {
            name: stats.bootstrap(values, lambda x: x.mean(axis=(-2, -1)), reps=reps)
            for name, values in data.per_trial.items()
        }
        out[label(point.values)] = {
            "risk": stats.risk_return(rollouts, mv_lambda, CVAR_ALPHA, reps=reps),
            "per_trial": extra,
            "trials": int(rollouts.shape[0]),
            "episodes": int(rollouts.shape[1]),
        }
    return out


def risk_table(
    points: list[tuple[Point, ReportData]], risks: dict[str, dict[str, Any]], mv_lambda: float | None
) -> list[str]:
    """The markdown lines of a section's risk table (test rollouts of each final policy)."""
    first = next(iter(risks.values()))
    extras = list(first["per_trial"])
    columns = ["point", "trials", "test mean", "within-policy std", "CVaR 10%", "across-trial std of the means",
               "Sharpe (mean / std)"]  # fmt: skip
    if mv_lambda is not None:
        columns.append(f"J = mean - {mv_lambda:g} var")
    columns += extras
    lines = [f"Risk and return of the final policies ({first['episodes']} test episodes per trial; each figure "
             "per trial, averaged over trials, with a 95% bootstrap interval over trials):", "",
             "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]  # fmt: skip
    for point, _ in points:
        name = label(point.values)
        if name not in risks:
            continue
        rr = risks[name]["risk"]
        cells = [name, str(risks[name]["trials"]), rr.mean.text(1), rr.within_std.text(1), rr.cvar.text(1),
                 rr.across_std.text(1), rr.sharpe.text(2)]  # fmt: skip
        if rr.mean_variance is not None:
            cells.append(rr.mean_variance.text(1))
        cells += [risks[name]["per_trial"][e].text(3) for e in extras]
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def draw_tradeoff(sections: list[tuple[Section, dict[str, dict[str, Any]]]], path: Path) -> None:
    """``tradeoff.png``: mean test return against within-policy std per point, a line per experiment."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safevar.analysis.plots import colour

    fig, ax = plt.subplots(figsize=(7.5, 5))
    labels: list[tuple[str, float, float]] = []
    for i, (section, risks) in enumerate(sections):
        for name, entry in risks.items():
            rr = entry["risk"]
            x, y = rr.within_std, rr.mean
            ax.errorbar([x.value], [y.value], xerr=[[x.value - x.low], [x.high - x.value]],
                        yerr=[[y.value - y.low], [y.high - y.value]], fmt="o", color=colour(i), capsize=3)  # fmt: skip
            labels.append((name, x.value, y.value))
        title = section.name if section.name == section.algorithm else f"{section.name} ({section.algorithm})"
        lines = tradeoff_lines([p for p, _ in section.points if label(p.values) in risks])
        for j, (fixed, members) in enumerate(lines):
            xs = [risks[label(p.values)]["risk"].within_std.value for p in members]
            ys = [risks[label(p.values)]["risk"].mean.value for p in members]
            name = title if len(lines) == 1 else f"{title}, {fixed}"
            ax.plot(xs, ys, color=colour(i), alpha=0.6, linestyle=LINESTYLES[j % len(LINESTYLES)], label=name)
    ax.autoscale_view()
    for (name, x, y), dy in zip(labels, label_offsets(ax, labels, fontsize=7), strict=True):
        ax.annotate(name, (x, y), textcoords="offset points", xytext=(LABEL_OFFSET[0], dy), fontsize=7)
    envs = ", ".join(sorted({section.env for section, _ in sections}))
    ax.set_title(f"Risk against return on {envs}: final policies' test rollouts")
    ax.set_xlabel("within-policy std of the test return (lower is safer)")
    ax.set_ylabel("mean test return")
    ax.legend(fontsize="small", title="95% bootstrap intervals over trials")
    ax.grid(alpha=0.3)
    save_figure(fig, path)


LINESTYLES = ("-", "--", ":", "-.")


def tradeoff_lines(points: list[Point]) -> list[tuple[str, list[Point]]]:
    """How ``tradeoff.png`` joins an experiment's points: along its risk knob (psi where it varies, else the first
    grid value that does), in the knob's order, one line per combination of the other grid values (a two-factor
    grid joined in grid order zig-zags and reads like a frontier); ``(the other values as a label, points)``."""
    keys = list(points[0].values) if points else []
    varying = [k for k in keys if len({json.dumps(p.values.get(k)) for p in points}) > 1]
    along = "psi" if "psi" in varying else (varying[0] if varying else None)
    groups: dict[str, list[Point]] = {}
    for point in points:
        others = {k: v for k, v in point.values.items() if k != along and k in varying}
        groups.setdefault(label(others), []).append(point)

    def knob(point: Point) -> Any:
        value = point.values.get(along, 0)
        return sum(value) if isinstance(value, list | tuple) else value

    return [(fixed, sorted(members, key=knob)) for fixed, members in groups.items()]


LABEL_OFFSET = (5.0, 4.0)  # points right of and above its data point, where a point's label goes first


def label_offsets(ax: Any, labels: list[tuple[str, float, float]], fontsize: float = 7) -> list[float]:
    """Vertical offsets (points) for labels placed right of their data points, moved down one line at a time
    until no label's box overlaps one placed before it (the boxes' widths estimated from the text length)."""
    scale = ax.figure.dpi / 72.0  # display pixels per point
    line = 1.3 * fontsize  # a line of text, in points
    placed, offsets = [], []
    for name, x, y in labels:
        px, py = ax.transData.transform((x, y))
        left, width = px + LABEL_OFFSET[0] * scale, 0.6 * fontsize * len(name) * scale
        dy = LABEL_OFFSET[1]
        while any(
            left < r and lo < left + width and abs(py + dy * scale - b) < line * scale for lo, r, b in placed
        ):
            dy -= line
        placed.append((left, left + width, py + dy * scale))
        offsets.append(dy)
    return offsets


def _draw(points: list, estimates: dict, section: Section, figures: Path, stem: str, reps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safevar.analysis.metrics import smooth
    from safevar.analysis.plots import colour

    names = [label(p.values) for p, _ in points]
    shown = [f"{n} (one trial)" if d.final.size < 2 else n for n, (_, d) in zip(names, points, strict=True)]
    fig, axes = plt.subplots(1, 3, figsize=(15, 0.5 * len(points) + 2.5), sharey=True)
    for ax, metric in zip(axes, ("mean", "iqm", "std"), strict=True):
        for i, (name, text) in enumerate(zip(names, shown, strict=True)):
            est = estimates[name][metric]
            if est is None:  # one trial: no across-trial std
                ax.text(0.5, i, ONE_TRIAL, transform=ax.get_yaxis_transform(), ha="center", va="center",
                        color=colour(i))  # fmt: skip
                continue
            ax.errorbar([est.value], [i], xerr=[[est.value - est.low], [est.high - est.value]], fmt="o",
                        color=colour(i), capsize=4, label=text)  # fmt: skip
        ax.set_yticks(range(len(names)), shown)
        ax.set_title(
            {"mean": "mean final score", "iqm": "IQM of the final score", "std": "across-trial std"}[metric]
        )
        ax.set_xlabel(points[0][1].y_label if metric != "std" else "std (ddof = 1)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("grid point")
    handles, texts = axes[0].get_legend_handles_labels()
    fig.legend(handles, texts, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=min(len(texts), 4),
               fontsize="small", title="95% bootstrap intervals over trials (a point with one trial: its value)")  # fmt: skip
    fig.suptitle(f"{section.name}: {section.algorithm} on {section.env}", y=1.03)
    save_figure(fig, figures / f"{stem}-intervals.png")

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, ((_, data), text) in enumerate(zip(points, shown, strict=True)):
        width = max(1, data.curves.shape[1] // 100)
        curves = smooth(data.curves, width) if width > 1 else data.curves
        step = max(1, curves.shape[1] // 200)
        mean, low, high = stats.mean_band(curves[:, ::step], reps=min(reps, 500))
        x = data.x[::step]
        ax.plot(x, mean, color=colour(i), label=text)
        if data.final.size >= 2:
            ax.fill_between(x, low, high, color=colour(i), alpha=0.2, linewidth=0)
    ax.set_title(f"{section.name}: mean across trials, 95% bootstrap band")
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
    for i, (name, text) in enumerate(zip(names, shown, strict=True)):
        profile, low, high = profiles[name]
        ax.plot(taus, profile, color=colour(i), label=text)
        if finals[name].size >= 2:
            ax.fill_between(taus, low, high, color=colour(i), alpha=0.15, linewidth=0)
    ax.set_title(f"{section.name}: performance profiles, 95% bootstrap bands")
    ax.set_xlabel(f"final score tau ({points[0][1].y_label})")
    ax.set_ylabel("fraction of trials with score > tau")
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    save_figure(fig, figures / f"{stem}-profiles.png")


def run(args: argparse.Namespace) -> int:
    if args.reps < 100:
        raise ValueError(f"--reps must be >= 100, got {args.reps}")
    out = args.out if args.out is not None else args.dirs[0]
    if args.mv_lambda is not None and not args.mv_lambda >= 0:
        raise ValueError(f"--mv-lambda must be >= 0, got {args.mv_lambda}")
    path = write_report(list(args.dirs), out, reps=args.reps, mv_lambda=args.mv_lambda)
    print(f"wrote {path} and {out / 'report'}/")
    return 0
