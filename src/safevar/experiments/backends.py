"""Where jobs run: in this process, in a local pool of worker processes, or as Ray tasks.

Every backend runs :func:`safevar.experiments.jobs.execute` on ``(job, state_dir)`` pairs, so the files a job
leaves, and its numbers, are the same on all of them. A worker that dies mid-job (SIGKILL, out of memory) is
replaced and its job retried, up to ``retries`` times; the retry continues from the job's own checkpoint where the
algorithm keeps one (Safe PPO), and starts the job again otherwise (the tabular batches, which are seeded).
"""

from __future__ import annotations

import collections
import contextlib
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from safevar.experiments.jobs import execute, record_failure

Task = tuple[dict[str, Any], str]  # (job dict, state dir)
Report = Callable[[dict[str, Any], dict[str, Any]], None]  # (job dict, status) after each job
BACKENDS = ("local", "ray")
RAY_HINT = "pip install 'safevar[ray]'"


def threads_per_worker(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def _set_threads(threads: int) -> None:
    """Threads of the compiled kernels in this process; the results do not depend on them (one random stream
    per trial), only the speed does. Torch threads are set per job from the config."""
    with contextlib.suppress(Exception):
        import numba

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))


def run_in_process(tasks: Sequence[Task], report: Report, progress: Any = False) -> None:
    """One job after another in this process (``train`` commands and ``reproduce``: their progress bars show)."""
    for job, state in tasks:
        report(job, execute(job, state, progress))


# ------------------------------------------------------------------------------------------------ local pool
def _die_with_parent() -> None:
    """Linux: the worker gets SIGKILL when its driver dies, so a killed sweep leaves no orphan computing."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes
            import signal

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _worker_main(conn: Any, threads: int) -> None:
    _die_with_parent()
    _set_threads(threads)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        job, state = task
        conn.send(execute(job, state))


def run_local(tasks: Sequence[Task], report: Report, workers: int, retries: int = 2) -> None:
    """A pool of ``workers`` spawned processes; a worker that dies is replaced and its job retried."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    context = mp.get_context("spawn")  # no forked numba threads, torch or MuJoCo state
    queue = collections.deque(tasks)
    deaths: collections.Counter[str] = collections.Counter()
    threads = threads_per_worker(workers)
    pool: list[dict[str, Any]] = []

    def start() -> dict[str, Any]:
        parent, child = context.Pipe()
        process = context.Process(target=_worker_main, args=(child, threads), name="safevar-worker")
        process.start()
        child.close()
        worker = {"process": process, "conn": parent, "task": None}
        pool.append(worker)
        return worker

    try:
        for _ in range(min(workers, len(queue))):
            start()
        while queue or any(w["task"] is not None for w in pool):
            for worker in pool:
                if worker["task"] is None and queue and worker["process"].is_alive():
                    worker["task"] = queue.popleft()
                    worker["conn"].send(worker["task"])
            busy = [w for w in pool if w["task"] is not None]
            ready = wait([w["conn"] for w in busy] + [w["process"].sentinel for w in busy])
            for worker in busy:
                if worker["conn"] in ready or worker["process"].sentinel in ready:
                    status = None
                    with contextlib.suppress(EOFError, OSError):
                        if worker["conn"].poll():
                            status = worker["conn"].recv()
                    job, state = worker["task"]
                    if status is not None:
                        worker["task"] = None
                        report(job, status)
                        continue
                    if worker["process"].is_alive():
                        continue
                    worker["process"].join()
                    code = worker["process"].exitcode
                    pool.remove(worker)
                    deaths[job["id"]] += 1
                    why = f"signal {-code}" if code is not None and code < 0 else f"exit status {code}"
                    if deaths[job["id"]] <= retries:
                        print(f"safevar: worker running {job['id']} died ({why}); retrying", file=sys.stderr)
                        queue.appendleft((job, state))
                    else:
                        reason = f"its worker died {deaths[job['id']]} times (last: {why})"
                        report(job, record_failure(state, job["id"], reason))
                    if queue and len(pool) < workers:
                        start()
            if queue and not pool:
                start()
    finally:
        for worker in pool:
            with contextlib.suppress(Exception):
                worker["conn"].send(None)
        for worker in pool:
            worker["process"].join(timeout=5)
            if worker["process"].is_alive():
                worker["process"].kill()
                worker["process"].join()


# ------------------------------------------------------------------------------------------------------- Ray
def _ray_execute(job: dict[str, Any], state: str, threads: int) -> dict[str, Any]:
    _set_threads(threads)
    return execute(job, state)


def import_ray() -> Any:
    try:
        import ray
    except ModuleNotFoundError:
        raise ValueError(f"--backend ray needs Ray, which is not installed: {RAY_HINT}") from None
    return ray


def run_ray(
    tasks: Sequence[Task], report: Report, workers: int | None, address: str | None = None, retries: int = 2
) -> None:
    """The jobs as Ray tasks, on the cluster at ``address`` or on a local Ray instance bound to 127.0.0.1.

    Ray only executes: each task writes its own files (atomically) and returns a small status, and Ray retries a
    task whose worker died (``max_retries``); a job that raised is recorded as failed, not retried.
    """
    ray = import_ray()
    own = not ray.is_initialized()
    if own:
        common = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR"}
        if address:
            ray.init(address=address, **common)
        else:
            cpus = workers or os.cpu_count() or 1
            ray.init(address="local", num_cpus=cpus, _node_ip_address="127.0.0.1", **common)
    try:
        limit = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(_ray_execute)
        queue = collections.deque(tasks)
        pending: dict[Any, Task] = {}
        while queue or pending:
            while queue and len(pending) < limit:
                job, state = queue.popleft()
                pending[remote.remote(job, state, 1)] = (job, state)
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                job, state = pending.pop(ref)
                try:
                    status = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    reason = f"Ray gave up after {retries} retries: {type(exc).__name__}"
                    status = record_failure(state, job["id"], reason)
                report(job, status)
    finally:
        if own:
            ray.shutdown()
