"""Run directories that never lose results: everything is written to a staging folder beside ``DIR`` and moved into
place only when the run has finished, so a crash or Ctrl-C leaves an earlier ``DIR`` untouched.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from safevar.envs import ENV_ID
from safevar.envs.model import TabularModel, make_model


def check_destination(out: str | os.PathLike, overwrite: bool) -> Path:
    """Refuse, before any work is done, to replace a directory that already holds something."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ValueError(f"--out {out} already holds results; choose another directory or pass --overwrite")
    return out


@contextlib.contextmanager
def staged_run(out: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a staging directory; on success it replaces ``out`` (the old one is removed only after the move)."""
    out = check_destination(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.replace(out, old / "run")
    os.replace(stage, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def add_env_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("environment")
    group.add_argument(
        "--env", default=ENV_ID, help=f"Gymnasium id of a discrete environment (default: {ENV_ID})"
    )
    group.add_argument(
        "--layout", metavar="FILE", help="ASCII map file for safevar/FourRooms-v0 (see README)"
    )
    group.add_argument(
        "--slip", type=float, help="FourRooms: probability that a move goes astray (default 0.2)"
    )
    group.add_argument(
        "--slip-mode",
        choices=("action", "neighbour"),
        help="FourRooms: how a move goes astray (default action)",
    )
    group.add_argument(
        "--frozen-std", type=float, help="FourRooms: std of the frozen cells' reward (default 8)"
    )


def env_kwargs_from_args(args: argparse.Namespace) -> dict[str, Any]:
    kwargs: dict[str, Any] = {}
    if args.layout is not None:
        path = Path(args.layout)
        if not path.is_file():
            raise ValueError(f"--layout {path}: no such file")
        kwargs["layout"] = path.read_text(encoding="utf-8")
    for name in ("slip", "slip_mode", "frozen_std"):
        if getattr(args, name, None) is not None:
            kwargs[name] = getattr(args, name)
    if kwargs and args.env != ENV_ID:
        raise ValueError(f"--layout/--slip/--slip-mode/--frozen-std apply to {ENV_ID}, not to {args.env}")
    return kwargs


def model_from_args(args: argparse.Namespace) -> tuple[TabularModel, dict[str, Any]]:
    kwargs = env_kwargs_from_args(args)
    return make_model(args.env, **kwargs), kwargs


def psi_label(psi: float) -> str:
    return f"psi={psi:g}"


def psi_slug(psi: float) -> str:
    return f"psi{psi:g}".replace(".", "p")
