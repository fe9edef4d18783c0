"""One job's life on disk, the same on every backend.

A job's state folder holds, each written atomically:

- ``running.json`` while an attempt runs (pid, host, attempt number, start time). A killed attempt leaves it
  behind; the next attempt reads its number and counts on from it.
- ``result.npz`` (the job's arrays) and then ``done.json`` (attempts, seconds, host, the algorithm's info): a job
  is finished exactly when ``done.json`` exists, and a finished job is never run again.
- ``failed.json`` (the one-line reason) when the job raised an error; a rerun with ``--resume`` tries it again.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from safevar.io import read_json, read_npz, write_json, write_npz
from safevar.runs.algorithms import JobSpec, get

RUNNING, DONE, FAILED, RESULT = "running.json", "done.json", "failed.json", "result.npz"


def one_line(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return " ".join(text.split())


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()) + f".{int(time.time() * 1e6) % 1_000_000:06d}Z"


def execute(job_data: dict[str, Any], state_dir: str, progress: Any = False) -> dict[str, Any]:
    """Run one job unless it has finished; return ``{"status": "done" | "failed", ...}``.

    Never raises for an error of the job itself: the reason goes to ``failed.json`` (one line) and is returned.
    """
    from safevar.config import config_from_dict

    job = JobSpec.from_dict(job_data)
    state = Path(state_dir)
    if (state / DONE).is_file():
        return {"status": "done", "skipped": True, **read_json(state / DONE)}
    state.mkdir(parents=True, exist_ok=True)
    for stale in state.glob(".*.tmp"):  # the partial file of an attempt that was killed mid-write
        with contextlib.suppress(FileNotFoundError):
            stale.unlink()
    attempt = 1
    if (state / RUNNING).is_file():
        with contextlib.suppress(ValueError, KeyError, TypeError):
            attempt = int(read_json(state / RUNNING)["attempt"]) + 1
    with contextlib.suppress(FileNotFoundError):
        (state / FAILED).unlink()
    started = time.perf_counter()
    write_json(
        state / RUNNING, {"job": job.id, "pid": os.getpid(), "host": socket.gethostname(), "attempt": attempt,
                          "started": _now()},
    )  # fmt: skip
    try:
        algorithm = get(job.algorithm)
        config = config_from_dict(algorithm.config_class(), job.config)
        arrays, info = algorithm.run_job(job, config, Path(job.workdir), progress)
        write_npz(state / RESULT, **{k: np.asarray(v) for k, v in arrays.items()})
    except Exception as exc:  # the job's own error: recorded, the sweep goes on with the other jobs
        record = {"job": job.id, "reason": f"{type(exc).__name__}: {one_line(exc)}", "attempt": attempt,
                  "finished": _now()}  # fmt: skip
        write_json(state / FAILED, record)
        with contextlib.suppress(FileNotFoundError):
            (state / RUNNING).unlink()
        return {"status": "failed", **record}
    record = {
        "job": job.id,
        "attempts": attempt,
        "seconds": round(time.perf_counter() - started, 4),
        "finished": _now(),
        "pid": os.getpid(),
        "host": socket.gethostname(),
        **info,
    }
    write_json(state / DONE, record)
    with contextlib.suppress(FileNotFoundError):
        (state / RUNNING).unlink()
    return {"status": "done", **record}


def record_failure(state_dir: str, job_id: str, reason: str) -> dict[str, Any]:
    """Written by a driver when the job's worker died too often (the job could not write it itself)."""
    record = {"job": job_id, "reason": reason, "finished": _now()}
    write_json(Path(state_dir) / FAILED, record)
    return {"status": "failed", **record}


def state_of(state_dir: Path) -> tuple[str, str]:
    """``(state, detail)`` of a job folder: done, failed (reason), running (pid, host), or pending."""
    if (state_dir / DONE).is_file():
        done = read_json(state_dir / DONE)
        return "done", f"{done.get('seconds', float('nan')):.1f} s, attempts {done.get('attempts', 1)}"
    if (state_dir / FAILED).is_file():
        return "failed", str(read_json(state_dir / FAILED).get("reason", "unknown"))
    if (state_dir / RUNNING).is_file():
        running = read_json(state_dir / RUNNING)
        alive = _alive(running.get("pid"), running.get("host"))
        where = f"pid {running.get('pid')} on {running.get('host')}, attempt {running.get('attempt')}"
        if alive is False:
            return "pending", f"interrupted ({where}); runs again with --resume"
        return "running", f"{where}, since {running.get('started')}"
    return "pending", ""


def _alive(pid: Any, host: Any) -> bool | None:
    """Whether ``pid`` runs, when it is on this host; None when that cannot be told."""
    if host != socket.gethostname() or not isinstance(pid, int):
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    with contextlib.suppress(OSError):  # a killed process that nobody has reaped yet is a zombie: not running
        with open(f"/proc/{pid}/status", encoding="utf-8") as handle:
            if "State:\tZ" in handle.read():
                return False
    return True


def job_folders(job: JobSpec, state_dir: Path) -> list[Path]:
    """The folders that hold a job's files and no other job's: its state folder and, for a job of some of a
    point's trials, their folders ``workdir/trial-<k>`` (the point's ``workdir`` is shared with its other jobs);
    a job of the whole point owns its ``workdir``."""
    from safevar.runs.psi_runs import trial_folder

    workdir = Path(job.workdir)
    owned = [workdir / trial_folder(k) for k in job.trials] if job.trials else [workdir]
    return [state_dir, *(folder for folder in owned if folder != state_dir)]


def load_result(state_dir: Path) -> dict[str, np.ndarray]:
    return read_npz(state_dir / RESULT)
