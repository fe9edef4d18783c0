"""``safevar evaluate RUN_DIR``: fresh rollouts of saved Safe PPO or deep Safe OC policies; mean, std and CVaR(10%)
of the return.

``RUN_DIR`` is one trial folder (it holds ``checkpoint.pt``) or a sweep folder (every ``checkpoint.pt`` below
it). The observation statistics saved in each checkpoint are used frozen. Results go to
``RUN_DIR/evaluation.json`` (written atomically) and are printed as a table (``--json`` prints the JSON
instead).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from safevar.config import psi_text
from safevar.io import write_json

CVAR_ALPHA = 0.1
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
    """``(agent module, checkpoint)`` of a Safe PPO or a deep Safe OC checkpoint (a foreign file: Safe PPO's error)."""
    from safevar.deep import safe_oc, safe_ppo

    try:
        return safe_ppo, safe_ppo.load_checkpoint(path)
    except ValueError as not_ppo:
        try:
            return safe_oc, safe_oc.load_checkpoint(path)
        except ValueError:
            raise not_ppo from None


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

    from safevar.analysis.risk import cvar, std_across_trials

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
                "std": float(np.std(returns)),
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
        "std": "std over the evaluation episodes (ddof=0); std_across_trials: sample std of the trial means",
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
