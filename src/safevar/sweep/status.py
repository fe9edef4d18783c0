"""``safevar status DIR``: each job of a sweep (or of a ``train safe-ppo`` run) as done, running, failed or
pending, from the job files alone (nothing needs to be running)."""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

from safevar.io import read_json
from safevar.sweep.cluster import NO_STORAGE_NOTE, RAY_FILE
from safevar.sweep.jobs import state_of

STATES = ("done", "running", "failed", "pending")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", type=Path, metavar="DIR", help="a sweep directory (it holds plan.json)")


def job_states(out: Path) -> list[tuple[str, str, str]]:
    """``(job id, state, detail)`` of every job planned in ``out``."""
    from safevar.sweep import PLAN_FILE, TRAIN_JOBS_DIR

    plan_path = out / PLAN_FILE
    if not plan_path.is_file() and (out / TRAIN_JOBS_DIR / PLAN_FILE).is_file():
        plan_path = out / TRAIN_JOBS_DIR / PLAN_FILE
    if not plan_path.is_file():
        from safevar.runs.psi_runs import SWEEP_FILE

        if (out / SWEEP_FILE).is_file():  # a train run's trial folders copied without their job records
            raise FileNotFoundError(
                f"{out} has a {SWEEP_FILE} but no job records ({TRAIN_JOBS_DIR}/{PLAN_FILE}): a copy of a run's "
                "trial folders, which has no job states; safevar report reads it"
            )
        raise FileNotFoundError(f"no {PLAN_FILE} in {out}: not a sweep directory")
    plan = read_json(plan_path)
    try:
        jobs = [(job_name(job), plan_path.parent / job["state"]) for job in plan["jobs"]]
    except (KeyError, TypeError):
        raise ValueError(f"{plan_path} is not a sweep plan") from None
    return [(job_id, *state_of(state)) for job_id, state in jobs]


def job_name(job: dict) -> str:
    """A job as ``status`` lists it: its id, which names the first of its trials (``psi0/trial-0``), with the range
    when it trains several (``psi0/trial-0..19``)."""
    trials = job.get("trials") or []
    if len(trials) > 1 and str(job["id"]).endswith(f"-{trials[0]}"):
        return f"{job['id']}..{trials[-1]}"
    return str(job["id"])


def run(args: argparse.Namespace) -> int:
    rows = job_states(args.dir)
    width = max(len(job_id) for job_id, _, _ in rows)
    for job_id, state, detail in rows:
        print(f"{job_id:<{width}}  {state:<7}  {detail}".rstrip())
    counts = collections.Counter(state for _, state, _ in rows)
    print(", ".join(f"{counts[s]} {s}" for s in STATES) + f" ({len(rows)} jobs)")
    if counts["done"] < len(rows) and ray_without_storage(args.dir):
        print(f"note: {NO_STORAGE_NOTE}")
    return 0


def ray_without_storage(out: Path) -> bool:
    """Whether the sweep in ``out`` last ran on Ray with no ``--storage`` (its ``ray.json`` says so)."""
    try:
        return (out / RAY_FILE).is_file() and read_json(out / RAY_FILE).get("storage") is None
    except (OSError, ValueError, AttributeError):
        return False
