"""``safevar evaluate RUN_DIR``: fresh rollouts of saved Safe PPO or deep Safe OC policies; mean, std and CVaR(10%)
of the return.

Per trial, over its evaluation episodes: ``mean``; ``std``, the sample std (``ddof=1``, the convention of
``safevar report`` and :mod:`safevar.analysis.stats`; NaN for a single episode); ``cvar_10``, the mean of the
worst 10% of the returns (:func:`safevar.analysis.risk.cvar`). Files written before this convention hold the
population std (``ddof=0``) in ``std``; their ``returns`` are the same, and ``safevar report`` recomputes its
own figures from those.

``RUN_DIR`` is one trial folder (it holds ``checkpoint.pt``) or a sweep folder (every ``checkpoint.pt`` below
it). The observation statistics saved in each checkpoint are used frozen. Results go to
``RUN_DIR/evaluation.json`` (written atomically) and are printed as a table (``--json`` prints the JSON
instead).
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from safevar.config import psi_text
from safevar.io import write_json

EVALUATION_FILE = "evaluation.json"  # in the run directory; safevar report reads its returns


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a trial folder or a sweep folder")
    parser.add_argument(
        "--episodes", type=int, default=100, help="fresh episodes per checkpoint (default: 100)"
    )
    parser.add_argument(
        "--seed", type=int, default=10_000, help="seed of the evaluation envs and noise (default: 10000)"
    )
    parser.add_argument(
        "--deterministic", action="store_true", help="act with the policy mean instead of sampling"
    )
    parser.add_argument("--json", action="store_true", help="print the JSON instead of the table")
    parser.add_argument(
        "--quiet", action="store_true", help="no progress bar (shown on a terminal, on stderr)"
    )


def find_checkpoints(run_dir: Path) -> list[Path]:
    from safevar.deep.safe_ppo import CHECKPOINT_NAME

    if not run_dir.is_dir():
        raise NotADirectoryError(f"not a directory: {run_dir}")
    if (run_dir / CHECKPOINT_NAME).is_file():
        return [run_dir / CHECKPOINT_NAME]
    found = sorted(run_dir.rglob(CHECKPOINT_NAME))
    if not found:
        raise FileNotFoundError(f"no {CHECKPOINT_NAME} in {run_dir} or below it")
    return found


def load_any(path: Path) -> tuple[Any, dict[str, Any]]:
    """``(agent module, checkpoint)`` of a checkpoint of any registered deep agent, chosen by the checkpoint's
    recorded format tag (:func:`safevar.runs.algorithms.by_checkpoint_format`), then validated by that
    agent's own loader."""
    from safevar.deep.checkpoint import read_checkpoint
    from safevar.runs.algorithms import REGISTRY, by_checkpoint_format, get

    contents = read_checkpoint(path)
    tag = contents.get("format") if isinstance(contents, dict) else None
    algorithm = by_checkpoint_format(tag)
    if algorithm is None or algorithm.agent is None:
        known = sorted(f for name in REGISTRY if (f := get(name).checkpoint_format) is not None)
        raise ValueError(
            f"{path} is not a safevar checkpoint (format tag {tag!r}; known: {', '.join(known)})"
        )
    agent = importlib.import_module(algorithm.agent)
    return agent, agent.load_checkpoint(path)


def within_std(returns: np.ndarray) -> float:
    """The sample std (``ddof=1``) of one trial's evaluation returns; NaN for a single episode (no spread seen)."""
    returns = np.asarray(returns, dtype=float)
    return float(np.std(returns, ddof=1)) if returns.size > 1 else float("nan")


def _psi(value: Any) -> float | list[float]:
    return [float(v) for v in value] if isinstance(value, list | tuple) else float(value)


def evaluate_run(
    run_dir: Path,
    episodes: int = 100,
    seed: int = 10_000,
    deterministic: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """Evaluate every checkpoint of a run; return (and write) the evaluation record. ``progress``: a bar over the
    checkpoints on stderr when it is a terminal."""
    from tqdm.auto import tqdm

    from safevar.analysis.risk import CVAR_ALPHA, cvar, std_across_trials

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    rows = []
    paths = find_checkpoints(run_dir)
    bar = tqdm(  # on a terminal only, as the sweep's
        paths, desc=f"evaluate {run_dir.name}", unit="trial", disable=None if progress else True
    )
    for path in bar:
        trial = str(path.parent.relative_to(run_dir)) if path.parent != run_dir else "."
        bar.set_postfix_str(trial)
        agent, ckpt = load_any(path)
        returns = agent.evaluate(ckpt, episodes, seed=seed, deterministic=deterministic)
        rows.append(
            {
                "trial": trial,
                "env_id": ckpt["config"]["env"],
                "psi": _psi(ckpt["config"]["psi"]),
                "seed": int(ckpt["config"]["seed"]),
                "trained_steps": int(ckpt["global_step"]),
                "finished": bool(ckpt["finished"]),
                "episodes": int(returns.size),
                "mean": float(np.mean(returns)),
                "std": within_std(returns),
                "cvar_10": cvar(returns, CVAR_ALPHA),
                "returns": [float(r) for r in returns],
            }
        )
    per_psi = []
    psis = {json.dumps(row["psi"]): row["psi"] for row in rows}  # a per-option psi is a list
    for psi in sorted(psis, key=lambda text: (isinstance(psis[text], list), psis[text])):
        group = [row for row in rows if json.dumps(row["psi"]) == psi]
        means = np.array([row["mean"] for row in group])
        per_psi.append(
            {
                "psi": group[0]["psi"],
                "trials": len(group),
                "mean": float(np.mean(means)),
                "std_across_trials": std_across_trials(means),
                "mean_std": float(np.mean([row["std"] for row in group])),
                "mean_cvar_10": float(np.mean([row["cvar_10"] for row in group])),
            }
        )
    record = {
        "episodes": episodes,
        "seed": seed,
        "deterministic": deterministic,
        "std": "sample std (ddof=1) over the evaluation episodes; std_across_trials: sample std of the trial means",
        "cvar_10": "mean of the worst 10% of the episodic returns (safevar.analysis.risk.cvar)",
        "returns": "each evaluation episode's raw return, in the order they ended (safevar report reads them)",
        "trials": rows,
        "per_psi": per_psi,
    }
    write_json(run_dir / EVALUATION_FILE, record)
    return record


def format_table(record: dict[str, Any]) -> str:
    lines = [f"{'trial':<24} {'psi':>6} {'episodes':>8} {'mean':>10} {'std':>9} {'CVaR10%':>10}"]
    for row in record["trials"]:
        lines.append(
            f"{row['trial']:<24} {psi_text(row['psi']):>6} {row['episodes']:>8d} {row['mean']:>10.1f} "
            f"{row['std']:>9.1f} {row['cvar_10']:>10.1f}"
        )
    if len(record["trials"]) > 1:
        lines.append("")
        lines.append(f"{'per psi':<24} {'psi':>6} {'trials':>8} {'mean':>10} {'std(tr)':>9} {'CVaR10%':>10}")
        for row in record["per_psi"]:
            lines.append(
                f"{'':<24} {psi_text(row['psi']):>6} {row['trials']:>8d} {row['mean']:>10.1f} "
                f"{row['std_across_trials']:>9.1f} {row['mean_cvar_10']:>10.1f}"
            )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    record = evaluate_run(args.run_dir, args.episodes, args.seed, args.deterministic, progress=not args.quiet)
    if args.json:
        print(json.dumps(record, indent=2))
    else:
        print(format_table(record))
        print(f"written: {args.run_dir / 'evaluation.json'}")
    return 0
