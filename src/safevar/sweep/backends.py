"""Where jobs run: in this process, in a local pool of worker processes, or as Ray tasks.

Every backend runs :func:`safevar.sweep.jobs.execute` on ``(job, state_dir)`` pairs, so the files a job
leaves, and its numbers, are the same on all of them. A worker that dies mid-job (SIGKILL, out of memory) is
replaced and its job retried, up to ``retries`` times; the retry continues from the job's own checkpoint where the
algorithm keeps one (Safe PPO), and starts the job again otherwise (the tabular batches, which are seeded). On a
Ray cluster without a shared filesystem the files travel with the tasks (:mod:`safevar.sweep.cluster`).
"""

from __future__ import annotations

import collections
import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from safevar.runs.algorithms import JobSpec
from safevar.sweep import cluster
from safevar.sweep.jobs import execute, one_line, record_failure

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
CONNECT_TIMEOUT = 30.0  # seconds: an address that does not answer, a cluster without a free CPU


def _ray_execute(
    job: dict[str, Any], state: str, threads: int, context: cluster.Context | None, carried: cluster.Files
) -> dict[str, Any]:
    _set_threads(threads)
    if context is None:  # a caller of run_ray without a sweep directory: the nodes see the paths
        return execute(job, state)
    return cluster.run_task(job, state, context, carried)


def import_ray() -> Any:
    try:
        import ray
    except ModuleNotFoundError:
        raise ValueError(f"--backend ray needs Ray, which is not installed: {RAY_HINT}") from None
    return ray


def _cpus(which: Callable[[], dict[str, float]]) -> float:
    with contextlib.suppress(Exception):  # the GCS restarting: as good as none
        return float(which().get("CPU", 0))
    return 0.0


@contextlib.contextmanager
def ray_session(
    address: str | None, workers: int | None, connect_timeout: float = CONNECT_TIMEOUT
) -> Iterator[Any]:
    """Ray, connected to the cluster at ``address`` (or a local instance bound to 127.0.0.1) for the block and
    shut down after it; a session already open is used as it is.

    An address where nothing answers within ``connect_timeout`` seconds, and a cluster where no CPU is free by
    then, are one-line ValueErrors (Ray itself would retry for minutes, or wait for ever).
    """
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    common = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR"}
    if address:
        cluster.check_address(address, connect_timeout)
        ray.init(address=address, **common)
    else:
        cpus = workers or os.cpu_count() or 1
        ray.init(address="local", num_cpus=cpus, _node_ip_address="127.0.0.1", **common)
    try:
        where = f"the Ray cluster at {address}" if address else "the local Ray instance"
        deadline = time.monotonic() + connect_timeout
        if _cpus(ray.available_resources) < 1:
            print(f"safevar: {where} has no free CPU; waiting up to {connect_timeout:g} s", file=sys.stderr)
        while _cpus(ray.available_resources) < 1:
            if time.monotonic() > deadline:
                total = _cpus(ray.cluster_resources)
                raise ValueError(f"{where} has no free CPU after {connect_timeout:g} s ({total:g} CPUs in all): "
                                 "start a node with CPUs (ray start --address ...), or wait for its other "
                                 "work")  # fmt: skip
            time.sleep(0.2)
        yield ray
    finally:
        ray.shutdown()


def run_ray(
    tasks: Sequence[Task], report: Report, workers: int | None, address: str | None = None, retries: int = 2,
    context: cluster.Context | None = None, connect_timeout: float = CONNECT_TIMEOUT,
) -> None:  # fmt: skip
    """The jobs as Ray tasks, on the cluster at ``address`` or on a local Ray instance bound to 127.0.0.1.

    With a ``context`` (:func:`safevar.sweep.cluster.prepare`), a task on a node that cannot see the sweep
    directory runs its job in a folder of its own and returns its files, which are written here
    (:mod:`safevar.sweep.cluster`); otherwise each task writes its own files (atomically) and returns a
    small status. Ray retries a task whose worker or node died (``max_retries``); a job that raised is recorded
    as failed, not retried. A cluster left with no CPU for ``connect_timeout`` seconds fails the jobs not done.
    """
    with ray_session(address, workers, connect_timeout) as ray:
        limit = workers or max(1, int(_cpus(ray.cluster_resources)))
        remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(_ray_execute)
        out = Path(context["out"]) if context is not None else None
        queue = collections.deque(tasks)
        pending: dict[Any, Task] = {}
        no_cpu_since: float | None = None
        while queue or pending:
            while queue and len(pending) < limit:
                job, state = queue.popleft()
                carried = {} if out is None else cluster.carried_files(JobSpec.from_dict(job), Path(state))
                pending[remote.remote(job, state, 1, context, carried)] = (job, state)
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            if not ready:
                if _cpus(ray.cluster_resources) >= 1:
                    no_cpu_since = None
                    continue
                no_cpu_since = no_cpu_since or time.monotonic()
                if time.monotonic() - no_cpu_since < connect_timeout:
                    continue
                reason = f"the Ray cluster had no CPU left for {connect_timeout:g} s (its nodes died?)"
                for ref in pending:
                    with contextlib.suppress(Exception):
                        ray.cancel(ref, force=True)
                for job, state in [*pending.values(), *queue]:
                    report(job, record_failure(state, job["id"], reason))
                return
            for ref in ready:
                job, state = pending.pop(ref)
                try:
                    status = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:  # safevar's own code raised on the node
                    reason = f"the Ray task raised {type(exc.cause).__name__}: {one_line(exc.cause)}"
                    status = record_failure(state, job["id"], reason)
                except ray.exceptions.RayError as exc:
                    reason = f"Ray gave up after {retries} retries: {type(exc).__name__}"
                    status = record_failure(state, job["id"], reason)
                if "files" in status and out is not None:
                    cluster.receive(status, JobSpec.from_dict(job), Path(state), out)
                report(job, status)
