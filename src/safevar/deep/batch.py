"""Running a batch of trials as pipelined groups, and resuming it: the plumbing every batched deep agent shares.

An agent splits its K trials into groups (each group: one vector env, one set of batched networks) that implement
:class:`Group`; :func:`run_pipelined` steps one group's envs in the main thread while the previous group learns in a
worker thread (torch and MuJoCo release the GIL), and writes checkpoints only when every group has reached the same
iteration, so that a batch is always saved as a whole. Groups never share state, so the schedule changes the
wall-clock time and never the numbers. :func:`catch_up` repairs the one inconsistency a kill can leave: a batch
whose trial checkpoints were written at two iterations (killed between two trials' writes).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from safevar.config import check


class Group(Protocol):
    iteration: int  # iterations this group has finished
    done_this_call: int  # of which in this call

    @property
    def steps_per_iteration(self) -> int: ...

    def rollout(self) -> Any:
        """Step the group's envs for one rollout (main thread)."""

    def learn(self, rollout: Any) -> Any:
        """Advantages and update of one rollout (worker thread: touch nothing but this group)."""

    def finish(self, rollout: Any, learned: Any) -> list[Callable[[], None]] | None:
        """Count the iteration, record its metrics; if a checkpoint is due, take it now and return its writers."""


def check_batch(configs: Sequence[Any], varying: Sequence[str] = ("psi", "seed")) -> None:
    """Configs of one batch may differ only in the ``varying`` fields (one-line ValueError otherwise)."""
    check(len(configs) >= 1, "a batch needs at least one config")
    blank = {name: getattr(configs[0], name) for name in varying}
    shared = [dataclasses.replace(c, **blank) for c in configs]
    for same in shared:
        if same != shared[0]:
            fields = [
                f.name
                for f in dataclasses.fields(same)
                if getattr(same, f.name) != getattr(shared[0], f.name)
            ]
            raise ValueError(
                f"configs of one batch may differ only in {' and '.join(varying)}, not in {', '.join(fields)}"
            )


def check_run_dirs(run_dirs: Sequence[str | Path] | None, trials: int) -> list[Path] | None:
    if run_dirs is None:
        return None
    paths = [Path(d) for d in run_dirs]
    check(len(paths) == trials, f"{trials} configs need {trials} run_dirs, got {len(paths)}")
    check(len(set(paths)) == len(paths), "every trial of a batch needs its own run_dir")
    return paths


def split(trials: int, groups: int) -> list[slice]:
    """Contiguous, nearly equal slices of ``range(trials)``, at most ``groups`` of them."""
    bounds = np.linspace(0, trials, min(groups, trials) + 1).round().astype(int)
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def run_pipelined(
    groups: Sequence[Group],
    *,
    end: int,
    max_iterations: int | None,
    progress: bool | Callable[[int], None],
    total_steps: int,
    initial_steps: int,
) -> None:
    """Advance every group to iteration ``end`` (or by ``max_iterations`` in this call), pipelined.

    Round robin: the group furthest behind (and not the one learning) rolls out in the main thread while the worker
    learns from the previous rollout; then the main thread waits for the worker and records that iteration.
    ``progress`` is True for a tqdm bar over ``total_steps`` or a callable that gets each iteration's steps.
    """
    bar = None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=total_steps, initial=initial_steps, unit="step")
    report = progress if callable(progress) else None
    pending: dict[int, tuple[int, list[Callable[[], None]]]] = {}

    def wanted(group: Group) -> bool:
        return group.iteration < end and (max_iterations is None or group.done_this_call < max_iterations)

    learning: tuple[int, Any, Any] | None = None  # (group index, future, rollout)
    with ThreadPoolExecutor(max_workers=1) as worker:
        try:
            while True:
                ready = [
                    g
                    for g, group in enumerate(groups)
                    if wanted(group) and (learning is None or g != learning[0])
                ]
                if not ready and learning is None:
                    break
                g = min(ready, key=lambda i: groups[i].iteration) if ready else None
                rollout = groups[g].rollout() if g is not None else None
                if learning is not None:
                    done, future, done_rollout = learning
                    learning = None
                    writers = groups[done].finish(done_rollout, future.result())
                    if writers is not None:
                        pending[done] = (groups[done].iteration, writers)
                    if len(pending) == len(groups) and len({it for it, _ in pending.values()}) == 1:
                        for _, group_writers in pending.values():  # the whole batch at one iteration
                            for write in group_writers:
                                write()
                        pending.clear()
                    if bar is not None:
                        bar.update(groups[done].steps_per_iteration)
                    if report is not None:
                        report(groups[done].steps_per_iteration)
                if g is not None:
                    learning = (g, worker.submit(groups[g].learn, rollout), rollout)
        finally:
            if learning is not None:
                learning[1].cancel()
            if bar is not None:
                bar.close()


def catch_up(
    ckpts: list[dict[str, Any]],
    advance: Callable[[list[int], int], None],
    reload: Callable[[int], dict[str, Any]],
) -> list[dict[str, Any]]:
    """Bring trials whose checkpoint lags the others' iteration up to it.

    ``advance(trials, iteration)`` trains those trials from their checkpoints up to ``iteration`` and writes their
    checkpoints; ``reload(k)`` reads trial k's checkpoint again. Trials are independent, so this gives the numbers
    an uninterrupted batch would have given.
    """
    while len({int(c["iteration"]) for c in ckpts}) > 1:
        iterations = [int(c["iteration"]) for c in ckpts]
        low = min(iterations)
        lagging = [k for k, i in enumerate(iterations) if i == low]
        advance(lagging, min(i for i in iterations if i > low))
        for k in lagging:
            ckpts[k] = reload(k)
    return ckpts
