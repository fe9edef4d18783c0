"""Non-finite numbers are never a result: a run whose learned quantities overflow (a huge psi, a huge learning rate)
stops with one line that names the quantity and the step, before anything of it is written.

The checks only read the arrays, so they change no number of a run that stays finite.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np


class NonFiniteError(ValueError):
    """A learned quantity became NaN or infinite."""


def _array(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def first_non_finite(arrays: Mapping[str, Any], limit: float = np.inf) -> tuple[str, int] | None:
    """``(name, trial)`` of the first array in ``arrays`` (leading axis: trials) with a NaN, an infinite element or
    one larger in magnitude than ``limit``, and the first trial where it is; None when every element is fine."""
    for name, value in arrays.items():
        array = _array(value)
        if array.dtype.kind not in "fc":
            continue
        bad = ~np.isfinite(array) | (np.abs(array) > limit) if limit < np.inf else ~np.isfinite(array)
        if bad.any():
            trial = int(np.argwhere(bad.reshape(bad.shape[0], -1).any(axis=1))[0, 0]) if bad.ndim else 0
            return name, trial
    return None


def run_episodes_checked(
    run: Callable[[int, int], None],
    first: int,
    count: int,
    state: Sequence[np.ndarray],
    watched: Mapping[str, np.ndarray],
    label: str,
) -> None:
    """``run(first, count)`` (episodes ``first .. first + count - 1`` of a kernel that updates ``state`` in place),
    then a check that every table in ``watched`` is finite. If one is not, the chunk is replayed from a copy of
    ``state`` one episode at a time (chunking changes no number), and a :class:`NonFiniteError` names the table,
    the episode and the trial where it first overflowed."""
    saved = [array.copy() for array in state]
    run(first, count)
    if first_non_finite(watched) is None:
        return
    for array, copy in zip(state, saved, strict=True):
        array[...] = copy
    for episode in range(first, first + count):
        run(episode, 1)
        found = first_non_finite(watched)
        if found is not None:
            raise NonFiniteError(f"{label}: {found[0]} became non-finite (NaN or inf) in episode {episode + 1} "
                                 f"of trial {found[1]}; nothing was written (a smaller psi or learning rate keeps "
                                 "it finite)")  # fmt: skip
    raise AssertionError("a chunk overflowed but none of its episodes did when replayed")  # pragma: no cover
