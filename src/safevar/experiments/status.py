"""``safevar status DIR``: each job of a sweep (or of a ``train safe-ppo`` run) as done, running, failed or
pending, from the job files alone (nothing needs to be running)."""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

from safevar.experiments.jobs import state_of
from safevar.io import read_json

STATES = ("done", "running", "failed", "pending")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", type=Path, metavar="DIR", help="a sweep directory (it holds plan.json)")


def job_states(out: Path) -> list[tuple[str, str, str]]:
    """``(job id, state, detail)`` of every job planned in ``out``."""
    from safevar.experiments.sweep import PLAN_FILE

    plan_path = out / PLAN_FILE
    if not plan_path.is_file() and (out / ".jobs" / PLAN_FILE).is_file():
        plan_path = out / ".jobs" / PLAN_FILE
    if not plan_path.is_file():
        raise FileNotFoundError(f"no {PLAN_FILE} in {out}: not a sweep directory")
    plan = read_json(plan_path)
    try:
        jobs = [(job["id"], plan_path.parent / job["state"]) for job in plan["jobs"]]
    except (KeyError, TypeError):
        raise ValueError(f"{plan_path} is not a sweep plan") from None
    return [(job_id, *state_of(state)) for job_id, state in jobs]


def run(args: argparse.Namespace) -> int:
    rows = job_states(args.dir)
    width = max(len(job_id) for job_id, _, _ in rows)
    for job_id, state, detail in rows:
        print(f"{job_id:<{width}}  {state:<7}  {detail}".rstrip())
    counts = collections.Counter(state for _, state, _ in rows)
    print(", ".join(f"{counts[s]} {s}" for s in STATES) + f" ({len(rows)} jobs)")
    return 0
