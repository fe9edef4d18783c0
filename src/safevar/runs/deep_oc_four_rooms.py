"""Deep Safe OC on Four Rooms evaluated as the tabular agent is: the learned options as tables, exactly.

Every observation of a Four Rooms env (one-hot vectors or pixels) is the image of one state of its tabular model
(:func:`safevar.envs.four_rooms.observations_of_states`), so a trial's networks applied to the image of every state
give its options as tables (:func:`safevar.deep.safe_oc.tabular_options`): ``pi(a|s, w)``, ``beta(s, w)`` and
``mu(w|s)``. On the option model (:mod:`safevar.tabular.option_model`) they are evaluated exactly and sampled as the
tabular Safe OC's final options are (:mod:`safevar.runs.safe_oc_run`):

* the exact mean and std of the discounted return from the start distribution (:func:`safevar.exact.start_return`,
  through :func:`safevar.runs.rundir.exact_summary`), in the env's own reward units (the agent's
  ``reward_scale`` is a training device and is not applied);
* the exact frozen-visit fraction: the expected steps begun in frozen cells over the expected steps of an episode
  (:func:`safevar.tabular.safe_oc.cell_visits`); both exact figures are without the env's time limit;
* where the options end: the share of each option's expected terminations, and of its expected arrivals, in the
  cells within one step of a hallway (:func:`hallway_figures`; exact, from
  :func:`safevar.tabular.option_model.termination_flow`): options that end near hallways (the Option-Critic
  picture) have a termination share above their arrival share;
* :data:`TEST_EPISODES` test episodes on the option model and one recorded trajectory from state 0 (the top-left
  corner), :func:`safevar.tabular.rollouts.sample_option_rollouts` with the trial's seed and the env's time limit:
  the test-phase visits and frozen fraction, the returns for ``safevar report``'s risk table, Fig. 5's trajectory.

:mod:`.deep_safe_oc_run` does this for every trial of a job once the batch has trained, when :func:`four_rooms_env`
recognises the job's env; it keeps the figures as job arrays (leading trials axis), puts them per point in
``summary.json`` (:func:`summary_fields`) and draws Fig. 2, Fig. 5 and the termination maps with the tabular
agent's figure code (:func:`draw`, :func:`safevar.runs.safe_oc_run.draw_option_maps`).

Which envs: any id whose unwrapped env is a :class:`~safevar.envs.FourRoomsEnv` (``safevar/FourRoomsOneHot-v0``,
``safevar/FourRoomsPixels-v0``, a user's own registration with another map or slip) and whose observations, as the
agent gets them, are exactly the ``onehot`` or ``pixels`` observations of the model's states (checked on a reset).
``safevar/FourRooms-v0`` itself (integer observations) is not one: deep Safe OC needs a Box observation space.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from safevar.config import psi_text
from safevar.envs.model import TabularModel

TEST_EPISODES = 100
DEFAULT_MAX_STEPS = 500  # the test episodes' time limit when the env has none (Four Rooms' own)

EXACT_NOTE = (
    "exact_*: each trial's final options as tables over the Four Rooms states, evaluated on the option model: the "
    "discounted return from the start distribution (mean, std; env reward units) and the expected share of steps "
    "begun in frozen cells, both without the time limit; mean over trials and *_per_trial. frozen_visit_fraction, "
    "test_*: test episodes sampled on the option model (test_episodes per trial)"
)


@dataclasses.dataclass(frozen=True)
class FourRooms:
    """What evaluating a deep agent exactly needs of a Four Rooms env."""

    model: TabularModel
    obs_mode: str  # "onehot" or "pixels": what the agent sees
    max_steps: int  # the time limit of an episode (the test episodes')
    layout: str  # the ASCII map (where the hallways are)


def four_rooms_env(env_id: str, max_episode_steps: int = 0) -> FourRooms | None:
    """The model, observation mode and time limit of ``env_id`` if it is a Four Rooms env the deep agent sees as
    one-hot vectors or pixels of the model's states, else None (``max_episode_steps``: the config's override)."""
    import gymnasium as gym

    from safevar.envs.four_rooms import FourRoomsEnv, observation_space_of, observations_of_states

    try:
        env = gym.make(env_id, disable_env_checker=True)
    except (gym.error.Error, ImportError, TypeError, ValueError):
        return None
    try:
        base = env.unwrapped
        if not isinstance(base, FourRoomsEnv):
            return None
        for mode in ("onehot", "pixels"):
            if env.observation_space == observation_space_of(base.model, mode):
                break
        else:
            return None
        obs, _ = env.reset(seed=0)
        if not np.array_equal(obs, observations_of_states(base.model, mode, np.array([base.s]))[0]):
            return None  # a wrapper changes what the agent sees
        limit = max_episode_steps or (env.spec.max_episode_steps if env.spec else None) or DEFAULT_MAX_STEPS
        return FourRooms(base.model, mode, int(limit), base.layout)
    finally:
        env.close()


def options_of(nets: Any, env: FourRooms, rms: Any = None, clip_obs: float = 10.0) -> dict[str, np.ndarray]:
    """Trial 0 of ``nets``'s options as tables over ``env``'s states (:func:`safevar.deep.safe_oc.tabular_options`
    on the image of every state, normalised with ``rms`` as in training)."""
    from safevar.deep.safe_oc import tabular_options
    from safevar.envs.four_rooms import observations_of_states

    return tabular_options(nets, observations_of_states(env.model, env.obs_mode), rms, clip_obs)


def options_of_checkpoint(ckpt: dict[str, Any], env: FourRooms) -> dict[str, np.ndarray]:
    """A checkpoint's options as tables, loaded as ``safevar evaluate`` loads it
    (:func:`safevar.deep.safe_oc.policy_from_checkpoint`: the networks and the frozen observation statistics)."""
    from safevar.deep.safe_oc import policy_from_checkpoint

    config, nets, rms, _ = policy_from_checkpoint(ckpt)
    return options_of(nets, env, rms, config.clip_obs)


def exact_figures(model: TabularModel, options: dict[str, np.ndarray], gamma: float) -> dict[str, float]:
    """The exact mean and std of the discounted start return and the exact frozen-visit fraction of one trial's
    options (tables of :func:`options_of`); NaN where the options may never reach the goal."""
    from safevar.runs.rundir import exact_summary
    from safevar.tabular import option_model
    from safevar.tabular.safe_oc import cell_visits

    pi, beta, mu = options["intra_policy"], options["termination"], options["option_policy"]
    start = exact_summary([(option_model.option_model(model, beta, mu), option_model.flat_policy(pi))], gamma)
    try:
        visits, _ = cell_visits(model, pi, beta, mu)
        frozen = float(visits[model.frozen].sum() / visits.sum())
    except np.linalg.LinAlgError:
        frozen = float("nan")
    return {
        "mean": start["exact_start_return_mean"],
        "std": start["exact_start_return_std"],
        "frozen_fraction": frozen,
    }


HALLWAY_RADIUS = 1  # "near a hallway": a hallway cell or a free cell next to one


def hallway_figures(model: TabularModel, layout: str, options: dict[str, np.ndarray]) -> dict[str, Any]:
    """Where one trial's options end, exactly (:func:`safevar.tabular.option_model.termination_flow`): per option
    the share of its expected terminations, and of its expected arrivals, in the cells within
    :data:`HALLWAY_RADIUS` of a hallway of ``layout`` (:func:`safevar.envs.four_rooms.hallway_states`), and both
    pooled over the options (keys ``hallway_<name>`` of :func:`~safevar.tabular.option_model.hallway_shares`); NaN
    where the options may never reach the goal; and each option's mean beta there against elsewhere
    (:func:`~safevar.tabular.option_model.hallway_beta_ratio`). ``options``: the tables of :func:`options_of`."""
    from safevar.envs.four_rooms import hallway_states
    from safevar.tabular.option_model import hallway_beta_ratio, hallway_shares, termination_flow

    tables = (options["intra_policy"], options["termination"], options["option_policy"])
    try:
        flow = termination_flow(model, *tables)
    except np.linalg.LinAlgError:
        flow = (np.full(tables[1].shape, np.nan), np.full(tables[1].shape, np.nan))
    near = hallway_states(layout, HALLWAY_RADIUS)
    shares = {**hallway_shares(*flow, near), **hallway_beta_ratio(options["termination"], near)}
    return {f"hallway_{name}": value for name, value in shares.items()}


def job_arrays(
    tables: list[dict[str, np.ndarray]],
    env: FourRooms,
    seeds: list[int],
    gamma: float,
    episodes: int = TEST_EPISODES,
) -> dict[str, np.ndarray]:
    """The exact figures, the test rollouts and the tables of a job's trials (trial k: ``tables[k]``, rollouts
    seeded ``seeds[k]``), leading trials axis: ``exact_mean``, ``exact_std``, ``exact_frozen_fraction`` ``[T]``;
    ``test_returns``, ``test_discounted_returns`` ``[T, episodes]``; ``test_visits [T, S]``;
    ``test_trajectory_states``, ``test_trajectory_options`` ``[T, max_steps + 1]`` (-1 after the end);
    ``intra_policy [T, S, W, A]``, ``termination``, ``option_policy`` ``[T, S, W]``."""
    from safevar.tabular.rollouts import sample_option_rollouts

    exact = [exact_figures(env.model, t, gamma) for t in tables]
    hallways = [hallway_figures(env.model, env.layout, t) for t in tables]
    rollouts = [
        sample_option_rollouts(
            env.model,
            t["intra_policy"][None],
            t["termination"][None],
            t["option_policy"][None],
            episodes,
            seed=seed,
            gamma=gamma,
            max_steps=env.max_steps,
        )  # fmt: skip
        for t, seed in zip(tables, seeds, strict=True)
    ]
    stack = lambda name: np.concatenate([getattr(r, name) for r in rollouts])  # noqa: E731
    return {
        "exact_mean": np.array([e["mean"] for e in exact]),
        "exact_std": np.array([e["std"] for e in exact]),
        "exact_frozen_fraction": np.array([e["frozen_fraction"] for e in exact]),
        "test_returns": stack("returns"),
        "test_discounted_returns": stack("discounted_returns"),
        "test_visits": stack("visits"),
        "test_frozen_fraction": np.concatenate([r.frozen_visit_fraction for r in rollouts]),
        "test_trajectory_states": stack("trajectory_states"),
        "test_trajectory_options": stack("trajectory_options"),
        **{name: np.array([h[name] for h in hallways]) for name in hallways[0]},
        **{
            name: np.stack([t[name] for t in tables])
            for name in ("intra_policy", "termination", "option_policy")
        },
    }


def checkpoint_arrays(paths: list[Path], env: FourRooms, configs: list[Any]) -> dict[str, np.ndarray]:
    """:func:`job_arrays` of the final checkpoints in ``paths`` (trial k trained with ``configs[k]``)."""
    from safevar.deep.safe_oc import CHECKPOINT_NAME, load_checkpoint

    tables = [options_of_checkpoint(load_checkpoint(p / CHECKPOINT_NAME), env) for p in paths]
    return job_arrays(tables, env, [c.seed for c in configs], configs[0].gamma)


def has_maps(arrays: dict[str, np.ndarray]) -> bool:
    return "exact_mean" in arrays


def _merged(point: Any, name: str) -> np.ndarray:
    return np.concatenate([a[name] for a in point.arrays])


def summary_fields(point: Any) -> dict[str, Any]:
    """A point's exact and test figures over its jobs (empty when its jobs have none): means over trials and the
    per-trial lists."""
    if not has_maps(point.arrays[0]):
        return {}
    fields: dict[str, Any] = {}
    for key, name in (
        ("exact_start_return_mean", "exact_mean"),
        ("exact_start_return_std", "exact_std"),
        ("exact_frozen_visit_fraction", "exact_frozen_fraction"),
        ("frozen_visit_fraction", "test_frozen_fraction"),
    ):
        values = _merged(point, name)
        fields[key], fields[key + "_per_trial"] = float(values.mean()), values.tolist()
    returns = _merged(point, "test_discounted_returns")
    fields.update({
        "test_episodes": int(returns.shape[1]),
        "test_discounted_return_mean": float(returns.mean()),
        "test_discounted_return_std_within": float(np.mean(returns.std(axis=1, ddof=1))),
        "test_return_mean": float(_merged(point, "test_returns").mean()),
    })  # fmt: skip
    for name in ("termination_share", "arrival_share", "beta_ratio"):
        if f"hallway_{name}" in point.arrays[0]:  # jobs written before them have none
            fields[f"hallway_{name}_per_trial"] = _merged(point, f"hallway_{name}").tolist()
            pooled = _merged(point, f"hallway_{name}_pooled")
            fields[f"hallway_{name}_pooled_per_trial"] = pooled.tolist()
            fields[f"hallway_{name}_pooled"] = (
                float(np.nanmean(pooled)) if np.isfinite(pooled).any() else None
            )
    return fields


def report_fields(point: Any) -> tuple[np.ndarray | None, dict[str, np.ndarray]]:
    """``ReportData.rollouts`` (the test episodes' discounted returns, ``[trials, episodes]``, as the tabular
    Safe OC reports) and its per-trial figures; ``(None, {})`` without maps."""
    if not has_maps(point.arrays[0]):
        return None, {}
    return _merged(point, "test_discounted_returns"), {
        "frozen share of test steps": _merged(point, "test_frozen_fraction"),
        "exact frozen-visit fraction": _merged(point, "exact_frozen_fraction"),
        "exact std of the start return": _merged(point, "exact_std"),
    }


def draw(out: Path, env_id: str, points: list[Any]) -> None:
    """fig2_visitation.png, fig5_trajectories.png and terminations_<psi>.png of points with maps, drawn by the
    tabular Safe OC's :func:`~safevar.runs.safe_oc_run.draw_option_maps` (labels and file names as its)."""
    from safevar.runs.rundir import psi_label, psi_slug
    from safevar.runs.safe_oc_run import OptionMaps, draw_option_maps
    from safevar.runs.tabular_family import point_labels

    env = four_rooms_env(env_id)
    if env is None:
        raise ValueError(f"{env_id} is not a Four Rooms env with one-hot or pixel observations")
    labels = point_labels(points) or [(psi_label(p.config.psi), psi_slug(p.config.psi)) for p in points]
    maps = []
    for point, (label, slug) in zip(points, labels, strict=True):
        frozen = _merged(point, "test_frozen_fraction")
        maps.append(
            OptionMaps(
                label,
                slug,
                _merged(point, "test_visits").sum(axis=0),
                len(frozen),
                float(frozen.mean()),
                point.arrays[0]["test_trajectory_states"][0],
                point.arrays[0]["test_trajectory_options"][0],
                point.arrays[0]["termination"][0],
                note=f", exact {np.mean(_merged(point, 'exact_frozen_fraction')):.3f}",
            )  # fmt: skip
        )
    draw_option_maps(out, env.model, maps)


def format_rows(summary: dict[str, Any]) -> list[str]:
    """The exact figures of a summary's points as text lines (none without maps)."""
    rows = [r for r in summary["psi"] if "exact_start_return_mean" in r]
    if not rows:
        return []
    halls = all(r.get("hallway_termination_share_pooled") is not None for r in rows)
    head = f"{'psi':>14} {'exact G':>8} {'std':>6} {'frozen (exact)':>14} {'frozen (test)':>13}"
    lines = [head + (f" {'ends near halls':>15} {'passes halls':>12}" if halls else "")]
    for r in rows:
        line = (
            f"{psi_text(r['psi']):>14} {r['exact_start_return_mean']:>8.2f} {r['exact_start_return_std']:>6.2f} "
            f"{r['exact_frozen_visit_fraction']:>14.3f} {r['frozen_visit_fraction']:>13.3f}"
        )
        if halls:
            line += (
                f" {r['hallway_termination_share_pooled']:>15.3f} {r['hallway_arrival_share_pooled']:>12.3f}"
            )
        lines.append(line)
    lines.append(
        "exact G: the final options' discounted start return on the Four Rooms model (mean, std), mean over trials; "
        "frozen: share of steps in frozen cells (exact, and in the test episodes)"
        + (
            "; ends near halls / passes halls: the share of the options' expected terminations / arrivals in cells "
            "within one step of a hallway (exact, pooled over the options, mean over trials)"
            if halls
            else ""
        )
    )
    return lines
