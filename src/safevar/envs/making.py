"""``gymnasium.make`` as every safevar command calls it: a user's ``module:Env-v0`` whose module does not import is
a one-line error naming the id, and MuJoCo's warning about Gymnasium's own HalfCheetah XML is not printed."""

from __future__ import annotations

import contextlib
import importlib
import sys
from collections.abc import Iterator
from typing import Any

# MuJoCo >= 3.3 warns on every load of Gymnasium's half_cheetah.xml ("compiler attribute 'settotalmass' is
# deprecated"): Gymnasium's file to change, nothing a user can act on, and it came before every real error.
QUIET_MUJOCO_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)


@contextlib.contextmanager
def quiet_mujoco_deprecations() -> Iterator[None]:
    """MuJoCo's warnings pass through as before, except those of :data:`QUIET_MUJOCO_WARNINGS`."""
    mujoco = sys.modules.get("mujoco")
    if mujoco is None:
        try:
            import mujoco
        except ImportError:  # no MuJoCo, no MuJoCo warnings
            yield
            return
    previous = mujoco.get_mju_user_warning()

    def warn(message: str) -> None:
        if any(text in message for text in QUIET_MUJOCO_WARNINGS):
            return
        if previous is not None:
            previous(message)
        else:
            print(f"WARNING: {message}", file=sys.stderr)

    mujoco.set_mju_user_warning(warn)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def import_env_module(env_id: Any) -> None:
    """Import the module of a ``module:Env-v0`` id (as ``gymnasium.make`` would); any error there is a one-line
    ``ValueError`` naming the id and the module."""
    if not isinstance(env_id, str) or ":" not in env_id:
        return
    module = env_id.rpartition(":")[0]
    try:
        importlib.import_module(module)
    except Exception as exc:  # the user's module: whatever it raises is their error to read, in one line
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise ValueError(f"environment {env_id!r}: importing its module {module!r} failed: {text}") from None


def make(env_id: Any, **kwargs: Any) -> Any:
    """``gymnasium.make(env_id, **kwargs)`` after :func:`import_env_module`, with :func:`quiet_mujoco_deprecations`."""
    import gymnasium as gym

    import_env_module(env_id)
    with quiet_mujoco_deprecations():
        return gym.make(env_id, **kwargs)
