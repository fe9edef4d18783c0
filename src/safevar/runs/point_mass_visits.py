"""Test rollouts of Safe PPO on ``safevar/FrozenPointMass-v0``: state visitation, the frozen share, the heat maps.

When a Safe PPO job's environment is a :class:`~safevar.envs.FrozenPointMassEnv` (checked by making it),
:mod:`.safe_ppo_run` draws :data:`TEST_EPISODES` fresh episodes of every trial's final policy
(:func:`safevar.deep.safe_ppo.evaluate`: sampled actions, frozen observation statistics, the env seeds of
``safevar evaluate``) and keeps, per trial, the visit counts of the positions every step starts from
(:data:`BINS_PER_CELL` bins per cell side), the share of those steps that start in a frozen cell and the episodes'
returns. The run's ``summary.json`` then gives per point ``frozen_visit_fraction`` (mean over trials, and per trial)
and the test returns' mean, within-policy std and CVaR(10%) (averaged over trials), and ``visitation.png`` draws one
heat map per point (the trials' counts summed), the paper's Fig. 2. Positions are read back from the float32
observations, exact to about 1e-6 cells.
"""

from __future__ import annotations

from typing import Any

import numpy as np

TEST_EPISODES = 100
BINS_PER_CELL = 4


def point_mass_env(env_id: str) -> Any | None:
    """The unwrapped env of ``env_id`` if it is a FrozenPointMass (its map geometry), else None."""
    import gymnasium as gym

    from safevar.envs import FrozenPointMassEnv

    try:
        env = gym.make(env_id, disable_env_checker=True)
    except gym.error.Error:
        return None
    base = env.unwrapped
    env.close()
    return base if isinstance(base, FrozenPointMassEnv) else None


def rollout_visits(
    ckpt: dict[str, Any], geometry: Any, episodes: int = TEST_EPISODES
) -> dict[str, np.ndarray]:
    """Visit counts ``[rows * b, cols * b]``, the frozen share of the steps and the returns of ``episodes`` test
    episodes of a checkpoint's policy."""
    from safevar.deep.safe_ppo import evaluate
    from safevar.envs.frozen_point_mass import visit_counts

    positions: list[np.ndarray] = []

    def observe(obs: np.ndarray, counted: np.ndarray) -> None:
        positions.append(geometry.positions(obs[counted]))

    returns = evaluate(ckpt, episodes, observe=observe)
    where = np.concatenate(positions)
    cells = np.floor(where).astype(np.int64)
    frozen = geometry.frozen_cells[cells[:, 1], cells[:, 0]]
    return {
        "visits": visit_counts(where, geometry.grid_shape, BINS_PER_CELL),
        "frozen_fraction": np.array(frozen.mean()),
        "returns": returns,
    }


def job_arrays(ckpts: list[dict[str, Any]], geometry: Any) -> dict[str, np.ndarray]:
    """The test arrays of a job's trials, with a leading trials axis: ``test_visits``, ``test_frozen_fraction``,
    ``test_returns``."""
    runs = [rollout_visits(ckpt, geometry) for ckpt in ckpts]
    return {
        "test_visits": np.stack([r["visits"] for r in runs]),
        "test_frozen_fraction": np.array([float(r["frozen_fraction"]) for r in runs]),
        "test_returns": np.stack([r["returns"] for r in runs]),
    }


def summary_fields(arrays: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """A point's test figures over its jobs (empty when the jobs have no test returns; the frozen share only on
    FrozenPointMass)."""
    from safevar.analysis.risk import cvar

    if not arrays or "test_returns" not in arrays[0]:
        return {}
    returns = np.concatenate([a["test_returns"] for a in arrays])
    fields: dict[str, Any] = {"test_episodes": int(returns.shape[1])}
    if "test_frozen_fraction" in arrays[0]:
        frozen = np.concatenate([a["test_frozen_fraction"] for a in arrays])
        fields["frozen_visit_fraction"] = float(frozen.mean())
        fields["frozen_visit_fraction_trials"] = frozen.tolist()
    fields.update({
        "test_return_mean": float(returns.mean()),
        "test_return_std_within": float(np.mean([np.std(r, ddof=1) for r in returns])),
        "test_return_cvar_10": float(np.mean([cvar(r, 0.1) for r in returns])),
    })  # fmt: skip
    return fields


def draw(points: list[Any], labels: list[str], env_id: str, path: Any) -> None:
    """``visitation.png``: one heat map per point (its trials' counts summed)."""
    from safevar.analysis.point_mass_plots import MapVisits, visitation_figure
    from safevar.io import save_figure

    geometry = point_mass_env(env_id)
    panels = []
    for point, label in zip(points, labels, strict=True):
        visits = sum(a["test_visits"].sum(axis=0) for a in point.arrays)
        frozen = np.concatenate([a["test_frozen_fraction"] for a in point.arrays])
        trials = sum(a["test_returns"].shape[0] for a in point.arrays)
        episodes = trials * point.arrays[0]["test_returns"].shape[1]
        panels.append(
            MapVisits(
                visits,
                geometry.walls,
                geometry.frozen_cells,
                geometry.goal_cell,
                label,
                float(frozen.mean()),
                episodes,
            )  # fmt: skip
        )
    per_trial = point.arrays[0]["test_returns"].shape[1]
    title = f"State visitation of {env_id}: test rollouts, {per_trial} episodes per trial, trials summed"
    save_figure(visitation_figure(panels, title), path, dpi=100)
