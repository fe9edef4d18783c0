"""``safevar train safe-ppo``: Safe PPO trials for several psi, each psi's trials one batch (up to 20 a job) on the
local pool of :mod:`safevar.sweep`, then the Fig. 3 summary. This module is also Safe PPO's description
of itself to the registry (:data:`FAMILY`, :data:`ALGORITHM`): the deep family
(:mod:`safevar.runs.deep_family`) does the rest.

Layout of ``--out DIR`` (the deep family's)::

    DIR/sweep.json                    the algorithm, the base config, the psi values and the number of trials
    DIR/psi-<psi>/trial-<k>/          one folder per (psi, trial); trial k uses seed + k for every psi
        config.json  metrics.csv  episodes.csv  checkpoint.pt  tensorboard/
    DIR/.jobs/                        each job's state: done.json once finished (see safevar.sweep.jobs)
    DIR/summary.json                  per psi: mean and across-trial std of the final score
    DIR/score.png  DIR/score_std.png  the paper's Fig. 3: score vs steps with +-1 std bands; averaged std per psi
    DIR/visitation.png                on safevar/FrozenPointMass-v0 only: test-rollout heat maps, one per psi
                                      (and the frozen share of the test steps in summary.json; see point_mass_visits)
    DIR/budget.png                    with --std-budget: each trial's psi and running std against B over training
                                      (and in summary.json the share of trials whose 100 test episodes meet B)

The score is the mean raw return of the last 100 training episodes.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from safevar.io import save_figure
from safevar.runs import deep_family, point_mass_visits
from safevar.runs.algorithms import JobSpec, Point
from safevar.runs.deep_family import DeepFamily

NAME = "safe-ppo"


def job_arrays(
    job: JobSpec, config: Any, configs: list, paths: list[Path], length: int, checkpoints: bool = True
) -> dict[str, np.ndarray]:
    """On FrozenPointMass the test rollouts for the heat maps and the frozen share; on any other env with
    ``test_episodes`` > 0 the final policies' test returns, as ``safevar evaluate`` draws them. Both need the
    final checkpoints: nothing without ``checkpoints``."""
    from safevar.deep.safe_ppo import CHECKPOINT_NAME, evaluate, load_checkpoint

    if not checkpoints:
        return {}
    geometry = point_mass_visits.point_mass_env(config.env)
    episodes = int(job.options.get("test_episodes", 0))
    if geometry is not None:
        ckpts = [load_checkpoint(p / CHECKPOINT_NAME) for p in paths]
        return point_mass_visits.job_arrays(ckpts, geometry)
    if episodes > 0:
        returns = [evaluate(load_checkpoint(p / CHECKPOINT_NAME), episodes) for p in paths]
        return {"test_returns": np.stack(returns)}  # [trials, episodes]
    return {}


def write_outputs(
    out: Path, env: str, env_kwargs: dict, options: dict, points: list[Point], timing: bool
) -> dict:
    """score.png and score_std.png; returns the summary (per point: mean and across-trial std of the final
    score, the across-trial std averaged over training)."""
    per_psi = []
    curves: dict[Any, tuple[np.ndarray, np.ndarray]] = {}
    only_psi = all(set(p.values) <= {"psi"} for p in points)
    for point in points:
        steps, scores, entry = deep_family.score_entry(point)
        curves[point.config.psi if only_psi else _label(point.values)] = (steps, scores)
        entry.update(point_mass_visits.summary_fields(point.arrays))
        entry.update(deep_family.budget_fields(point))
        if not only_psi:
            entry.update({k: v for k, v in point.values.items() if k != "psi"})
        per_psi.append(entry)
    summary = {"score": deep_family.SCORE_NOTE, "psi": per_psi}
    out.mkdir(parents=True, exist_ok=True)
    save_figure(deep_family.score_axes(curves, env).figure, out / "score.png", dpi=100)
    labels = None if only_psi else [_label(p.values) for p in points]
    save_figure(deep_family.std_axes(per_psi, env, labels=labels).figure, out / "score_std.png", dpi=100)
    names = labels or [_objective_label(p.config) for p in points]
    if "test_visits" in points[0].arrays[0]:
        point_mass_visits.draw(points, names, env, out / "visitation.png")
    deep_family.draw_budgets(out, points, names, "Safe PPO", env)
    return summary


def _objective_label(config: Any) -> str:
    if config.objective == "mvpi":
        return f"MVPI, mv_lambda = {config.mv_lambda:g}"
    if deep_family.budget_of(config):
        return f"psi starts at {config.psi:g}"
    return f"psi = {config.psi:g}"


def _label(values: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}" for k, v in values.items())


def print_summary(summary: dict[str, Any]) -> None:
    print(f"{'psi':>6} {'trials':>6} {'steps':>9} {'score mean':>11} {'std':>9} {'avg std':>9}")
    for row in summary["psi"]:
        print(
            f"{row['psi']:>6g} {row['trials']:>6d} {row['steps']:>9d} {row['final_score_mean']:>11.1f} "
            f"{row['final_score_std']:>9.1f} {row['averaged_across_trial_std']:>9.1f}"
        )
    deep_family.print_budgets(summary)
    sys.stdout.flush()


FAMILY = DeepFamily(
    name=NAME,
    title="Safe PPO",
    agent="safevar.deep.safe_ppo",
    checkpoint_format="safevar.safe_ppo",  # safevar.deep.safe_ppo.CHECKPOINT_FORMAT (not imported: no torch here)
    write_outputs=write_outputs,
    report=deep_family.score_report,
    print_summary=print_summary,
    job_arrays=job_arrays,
    # test_episodes: fresh test episodes of each trial's final policy (safevar evaluate's), kept as the job's
    # test_returns for the report's risk table; FrozenPointMass always draws its 100 (with the heat maps)
    options={"trials": 1, "test_episodes": 0},
    risk_knobs=("psi", "mv_lambda"),  # MVPI's risk weight: mv_lambda 0 is plain PPO
)
ALGORITHM = FAMILY.algorithm()
add_arguments, run = FAMILY.add_arguments, FAMILY.run  # the train command
report_data, read_run, check = FAMILY.report, FAMILY.read_run, FAMILY.check
